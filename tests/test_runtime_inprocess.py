"""The runtime's job, fault, abort and pause paths on the in-process cell (loopback bus, no processes).

The same Runtime, DriverNode front ends, fake backends, World and Recorder as a dry run, with the
zenoh transport replaced by cellrt.bus.loopback: each job takes well under a second, so the fault paths
get tests that do not race a loaded machine. The process-level tests (tests/faults/) keep checking
the same paths over the real bus.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from cellrt import messages as m
from cellrt import topics
from cellrt.bus.loopback import key_matches, wait_until
from cellrt.dryrun import DryRunOptions, prepare
from cellrt.runtime import Runtime
from fakes.inprocess import InProcessCell

PLAN = Path(__file__).resolve().parents[1] / "plans" / "large-deformation.toml"


@pytest.fixture(scope="module")
def prep():
    return prepare(DryRunOptions(plan=str(PLAN)))


def _cell(prep, tmp_path: Path, seed: int | None = None) -> InProcessCell:
    env = prep.plan.envelope
    return InProcessCell(prep.plan.job.cell_id, prep.plant, prep.seed if seed is None else seed,
                         (env.z_min_mm, env.z_max_mm), tmp_path / "job.mcap")


class StateWatch:
    """Calls `action` once, on the bus's delivery thread, when the runtime enters `state` in `cycle`."""

    def __init__(self, cell: InProcessCell, state: str, cycle: int, action) -> None:
        self.fired = threading.Event()
        self.seen: list[tuple[int, str]] = []
        bus = cell.bus("tester")

        def on_transition(msg: m.StateTransition, _key: str) -> None:
            self.seen.append((msg.cycle, msg.dest))
            if msg.dest == state and msg.cycle == cycle and not self.fired.is_set():
                self.fired.set()
                action()

        bus.subscribe(topics.RUNTIME_TRANSITION, m.StateTransition, on_transition)


def _arm_history(cell: InProcessCell) -> list[tuple[str, int, str]]:
    return list(cell.nodes[topics.ARM].stats.history)


def _operator(cell: InProcessCell, action: str, job_id: str = "") -> None:
    cell.buses.get("operator") or cell.bus("operator")
    cell.buses["operator"].publish(topics.OPERATOR_REQUEST, m.Operator(action=action, job_id=job_id, reason="test"))


def test_key_expressions_match_like_zenoh():
    assert key_matches("cell/c1/**", "cell/c1/arm/state")
    assert key_matches("cell/c1/*/fault", "cell/c1/arm/fault")
    assert not key_matches("cell/c1/*/fault", "cell/c1/arm/x/fault")
    assert key_matches("cell/c1/alive/**", "cell/c1/alive/arm")
    assert not key_matches("cell/c1/arm/cmd", "cell/c2/arm/cmd")
    assert key_matches("a/**/b", "a/b") and key_matches("a/**/b", "a/x/y/b")


def test_a_whole_job_in_process_is_the_dry_run_job(prep, tmp_path):
    """Every cycle passes every state, the log is whole, and replay makes the same decisions."""
    from cellrt.logs.audit import audit
    from cellrt.logs.replay import replay

    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        result = rt.run()
        assert wait_until(lambda: cell.recorder.counts.written >= cell.recorder.counts.received, 5.0)
    assert result.outcome == "done"
    n = len(result.cycles) - 1
    assert 1 <= n <= prep.plan.job.max_cycles
    # Every pass the runtime asked for (forward and return, each cycle) reached the arm and was done.
    runs = [h for h in _arm_history(cell) if h[0] == "run_toolpath"]
    assert len(runs) == 2 * n and all(status == "done" for _, _, status in runs)
    summary, log = audit(tmp_path / "job.mcap")
    assert summary["complete"] and summary["state_sequence_valid"], summary
    assert log.job is not None and log.job.job_id == result.job_id
    assert sorted(log.cycles) == list(range(n + 1))
    report = replay(tmp_path / "job.mcap")
    assert report["identical"], report


