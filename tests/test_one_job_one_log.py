"""One job, one log: unique default names, never a log written over, a log directory checked before
anything starts, and a fake strip that belongs to its job."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cellrt.benchmarks.fault_harness import MAX_CYCLES, fault_plan, read_log
from cellrt.errors import BadInput
from cellrt.logs import logtarget
from cellrt.logs.recorder import McapSink, job_identity
from fakes.plant import PlantParams
from fakes.world import World

ROOT = Path(__file__).resolve().parent.parent


def cellrt(*args: str, cwd: Path = ROOT, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cellrt.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=dict(os.environ, PYTHONPATH=str(ROOT)))


@pytest.mark.timeout(200)
def test_two_dry_runs_started_in_the_same_second_write_two_complete_logs(tmp_path):
    plan = fault_plan(tmp_path, replace={MAX_CYCLES: "max_cycles = 1"})
    args = [sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--quiet"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    procs_ = [subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
              for _ in range(2)]
    try:
        outs = [p.communicate(timeout=180) for p in procs_]
    finally:
        for p in procs_:
            if p.poll() is None:
                p.kill()
                p.wait()
    for p, (_out, err) in zip(procs_, outs, strict=True):
        assert p.returncode in (0, 3), err[-2000:]  # ran to its end: tolerance met (0) or not (3)
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(logs) == 2, sorted((tmp_path / "logs").iterdir())
    ids = set()
    for log in logs:
        by, st = read_log(log)
        assert st is not None and st.complete, st
        job = by["JobMetadata"][0]["job_id"]
        assert log.name == f"{job}.mcap"  # the log is named after its job
        assert by["JobEnd"][0]["outcome"] == "done" and by["JobEnd"][0]["job_id"] == job
        ids.add(job)
    assert len(ids) == 2
    assert not list((tmp_path / "logs").glob("*.part"))


@pytest.mark.timeout(60)
def test_log_onto_an_existing_log_is_exit_2_and_leaves_it_unchanged(tmp_path):
    plan = fault_plan(tmp_path)
    log = tmp_path / "old.mcap"
    log.write_bytes(b"\x89MCAP0\r\n a finished job's log")
    before = (log.read_bytes(), log.stat().st_mtime_ns)
    t0 = time.monotonic()
    r = cellrt("dry-run", str(plan), "--log", str(log))
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert f"--log {log}" in last and "a log is never written over" in last, last
    assert "Traceback" not in r.stderr and "cell up" not in r.stderr  # nothing started
    assert (log.read_bytes(), log.stat().st_mtime_ns) == before
    assert not log.with_name("old.strip.npz").exists()
    assert time.monotonic() - t0 < 30


@pytest.mark.timeout(60)
def test_a_cut_off_log_is_not_written_over_either(tmp_path):
    plan = fault_plan(tmp_path)
    part = tmp_path / "old.mcap.part"
    part.write_bytes(b"cut off")
    r = cellrt("dry-run", str(plan), "--log", str(tmp_path / "old.mcap"))
    assert r.returncode == 2 and "old.mcap.part" in r.stderr, r.stderr
    assert part.read_bytes() == b"cut off"


@pytest.mark.timeout(30)
def test_the_recorder_never_writes_over_a_file(tmp_path):
    path = tmp_path / "x.mcap"
    path.write_bytes(b"keep")
    with pytest.raises(FileExistsError):
        McapSink(path)
    assert path.read_bytes() == b"keep" and not (tmp_path / "x.mcap.part").exists()
    r = cellrt("record", "--bus", "tcp/127.0.0.1:9", "--out", str(path), timeout=20)
    assert r.returncode == 2 and "a log is never written over" in r.stderr, r.stderr
    assert path.read_bytes() == b"keep"


def test_a_log_that_appears_while_recording_is_not_replaced(tmp_path):
    sink = McapSink(tmp_path / "x.mcap")
    (tmp_path / "x.mcap").write_bytes(b"someone else's")
    with pytest.raises(FileExistsError):
        sink.close()
    assert (tmp_path / "x.mcap").read_bytes() == b"someone else's"
    assert (tmp_path / "x.mcap.part").stat().st_size > 0  # ours stays, under its .part name


def test_job_id_and_log_name_come_from_one_clock_reading(tmp_path):
    a, pa = job_identity("job", tmp_path)
    b, pb = job_identity("job", tmp_path)
    assert pa.name == f"{a}.mcap" and pb.name == f"{b}.mcap" and a != b


@pytest.mark.timeout(60)
def test_preflight_refuses_a_log_directory_it_cannot_write(tmp_path):
    plan = fault_plan(tmp_path)
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    r = cellrt("dry-run", str(plan), "--log", str(blocker / "job.mcap"))
    assert r.returncode == 2 and str(blocker) in r.stderr and "cannot create the log directory" in r.stderr, r.stderr
    r = cellrt("dry-run", str(plan), "--log", "/proc/job.mcap")  # a read-only file system, even for root
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and "/proc: cannot write a log there" in last, r.stderr
    assert "cell up" not in r.stderr


def test_preflight_refuses_a_disk_without_room_for_the_job(tmp_path, monkeypatch):
    real = os.statvfs(tmp_path)

    class Full:
        f_bavail, f_frsize = 100, real.f_frsize

    monkeypatch.setattr(os, "statvfs", lambda p: Full)
    with pytest.raises(BadInput, match=r"MB free, the job's log needs about \d+ MB"):
        logtarget.check(tmp_path / "job.mcap", logtarget.job_bytes(6))


def test_the_fake_strip_belongs_to_its_job(tmp_path):
    params = PlantParams.from_dict({}, "[fake]")
    state = tmp_path / "job.strip.npz"
    w = World(params, seed=1, state_file=state, job_id="job-a")
    w.plant.run_cycle(-20.0 * np.sin(np.linspace(0, np.pi, 20)))
    w._persist()
    formed = w.plant.deflection_mm().copy()
    assert np.abs(formed).max() > 1.0
    resumed = World(params, seed=1, state_file=state, job_id="job-a")
    assert resumed.plant.cycle == 1 and np.allclose(resumed.plant.deflection_mm(), formed)
    other = World(params, seed=1, state_file=state, job_id="job-b")  # a new job: a fresh coupon
    assert other.plant.cycle == 0 and np.abs(other.plant.deflection_mm()).max() < 0.5
    with np.load(state) as d:
        assert json.dumps(str(d["job_id"])) == '"job-a"'
