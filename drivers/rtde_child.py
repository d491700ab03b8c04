"""The child process that owns every ur_rtde object, and the shared-memory layout of the robot state it publishes.

Nothing here runs in the driver's own process except the constants: `drivers/rtde_worker.py` starts
the child and talks to it (it says why there is a child at all).
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from drivers.stream_watch import StreamWatch

log = logging.getLogger("cellrt.driver.ur")

DASHBOARD_PORT = 29999

# Shared state layout (doubles); index 0 is a seqlock counter (odd while the child writes).
S_SEQ, S_WALL, S_STAMP, S_CONNECTED, S_ROBOT_MODE, S_SAFETY_MODE, S_RUNTIME, S_SAFETY_BITS = range(8)
S_DI, S_DO, S_PROGRAM, S_PSTOP, S_ESTOP = range(8, 13)
S_POSE, S_Q, S_FORCE = 13, 19, 25
S_LEN = 31

ROBOT_RUNNING = 7
SAFETY_OK = (1, 2)  # NORMAL, REDUCED
SAFETY_NAMES = {3: "protective stop", 4: "recovery mode", 5: "safeguard stop", 6: "system emergency stop",
                7: "robot emergency stop", 8: "safety violation", 9: "safety fault"}
ROBOT_MODE_NAMES = {-1: "no controller", 0: "disconnected", 1: "confirm safety", 2: "booting", 3: "power off",
                    4: "power on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating firmware"}


class WorkerError(Exception):
    """The child failed a call (its reason), or did not answer in time (then it is killed)."""


# --- the child process ----------------------------------------------------------------------------


@dataclass
class _Shared:
    state: Any  # mp.Array('d', S_LEN, lock=False)
    stop_gen: Any  # mp.Value('q', lock=False): bumped by every stop request


def _worker_main(conn: Connection, shared: _Shared, host: str, frequency: float, control: bool, io: bool,
                 watchdog_hz: float = 0.0) -> None:
    """The child: owns the ur_rtde interfaces, answers one call at a time, publishes state."""
    import os

    # Out of the driver's process group: a signal to that group (a launcher, a terminal) reaches the
    # driver, which stops the arm through us and then closes us; we end when the driver is gone.
    with contextlib.suppress(OSError):
        os.setsid()
    try:
        session = _RtdeSession(shared, host, frequency, control, io, watchdog_hz)
    except BaseException as e:  # ImportError, RuntimeError('Could not connect ...'), logic_error ...
        conn.send(("error", _one_line(e)))
        return
    conn.send(("ok", {"connected": True}))
    threading.Thread(target=session.publish_loop, name="state", daemon=True).start()
    while True:
        try:
            op, kw = conn.recv()
        except (EOFError, OSError):
            break
        try:
            result = getattr(session, "op_" + op)(**kw)
            conn.send(("ok", result))
        except BaseException as e:
            conn.send(("error", _one_line(e)))
        if op == "close":
            import os

            os._exit(0)  # the interfaces are disconnected: skip their destructors' second disconnect


def _realtime(priority: int) -> bool:
    """SCHED_FIFO at `priority` for the calling thread (0: back to normal); False if not permitted."""
    import os

    try:
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return priority > 0
    except (OSError, AttributeError):
        return False


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


class _RtdeSession:
    """In the child: the interfaces, the state publisher and the motion loops."""

    def __init__(self, shared: _Shared, host: str, frequency: float, control: bool, io: bool,
                 watchdog_hz: float = 0.0) -> None:
        import rtde_receive  # imported here: the driver process itself never loads ur_rtde

        self.shared = shared
        self.lock = threading.Lock()  # one ur_rtde call at a time from the two threads
        self.r = rtde_receive.RTDEReceiveInterface(host, frequency)
        self.c = None
        self.io = None
        if control:
            import rtde_control

            self.c = rtde_control.RTDEControlInterface(host, frequency)
            # The controller enforces our heartbeat from here on: every command writes the watched
            # register, and publish() kicks it while no command is going out (idle, moveL polling).
            if watchdog_hz > 0 and not self.c.setWatchdog(watchdog_hz):
                raise RuntimeError("the controller refused to set the RTDE watchdog")
        self.kick_every_s = min(0.02, 0.25 / watchdog_hz) if watchdog_hz > 0 else 0.0
        self.kicked_at = 0.0
        if io:
            import rtde_io

            self.io = rtde_io.RTDEIOInterface(host)
        self.dt = 1.0 / frequency
        self.servoing = False
        self.streaming = False

    # state --------------------------------------------------------------------------------------

    def publish(self) -> None:
        r, c, s = self.r, self.c, self.shared.state
        with self.lock:
            if self.kick_every_s and not self.servoing and time.monotonic() - self.kicked_at > self.kick_every_s:
                assert c is not None
                c.kickWatchdog()
                self.kicked_at = time.monotonic()
            connected = r.isConnected() and (c is None or c.isConnected())
            vals = [time.time(), r.getTimestamp(), 1.0 if connected else 0.0, r.getRobotMode(), r.getSafetyMode(),
                    r.getRuntimeState(), r.getSafetyStatusBits(), r.getActualDigitalInputBits(),
                    r.getActualDigitalOutputBits(),
                    1.0 if c is None or c.isProgramRunning() else 0.0,
                    1.0 if r.isProtectiveStopped() else 0.0, 1.0 if r.isEmergencyStopped() else 0.0]
            pose, q, force = r.getActualTCPPose(), r.getActualQ(), r.getActualTCPForce()
        s[S_SEQ] += 1  # odd: writing
        s[S_WALL:S_WALL + len(vals)] = vals
        if len(pose) == 6:
            s[S_POSE:S_POSE + 6] = pose
        if len(q) == 6:
            s[S_Q:S_Q + 6] = q
        if len(force) == 6:
            s[S_FORCE:S_FORCE + 6] = force
        s[S_SEQ] += 1

    def publish_fast(self) -> None:
        """The per-cycle part of the state while streaming (pose, force, modes); the rest every 10th cycle."""
        r, s = self.r, self.shared.state
        with self.lock:
            vals = [time.time(), r.getTimestamp()]
            modes = [r.getRobotMode(), r.getSafetyMode()]
            pose, force = r.getActualTCPPose(), r.getActualTCPForce()
        s[S_SEQ] += 1
        s[S_WALL:S_WALL + 2] = vals
        s[S_ROBOT_MODE:S_ROBOT_MODE + 2] = modes
        if len(pose) == 6:
            s[S_POSE:S_POSE + 6] = pose
        if len(force) == 6:
            s[S_FORCE:S_FORCE + 6] = force
        s[S_SEQ] += 1

    def publish_loop(self) -> None:
        import os

        parent = os.getppid()
        while True:
            if os.getppid() != parent:  # the driver died (even SIGKILL): never outlive it holding the robot
                os._exit(1)
            if self.streaming:  # the motion loop publishes every cycle itself: do not compete for the CPU
                time.sleep(0.01)
                continue
            try:
                self.publish()
            except Exception as e:  # say it (the driver sees the state go stale) and keep trying
                print(f"ur_rtde state publisher: {_one_line(e)}", file=sys.stderr, flush=True)
                time.sleep(0.1)
            time.sleep(self.dt)

    def _stopped(self, gen: int) -> bool:
        return self.shared.stop_gen.value != gen

    def _safety_problem(self) -> str:
        s = self.shared.state
        if s[S_CONNECTED] < 0.5:
            return "connection to the controller lost"
        if int(s[S_SAFETY_MODE]) not in SAFETY_OK:
            return SAFETY_NAMES.get(int(s[S_SAFETY_MODE]), f"safety mode {int(s[S_SAFETY_MODE])}")
        if int(s[S_ROBOT_MODE]) != ROBOT_RUNNING:
            return f"robot mode {ROBOT_MODE_NAMES.get(int(s[S_ROBOT_MODE]), int(s[S_ROBOT_MODE]))}"
        if s[S_PROGRAM] < 0.5:
            return "the control script is not running"
        return ""

    def _explained(self, problem: str) -> str:
        """A refused command or a stopped script is usually the shadow of a safety event that the receive
        connection reports a cycle or two later: wait briefly for the real reason."""
        if not problem.startswith(("the control script", "the controller refused")):
            return problem
        deadline = time.monotonic() + 0.03
        while time.monotonic() < deadline:
            time.sleep(self.dt)
            with contextlib.suppress(Exception):
                self.publish()
            better = self._safety_problem()
            if better and not better.startswith("the control script"):
                return better
        return problem

    def _halt(self, deceleration: float) -> None:
        if self.c is None:
            return
        with self.lock:
            if self.servoing:
                self.c.servoStop(deceleration)
                self.servoing = False
            self.c.stopL(deceleration)

    # operations ------------------------------------------------------------------------------------

    def op_ping(self) -> dict[str, Any]:
        return {"stamp": self.r.getTimestamp()}

    def op_stop(self, deceleration: float) -> dict[str, Any]:
        self._halt(deceleration)
        return {"stopped": True}

    def op_move_linear(self, pose: list[float], speed: float, acceleration: float, gen: int, timeout_s: float,
                       tolerance_m: float, deceleration: float) -> dict[str, Any]:
        """moveL, asynchronously, so that this loop can stop it (a synchronous moveL blocks the script)."""
        assert self.c is not None
        with self.lock:
            ok = self.c.moveL(pose, speed, acceleration, True)
        if not ok:
            problem = self._safety_problem()
            raise RuntimeError(f"the controller refused moveL{': ' + problem if problem else ''}")
        t0 = time.monotonic()
        target = np.asarray(pose[:3])
        while True:
            time.sleep(self.dt)
            self.publish()
            why = "stopped" if self._stopped(gen) else self._explained(self._safety_problem())
            if why:
                self._halt(deceleration)
                return {"ended": why, "duration_s": time.monotonic() - t0}
            s = self.shared.state
            if np.linalg.norm(np.asarray(s[S_POSE:S_POSE + 3]) - target) <= tolerance_m:
                return {"ended": "", "duration_s": time.monotonic() - t0}
            if time.monotonic() - t0 > timeout_s:
                self._halt(deceleration)
                return {"ended": f"did not arrive within {timeout_s:.1f} s", "duration_s": time.monotonic() - t0}

    def op_servo_path(self, poses: list[list[float]], gen: int, lookahead: float, gain: float, force_limit: float,
                      tolerance_m: float, settle_s: float, deceleration: float, timing: str = "absolute",
                      rt_priority: int = 0, stale_s: float = 0.003, stuck_s: float = 0.1) -> dict[str, Any]:
        """Stream poses with servoL at the controller's rate, checking stop, safety and force every cycle.

        Each cycle reads the state first and sends its servoL only if that state is fresh and alive
        (drivers/stream_watch.py): a state older than stale_s ends the stream at that cycle, so no
        servoL goes out more than one period after the state went stale.

        timing "ur_rtde": initPeriod/waitPeriod (each cycle waits dt from its own start, the end of the
        wait a busy spin); "absolute": sleep until t0 + i*dt (no drift, no spin: on a small loaded machine
        the spin takes the CPU the controller side needs). rt_priority > 0 asks for SCHED_FIFO for this
        loop (needs CAP_SYS_NICE; without it the loop runs at normal priority, as said in the result)."""
        assert self.c is not None
        c, s = self.c, self.shared.state
        starts: list[float] = []
        peak = 0.0
        ended = ""
        t0 = time.monotonic()
        realtime = _realtime(rt_priority)
        self.servoing = self.streaming = True
        watch = StreamWatch(stale_s, stuck_s)
        blind_end = False
        t_next = time.perf_counter()
        try:
            for i, pose in enumerate(poses):
                if timing == "absolute":
                    t_next += self.dt
                    delay = t_next - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    elif delay < -0.05:
                        t_next = time.perf_counter()  # far behind: do not burst to catch up
                    t_cycle = None
                else:
                    t_cycle = c.initPeriod()
                if i % 10 == 0:
                    self.publish()
                else:
                    self.publish_fast()
                fx, fy, fz = s[S_FORCE:S_FORCE + 3]
                f = math.sqrt(fx * fx + fy * fy + fz * fz)
                peak = max(peak, f)
                blind = watch.update(time.perf_counter(), s[S_STAMP], s[S_FORCE:S_FORCE + 6], s[S_POSE:S_POSE + 6], pose)
                if self._stopped(gen):
                    ended = "stopped"
                elif blind:
                    ended = f"{blind} at sample {i}/{len(poses)}: streaming stopped, arm stopped"
                    blind_end = True
                elif f > force_limit:
                    ended = f"TCP force {f:.0f} N over the limit {force_limit:.0f} N at sample {i}/{len(poses)}: arm stopped"
                elif i % 5 == 0:
                    ended = self._explained(self._safety_problem())
                if ended:
                    break
                starts.append(time.perf_counter())
                with self.lock:
                    ok = c.servoL(pose, 0.5, 0.5, self.dt, lookahead, gain)
                if not ok:
                    ended = self._explained(self._safety_problem() or "the controller refused servoL")
                    break
                if t_cycle is not None:
                    c.waitPeriod(t_cycle)
            if not ended:
                # Let the TCP arrive at the last pose before the servo ends (the lookahead lags it).
                target = np.asarray(poses[-1][:3])
                deadline = time.monotonic() + settle_s
                while np.linalg.norm(np.asarray(s[S_POSE:S_POSE + 3]) - target) > tolerance_m:
                    if time.monotonic() > deadline:
                        ended = f"the TCP did not settle at the end of the pass within {settle_s:.1f} s"
                        break
                    if self._stopped(gen):
                        ended = "stopped"
                        break
                    t_cycle = c.initPeriod()
                    self.publish()
                    blind = watch.update(time.perf_counter(), s[S_STAMP], s[S_FORCE:S_FORCE + 6],
                                         s[S_POSE:S_POSE + 6], poses[-1])
                    blind_end = bool(blind)
                    ended = f"{blind} while settling: streaming stopped, arm stopped" if blind else \
                        self._explained(self._safety_problem())
                    if ended:
                        break
                    with self.lock:
                        c.servoL(poses[-1], 0.5, 0.5, self.dt, lookahead, gain)
                    c.waitPeriod(t_cycle)
        finally:
            self.streaming = False
            if blind_end:
                # ur_rtde's servoStop/stopL wait for the controller's answer on the very state stream that
                # went quiet: the driver stops the program through the dashboard instead, and this session
                # stops its heartbeat, so the controller's watchdog stops the program even if that fails.
                self.servoing = False
                self.kick_every_s = 0.0
            else:
                self._halt(deceleration)
            if realtime:
                _realtime(0)
        periods = np.diff(starts) * 1e3 if len(starts) > 2 else np.array([self.dt * 1e3])
        return {"ended": ended, "blind": blind_end, "points": len(starts), "max_force_n": peak,
                "duration_s": time.monotonic() - t0,
                "period_p50_ms": float(np.percentile(periods, 50)), "period_p99_ms": float(np.percentile(periods, 99)),
                "realtime": realtime, "timing": timing}

    def op_set_outputs(self, outputs: dict[int, bool]) -> dict[str, Any]:
        assert self.io is not None
        with self.lock:
            for pin, value in outputs.items():
                if not self.io.setStandardDigitalOut(int(pin), bool(value)):
                    raise RuntimeError(f"the controller refused digital output {pin}")
        return {"set": {int(k): bool(v) for k, v in outputs.items()}}

    def op_close(self) -> dict[str, Any]:
        with self.lock:
            for obj in (self.c, self.io, self.r):
                if obj is not None:
                    with contextlib.suppress(Exception):
                        if obj is self.c:
                            obj.stopScript()
                        obj.disconnect()
        return {}
