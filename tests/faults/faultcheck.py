"""What every injected fault must leave behind, checked from the job's log (or the probe's view of the bus).

The harness itself (start a dry run, watch its transitions, send the signal,
stop everything) lives in cellrt/benchmarks/fault_harness.py, shared with `cellrt bench`.
"""

from __future__ import annotations

from cellrt import machine
from cellrt.benchmarks.fault_harness import FaultOutcome

KILL_BUDGET_MS = 500.0  # a SIGKILLed driver's liveliness token goes at once (1-10 ms measured)
# A hung (SIGSTOPped) node is seen only when its lease runs out: 1 s (BusConfig.lease_ms), ~990 ms
# measured; the slack covers a loaded 2-core CI machine.
HANG_BUDGET_MS = 1800.0
STOP_AFTER_FAULT_MS = 500.0  # the arm's stop command follows the fault at once (it is sent first, on a thread)

# Where a fault raised in `state` may be recorded: a short state (tens of ms at --speed 10) can end
# before even a 5 ms detection, and a hang is seen only a lease later, a few states on.
_CYCLE = machine.CYCLE_STATES
NEXT = {s.value: _CYCLE[(i + 1) % len(_CYCLE)].value for i, s in enumerate(_CYCLE)}


def finished_cycles(source: str, cycle: int) -> int:
    """How many CycleRecords (0..n-1) must be in the log when the job faulted in `source` of `cycle`.

    A transition's cycle is the cycle being formed; `plan` with cycle k follows cycle k's update
    (records 0..k). In `update` the record of the cycle may or may not be out yet: the lower count.
    """
    if source in ("plan", "paused"):
        return cycle + 1
    if source == "capture" and cycle == 0:
        return 0  # the initial capture
    return cycle


def check_job_faulted(out: FaultOutcome, node: str, *, log_complete: bool = True) -> dict:
    """Exit 1, a Fault from the runtime naming `node`, the machine in `fault`, the finished cycles logged."""
    info = out.describe()
    assert out.returncode == 1, info
    assert not out.left_over, f"processes left running: {out.left_over}; {info}"
    fault = out.first_fault()
    assert fault is not None, f"no Fault from the runtime; {info}"
    assert node in fault["cause"], info
    st = out.log_state
    assert st is not None, f"no log at {out.log_path}"
    if log_complete:
        assert st.complete and not st.truncated, (st.truncation_reason, info)
    by = out.log
    states = ["idle"] + [t["dest"] for t in by["StateTransition"]]
    ok, why = machine.check_sequence(states)
    assert ok, why
    assert states[-1] == "fault", states[-6:]
    end = by["JobEnd"]
    assert [e["outcome"] for e in end] == ["faulted"], end
    assert node in end[0]["detail"], end
    assert "faulted" in out.stdout and node in out.stdout, out.stdout
    ft = out.fault_transition()
    assert ft is not None
    records = out.cycle_records()
    assert records == list(range(len(records))), records  # in order, none missing
    need = finished_cycles(ft["source"], ft["cycle"])
    assert need <= len(records) <= need + 1, (ft, records)
    names = [n for n, _ in st.metadata]
    assert all(f"cycle-{k}" in names for k in records), names
    return fault


def check_arm_stopped(out: FaultOutcome, within_ms: float) -> float:
    """A stop command went to the arm after the signal, within `within_ms` of it; returns that time."""
    assert out.stop_ms is not None, f"no stop command after the signal; {out.describe()}"
    assert out.stop_ms <= within_ms, out.describe()
    fault = out.first_fault()
    assert fault is not None
    assert abs(out.first_stop_after_signal()["stamp_ns"] - fault["stamp_ns"]) / 1e6 <= STOP_AFTER_FAULT_MS
    return out.stop_ms


def check_state(out: FaultOutcome, state: str, hops: int = 1) -> None:
    """The fault was raised in `state` or at most `hops` states later."""
    ft = out.fault_transition()
    assert ft is not None
    allowed = [state]
    for _ in range(hops):
        allowed.append(NEXT[allowed[-1]])
    assert ft["source"] in allowed, (ft, allowed, out.describe())
