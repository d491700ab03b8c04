"""The UR arm backend on ur_rtde 1.6.5: toolpath streaming, stop, robot/safety watch, TCP force.

ur_rtde itself runs in a child process (drivers/rtde_worker.py says why); drivers/ur_monitor.py
watches the robot state it publishes.

Streaming: servoL (chosen by measurement: cellrt/benchmarks/drivers.py, `cellrt bench --only drivers`)
----------------------------------------------------------------------------------------------------
A pass is sampled at the controller's 500 Hz along y at the cell's feed speed (short velocity ramps
at its ends) and streamed with servoL. The loop checks stop, force and safety every cycle, so a force
limit or a stop acts within one 2 ms cycle. Its clock is an absolute schedule (sleep until t0 + i/f)
rather than initPeriod/waitPeriod: waitPeriod measures each period from its own start (drift) and ends
in a busy spin that, on a small loaded machine, takes the CPU the rest of the cell needs. Measured on
the 2-core VM against the fake controller (three runs, load average 1.5-2.6): period p50 2.00 ms;
p99 at the driver 2.1-2.3 ms with the absolute schedule vs 2.2-5.8 ms with waitPeriod; p99 as the
controller receives them 2.5-4.7 ms, where a bare 500 Hz sleep loop on the same machine at the same
time had p99 2.2-4.4 ms (the floor here). The alternatives: a blended moveL path (ur_rtde's movePath)
is uploaded as a script and runs on the controller with no per-cycle check of ours (only a polled
stopL, an RTDE round trip or more later), and moveL from toolpath point to point brings the arm to
rest at each of the 20 points plus a ready/done handshake of 1-2 ms per point (`movel_handshake_ms`),
which would leave dwell marks on a strip in the wheel.

Safety: every motion checks the toolpath against the cell file's envelope (drivers/safety.py)
again; the TCP force is checked every cycle against min(plan's force_limit_n, the cell's); robot
mode, safety mode, protective/emergency stops, the control script and the state stream are watched
every few ms by `Monitor`, which publishes a cellrt.messages.Fault on cell/<id>/arm/fault (the
runtime faults the job on it) and stops the arm. If the child cannot stop the arm in time, the
driver sends the dashboard's `stop` on port 29999 itself (plain sockets, with timeouts).

Stop path: a stop (fault, abort, end, the node's SIGTERM or lifeline) first makes the child's motion
loop end at its next cycle, which sends servoStop/stopL; a stop that ur_rtde has not confirmed within
the cell file's `stop_deadline_s`, and any stop while the RTDE link itself is the fault (a frozen or
hung state stream, a lost connection), goes to the dashboard at once. Only after that may the child
be killed. The child runs in a session of its own, so a launcher that signals the driver's process
group never kills ur_rtde before the driver has stopped the arm and disconnected (stopScript); it
ends itself when the driver is gone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cellrt import contracts as c
from cellrt import messages as m
from cellrt import topics
from drivers.cellfile import CellFile
from drivers.node import Action, ActionError, DriverNode, Refused
from drivers.rtde_child import S_POSE
from drivers.rtde_worker import RtdeWorker, WorkerError, dashboard_stop, start_worker
from drivers.safety import check_toolpath
from drivers.ur_monitor import _LINK_BROKEN, Monitor, _cause, robot_state

log = logging.getLogger("cellrt.driver.ur")


class UrArm:
    """The arm backend (contracts: home, run_toolpath; state RobotState on arm/state)."""

    def __init__(self, node: DriverNode | None, cell: CellFile, publish_fault: Callable[[m.Fault], None] | None = None,
                 connect: bool = True) -> None:
        self.node, self.cell, self.cfg = node, cell, cell.arm
        self.publish_fault = publish_fault or (lambda f: None)
        self.worker: RtdeWorker | None = None
        self.connect_s = 0.0
        self.last_stream: dict[str, Any] = {}
        self.stop_count = 0
        self._connect_lock = threading.Lock()
        self._dashboard_lock = threading.Lock()
        self._dashboard_at = -1.0
        self.monitor = Monitor(lambda: self.worker, self.cfg.stale_state_s, self._fault, self._on_fault)
        self.monitor.start()
        if connect:
            self.connect()

    # connection -------------------------------------------------------------------------------------

    def connect(self, force: bool = False) -> float:
        """(Re)connect: a fresh child, interfaces created within the cell's connect deadline."""
        with self._connect_lock:
            if not force and self.worker is not None and self.worker.alive:
                return 0.0
            old, self.worker = self.worker, None
            if old is not None:
                old.kill()
            w = RtdeWorker(self.cfg.host, self.cfg.frequency_hz, control=True, io=False, watchdog_hz=self.cfg.watchdog_hz,
                           emergency_stop=lambda: self._dashboard_stop("the ur_rtde process is being killed"))
            try:
                self.connect_s = start_worker(w, self.cfg.connect_timeout_s)
            except WorkerError as e:
                raise ActionError(str(e)) from None
            self.monitor.rearm()
            self.worker = w
            log.info("connected to the UR at %s in %.2f s", self.cfg.host, self.connect_s)
            return self.connect_s

    def _ready(self) -> RtdeWorker:
        """The connected worker, reconnecting once if the last one is gone; refuses while the arm is faulted."""
        problem = self.monitor.check()
        # A lost link, a frozen stream or a hung child: a fresh connection. A control script that stopped
        # (after a protective stop the operator has cleared): a fresh connection uploads it again.
        if self.worker is None or not self.worker.alive or any(
                k in problem for k in ("connection", "frozen", "hung", "control script")):
            self.connect(force=True)
            problem = self.monitor.check()
        assert self.worker is not None
        if problem:
            raise ActionError(f"arm not ready: {problem}")
        return self.worker

    def _fault(self, cause: str, detail: str) -> None:
        job = self.node.armed_job if self.node is not None else ""
        try:
            self.publish_fault(m.Fault(job_id=job, node=topics.ARM, cause=cause, detail=detail))
        except Exception as e:
            log.error("could not publish the fault: %s", e)

    def _on_fault(self, problem: str) -> None:
        threading.Thread(target=self.stop, args=(problem,), name="fault-stop", daemon=True).start()

    # actions ------------------------------------------------------------------------------------------

    def actions(self) -> dict[str, Action]:
        return {c.ARM_HOME: self.home, c.ARM_RUN_TOOLPATH: self.run_toolpath}

    def _gen(self, w: RtdeWorker) -> int:
        gen = w.stop_gen
        if self.node is not None and self.node.stop_requested.is_set():
            raise ActionError("stopped")
        return gen

    def home(self, cmd: m.Command | None = None) -> dict[str, Any]:
        w = self._ready()
        gen = self._gen(w)
        res = self._call(w, "move_linear", self.cfg.home_timeout_s + 2.0, pose=list(self.cfg.home_pose),
                         speed=self.cfg.home_speed_m_s, acceleration=self.cfg.home_acceleration_m_s2, gen=gen,
                         timeout_s=self.cfg.home_timeout_s, tolerance_m=self.cfg.settle_tolerance_mm / 1000.0,
                         deceleration=self.cfg.stop_deceleration_m_s2)
        if res["ended"]:
            raise ActionError(f"home: {self._why(res['ended'])}")
        return {"pose": list(self.cfg.home_pose), "duration_s": res["duration_s"]}

    def pass_poses(self, tp: m.Toolpath, direction: str) -> list[list[float]]:
        """The servo samples of one pass: y at the feed speed (with short ramps), z interpolated."""
        a = self.cfg
        y_pts, z_pts = np.asarray(tp.y_mm, dtype=float), np.asarray(tp.z_mm, dtype=float)
        dt = 1.0 / a.frequency_hz
        length = float(y_pts[-1] - y_pts[0])
        v = a.stream_speed_mm_s
        ramp = min(0.2, length / v / 4)  # s: accelerate to the feed speed and back, no jerk at the ends
        total = length / v + ramp
        t = np.arange(0.0, total + dt, dt)
        # trapezoidal velocity profile: distance covered after t
        s = np.where(t < ramp, 0.5 * v / ramp * t**2,
                     np.where(t < total - ramp, v * (t - ramp / 2), length - 0.5 * v / ramp * np.clip(total - t, 0, None) ** 2))
        s = np.clip(s, 0.0, length)
        y = y_pts[0] + s if direction == "forward" else y_pts[-1] - s
        z = np.interp(y, y_pts, z_pts)
        frame = a.toolpath_frame
        return [frame.pose(float(yy), float(zz)) for yy, zz in zip(y, z, strict=True)]

    def run_toolpath(self, cmd: m.Command) -> dict[str, Any]:
        tp = cmd.toolpath
        if tp is None:
            raise Refused("run_toolpath needs a toolpath")
        a = self.cfg
        args: c.RunToolpathArgs = c.args_of(cmd)
        check_toolpath(tp, a.z_min_mm, a.z_max_mm)  # defence in depth: the runtime checked the plan's envelope
        direction = args.pass_
        limit = min(args.force_limit_n if args.force_limit_n is not None else a.force_limit_n, a.force_limit_n)
        poses = self.pass_poses(tp, direction)
        w = self._ready()
        gen = self._gen(w)
        snap = w.snapshot()
        assert snap is not None
        start = np.asarray(poses[0][:3])
        off_mm = float(np.linalg.norm(snap[S_POSE:S_POSE + 3] - start)) * 1000.0
        if off_mm > a.start_tolerance_mm:
            if direction == "return":
                raise ActionError(f"the return pass must start where the forward pass ended; the TCP is {off_mm:.1f} mm away")
            res = self._call(w, "move_linear", a.home_timeout_s + 2.0, pose=poses[0], speed=a.home_speed_m_s,
                             acceleration=a.home_acceleration_m_s2, gen=gen, timeout_s=a.home_timeout_s,
                             tolerance_m=a.settle_tolerance_mm / 1000.0, deceleration=a.stop_deceleration_m_s2)
            if res["ended"]:
                raise ActionError(f"approach to the toolpath start: {self._why(res['ended'])}")
        expected = len(poses) / a.frequency_hz
        settle = 2.0
        res = self._call(w, "servo_path", expected * 1.5 + settle + 2.0, poses=poses, gen=gen,
                         lookahead=a.servo_lookahead_s, gain=a.servo_gain, force_limit=limit,
                         tolerance_m=a.settle_tolerance_mm / 1000.0, settle_s=settle,
                         deceleration=a.stop_deceleration_m_s2, timing=a.servo_timing, rt_priority=a.rt_priority,
                         stale_s=a.servo_stale_s, stuck_s=a.stuck_sensor_s)
        self.last_stream = res
        if res.get("blind"):
            why = dashboard_stop(a.host)
            if why:
                log.error("stop through the dashboard after a blind stream failed: %s", why)
        if res["ended"]:
            raise ActionError(f"{direction} pass: {self._why(res['ended'])}")
        return {"points": len(tp.z_mm), "max_force_n": res["max_force_n"], "duration_s": res["duration_s"],
                "samples": res["points"], "period_p99_ms": res["period_p99_ms"], "realtime": res["realtime"]}

    def _why(self, ended: str) -> str:
        """A motion the monitor stopped ended 'stopped': say the fault that stopped it."""
        if ended == "stopped" and self.monitor.problem:
            return f"{self.monitor.problem}: arm stopped"
        return ended

    def _call(self, w: RtdeWorker, op: str, deadline_s: float, **kw: Any) -> dict[str, Any]:
        try:
            return w.call(op, deadline_s, **kw)
        except WorkerError as e:
            # A call past its deadline has killed the child, after the dashboard's stop (emergency_stop).
            raise ActionError(str(e)) from None

    # the node's hooks -----------------------------------------------------------------------------------

    def stop(self, reason: str = "") -> None:
        """Stop now, from any thread, before anything is torn down: the motion loop stops at its next cycle
        (servoStop, stopL); an idle child gets a stopL. What ur_rtde does not confirm within the cell's
        stop_deadline_s, and every stop while the RTDE link is the fault, goes to the dashboard too."""
        self.stop_count += 1
        w = self.worker
        if w is None:
            return
        w.request_stop()
        deadline_s = self.cfg.stop_deadline_s
        problem = reason or self.monitor.problem
        if not w.alive:
            self._dashboard_stop("the ur_rtde process is gone")
            return
        if _cause(problem) in _LINK_BROKEN:
            # The RTDE link is what failed: its stop may never arrive. The dashboard is another connection.
            self._dashboard_stop(problem)
        if not w.busy:
            try:
                w.call("stop", deadline_s, lock_timeout_s=deadline_s, kill_on_timeout=False,
                       deceleration=self.cfg.stop_deceleration_m_s2)
                return
            except WorkerError as e:
                log.error("stopL not confirmed: %s", e)
        else:
            # The busy loop checks the stop every cycle; it returns once servoStop/stopL are confirmed.
            t_end = time.monotonic() + deadline_s
            while w.busy and time.monotonic() < t_end:
                time.sleep(0.002)
            if not w.busy:
                return
            log.error("the motion did not confirm its stop within %.2f s", deadline_s)
        self._dashboard_stop("ur_rtde did not confirm the stop")
        if w.busy and _cause(problem) in _LINK_BROKEN:
            # The call the child is blocked in waits on the link that failed (a moveL on a frozen stream
            # waits out its own timeout, minutes). The arm is stopped through the dashboard by now: end
            # the child, and with it the call, so the fault reaches the runtime at once.
            log.error("ending the ur_rtde process: its %s waits on the link that failed", w.busy)
            w.kill()

    def _dashboard_stop(self, why: str) -> None:
        with self._dashboard_lock:  # two stops at once (the monitor's, the runtime's) send one
            if time.monotonic() - self._dashboard_at < 0.05:
                return
            log.error("stop through the dashboard (%s)", why)
            failed = dashboard_stop(self.cfg.host, timeout_s=0.5)
            self._dashboard_at = time.monotonic()
        if failed:
            log.error("the stop through the dashboard failed: %s", failed)

    def state(self) -> m.RobotState | None:
        w = self.worker
        return robot_state(w.snapshot()) if w is not None and w.alive else None

    def close(self) -> None:
        self.monitor.close()
        w, self.worker = self.worker, None
        if w is not None:
            w.close()
