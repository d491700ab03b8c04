"""Watches the robot state the ur_rtde child publishes: a stale or frozen stream, a lost link, safety and robot modes.

A new problem is published once as a Fault and stops the arm; the arm and the gripper both use it
(the gripper watches its link only).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from cellrt import messages as m
from drivers.rtde_child import (
    ROBOT_MODE_NAMES,
    ROBOT_RUNNING,
    S_CONNECTED,
    S_FORCE,
    S_POSE,
    S_PROGRAM,
    S_Q,
    S_ROBOT_MODE,
    S_SAFETY_MODE,
    S_STAMP,
    S_WALL,
    SAFETY_NAMES,
    SAFETY_OK,
)
from drivers.rtde_worker import RtdeWorker

log = logging.getLogger("cellrt.driver.ur")

def robot_state(snap: np.ndarray | None) -> m.RobotState | None:
    if snap is None:
        return None
    return m.RobotState(
        tcp_pose=[float(v) for v in snap[S_POSE:S_POSE + 6]],
        joints=[float(v) for v in snap[S_Q:S_Q + 6]],
        tcp_force=[float(v) for v in snap[S_FORCE:S_FORCE + 6]],
        robot_mode=int(snap[S_ROBOT_MODE]),
        safety_mode=int(snap[S_SAFETY_MODE]),
        program_running=bool(snap[S_PROGRAM] > 0.5),
    )


class Monitor:
    """Watches the shared state every few ms; a new problem is published once as a Fault and stops the arm."""

    def __init__(self, worker_of: Callable[[], RtdeWorker | None], stale_s: float, publish: Callable[[str, str], None],
                 on_fault: Callable[[str], None], period_s: float = 0.002) -> None:
        self.worker_of, self.stale_s, self.publish, self.on_fault = worker_of, stale_s, publish, on_fault
        self.period_s = period_s
        self.problem = ""
        self.expect_program = True
        self.watch_safety = True
        self._last_stamp = (-1.0, time.monotonic())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ur-monitor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def rearm(self) -> None:
        """A fresh connection: forget the last problem and the last state stamp seen."""
        self.problem = ""
        self._last_stamp = (-1.0, time.monotonic())

    def close(self) -> None:
        """Stop watching; when this returns no check is under way (a closing driver reports no fault)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def check(self) -> str:
        """The current problem with the arm, or ''."""
        w = self.worker_of()
        if w is None:
            return ""  # not connected yet (or deliberately closed): nothing to watch
        if not w.alive:
            return "connection to the UR controller lost (the ur_rtde process ended)"
        snap = w.snapshot()
        if snap is None:
            return ""
        now = time.monotonic()
        if time.time() - snap[S_WALL] > self.stale_s:
            return f"no robot state for {time.time() - snap[S_WALL]:.2f} s (ur_rtde hung)"
        if snap[S_CONNECTED] < 0.5:
            return "connection to the UR controller lost"
        stamp, since = self._last_stamp
        if snap[S_STAMP] != stamp:
            self._last_stamp = (snap[S_STAMP], now)
        elif now - since > self.stale_s:
            return f"the controller's state stream is frozen (no new data for {now - since:.2f} s)"
        if not self.watch_safety:
            return ""
        safety = int(snap[S_SAFETY_MODE])
        if safety not in SAFETY_OK:
            return SAFETY_NAMES.get(safety, f"safety mode {safety}")
        mode = int(snap[S_ROBOT_MODE])
        if mode != ROBOT_RUNNING:
            return f"robot mode {ROBOT_MODE_NAMES.get(mode, mode)} (not running)"
        if self.expect_program and snap[S_PROGRAM] < 0.5:
            return "the control script stopped running on the controller"
        return ""

    def _run(self) -> None:
        since: float | None = None
        while not self._stop.wait(self.period_s):
            try:
                problem = self.check()
            except Exception as e:  # the monitor must never die silently
                problem = f"monitor error: {e}"
            # A stopped script is usually a protective stop the other connection reports a cycle later:
            # give the real reason 30 ms to show before reporting the shadow.
            if problem.startswith("the control script"):
                since = since or time.monotonic()
                if time.monotonic() - since < 0.03:
                    continue
            else:
                since = None
            if problem and (not self.problem or _cause(problem) != _cause(self.problem)):
                log.error("arm fault: %s", problem)
                self.on_fault(problem)
                self.publish(_cause(problem), problem)
            self.problem = problem


# Faults of the RTDE link itself: a stop sent over it may never arrive.
_LINK_BROKEN = ("frozen", "hung", "connection")


def _cause(problem: str) -> str:
    for key in ("protective stop", "emergency stop", "safeguard stop", "frozen", "connection", "hung", "robot mode",
                "control script"):
        if key in problem:
            return key.replace(" ", "_")
    return "arm_fault"
