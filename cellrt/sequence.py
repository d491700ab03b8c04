"""One part of a campaign: a sequence plan's toolpaths, open loop, through the runtime's cycle machine.

The same machine, devices, checks and records as an MPC job (cellrt/runtime.py):
    idle (the coupon is loaded) -> preflight -> capture (initial; the coupon must be flat) ->
    [plan (the part's next toolpath) -> home -> grip -> stream -> return -> release -> capture -> update]*
but nothing is planned or adapted: the `plan` state takes the next of the part's toolpaths and
checks it against the envelope, `update` records the cycle. The "error" of a cycle record is
max |x| (the strip's largest deflection; a sequence has no target).

The coupon comes first, before the machine leaves idle (no state timer may run while an operator
walks to the cell): `load_coupon(runtime)` swaps a fresh coupon into the fake world, or asks the
operator to load one and waits for the confirmation (terminal or `cellrt ctl confirm`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellrt import messages as m
from cellrt.cycle.controller import toolpath_message
from cellrt.errors import JobFault
from cellrt.machine import Trigger
from cellrt.plan import Plan, SequencePart
from cellrt.resume import ResumePoint
from cellrt.runtime import CycleResult, Runtime
from cellrt.safety import toolpath_problem
from cellrt.twin import chebyshev

# The fake world's action that puts a fresh coupon in the cell (fakes/world.py); not a device contract.
WORLD = "plant"
WORLD_NEW_COUPON = "new_coupon"


@dataclass(frozen=True)
class PartInfo:
    campaign_id: str
    part: int  # index into the plan's [[sequence]] list
    n_parts: int  # parts in this campaign (for "part k/N")
    coupon: int
    fresh_coupon: bool = True  # False: a resumed part continues on the coupon in the cell


class OpenLoop:
    """What decides an open-loop part's cycles (in place of the twin and the MPC): the part's next
    toolpath, as written; nothing is predicted and nothing adapted. The measured state is kept the
    way the runtime's records need it."""

    rls = None
    pred = None

    def __init__(self, toolpaths_mm: list[list[float]]) -> None:
        self.toolpaths_mm = [np.asarray(z, dtype=float) for z in toolpaths_mm]
        self.cycle = 0
        self.x: np.ndarray | None = None
        self.x_prev: np.ndarray | None = None
        self.toolpath_applied: np.ndarray | None = None

    def observe(self, x_mm: np.ndarray) -> None:
        self.x_prev, self.x = self.x, np.asarray(x_mm, dtype=float)

    def max_error_mm(self) -> float:
        """max |x|: how far the strip is bent (a sequence has no target)."""
        assert self.x is not None
        return float(np.max(np.abs(self.x)))

    def next_toolpath(self) -> np.ndarray:
        return self.toolpaths_mm[self.cycle]

    def begin_cycle(self) -> int:
        self.cycle += 1
        return self.cycle


