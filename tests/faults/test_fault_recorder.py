"""The recorder killed or hung mid-pass: no motion without a live recorder.

Expected: the runtime faults naming the recorder (kill: within 500 ms; hang: within the ~1 s lease)
and commands the arm to stop; the dry run exits 1. A killed recorder cannot write the fault, so
that part is checked on the bus (a probe session saw the runtime's Fault and stop Command), on
stderr and by the exit code; its `.mcap.part` stays readable up to its last closed chunk, with
the CycleRecords of the finished cycles, and it loses at most about one flush period (0.5 s).
A hung recorder is resumed by the teardown (SIGCONT + SIGTERM) and closes a file with a footer;
but it was off the bus from its lease's end, so the fault and the job's end are missing from it
(the probe saw them): a footer does not prove that nothing is missing.
"""

from __future__ import annotations

import signal

import pytest
from faultcheck import HANG_BUDGET_MS, KILL_BUDGET_MS, STOP_AFTER_FAULT_MS

from cellrt.benchmarks.fault_harness import FaultCase, fault_plan, run_fault_job
from cellrt.logs.logread import LogState, iter_log


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    return fault_plan(tmp_path_factory.mktemp("recorder"))


@pytest.mark.timeout(90)
def test_recorder_killed_mid_pass(plan, tmp_path):
    out = run_fault_job(plan, FaultCase("recorder", signal.SIGKILL, "stream", 1, delay_s=0.2), tmp_path)
    info = out.describe()
    assert out.returncode == 1, info
    assert not out.left_over, out.left_over
    # The runtime's own account, on stderr: the fault, and the dry run's verdict on the recorder.
    assert "FAULT in stream: recorder vanished from the bus" in out.stderr, info
    assert "the recorder failed (exit -9)" in out.stderr, info
    # What the probe saw on the bus: the Fault naming the recorder, then the arm's stop.
    faults = [f for f in out.faults if f.node == "runtime"]
    assert len(faults) == 1 and "recorder" in faults[0].cause and faults[0].state == "stream", faults
    assert out.detect_ms is not None and 0 <= out.detect_ms <= KILL_BUDGET_MS, info
    stops = [c for c in out.commands if c.action == "stop" and c.stamp_ns >= out.signal_ns]
    assert stops, info
    assert (stops[0].stamp_ns - out.signal_ns) / 1e6 <= KILL_BUDGET_MS
    assert abs(stops[0].stamp_ns - faults[0].stamp_ns) / 1e6 <= STOP_AFTER_FAULT_MS
    assert out.transitions[-1].dest == "fault"
    # The cut-off log: never renamed, readable up to its last closed chunk.
    assert not out.log_path.exists() and out.log_path.with_name(out.log_path.name + ".part").exists()
    st = out.log_state
    assert st is not None and st.truncated and not st.complete
    assert out.cycle_records() == [0], out.cycle_records()  # the initial capture was flushed at once
    assert "cycle-0" in [n for n, _ in st.metadata]
    assert out.log["JobMetadata"] and "JobEnd" not in out.log
    # The open chunk died with the recorder; it closes one at least every 0.5 s, so little is lost.
    newest = max(msg.log_time_ns for msg in iter_log(st.path, LogState(path=st.path)))
    assert (out.signal_ns - newest) / 1e9 <= 0.8, (out.signal_ns - newest) / 1e9


@pytest.mark.timeout(90)
def test_recorder_hung_mid_pass(plan, tmp_path):
    out = run_fault_job(plan, FaultCase("recorder", signal.SIGSTOP, "stream", 1, delay_s=0.2), tmp_path)
    info = out.describe()
    assert out.returncode == 1, info
    assert not out.left_over, out.left_over
    faults = [f for f in out.faults if f.node == "runtime"]
    assert len(faults) == 1 and "recorder" in faults[0].cause and faults[0].state in ("stream", "return"), faults
    assert out.detect_ms is not None and 500 <= out.detect_ms <= HANG_BUDGET_MS, info
    assert out.stop_ms is not None and out.stop_ms <= HANG_BUDGET_MS, info
    assert out.transitions[-1].dest == "fault"
    # Resumed by the teardown (SIGCONT, SIGTERM), the recorder closes its file cleanly, but its session
    # had lapsed: what was published while it was cut off (the fault, the job's end) is not in it.
    st = out.log_state
    assert st is not None and st.complete, st
    assert out.cycle_records() == [0]
    assert "JobEnd" not in out.log
    assert not [f for f in out.log.get("Fault", []) if f["node"] == "runtime"]
