"""The runtime itself (the `cellrt dry-run` parent process) SIGKILLed, or hung, mid-job.

Killed: its children (router, recorder, fake cell) see their lifelines end (cellrt/bus/lifeline.py) and
stop by themselves: the drivers stop their devices and leave, the recorder waits for them and
closes the log, the router goes last. Expected: the log is
readable and, because the recorder survived, complete; it holds the CycleRecords of the
finished cycles and no JobEnd (the job never ended; `cellrt resume` starts from here), and
nothing the runtime published before it died is missing from it. A pass the runtime had started
does not run on to its end: the arm's driver stops it when the runtime's token vanishes.

Hung (SIGSTOP for 2 s, then SIGCONT): the arm's driver stops the pass when the runtime's lease
runs out; the runtime, resumed, faults and exits 1.
"""

from __future__ import annotations

import re
import signal

import pytest
from faultcheck import HANG_BUDGET_MS

from cellrt.benchmarks.fault_harness import FaultCase, fault_plan, newest_runtime_ns, run_fault_job
from fakes.backends import HOME_POSE


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    return fault_plan(tmp_path_factory.mktemp("runtime"))


@pytest.mark.timeout(120)
@pytest.mark.parametrize("state,cycle,records", [("stream", 1, [0]), ("release", 2, [0, 1])])
def test_runtime_killed(plan, tmp_path, state, cycle, records):
    out = run_fault_job(plan, FaultCase("runtime", signal.SIGKILL, state, cycle, delay_s=0.01), tmp_path)
    info = out.describe()
    assert out.returncode == -signal.SIGKILL, info
    assert set(out.children) >= {"router", "recorder", "plant", "arm", "vicon", "gripper"}, out.children
    assert not out.left_over, out.left_over
    st = out.log_state
    assert st is not None and st.complete and not st.truncated, st
    assert out.cycle_records() == records
    names = [n for n, _ in st.metadata]
    assert all(f"cycle-{k}" in names for k in records) and "job" in names
    assert "JobEnd" not in out.log and "Fault" not in out.log
    dests = [t["dest"] for t in out.log["StateTransition"]]
    assert dests[-1] == state, dests
    # No data lost: the newest thing the runtime published (as a probe on the bus saw it) is in the log.
    assert out.runtime_last_ns > 0
    assert newest_runtime_ns(out.log_path) == out.runtime_last_ns
    if state == "stream":
        # Nobody is left to command the arm: its driver stops the pass itself when the runtime's
        # token vanishes (at --speed 20 a pass takes 0.6 s; killed 10 ms in, it must not reach y = 120 mm).
        # Orphaned, the driver stops the arm and leaves (its lifeline ended): its last state says stopped.
        after = [r for r in out.log["RobotState"] if r["stamp_ns"] >= out.signal_ns]
        assert after and not after[-1]["program_running"], after[-3:]
        y_mm = [(r["tcp_pose"][1] - HOME_POSE[1]) * 1e3 for r in out.log["RobotState"]
                if r["stamp_ns"] >= out.signal_ns]
        assert max(y_mm) < 60.0, max(y_mm)


@pytest.mark.timeout(120)
def test_runtime_hung_mid_pass(tmp_path):
    """SIGSTOPped for 2 s mid-pass, then resumed: the arm stops within the runtime's lease; the
    resumed runtime finds the cell gone from its lapsed session, faults and exits 1.

    At --speed 5 a pass takes 2.4 s, so a pass that went on would reach its end (y = 120 mm)
    before the hang is over; stopped by its driver a lease after the signal it ends near 50 mm.
    """
    plan = fault_plan(tmp_path)
    case = FaultCase("runtime", signal.SIGSTOP, "stream", 1, delay_s=0.1, resume_after_s=2.0)
    out = run_fault_job(plan, case, tmp_path / "job", speed=5.0)
    info = out.describe()
    assert out.returncode == 1, info
    assert not out.left_over, out.left_over
    states = [(r["stamp_ns"] - out.signal_ns, r) for r in out.log["RobotState"] if r["stamp_ns"] >= out.signal_ns]
    stopped = [dt for dt, r in states if not r["program_running"]]
    assert stopped and 500e6 <= stopped[0] <= HANG_BUDGET_MS * 1e6, (stopped[:1], info)
    y_mm = [(r["tcp_pose"][1] - HOME_POSE[1]) * 1e3 for _, r in states]
    assert max(y_mm) < 100.0, max(y_mm)
    # After SIGCONT: a fault (a node gone from its view), exit 1; the log is whole up to the hang.
    # (a node gone from its lapsed session's view, or the pending pass's query ended: both name it)
    assert re.search(r"FAULT in stream: .*(arm|vicon|gripper|recorder)", out.stderr), info
    st = out.log_state
    assert st is not None and st.complete
    assert out.cycle_records() == [0]
