"""`cellrt replay`: the twin and the MPC re-run on a log's measurements make the same decisions."""

from __future__ import annotations

import json

import msgspec
import pytest
from test_audit_support import ROOT, dry_run_log, edit_json, rewrite, run_cli

from cellrt.logs import replay
from cellrt.logs.logread import iter_log
from cellrt.twin import twinfile


@pytest.fixture(scope="module")
def log():
    return dry_run_log()


def test_replay_reproduces_the_toolpaths(log, capsys) -> None:
    code, out, err = run_cli(["replay", log, "--json"], capsys)
    r = json.loads(out)
    assert code == 0, r["differences"]
    assert r["identical"] and r["adapt"] is True and r["adapt_source"] == "JobMetadata.adapt"
    assert len(r["cycles"]) >= 1
    for c in r["cycles"]:
        assert c["toolpath_max_diff_mm"] <= 1e-9 and c["prediction_max_diff_mm"] <= 1e-9
        assert c["plan_coeffs_max_diff_mm"] <= 1e-9
        assert c["logged"]["rls_updated"] == c["replayed"]["rls_updated"]
        assert c["logged"]["iterations"] == c["replayed"]["iterations"]
        if c["replayed"]["rls_updated"]:
            assert c["b_max_diff"] <= 1e-9
    assert any(c["replayed"]["rls_updated"] for c in r["cycles"])
    code, out, _ = run_cli(["replay", log], capsys)
    assert code == 0 and "IDENTICAL" in out


def test_replay_without_adaptation(capsys) -> None:
    r = replay.replay(dry_run_log("--no-adapt"))
    assert r["identical"], r["differences"]
    assert r["adapt"] is False and not any(c["replayed"]["rls_updated"] for c in r["cycles"])


def test_changed_toolpath_is_reported_with_its_cycle(log, tmp_path, capsys) -> None:
    def nudge(msg):
        d = msgspec.json.decode(msg.data)
        if msg.type_name == "Toolpath" and d["cycle"] == 2:
            return edit_json(msg, z_mm=[v + (0.01 if i == 5 else 0.0) for i, v in enumerate(d["z_mm"])])
        return msg.data

    code, out, _ = run_cli(["replay", rewrite(log, tmp_path / "nudged.mcap", nudge), "--json"], capsys)
    r = json.loads(out)
    assert code == 1 and not r["identical"]
    first = r["first_difference"]
    assert first["cycle"] == 2 and "toolpath by 0.01" in first["cause"]
    assert [d["cycle"] for d in r["differences"]] == [2]  # the replay's own plans go on unchanged


def test_changed_rls_decision_is_reported(log, tmp_path) -> None:
    rls = [msgspec.json.decode(x.data)["cycle"] for x in iter_log(log)
           if x.type_name == "RlsUpdate"]
    k = rls[0]

    def no_update(msg):
        if msg.type_name == "RlsUpdate" and msgspec.json.decode(msg.data)["cycle"] == k:
            return None
        if msg.type_name == "CycleRecord" and msgspec.json.decode(msg.data)["cycle"] == k:
            return edit_json(msg, rls_updated=False)
        return msg.data

    r = replay.replay(rewrite(log, tmp_path / "no_update.mcap", no_update))
    assert r["first_difference"]["cycle"] == k
    assert "RLS decision differs: the log kept B, the replay updated B" in r["first_difference"]["cause"]


def test_twin_with_another_hash_is_refused(log, tmp_path, capsys) -> None:
    twin = twinfile.load(ROOT / "plans/twins/default.twin.npz")
    other = tmp_path / "other.twin.npz"
    twinfile.save(other, twin.with_B(twin.B * 1.01), {"note": "not the job's twin"})
    code, out, err = run_cli(["replay", log, "--twin", other], capsys)
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "not the twin this job ran with" in err and "Traceback" not in err


def test_attached_twin_is_used_when_the_path_is_gone(log, tmp_path) -> None:
    def moved(msg):  # the twin file is no longer where the job found it
        return edit_json(msg, twin_path=str(tmp_path / "gone.twin.npz")) if msg.type_name == "JobMetadata" else msg.data

    r = replay.replay(rewrite(log, tmp_path / "moved.mcap", moved))
    assert r["identical"] and "attachment twin.npz" in r["twin"]["source"]


def test_a_log_recorded_before_the_decision_core_still_replays_identical(capsys) -> None:
    """tests/fixtures/large-deformation-2026-12.mcap was recorded by the runtime before its decisions
    moved into cellrt/cycle/controller.py (6 cycles, 4 RLS updates, the twin attached). Every later
    runtime must make the same decisions from it, or say why."""
    fixture = ROOT / "tests" / "fixtures" / "large-deformation-2026-12.mcap"
    code, out, _ = run_cli(["replay", str(fixture), "--json"], capsys)
    r = json.loads(out)
    assert code == 0 and r["identical"], r["differences"]
    assert len(r["cycles"]) == 6
    assert sum(bool(c["replayed"]["rls_updated"]) for c in r["cycles"]) == 4
    assert "attachment" in r["twin"]["source"]  # the file the job ran with is not in this repository


def test_replay_reproduces_the_papers_method(tmp_path, capsys) -> None:
    """The shipped plans plan the safe way (the module's log); the paper's method (aim at the target,
    RLS on its triggers, P0 = p0 I) stays selectable and replays as exactly."""
    import subprocess
    import sys

    text = (ROOT / "plans" / "large-deformation.toml").read_text()
    # The paper's method on the paper's twin (trained on its DOE, the raw toolpath as input).
    text = text.replace('twin = "twins/default.twin.npz"', f'twin = "{ROOT / "plans" / "twins" / "paper-doe.twin.npz"}"')
    text = text.replace('method = "safe"', 'method = "paper"').replace("exclude_h2 = true", "exclude_h2 = false")
    text = text.replace('mode = "gain"', 'mode = "rls"').replace("threshold_mm = 8.0", "")
    assert "threshold_mm = " not in text
    text = text.replace("r = 1e-3", "r = 1e-5").replace("stop_without_gain_mm = 0.5", "")
    text = text.replace("error_trigger_mm = 0.2", "error_trigger_mm = 3.0")
    plan = tmp_path / "paper.toml"
    plan.write_text(text)
    log = tmp_path / "paper.mcap"
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--log", str(log), "--quiet"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert log.exists(), r.stderr[-2000:]
    code, out, _ = run_cli(["replay", str(log), "--json"], capsys)
    rep = json.loads(out)
    assert code == 0 and rep["identical"], rep["differences"]
    assert len(rep["cycles"]) >= 2 and any(c["replayed"]["rls_updated"] for c in rep["cycles"])
