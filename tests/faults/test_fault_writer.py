"""No motion without a working log: a recorder whose writer fails (its file may grow no further, as on a
full disk: RLIMIT_FSIZE makes the write fail with EFBIG) withdraws its token and says why, and the
runtime moves nothing after it."""

from __future__ import annotations

import pytest

from cellrt.benchmarks.fault_harness import fault_plan
from cellrt.benchmarks.faults import WRITER_LIMIT_BYTES, writer_failure_job


@pytest.mark.timeout(150)
def test_a_writer_that_fails_at_the_start_of_the_job_moves_nothing(tmp_path):
    out = writer_failure_job(fault_plan(tmp_path), tmp_path / "job", 200_000)  # less than the attached twin
    info = out.describe()
    assert out.returncode == 1, info
    f = out.recorder_fault
    assert f is not None and f.cause == "writer_failed" and "File too large" in f.detail, info
    assert not [c for c in out.commands if c.action in ("home", "grip", "release", "run_toolpath")], info
    assert "FAULT in preflight" in out.stderr and "the recorder failed" in out.stderr, info
    assert "Traceback" not in out.stderr, info


@pytest.mark.timeout(150)
def test_a_writer_that_fails_mid_job_stops_the_job_and_nothing_moves_after_it(tmp_path):
    out = writer_failure_job(fault_plan(tmp_path), tmp_path / "job", WRITER_LIMIT_BYTES)
    info = out.describe()
    assert out.returncode == 1, info
    f = out.recorder_fault
    assert f is not None and f.cause == "writer_failed", info
    moved = [c for c in out.commands if c.action in ("home", "grip", "release", "run_toolpath")]
    assert moved and moved[0].stamp_ns < f.stamp_ns, info  # it failed mid-job, after motion had begun
    assert out.commands_after_failure() == [], info
    assert out.stop_ms is not None, info  # the arm was told to stop
    assert "recorder" in out.stderr.split("FAULT in", 1)[1].splitlines()[0], info