def test_arm_crash_mid_stream_faults_the_job(prep, tmp_path):
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        watch = StateWatch(cell, "stream", 2, lambda: cell.crash(topics.ARM))
        result = rt.run()
    assert watch.fired.is_set()
    assert result.outcome == "faulted"
    assert "arm" in result.fault
    # Nothing after the fault: the cycle that lost its arm never reached capture or update.
    after = watch.seen[watch.seen.index((2, "stream")) + 1:]
    assert (2, "capture") not in after and (2, "update") not in after
    assert any(dest == "fault" for _, dest in after)


def test_operator_abort_stops_the_arm_and_ends_aborted(prep, tmp_path):
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        StateWatch(cell, "grip", 2, lambda: _operator(cell, "abort", rt.job_id))
        result = rt.run()
        history = _arm_history(cell)
    assert result.outcome == "aborted"
    assert any(action == "stop" and status == "done" for action, _, status in history)
    # The abort came before cycle 2's stream: the arm ran cycle 1's two passes only.
    assert sum(1 for action, _, _ in history if action == "run_toolpath") == 2


def test_an_abort_for_another_job_is_ignored(prep, tmp_path):
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        StateWatch(cell, "grip", 1, lambda: _operator(cell, "abort", "some-other-job"))
        result = rt.run()
    assert result.outcome == "done"


def test_pause_holds_before_the_cycles_first_motion_until_resume(prep, tmp_path):
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        StateWatch(cell, "plan", 1, lambda: _operator(cell, "pause", rt.job_id))
        done: list = []
        t = threading.Thread(target=lambda: done.append(rt.run()), daemon=True)
        t.start()
        assert wait_until(lambda: rt.state == "paused", 10.0)
        runs_while_paused = sum(1 for a, _, _ in _arm_history(cell) if a in ("home", "run_toolpath"))
        assert not wait_until(lambda: rt.state != "paused", 0.3)  # it stays paused by itself
        assert sum(1 for a, _, _ in _arm_history(cell) if a in ("home", "run_toolpath")) == runs_while_paused
        _operator(cell, "resume", rt.job_id)
        t.join(timeout=30.0)
    assert done and done[0].outcome == "done"


def test_recorder_lost_before_a_motion_faults_without_moving(prep, tmp_path):
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        runs_at_crash: list[int] = []

        def lose_recorder() -> None:
            runs_at_crash.append(sum(1 for a, _, _ in _arm_history(cell) if a == "run_toolpath"))
            cell.crash(topics.RECORDER)

        StateWatch(cell, "plan", 2, lose_recorder)
        result = rt.run()
        runs = sum(1 for a, _, _ in _arm_history(cell) if a == "run_toolpath")
    assert result.outcome == "faulted" and "recorder" in result.fault
    assert runs == runs_at_crash[0]  # no toolpath ran once the recorder was gone


def test_a_failing_vicon_faults_the_capture(prep, tmp_path):
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        StateWatch(cell, "release", 1, lambda: cell.crash("plant"))  # the Vicon's frames come from the world
        result = rt.run()
    assert result.outcome == "faulted"
    assert result.cycles[-1].index == 0  # cycle 1 was never measured


def test_a_model_error_beyond_the_plans_limit_faults(prep, tmp_path):
    import copy

    plan = copy.deepcopy(prep.plan)
    plan.motion.max_model_error_mm = 0.01  # any real prediction is further off than this
    with _cell(prep, tmp_path) as cell:
        rt = Runtime(plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        result = rt.run()
    assert result.outcome == "faulted"
    assert "model" in result.fault or "prediction" in result.fault


def test_a_second_vicon_responder_faults_the_job_naming_both(prep, tmp_path):
    """An impostor answering on the Vicon's command key, however late within the query, is a fault, never a pick."""
    import time

    with _cell(prep, tmp_path) as cell:
        impostor = cell.bus("impostor")

        def forged(cmd: m.Command) -> m.Reply:
            time.sleep(0.05)  # later than the real Vicon: zenoh's default consolidation would keep this one
            return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="done", result={})

        impostor.serve(topics.VICON, forged)
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        result = rt.run()
        runs = sum(1 for a, _, _ in _arm_history(cell) if a == "run_toolpath")
    assert result.outcome == "faulted"
    assert "2 replies from vicon" in result.fault and result.fault.count("session loopback-") == 2, result.fault
    assert runs == 0  # the first capture already had two answers: nothing moved
