"""A fake driver process SIGSTOPped (hung: alive to the kernel, silent on the bus), through a real dry run.

A hung node is seen only when its bus lease runs out (BusConfig.lease_ms = 1000 in every node's
own config; ~990 ms measured), so each case costs a lease on top of the job: a representative
subset, not the kill matrix. Each driver is hung once while it is busy with the runtime's
command (the runtime waits on its reply) and once while it is idle (the runtime is busy with
another device):

    arm      stream (mid-pass)      capture (idle; next needed at home)
    vicon    capture (mid-capture)  stream (idle)
    gripper  grip (mid-grip)        return (idle)

Expected: the runtime faults within ~1 s of the signal (budget 1.8 s) naming the node (its token
lapses, or the pending command's query ends first: both name it), commands the arm to stop where
the arm is not the hung one, exits 1 (the dry run's teardown sends the hung child SIGCONT and
SIGTERM), and the log is complete with every finished cycle. About 4 s per case.
"""

from __future__ import annotations

import signal

import pytest
from faultcheck import HANG_BUDGET_MS, check_arm_stopped, check_job_faulted, check_state

from cellrt.benchmarks.fault_harness import FaultCase, fault_plan, run_fault_job

CASES = [
    ("arm", "stream"), ("arm", "capture"),
    ("vicon", "capture"), ("vicon", "stream"),
    ("gripper", "grip"), ("gripper", "return"),
]


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    return fault_plan(tmp_path_factory.mktemp("hang"))


@pytest.mark.timeout(90)
@pytest.mark.parametrize("victim,state", CASES, ids=[f"{v}-{s}" for v, s in CASES])
def test_driver_hung(plan, tmp_path, victim, state):
    out = run_fault_job(plan, FaultCase(victim, signal.SIGSTOP, state, 1), tmp_path)
    check_job_faulted(out, victim)
    # Not before the lease could have run out (it is a hang, not a crash), not long after it.
    assert out.detect_ms is not None and 500 <= out.detect_ms <= HANG_BUDGET_MS, out.describe()
    # A lease at --speed 20 spans a few short states (a 1 s hang in capture is seen at home).
    check_state(out, state, hops=4)
    if victim != "arm":
        check_arm_stopped(out, HANG_BUDGET_MS)
