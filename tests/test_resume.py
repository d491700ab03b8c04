"""`cellrt resume`: a job killed mid-cycle continues from its log and ends as if never interrupted."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import procs
import psutil
import pytest

from cellrt.logs.logread import iter_log

ROOT = Path(__file__).resolve().parent.parent


def cellrt(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cellrt.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def toolpaths(path: Path) -> dict[int, np.ndarray]:
    return {json.loads(m.data)["cycle"]: np.array(json.loads(m.data)["z_mm"])
            for m in iter_log(path) if m.topic.endswith("/arm/toolpath")}


def records(path: Path) -> dict[int, dict]:
    return {json.loads(m.data)["cycle"]: json.loads(m.data) for m in iter_log(path) if m.type_name == "CycleRecord"}


def kill_mid_job(log: Path, after_line: str, delay_s: float) -> None:
    """Start a dry run, SIGKILL the runtime `delay_s` after a progress line, then stop what it left behind."""
    p = procs.spawn([sys.executable, "-m", "cellrt.cli", "dry-run", "--seed", "3", "--log", str(log), "--speed", "10"])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = p.stderr.readline().decode()
        if after_line in line or (not line and p.poll() is not None):
            break
    assert p.poll() is None, "the job ended before it could be interrupted"
    time.sleep(delay_s)
    kids = psutil.Process(p.pid).children(recursive=True)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    # The cell outlives its runtime; here it is stopped (the recorder closes the log on SIGTERM).
    for k in kids:
        try:
            k.send_signal(signal.SIGTERM)
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(kids, timeout=30)
    for a in alive:  # a loaded machine can be slow to stop: not what this test is about
        a.kill()
    psutil.wait_procs(alive, timeout=10)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    r = cellrt("dry-run", "--seed", "3", "--log", str(d / "full.mcap"), "--quiet")
    assert r.returncode == 0, r.stderr
    return d / "full.mcap"


@pytest.mark.timeout(240)
def test_killed_mid_motion_then_resumed_ends_like_the_uninterrupted_job(uninterrupted, tmp_path):
    cut = tmp_path / "cut.mcap"
    kill_mid_job(cut, "cycle 2/6", 1.5)  # at speed 10 a pass takes 1.2 s: this lands in cycle 3's motion
    done = records(cut)
    assert max(done) >= 2 and not any(m.type_name == "JobEnd" for m in iter_log(cut))
    r = cellrt("resume", str(cut), "--log", str(tmp_path / "resumed.mcap"))
    assert r.returncode == 0, r.stderr
    assert f"resuming after cycle {max(done)}" in r.stderr and "re-sync: the strip is 0.00 mm" in r.stderr
    full, before, after = toolpaths(uninterrupted), toolpaths(cut), toolpaths(tmp_path / "resumed.mcap")
    assert sorted(full) == sorted(set(before) | set(after))
    for k in full:
        got = after.get(k, before.get(k))
        assert np.max(np.abs(got - full[k])) < 1e-6, (k, np.max(np.abs(got - full[k])))
    last_full, last_res = records(uninterrupted), records(tmp_path / "resumed.mcap")
    k = max(last_full)
    assert max(last_res) == k
    assert np.max(np.abs(np.array(last_full[k]["measured_mm"]) - np.array(last_res[k]["measured_mm"]))) < 1e-6
    meta = next(json.loads(m.data) for m in iter_log(tmp_path / "resumed.mcap") if m.type_name == "JobMetadata")
    assert meta["resumed_from"] == str(cut) and meta["job_id"] == json.loads(
        next(m.data for m in iter_log(cut) if m.type_name == "JobMetadata"))["job_id"]


@pytest.mark.timeout(240)
def test_a_strip_that_moved_is_not_resumed_without_the_operator(tmp_path):
    cut = tmp_path / "cut.mcap"
    kill_mid_job(cut, "cycle 1/6", 0.3)
    # Someone formed the strip further by hand: the persisted strip no longer matches the log.
    strip = tmp_path / "cut.strip.npz"
    with np.load(strip) as d:
        state = dict(d)
    state["kappa_p"] = state["kappa_p"] * 1.5
    np.savez(strip, **state)
    r = cellrt("resume", str(cut), "--log", str(tmp_path / "r.mcap"))
    assert r.returncode == 1
    assert "not continuing" in r.stdout and "Traceback" not in r.stderr
    stops = [json.loads(m.data) for m in iter_log(tmp_path / "r.mcap") if m.type_name == "Command"]
    assert not any(c["action"] == "run_toolpath" for c in stops), "a toolpath ran before the re-sync check"


def test_a_finished_job_is_not_resumed(uninterrupted):
    r = cellrt("resume", str(uninterrupted))
    assert r.returncode == 2 and "nothing to resume" in r.stderr and len(r.stderr.strip().splitlines()) == 1
