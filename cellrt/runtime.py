"""Runs one forming job: drives the cycle machine, talks to the drivers through clients.

The decisions (plan, RLS update, when to stop, a resumed job's state) are the
`FormingController`'s (cellrt/cycle/controller.py): the runtime sequences the devices around it
and publishes everything decided on the bus (the recorder is the one writer of the log).

Safety: no motion without a validated toolpath inside the envelope, a live
recorder and live drivers. Any doubt (a node vanishing, a device refusing or
failing, a state timing out, a model error beyond the plan's limit, an
infeasible plan) stops the arm and faults the job; nothing retries a motion.

Why one module of about 700 lines: it is one job's sequence (preflight, the cycle's motions, the
re-sync of a resumed job) and the reactions that may cut into it at any moment (a fault, a lost
node, the operator's pause, resume, abort and confirm), and both share the job's events and locks
(`cancel`, the fault cause, the pause and abort flags); apart, each half would reach into the
other's private state. What can stand alone already does: the decisions (cycle/controller.py),
the device proxies (clients.py), the log watch (recorder_watch.py), the live status (progress.py).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellrt import __version__, geometry, topics, verdict
from cellrt import messages as m
from cellrt.bus import cpu_latency
from cellrt.bus.session import Bus, LivenessWatch
from cellrt.clients import ArmClient, Commander, DeviceError, GripperClient, ViconClient
from cellrt.contracts import END_BOTH, END_FREE, PASS_FORWARD, PASS_RETURN
from cellrt.cycle.controller import FormingController, Restored, toolpath_message
from cellrt.errors import BadInput, CellrtError, JobFault
from cellrt.logs.recorder_watch import RecorderWatch
from cellrt.machine import TERMINAL, CycleModel, State, Trigger, build
from cellrt.plan import Plan
from cellrt.planning import MpcError
from cellrt.progress import PassWatch, operator_line
from cellrt.resume import ResumePoint
from cellrt.safety import toolpath_problem
from cellrt.twin import chebyshev
from cellrt.twin.lift import Twin

log = logging.getLogger("cellrt.runtime")

REQUIRED_NODES = (*topics.DRIVERS, topics.RECORDER)
DEVICE_GRACE_S = 0.25


@dataclass
class CycleResult:
    index: int
    measured_mm: np.ndarray
    predicted_mm: np.ndarray | None
    toolpath_mm: np.ndarray | None
    max_error_mm: float  # max |x - r|
    rls_updated: bool
    solve_ms: float
    compute_ms: float = 0.0


@dataclass
class JobResult:
    job_id: str
    outcome: str  # done | faulted | aborted
    cycles: list[CycleResult] = field(default_factory=list)
    fault: str = ""
    state_times_s: dict[str, float] = field(default_factory=dict)
    tolerance_mm: float | None = None

    @property
    def final_max_error_mm(self) -> float | None:
        return self.cycles[-1].max_error_mm if self.cycles else None

    @property
    def verdict(self) -> str | None:
        """met / not_met / faulted / aborted (cellrt/verdict.py)."""
        return verdict.judge(self.outcome, self.final_max_error_mm, self.tolerance_mm)


class Runtime(CycleModel):
    """One job. Construct, then `run()`; the caller owns the bus and the processes."""

    def __init__(
        self,
        plan: Plan,
        twin: Twin,
        bus: Bus,
        *,
        adapt: bool | None = None,
        twin_hash: str = "",
        cell_file: str = "",
        progress: Callable[[str], None] | None = None,
        job_id: str | None = None,
        options: dict[str, Any] | None = None,
        resume: ResumePoint | None = None,
        confirm: Callable[[str], bool] | None = None,
        event: Callable[[str], None] | None = None,
        live: Callable[[str, bool], None] | None = None,
        confirm_wait_s: float = 0.0,
    ) -> None:
        super().__init__()
        self.plan = plan
        self.bus = bus
        self.adapt = plan.adaptation.enabled if adapt is None else adapt
        self.twin_hash = twin_hash
        self.cell_file = cell_file
        self.progress = progress or (lambda line: None)
        # Operator requests and decisions as events (not logger lines), and a transient status line
        # during passes and captures (cellrt/progress.py draws both).
        self.event = event or self.progress
        self.live = live
        self.resume_point = resume  # not `resume`: that is the machine's trigger
        if resume is not None:
            job_id = resume.job.job_id  # the same job, continued
        self.job_id = job_id or f"{plan.job.name}-{time.strftime('%Y%m%d-%H%M%S')}-{uuid.uuid4().hex[:6]}"
        self.options = dict(options or {})
        # No operator at hand: a re-sync mismatch is refused rather than guessed at.
        self.confirm = confirm or (lambda question: False)
        self.cancel = threading.Event()  # ends any wait on a device when the job must stop
        # Drivers refuse stale sequence numbers: a resumed job continues after the last one sent.
        seq_start = resume.last_seq + 1 if resume is not None else 1
        self.cmd = Commander(bus, self.job_id, cancel=self.cancel, seq_start=seq_start)
        self.arm = ArmClient(self.cmd)
        self.vicon = ViconClient(self.cmd)
        self.gripper = GripperClient(self.cmd)
        self.ctl = self._controller(twin)
        # Only a closed-loop job aims at a target; an open-loop sequence has nothing to be within.
        self.result = JobResult(self.job_id, "running",
                                tolerance_mm=plan.job.tolerance_mm if plan.job.kind == "mpc" else None)
        self._fault_cause = ""
        self._fault_lock = threading.Lock()
        self._pause = threading.Event()
        self._resume = threading.Event()
        self._abort = threading.Event()
        self._last_request: m.Operator | None = None
        # A question to the operator waiting for an answer over the bus (the live view's confirm).
        self.confirm_wait_s = confirm_wait_s
        self._question: str | None = None
        self._answer: m.Operator | None = None
        self._answered = threading.Event()
        self._question_lock = threading.Lock()
        self._status: PassWatch | None = None
        self._entered = time.monotonic()
        self._prev_state: str = State.IDLE.value
        self.machine = build(self, plan.state_timeouts(), after_state_change="_on_state_change")
        self.last_solve_ms = 0.0
        self._watch: LivenessWatch | None = None
        self._recorder: RecorderWatch | None = None
        self._transition_ns = [0, 0]  # stamps of the transitions into the previous and the current state
        if resume is not None:
            self._restore(resume)

    def _controller(self, twin: Twin) -> Any:
        """What decides each cycle: the twin and the MPC (an open-loop campaign part: cellrt/sequence.py)."""
        return FormingController(self.plan, twin, self.adapt)

    def _before_start(self) -> None:
        """After the job's metadata, before the machine leaves idle (no state timer runs): a campaign
        part gets its coupon here (cellrt/sequence.py)."""

    @property
    def cycle(self) -> int:
        """The cycle being formed (0: the initial capture); the controller keeps the count."""
        return self.ctl.cycle

    def _restore(self, point: ResumePoint) -> None:
        """The job's state after its last completed cycle, from the log."""
        recs = point.cycles
        try:
            self.ctl.restore(Restored(
                cycle=point.cycle, measured_mm=[np.asarray(r.measured_mm, dtype=float) for r in recs],
                last_toolpath_mm=None if recs[-1].toolpath_mm is None else np.asarray(recs[-1].toolpath_mm, dtype=float),
                last_predicted_mm=None if recs[-1].predicted_mm is None else np.asarray(recs[-1].predicted_mm, dtype=float),
                b_after=point.b_after, b=point.b, p=point.p, rls_updates=point.rls_updates,
                toolpaths_mm=[None if r.toolpath_mm is None else np.asarray(r.toolpath_mm, dtype=float) for r in recs],
            ))
        except ValueError as e:
            raise BadInput(str(point.log), str(e)) from None
        for r in recs:
            self.result.cycles.append(
                CycleResult(r.cycle, np.asarray(r.measured_mm), None if r.predicted_mm is None else np.asarray(r.predicted_mm),
                            None if r.toolpath_mm is None else np.asarray(r.toolpath_mm), r.max_error_mm, r.rls_updated,
                            r.solve_ms)
            )

    # --- events on the bus ------------------------------------------------------------

    def _on_state_change(self, event: Any) -> None:
        now = time.monotonic()
        elapsed = now - self._entered
        src = self._prev_state
        self.result.state_times_s[src] = self.result.state_times_s.get(src, 0.0) + elapsed
        self._entered = now
        self._prev_state = self.state
        tr = m.StateTransition(
            job_id=self.job_id, cycle=self.cycle, source=src, dest=self.state,
            trigger=event.event.name, elapsed_ms=elapsed * 1e3,
        )
        self._transition_ns = [self._transition_ns[1], tr.stamp_ns]
        self.bus.publish(topics.RUNTIME_TRANSITION, tr)
        if self.state == State.FAULT and not self._fault_cause:
            cause = f"state {self.timed_out} timed out" if self.timed_out else "fault"
            self._raise_fault(cause, from_machine=True)

    def _operator_event(self, action: str, outcome: str, reason: str = "", who: str = "", via: str = "",
                        question: str = "") -> None:
        """Publish (so the recorder logs it) and show what became of an operator request or question."""
        ev = m.OperatorEvent(job_id=self.job_id, cycle=self.cycle, state=getattr(self, "state", ""), action=action,
                             outcome=outcome, reason=reason, who=who, via=via, question=question)
        try:
            self.bus.publish(topics.RUNTIME_OPERATOR, ev)
        except Exception as e:  # the record is wanted, but never at the price of the request itself
            log.error("could not publish the operator event: %s", e)
        self.event(operator_line(ev))

    def _on_operator(self, msg: m.Operator, key: str) -> None:
        if msg.job_id and msg.job_id != self.job_id:
            self._operator_event(msg.action, "ignored", f"for job {msg.job_id}", msg.who, msg.via)
            return
        if msg.action == "confirm":
            with self._question_lock:
                pending = self._question is not None and self._answer is None
                if pending:
                    self._answer = msg
            if pending:
                self._answered.set()
            else:
                self._operator_event("confirm", "ignored", "no question is waiting for an answer", msg.who, msg.via)
            return
        if self.result.outcome != "running" or self._abort.is_set():
            self._operator_event(msg.action, "ignored", "the job is ending", msg.who, msg.via)
            return
        self._operator_event(msg.action, "aborting" if msg.action == "abort" else "requested", msg.reason, msg.who,
                             msg.via)
        self._last_request = msg
        if msg.action == "pause":
            self._resume.clear()
            self._pause.set()
        elif msg.action == "resume":
            self._pause.clear()
            self._resume.set()
        elif msg.action == "abort":
            self._abort.set()
            self._resume.set()
            self.cancel.set()
            threading.Thread(target=self._stop_arm, name="abort-stop", daemon=True).start()

    def _on_node_lost(self, node: str) -> None:
        if node in REQUIRED_NODES and self.result.outcome == "running" and self.state not in (State.IDLE, State.DONE):
            self._raise_fault(f"{node} vanished from the bus", from_machine=False)

    def _on_device_fault(self, msg: m.Fault, key: str) -> None:
        # Only the node itself may publish on its fault key (the access rules); a fault that names
        # another job is that job's (one left armed elsewhere), not a doubt about this one.
        if msg.job_id not in ("", self.job_id):
            log.warning("ignored a fault of job %r on %s", msg.job_id, key)
            return
        if msg.severity == "fault" and self.state not in (State.IDLE, *TERMINAL):
            self._raise_fault(f"{msg.node} reported {msg.cause}: {msg.detail}", from_machine=False)

    # --- faults ------------------------------------------------------------------------

    def _stop_arm(self) -> None:
        if topics.ARM in (self._watch.alive if self._watch else {topics.ARM}):
            try:
                self.arm.stop(timeout_s=1.0)
            except Exception as e:  # the arm may be the thing that failed
                log.error("could not command the arm to stop: %s", e)

    def _raise_fault(self, cause: str, from_machine: bool) -> None:
        """Record the first cause, stop the arm at once, and end any wait on a device."""
        with self._fault_lock:
            if self._fault_cause:
                return
            self._fault_cause = cause
        log.error("FAULT in %s: %s", self.state, cause)
        self.cancel.set()
        threading.Thread(target=self._stop_arm, name="fault-stop", daemon=True).start()
        try:
            self.bus.publish(
                topics.fault_key(self.bus.cell_id, topics.RUNTIME),
                m.Fault(job_id=self.job_id, node=topics.RUNTIME, state=self.state, cause=cause),
            )
        except Exception as e:
            log.error("could not publish the fault: %s", e)

    def _check(self) -> None:
        """Between steps: a fault or an abort raised elsewhere ends the job here."""
        if self._fault_cause:
            raise JobFault(self._fault_cause)
        if self._abort.is_set():
            raise _Aborted()

    # --- the job -------------------------------------------------------------------------

    def run(self) -> JobResult:
        self.bus.subscribe(topics.OPERATOR_REQUEST, m.Operator, self._on_operator)
        self.bus.subscribe(f"cell/{self.bus.cell_id}/*/{topics.FAULT_NAME}", m.Fault, self._on_device_fault)
        self._watch = LivenessWatch(self.bus, on_lost=self._on_node_lost)
        self._recorder = RecorderWatch(self.bus)
        self._status = PassWatch(self.bus, self.live) if self.live is not None else None
        self.bus.declare_alive()
        try:
            self._job()
            self.result.outcome = "done"
        except _Aborted:
            self._aborted()
        except (JobFault, DeviceError, MpcError, CellrtError) as e:
            if self._abort.is_set() and not self._fault_cause:
                # The operator's abort cancelled the wait on a device: an abort, not a fault.
                self._aborted()
                self._finish()
                return self.result
            self.result.outcome = "faulted"
            self._raise_fault(self._fault_cause or str(e), from_machine=False)
            self.result.fault = self._fault_cause
            if self.state not in TERMINAL:
                self.fire(Trigger.FAULT)
        except BaseException as e:  # a bug or Ctrl-C: still a safe stop, still a closed log
            self.result.outcome = "aborted" if isinstance(e, KeyboardInterrupt) else "faulted"
            self._raise_fault(_reason_of(e), from_machine=False)
            self.result.fault = self._fault_cause
            if self.state not in TERMINAL:
                self.fire(Trigger.FAULT)
            self._finish()
            raise
        self._finish()
        return self.result

    def _aborted(self) -> None:
        self.result.outcome = "aborted"
        self.result.fault = "aborted by the operator"
        if self.state not in TERMINAL:
            self.fire(Trigger.ABORT)
        self._stop_arm()

    def _finish(self) -> None:
        self.cancel.set()
        fin = self.result.final_max_error_mm
        self.bus.publish(
            topics.RUNTIME_JOB_END,
            m.JobEnd(
                job_id=self.job_id,
                outcome=self.result.outcome,
                cycles=max(0, len(self.result.cycles) - 1),
                final_max_error_mm=None if fin is None else float(fin),
                detail=self.result.fault,
                verdict=self.result.verdict,
                tolerance_mm=self.result.tolerance_mm,
            ),
        )
        # Disarm with fresh waits (the job's own waits are cancelled by now).
        closing = self.cmd.without_cancel()
        alive = self._watch.alive if self._watch is not None else set(topics.DRIVERS)
        for node in topics.DRIVERS:
            if node not in alive:  # gone (killed, cut off): waiting out a deadline on it helps nobody
                continue
            try:
                closing.send(node, "disarm", 1.0)
            except Exception:
                pass

    def _report_wake_request(self) -> None:
        """Asked for and refused (no access to /dev/cpu_dma_latency): the operator hears it once per job."""
        if self.bus.config.wake_latency_us is not None and cpu_latency.held() is None:
            self.progress("no CPU wake-latency request could be held: bus round trips are slower "
                          "(docs/latency.md: the udev rule)")

    def _job(self) -> None:
        self.bus.publish(
            topics.RUNTIME_JOB,
            m.JobMetadata(
                job_id=self.job_id,
                name=self.plan.job.name,
                cell_id=self.bus.cell_id,
                software_version=__version__,
                plan_toml=self.plan.text,
                plan_path=str(Path(self.plan.path).resolve()) if self.plan.path else "",
                cell_file=self.cell_file,
                twin_hash=self.twin_hash,
                twin_path=str(self.plan.twin_path.resolve()) if self.plan.job.twin else "",
                adapt=self.adapt,
                # Whether this host kept its CPUs awake for the bus (cellrt/bus/cpu_latency.py): a
                # slow command round trip in the log is explained by it.
                options=dict(self.options, cpu_wake_latency_us=_wake_request()),
                resumed_from=str(self.resume_point.log) if self.resume_point is not None else "",
            ),
        )
        self._before_start()
        self._check()
        self.fire(Trigger.START)
        self._preflight()
        self.progress(f"job {self.job_id}: preflight ok")
        self._report_wake_request()
        if self.resume_point is not None:
            self._resync(self.resume_point)
        else:
            self.fire(Trigger.PREFLIGHT_OK)
            self._capture()
            self._record_cycle(None)
            self.fire(Trigger.CAPTURED_INITIAL)
        while True:
            self._check()
            if self._finished():
                self.fire(Trigger.FINISH)
                return
            self._plan()
            self._check()
            self.ctl.begin_cycle()  # from here on every transition belongs to the cycle being formed
            if self._pause.is_set():
                req = self._last_request
                self.fire(Trigger.PAUSE)
                self._operator_event("pause", "paused", req.reason if req else "", req.who if req else "",
                                     req.via if req else "")
                self.progress("paused: waiting for `cellrt ctl resume` (or abort)")
                self._resume.wait()
                self._check()
                self.fire(Trigger.RESUME)
                req = self._last_request
                self._operator_event("resume", "resumed", req.reason if req else "", req.who if req else "",
                                     req.via if req else "")
            else:
                self.fire(Trigger.PLANNED)
            self._motion()
            self._capture()
            self.fire(Trigger.CAPTURED)
            self._update()
            self.fire(Trigger.UPDATED)

    def _resync(self, point: ResumePoint) -> None:
        """Before any motion of a resumed job: home, re-grip, release, re-capture, and check the strip
        is where the log says it is (or where the interrupted toolpath must have put it)."""
        self.progress(f"resuming after cycle {point.cycle} (the interrupted toolpath ran: {point.executed})")
        self._resync_motions()
        last = self.ctl.x
        assert last is not None
        full = point.executed == "full" and point.interrupted_prediction is not None and point.interrupted_toolpath is not None
        if full:
            # The toolpath ran to the end: this capture is the measurement of the interrupted cycle.
            tp = point.interrupted_toolpath
            self.ctl.expect(point.interrupted_cycle, point.interrupted_prediction.predicted_mm,
                            tp.coeffs if tp.coeffs is not None else chebyshev.fit(np.asarray(tp.z_mm)), tp.z_mm)
            expected, what = self.ctl.pred, "the twin's prediction for the interrupted toolpath"
        else:
            expected, what = last, f"the measurement of cycle {point.cycle}"
        self._capture()
        assert self.ctl.x is not None
        off = float(np.max(np.abs(self.ctl.x - expected)))
        limit = self.plan.motion.resync_limit_mm
        self.progress(f"re-sync: the strip is {off:.2f} mm from {what} (limit {limit} mm)")
        if off > limit:
            question = f"the strip is {off:.2f} mm from {what} (limit {limit} mm): continue the job anyway?"
            yes = self._confirm(question)
            if not yes:
                raise JobFault(f"resume: the strip is {off:.2f} mm from {what} (limit {limit} mm); not continuing")
        if full:
            self.fire(Trigger.CAPTURED)
            self._update()
            self.fire(Trigger.UPDATED)
        else:
            # The strip as it is now is the state to plan from; the cycle count stays.
            self.fire(Trigger.CAPTURED_INITIAL)

    def _confirm(self, question: str) -> bool:
        """Ask the operator: at the terminal (or the command line's standing answer), else, for up to
        `confirm_wait_s`, over the bus (`cellrt live --operator`'s confirm). Every answer is an event."""
        asked_here = getattr(self.confirm, "interactive", True)
        if asked_here or self.confirm_wait_s <= 0:
            yes = self.confirm(question)
            self._operator_event("confirm", "accepted" if yes else "refused", getattr(self.confirm, "how", ""),
                                 getattr(self.confirm, "who", ""), getattr(self.confirm, "via", ""), question)
            return yes
        with self._question_lock:
            self._question, self._answer = question, None
            self._answered.clear()
        self._operator_event("confirm", "asked", f"waiting up to {self.confirm_wait_s:g} s for an answer",
                             question=question)
        self.progress(f"waiting up to {self.confirm_wait_s:g} s for the operator's answer (Foxglove: cellrt/confirm)")
        # The strip was just captured: the wait runs in `capture`, whose timeout must not end it.
        got = self._answered.wait(max(0.0, min(self.confirm_wait_s, self._timeout(State.CAPTURE) - 1.0)))
        with self._question_lock:
            ans, self._question = self._answer, None
        if not got or ans is None:
            self._operator_event("confirm", "refused", f"no answer within {self.confirm_wait_s:g} s", question=question)
            return False
        yes = bool(ans.answer)
        self._operator_event("confirm", "accepted" if yes else "refused", ans.reason, ans.who, ans.via, question)
        return yes

    @contextlib.contextmanager
    def _watching(self, what: str, *args: Any) -> Iterator[None]:
        """The live status of a pass or capture while it runs (nothing when no one watches)."""
        st = self._status
        if st is None:
            yield
            return
        if what == "pass":
            st.begin_pass(self.cycle, *args)
        else:
            st.begin_capture(self.cycle, *args)
        try:
            yield
        finally:
            st.end()

    def _device_timeout(self, state: str) -> float:
        """A device call's deadline: a little past its state's own timeout, so that when a state runs
        out of time the fault says so (the state timer fires first), not "no reply from the arm"."""
        return self._timeout(state) + DEVICE_GRACE_S

    def _timeout(self, state: str) -> float:
        return self.plan.state_timeouts()[state]

    def _preflight(self) -> None:
        missing = self.bus.wait_for(set(REQUIRED_NODES), self._timeout(State.PREFLIGHT) / 2)
        if missing:
            raise JobFault(f"preflight: not alive on the bus: {', '.join(sorted(missing))}")
        self._check()
        # The log holds the job's metadata and its start (a full disk or a dead writer is found here).
        self._log_written(self._transition_ns[1], "motion: preflight")
        problem = toolpath_problem(toolpath_message(np.zeros(m.N_CHEB), self.job_id, 0), self.plan.envelope.z_min_mm,
                                   self.plan.envelope.z_max_mm)
        if problem:
            raise JobFault(f"preflight: envelope: {problem}")
        for client in (self.arm, self.vicon, self.gripper):
            client.arm(timeout_s=2.0)
        self._check()

    def _capture(self) -> None:
        t = self._device_timeout(State.CAPTURE)
        with self._watching("capture", self.plan.motion.capture_frames):
            snap = self.vicon.capture(self.plan.motion.capture_frames, timeout_s=t)
        self._check()
        self._measured(snap)

    def _measured(self, snap: m.Snapshot) -> None:
        """The measurement x_k, computed from the snapshot's markers exactly as on the cell."""
        try:
            x, _diag = geometry.deflection_from_markers(snap.markers)
        except BadInput as e:
            raise JobFault(f"capture: the snapshot's markers make no coupon frame: {e}") from None
        self.ctl.observe(x)
        snap = m.Snapshot(
            job_id=self.job_id, cycle=self.cycle, deflection_mm=x, frames=snap.frames,
            spread_mm=snap.spread_mm, markers=snap.markers,
        )
        self.bus.publish(topics.RUNTIME_SNAPSHOT, snap)

    def _finished(self) -> bool:
        stop = self.ctl.should_stop()
        if stop.reason == "tolerance":
            self.progress(f"cycle {self.cycle}: max error {stop.max_error_mm:.2f} mm < tolerance "
                          f"{self.plan.job.tolerance_mm} mm: done")
        elif stop.reason == "max_cycles":
            self.progress(f"cycle {self.cycle}: max cycles reached, max error {stop.max_error_mm:.2f} mm")
        elif stop.reason == "overshot":
            self.progress(f"cycle {self.cycle}: max error {stop.max_error_mm:.2f} mm, every tracker out of tolerance "
                          "is past its target: no pass can bring it back, stopping")
        elif stop.reason == "no_gain":
            self.progress(f"cycle {self.cycle}: max error {stop.max_error_mm:.2f} mm, no pass is predicted to improve "
                          f"it by {self.plan.job.stop_without_gain_mm} mm (the cycle scatter) and by the twin's "
                          "error on it (its last relative error times the pass): stopping")
        return stop.stop

    def _plan(self) -> None:
        t0 = time.perf_counter()
        try:
            move = self.ctl.plan_next(self.job_id)
        except MpcError as e:
            raise JobFault(f"plan: {e}") from None
        if move.problem:  # the MPC's constraints should make this impossible: never move on a doubt
            raise JobFault(f"plan: the planned toolpath fails its check: {move.problem}")
        res = move.result
        self.last_solve_ms = res.solve_ms
        self.bus.publish(
            topics.RUNTIME_PLAN,
            m.PlanResult(
                job_id=self.job_id, cycle=move.cycle, status=res.status, coeffs=res.coeffs_mm,
                toolpaths_mm=res.toolpaths_mm, predicted_mm=move.horizon_mm, objective=float(res.objective),
                iterations=int(res.iterations), solve_ms=float(res.solve_ms),
            ),
        )
        self.bus.publish(
            topics.RUNTIME_PREDICTION,
            m.TwinPrediction(job_id=self.job_id, cycle=move.cycle, predicted_mm=move.predicted_mm,
                             reduced=move.predicted_reduced, coeffs=move.coeffs_mm),
        )
        self._tp = toolpath_message(move.coeffs_mm, self.job_id, move.cycle)
        self._plan_ms = (time.perf_counter() - t0) * 1e3

    def _log_written(self, through_ns: int, before: str) -> None:
        """No motion without a working log (cellrt/logs/recorder_watch.py)."""
        if self._recorder is not None:
            self._recorder.require(through_ns, before)
        self._check()

    def _before_motion(self) -> None:
        self._log_written(self._transition_ns[0], f"{self.state} motion")

    def _step(self, move: Callable[[], object], then: Trigger) -> None:
        """One motion of a state: only with a working log, then the transition it completes (unless a
        fault or an abort arrived while it ran)."""
        self._before_motion()
        move()
        self._check()
        self.fire(then)

    def _home_and_grip(self, then: Trigger) -> None:
        """home -> grip, and the transition out of `grip` (a cycle's pass, or a re-sync's release)."""
        self._step(lambda: self.arm.home(timeout_s=self._device_timeout(State.HOME)), Trigger.HOMED)
        self._step(lambda: self.gripper.grip(END_BOTH, timeout_s=self._device_timeout(State.GRIP)), then)

    def _resync_motions(self) -> None:
        """A resumed job's motions before its re-capture: home, re-grip, release (no pass)."""
        self.fire(Trigger.REHOME)
        self._home_and_grip(then=Trigger.REGRIPPED)
        self._release()

    def _release(self) -> None:
        self._step(lambda: self.gripper.release(END_FREE, timeout_s=self._device_timeout(State.RELEASE)),
                   Trigger.RELEASED)

    def _pass(self, direction: str, state: State, then: Trigger) -> None:
        tp, limit = self._tp, self.plan.motion.force_limit_n

        def run() -> None:
            with self._watching("pass", direction, tp, limit):
                self.arm.run_toolpath(tp, self._device_timeout(state), limit, direction)

        self._step(run, then)

    def _motion(self) -> None:
        """A cycle's motions: home, grip, the toolpath forward and back, release."""
        self._home_and_grip(then=Trigger.GRIPPED)
        self.bus.publish(topics.ARM_TOOLPATH, self._tp)
        self._pass(PASS_FORWARD, State.STREAM, Trigger.STREAMED)
        self._pass(PASS_RETURN, State.RETURN, Trigger.RETURNED)
        self._release()

    def _update(self) -> None:
        """Compare with the prediction, adapt B if a trigger fires, record the cycle."""
        t0 = time.perf_counter()
        up = self.ctl.update()
        if up.model_fault:
            raise JobFault(f"update: {up.model_fault}")
        d, rls = up.decision, self.ctl.rls
        if up.updated:
            self.bus.publish(
                topics.RUNTIME_RLS,
                m.RlsUpdate(
                    job_id=self.job_id, cycle=self.cycle, trigger=d.trigger, max_error_mm=d.max_error_mm,
                    max_change_mm=min(d.max_change_mm, 1e9), delta_b=up.delta_b, b_after=rls.B,
                    p_after=rls.P, p_trace=float(np.trace(rls.P)),
                ),
            )
        self._record_cycle(self.ctl.pred, up.updated, (time.perf_counter() - t0) * 1e3)
        err = self.ctl.max_error_mm()
        self.progress(
            f"cycle {self.cycle}/{self.plan.job.max_cycles}: max error {err:.2f} mm, "
            f"prediction off by {d.max_error_mm:.2f} mm" + (f", RLS update ({d.trigger})" if up.updated else "")
        )

    def _record_cycle(self, predicted: np.ndarray | None, updated: bool = False, update_ms: float = 0.0) -> None:
        x = self.ctl.x
        assert x is not None
        err = self.ctl.max_error_mm()
        tp = self.ctl.toolpath_applied if self.cycle > 0 else None
        rec = CycleResult(self.cycle, x.copy(), None if predicted is None else predicted.copy(), tp, err, updated,
                          self.last_solve_ms if self.cycle > 0 else 0.0,
                          (getattr(self, "_plan_ms", 0.0) + update_ms) if self.cycle > 0 else 0.0)
        self.result.cycles.append(rec)
        self.bus.publish(
            topics.RUNTIME_CYCLE,
            m.CycleRecord(
                job_id=self.job_id, cycle=self.cycle, toolpath_mm=tp, measured_mm=x,
                predicted_mm=predicted, max_error_mm=err, rls_updated=updated, solve_ms=rec.solve_ms,
            ),
        )


def _reason_of(e: BaseException) -> str:
    """A fault's cause, never empty: Ctrl-C has no message of its own."""
    if isinstance(e, KeyboardInterrupt):
        return "interrupted by the operator (Ctrl-C)"
    text = str(e)
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _wake_request() -> int | str:
    held = cpu_latency.held()
    return "none" if held is None else held


class _Aborted(Exception):
    pass
