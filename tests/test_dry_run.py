"""Whole jobs through real processes and the real bus, checked from their MCAP logs."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import procs
import psutil
import pytest

from cellrt import machine
from cellrt.logs.logread import LogState, iter_log

ROOT = Path(__file__).resolve().parent.parent
LARGE = (ROOT / "plans" / "large-deformation.toml").read_text()


def plan_file(tmp_path: Path, extra: str = "", name: str = "plan.toml") -> Path:
    text = LARGE.replace('twin = "twins/default.twin.npz"', f'twin = "{ROOT / "plans" / "twins" / "default.twin.npz"}"')
    p = tmp_path / name
    p.write_text(text + "\n" + extra)
    return p


def dry_run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def read_log(path: Path) -> tuple[dict[str, list], LogState]:
    st = LogState(path=path)
    by: dict[str, list] = {}
    for msg in iter_log(path, st):
        by.setdefault(msg.type_name, []).append(json.loads(msg.data))
    return by, st


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    d = tmp_path_factory.mktemp("job")
    log = d / "job.mcap"
    r = dry_run(str(plan_file(d)), "--log", str(log), "--seed", "2")
    assert r.returncode == 0, r.stderr
    return log, r


def test_a_whole_job_is_in_the_log(job):
    log, r = job
    assert f"log: {log}" in r.stdout
    by, st = read_log(log)
    assert st.complete and not st.truncated
    states = ["idle"] + [t["dest"] for t in by["StateTransition"]]
    assert machine.check_sequence(states) == (True, "")
    assert states[-1] == "done"
    n_cycles = by["JobEnd"][0]["cycles"]
    assert 1 <= n_cycles <= 6
    # Every cycle went through every state of the cycle, in order.
    for k in range(1, n_cycles + 1):
        seen = [t["dest"] for t in by["StateTransition"] if t["cycle"] == k]
        assert seen[: len(machine.CYCLE_STATES) - 1] == list(machine.CYCLE_STATES[1:]), (k, seen)
    records = by["CycleRecord"]
    assert [c["cycle"] for c in records] == list(range(n_cycles + 1))
    # Every toolpath the arm got starts at z = 0 (h2) and stays in the plan's envelope.
    paths = by["Toolpath"]
    assert len(paths) == n_cycles
    for tp in paths:
        z = np.array(tp["z_mm"])
        assert abs(z[0]) < 1e-9 and z.min() >= -45.0 - 1e-3 and z.max() <= 0.5 + 1e-3
    # The job's decisions are all there: one plan and prediction per cycle, the measurements, the job record.
    assert len(by["PlanResult"]) == n_cycles and len(by["TwinPrediction"]) == n_cycles
    assert len(by["Snapshot"]) >= n_cycles + 1
    assert by["JobMetadata"][0]["twin_hash"] and "[job]" in by["JobMetadata"][0]["plan_toml"]
    # Whether the host kept its CPUs awake for the bus (docs/latency.md): microseconds or "none".
    wake = by["JobMetadata"][0]["options"]["cpu_wake_latency_us"]
    assert wake == "none" or (isinstance(wake, int) and wake >= 0), wake
    names = [n for n, _ in st.metadata]
    assert "job" in names and all(f"cycle-{k}" in names for k in range(n_cycles + 1))


def test_the_job_gets_closer_to_the_target(job):
    log, _ = job
    by, _ = read_log(log)
    errs = [c["max_error_mm"] for c in by["CycleRecord"]]
    assert errs[-1] < 0.2 * errs[0]


def test_state_timeout_faults_and_stops_the_arm(tmp_path):
    log = tmp_path / "t.mcap"
    # At speed 1 a pass takes 12 s: a 0.5 s limit on `stream` must fault the job and stop the arm.
    text = plan_file(tmp_path).read_text().replace("stream = 120.0", "stream = 0.5")
    p = tmp_path / "timeout.toml"
    p.write_text(text)
    t0 = time.monotonic()
    r = dry_run(str(p), "--log", str(log), "--speed", "1", timeout=90)
    assert r.returncode == 1, r.stderr
    assert time.monotonic() - t0 < 30
    assert "state stream timed out" in r.stdout
    by, st = read_log(log)
    assert st.complete
    assert any("state stream timed out" in f["cause"] for f in by["Fault"])
    assert by["StateTransition"][-1]["dest"] == "fault"
    assert any(c["action"] == "stop" for c in by["Command"])
    assert by["JobEnd"][0]["outcome"] == "faulted"


def _wait_line(p: subprocess.Popen, needle: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    seen = []
    while time.monotonic() < deadline:
        line = p.stderr.readline().decode()
        if not line and p.poll() is not None:
            break
        seen.append(line)
        if needle in line:
            return line
    raise AssertionError(f"never saw {needle!r}: {''.join(seen)[-2000:]}")


def ctl(ep: str, action: str) -> None:
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "ctl", action, "--bus", ep], capture_output=True, text=True,
                       timeout=30, cwd=ROOT)
    assert r.returncode == 0, r.stderr


def test_pause_resume_and_abort(tmp_path):
    ep = procs.endpoint()
    log = tmp_path / "ctl.mcap"
    p = procs.spawn([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan_file(tmp_path)), "--log", str(log),
                     "--speed", "20", "--bus", ep])
    _wait_line(p, "preflight ok", 30)
    ctl(ep, "pause")
    _wait_line(p, "paused: waiting", 30)
    time.sleep(1.0)
    ctl(ep, "resume")
    _wait_line(p, "cycle 2/6", 30)
    ctl(ep, "abort")
    assert p.wait(timeout=30) == 1
    by, st = read_log(log)
    assert st.complete
    dests = [t["dest"] for t in by["StateTransition"]]
    assert "paused" in dests and dests[dests.index("paused") + 1] == "home"
    assert dests[-1] == "aborted" and by["JobEnd"][0]["outcome"] == "aborted"
    assert any(c["action"] == "stop" for c in by["Command"])


def test_ctrl_c_leaves_no_process_and_a_closed_log(tmp_path):
    log = tmp_path / "int.mcap"
    p = procs.spawn([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan_file(tmp_path)), "--log", str(log),
                     "--speed", "5"])
    _wait_line(p, "preflight ok", 30)
    children = psutil.Process(p.pid).children(recursive=True)
    assert len(children) >= 6  # router, recorder, world, arm, vicon, gripper
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    assert p.wait(timeout=30) in (1, 130)
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert not alive, alive
    assert log.exists() and not log.with_name(log.name + ".part").exists()
    by, st = read_log(log)
    assert st.complete and by["JobEnd"][0]["outcome"] == "aborted"
    assert any(c["action"] == "stop" for c in by["Command"])
