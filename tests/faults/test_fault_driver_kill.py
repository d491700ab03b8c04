"""A fake driver process SIGKILLed in each state of the cycle, through a real `cellrt dry-run`.

The full matrix: arm, vicon and gripper x home, grip, stream, return, release, capture (cycle 1)
and plan (after cycle 1's update, before cycle 2's motion: update and plan are back-to-back
computations of a few tens of ms, so this one case stands for both).
The signal is sent the moment a probe on the job's bus sees the runtime enter the state
(--speed 20: a pass takes 0.6 s, home 0.2 s, grip/release 25 ms, a 100-frame capture 50 ms).

Expected: the runtime sees the node vanish within 500 ms of the signal (its liveliness token
goes with the process), faults naming the node, commands the arm to stop unless the arm is the
one killed (a dead arm cannot be commanded), exits 1, and the recorder closes a complete log with
the CycleRecords of every finished cycle. About 3 s per case.
"""

from __future__ import annotations

import signal

import pytest
from faultcheck import KILL_BUDGET_MS, check_arm_stopped, check_job_faulted, check_state

from cellrt.benchmarks.fault_harness import FaultCase, fault_plan, run_fault_job

STATES = [("home", 1), ("grip", 1), ("stream", 1), ("return", 1), ("release", 1), ("capture", 1), ("plan", 1)]


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    return fault_plan(tmp_path_factory.mktemp("kill"))


@pytest.mark.timeout(90)
@pytest.mark.parametrize("state,cycle", STATES, ids=[s for s, _ in STATES])
@pytest.mark.parametrize("victim", ["arm", "vicon", "gripper"])
def test_driver_killed(plan, tmp_path, victim, state, cycle):
    out = run_fault_job(plan, FaultCase(victim, signal.SIGKILL, state, cycle), tmp_path)
    fault = check_job_faulted(out, victim)
    assert out.detect_ms is not None and 0 <= out.detect_ms <= KILL_BUDGET_MS, out.describe()
    # A kill is seen in ms: the fault is raised in the state it was sent in, or, as grip, release,
    # capture, update and plan last only tens of ms (less on a loaded machine), in one of the next two.
    check_state(out, state, hops=2)
    if victim != "arm":
        check_arm_stopped(out, KILL_BUDGET_MS)
    assert fault["node"] == "runtime"
