"""The compliant gripper backend: the UR's standard digital outputs drive it, digital inputs confirm it.

grip / release one end (`reference`, `free` or `both`) through RTDEIOInterface.setStandardDigitalOut,
then wait until the gripper's "closed" sensors on the standard digital inputs (read through
RTDEReceiveInterface's actual_digital_input_bits) say the same, within the cell file's
confirm deadline. Which pin is which end comes from the cell file's [gripper] table.

ur_rtde runs in its own child process for the same reason as the arm's (drivers/ur.py: hanging
constructors that hold the GIL); the gripper has its own RTDE connections to the controller, so
the arm and the gripper drivers stay separate processes that can fail on their own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from cellrt import contracts as c
from cellrt import messages as m
from cellrt import topics
from drivers.cellfile import CellFile
from drivers.node import Action, ActionError, DriverNode
from drivers.rtde_child import S_DI, S_DO
from drivers.rtde_worker import RtdeWorker, WorkerError, start_worker
from drivers.ur_monitor import Monitor

log = logging.getLogger("cellrt.driver.gripper")


class UrGripper:
    """Gripper backend (contracts: grip, release; state GripperState on gripper/state)."""

    def __init__(self, node: DriverNode | None, cell: CellFile, publish_fault: Callable[[m.Fault], None] | None = None,
                 connect: bool = True) -> None:
        self.node, self.cell, self.cfg = node, cell, cell.gripper
        self.host = cell.gripper_host
        self.publish_fault = publish_fault or (lambda f: None)
        self.worker: RtdeWorker | None = None
        self.connect_s = 0.0
        self._lock = threading.Lock()
        # The gripper watches its link only; the arm driver reports the robot's safety state.
        self.monitor = Monitor(lambda: self.worker, cell.arm.stale_state_s, self._fault, lambda p: None,
                               period_s=0.01)
        self.monitor.expect_program = False
        self.monitor.watch_safety = False
        self.monitor.start()
        if connect:
            self.connect()

    def connect(self, force: bool = False) -> float:
        with self._lock:
            if not force and self.worker is not None and self.worker.alive:
                return 0.0
            old, self.worker = self.worker, None
            if old is not None:
                old.kill()
            w = RtdeWorker(self.host, self.cell.arm.frequency_hz, control=False, io=True)
            try:
                self.connect_s = start_worker(w, self.cfg.connect_timeout_s)
            except WorkerError as e:
                raise ActionError(str(e)) from None
            self.monitor.rearm()
            self.worker = w
            return self.connect_s

    def _fault(self, cause: str, detail: str) -> None:
        job = self.node.armed_job if self.node is not None else ""
        try:
            self.publish_fault(m.Fault(job_id=job, node=topics.GRIPPER, cause=cause, detail=f"gripper: {detail}"))
        except Exception as e:
            log.error("could not publish the fault: %s", e)

    # actions ----------------------------------------------------------------------------------------

    def actions(self) -> dict[str, Action]:
        return {c.GRIP: self.grip, c.RELEASE: self.release}

    def closed(self) -> tuple[bool, bool] | None:
        """(reference closed, free closed) from the sensors, or None without a state."""
        w = self.worker
        snap = w.snapshot() if w is not None and w.alive else None
        if snap is None:
            return None
        di = int(snap[S_DI])
        high = self.cfg.input_high_when_closed
        return (bool(di >> self.cfg.reference_input & 1) == high, bool(di >> self.cfg.free_input & 1) == high)

    def _set(self, cmd: m.Command, close: bool) -> dict[str, Any]:
        end = c.args_of(cmd).end
        problem = self.monitor.check()
        if self.worker is None or not self.worker.alive or problem:
            self.connect(force=True)
        assert self.worker is not None
        g = self.cfg
        outputs: dict[int, bool] = {}
        if end in (c.END_REFERENCE, c.END_BOTH):
            outputs[g.reference_output] = close
        if end in (c.END_FREE, c.END_BOTH):
            outputs[g.free_output] = close
        try:
            self.worker.call("set_outputs", g.call_timeout_s, outputs=outputs)
        except WorkerError as e:
            raise ActionError(f"gripper: {e}") from None
        want_ref = end in (c.END_REFERENCE, c.END_BOTH)
        want_free = end in (c.END_FREE, c.END_BOTH)
        deadline = time.monotonic() + g.confirm_timeout_s
        while True:
            state = self.closed()
            if state is not None and (not want_ref or state[0] == close) and (not want_free or state[1] == close):
                return {"reference_closed": state[0], "free_closed": state[1]}
            if self.node is not None and self.node.stop_requested.is_set():
                raise ActionError("stopped")
            if time.monotonic() > deadline:
                ends = [n for n, want, got, pin in (("reference", want_ref, state and state[0], g.reference_input),
                                                    ("free", want_free, state and state[1], g.free_input))
                        if want and got != close]
                what = "closed" if close else "open"
                raise ActionError(f"gripper did not confirm {' and '.join(ends)} end {what} within "
                                  f"{g.confirm_timeout_s:.1f} s (digital inputs {self._di_text()})")
            time.sleep(0.005)

    def _di_text(self) -> str:
        w = self.worker
        snap = w.snapshot() if w is not None else None
        return "unknown" if snap is None else f"{int(snap[S_DI]):08b}, outputs {int(snap[S_DO]):08b}"

    def grip(self, cmd: m.Command) -> dict[str, Any]:
        return self._set(cmd, True)

    def release(self, cmd: m.Command) -> dict[str, Any]:
        return self._set(cmd, False)

    def stop(self) -> None:
        pass  # nothing moves: a gripper holds what it holds (opening on a stop could drop the strip)

    def state(self) -> m.GripperState | None:
        st = self.closed()
        if st is None:
            return None
        problem = self.monitor.problem
        return m.GripperState(reference_closed=st[0], free_closed=st[1], ok=not problem, detail=problem)

    def close(self) -> None:
        self.monitor.close()
        w, self.worker = self.worker, None
        if w is not None:
            w.close()
