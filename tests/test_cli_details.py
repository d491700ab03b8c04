"""Small promises of the command line: where `cellrt doe` writes by default, --speed's range, --debug
after the subcommand, did-you-mean for a misspelt key, and `fake-cell up` saying that it stopped."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import procs
import pytest

from cellrt import cli
from cellrt.errors import BadInput

ROOT = Path(__file__).resolve().parent.parent


def test_doe_without_out_never_overwrites_the_shipped_plan(tmp_path, monkeypatch, capsys) -> None:
    shipped = ROOT / "plans" / "doe.toml"
    before = hashlib.sha256(shipped.read_bytes()).hexdigest()
    monkeypatch.chdir(tmp_path)
    assert cli.main(["doe", "--seed", "3", "--parts", "4"]) == 0
    assert "logs/doe-seed3.toml" in capsys.readouterr().err
    assert (tmp_path / "logs" / "doe-seed3.toml").is_file()
    assert hashlib.sha256(shipped.read_bytes()).hexdigest() == before
    # From the repository root too: the default lands in logs/, which git ignores.
    r = subprocess.run(["git", "check-ignore", "-q", "logs/doe-seed3.toml"], cwd=ROOT)
    assert r.returncode == 0


@pytest.mark.parametrize("speed", ["-1", "nan", "inf", "1e6"])
def test_speed_out_of_range_is_bad_input(speed, capsys) -> None:
    for cmd in (["dry-run"], ["resume", "x.mcap"], ["fake-cell", "up"]):
        assert cli.main([*cmd, "--speed", speed]) == 2, cmd
        err = capsys.readouterr().err
        assert "--speed: expected 0 (as fast as possible) or a factor of real time" in err
        assert len(err.strip().splitlines()) == 1


def test_debug_after_the_subcommand() -> None:
    p = cli.build_parser()
    assert p.parse_args(["dry-run", "--debug"]).debug is True
    assert p.parse_args(["--debug", "dry-run"]).debug is True  # not reset by the subcommand's default
    assert p.parse_args(["dry-run"]).debug is False
    assert p.parse_args(["fake-cell", "up", "--debug"]).debug is True
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", "--speed", "-1", "--debug"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert "Traceback" in r.stderr and "BadInput" in r.stderr


def test_did_you_mean_for_plan_and_cell_file_keys() -> None:
    from cellrt import plan
    from drivers import cellfile

    with pytest.raises(BadInput) as e:
        plan.loads('[job]\nname = "x"\n[mpc]\nhorizn = 3\n', "p.toml")
    assert str(e.value) == "p.toml: mpc.horizn: unknown key; did you mean `horizon`?"
    with pytest.raises(BadInput) as e:
        plan.loads('[job]\nname = "x"\nzzzz = 1\n', "p.toml")
    assert "unknown key (known: name, cell_id, kind" in str(e.value)
    text = (ROOT / "plans" / "cell.toml").read_text()
    assert "[arm]" in text
    with pytest.raises(BadInput) as e:
        cellfile.loads(text.replace("[arm]", "[arm]\nforce_limt_n = 10.0", 1), "cell.toml")
    assert "arm.force_limt_n: unknown key; did you mean `force_limit_n`?" in str(e.value)


@pytest.mark.timeout(90)
def test_fake_cell_up_says_when_it_stops(tmp_path) -> None:
    ep = procs.endpoint()
    p = procs.spawn([sys.executable, "-m", "cellrt.cli", "fake-cell", "up", "--bus", ep],
                    env={"XDG_RUNTIME_DIR": str(tmp_path)})
    try:
        line = p.stdout.readline().decode()
        assert f"up on {ep}" in line, line
        assert list((tmp_path / "cellrt").glob("*.json"))  # ctl can find the cell's bus
        os.kill(p.pid, signal.SIGINT)
        out = p.stdout.read().decode()
        assert p.wait(timeout=60) in (0, 130)
    finally:
        procs.stop(p)
    assert "fake cell cell1 stopped after" in out and "its processes have exited" in out
    assert not list((tmp_path / "cellrt").glob("*.json"))