class SequenceRuntime(Runtime):
    """One campaign part. `load_coupon(rt)` runs before any motion; it raises JobFault to refuse."""

    ctl: OpenLoop

    def __init__(self, plan: Plan, bus: Any, info: PartInfo, load_coupon: Callable[[SequenceRuntime], None],
                 **kw: Any) -> None:
        self.info = info
        self.part: SequencePart = plan.sequence[info.part]
        self.load_coupon = load_coupon
        self.confirmed = threading.Event()
        self.cycle_started: Callable[[int], None] = lambda j: None  # the campaign's ETA clock
        self.coupon_refused = False  # the coupon was not flat: the part's fault is the coupon's, not the cell's
        self._coupon_question = ""  # set while the operator is asked to load the coupon
        options = dict(kw.pop("options", None) or {})
        options.update(campaign_id=info.campaign_id, part=info.part, coupon=info.coupon)
        super().__init__(plan, None, bus, adapt=False, options=options, **kw)  # type: ignore[arg-type]

    @property
    def n_cycles(self) -> int:
        return len(self.part.toolpaths_mm)

    def _controller(self, twin: Any) -> OpenLoop:
        return OpenLoop(self.part.toolpaths_mm)

    def _on_operator(self, msg: m.Operator, key: str) -> None:
        # A confirm while the coupon is awaited says it is loaded; any other (a re-sync's question) is
        # the runtime's.
        if msg.action == "confirm" and self._coupon_question and (not msg.job_id or msg.job_id == self.job_id):
            self._operator_event("confirm", "accepted", "the coupon is loaded", msg.who, msg.via, self._coupon_question)
            self.confirmed.set()
            return
        super()._on_operator(msg, key)

    def _before_start(self) -> None:
        if self.resume_point is None or self.info.fresh_coupon:
            self.load_coupon(self)

    def _restore(self, point: ResumePoint) -> None:
        """Open loop: the completed cycles are all there is to restore (no planner history)."""
        recs = point.cycles
        self.ctl.cycle = point.cycle
        for r in recs[-2:]:
            self.ctl.observe(np.asarray(r.measured_mm, dtype=float))
        if recs[-1].toolpath_mm is not None:
            self.ctl.toolpath_applied = np.asarray(recs[-1].toolpath_mm, dtype=float)
        for r in recs:
            self.result.cycles.append(
                CycleResult(r.cycle, np.asarray(r.measured_mm), None,
                            None if r.toolpath_mm is None else np.asarray(r.toolpath_mm), r.max_error_mm, False, 0.0)
            )

    def _label(self) -> str:
        return f"part {self.info.part + 1}/{self.info.n_parts} (coupon {self.info.coupon})"

    def _finished(self) -> bool:
        if self.cycle == 0:
            bend = self.ctl.max_error_mm()
            limit = self.plan.campaign.flat_limit_mm
            if bend > limit:
                self.coupon_refused = True
                raise JobFault(f"coupon {self.info.coupon} is not flat: its initial capture is bent {bend:.2f} mm "
                               f"(limit {limit} mm); refused before any motion")
        if self.cycle >= self.n_cycles:
            self.progress(f"{self._label()}: all {self.n_cycles} cycles done, tip {self._tip():.2f} mm")
            return True
        return False

    def _tip(self) -> float:
        assert self.ctl.x is not None
        return float(self.ctl.x[-1])

    def _plan(self) -> None:
        """The part's next toolpath, checked like a planned one: nothing moves on a doubt."""
        self.cycle_started(self.cycle + 1)
        z = self.ctl.next_toolpath()
        u = chebyshev.fit(z)
        tp = toolpath_message(u, self.job_id, self.cycle + 1)
        tp = m.Toolpath(job_id=self.job_id, cycle=self.cycle + 1, y_mm=tp.y_mm, z_mm=z, coeffs=u)
        problem = toolpath_problem(tp, self.plan.envelope.z_min_mm, self.plan.envelope.z_max_mm)
        if problem:
            raise JobFault(f"plan: part {self.info.part}'s toolpath {self.cycle + 1} fails its check: {problem}")
        self.ctl.toolpath_applied = z
        self.last_solve_ms = 0.0
        self._tp = tp
        self._plan_ms = 0.0

    def _update(self) -> None:
        self._record_cycle(None)
        self.progress(f"{self._label()}, cycle {self.cycle}/{self.n_cycles}: tip {self._tip():.2f} mm, "
                      f"max |x| {self.ctl.max_error_mm():.2f} mm")

    def _resync(self, point: ResumePoint) -> None:
        """A resumed part: home, re-grip, release, re-capture before any motion. Open loop has no
        prediction: a toolpath that ran to its end (its return pass done) makes this capture its
        cycle's measurement; otherwise the strip must still be where the last record says."""
        self.progress(f"{self._label()}: resuming after cycle {point.cycle} (the interrupted toolpath ran: {point.executed})")
        self._resync_motions()
        last = self.ctl.x
        assert last is not None
        tp = point.interrupted_toolpath
        if point.executed == "full" and tp is not None:
            self.ctl.cycle = point.interrupted_cycle
            self.ctl.toolpath_applied = np.asarray(tp.z_mm, dtype=float)
            self._capture()
            self.progress(f"re-sync: toolpath {self.cycle} ran to its end; this capture is its measurement")
            self.fire(Trigger.CAPTURED)
            self._update()
            self.fire(Trigger.UPDATED)
            return
        self._capture()
        assert self.ctl.x is not None
        off = float(np.max(np.abs(self.ctl.x - last)))
        limit = self.plan.motion.resync_limit_mm
        what = f"the measurement of cycle {point.cycle}"
        self.progress(f"re-sync: the strip is {off:.2f} mm from {what} (limit {limit} mm)")
        if off > limit and not self._confirm(f"the strip is {off:.2f} mm from {what} (limit {limit} mm): continue the part anyway?"):
            raise JobFault(f"resume: the strip is {off:.2f} mm from {what} (limit {limit} mm); not continuing "
                           "(`cellrt resume FOLDER --fresh-coupon` restarts the part on a fresh coupon)")
        self.fire(Trigger.CAPTURED_INITIAL)

    def wait_confirmed(self, prompt_terminal: bool) -> None:
        """Until the operator confirms (`cellrt ctl confirm`, or y at the terminal); abort ends it."""
        self._coupon_question = f"load coupon {self.info.coupon} for part {self.info.part + 1}/{self.info.n_parts}"
        try:
            if prompt_terminal:
                threading.Thread(target=self._terminal_confirm, name="confirm-coupon", daemon=True).start()
            while not self.confirmed.wait(0.2):
                self._check()
        finally:
            self._coupon_question = ""

    def _terminal_confirm(self) -> None:
        import sys

        from cellrt.jobfile import operator_identity

        question = self._coupon_question
        sys.stderr.write(f"{question}, then type y (or run `cellrt ctl confirm`): ")
        sys.stderr.flush()
        while not self.confirmed.is_set():
            line = sys.stdin.readline()
            if not line:
                return
            if line.strip().lower() in ("y", "yes") and not self.confirmed.is_set():
                self._operator_event("confirm", "accepted", "the coupon is loaded", operator_identity(), "terminal",
                                     question)
                self.confirmed.set()


def fake_coupon_loader(rt: SequenceRuntime) -> None:
    """The fake cell: the world swaps in coupon `info.coupon` (its own material scatter and noise)."""
    rep = rt.cmd.send(WORLD, WORLD_NEW_COUPON, 5.0, coupon=rt.info.coupon)
    rt.progress(f"{rt._label()}: fresh coupon {rep.result.get('coupon')} in the fake cell")


def operator_coupon_loader(prompt_terminal: bool) -> Callable[[SequenceRuntime], None]:
    """The cell: the operator loads the coupon and confirms; nothing moves before that."""

    def load(rt: SequenceRuntime) -> None:
        rt.progress(f"{rt._label()}: load coupon {rt.info.coupon} and confirm (`cellrt ctl confirm`"
                    + (" or y here)" if prompt_terminal else ")"))
        rt.wait_confirmed(prompt_terminal)
        rt.progress(f"{rt._label()}: coupon {rt.info.coupon} confirmed by the operator")

    return load
