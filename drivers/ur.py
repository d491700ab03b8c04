"""The UR arm backend on ur_rtde 1.6.5: toolpath streaming, stop, robot/safety watch, TCP force.

Why a child process (`RtdeWorker`)
----------------------------------
ur_rtde has no timeouts of its own where it matters (docs/libraries.md, and measured against
fakes/ur_controller.py): a controller that accepts but never answers makes the interface
constructors hang forever *holding the GIL* (every other thread of the process stops, zenoh
callbacks included), and a controller that dies after connect leaves moveL waiting on stale
state. A thread with a timeout cannot save a process whose GIL is held. So every ur_rtde object
lives in a child process that owns nothing else; the driver process talks to it over a pipe and
waits with a deadline, and a call past its deadline gets the child killed (which closes its
sockets) and becomes a fault. The child publishes the robot state into shared memory at the
controller's rate, so reading state never needs a round trip and a hung child is seen as a stale
update time.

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

import contextlib
import logging
import math
import multiprocessing as mp
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from cellrt import contracts as c
from cellrt import messages as m
from cellrt import topics
from drivers.cellfile import CellFile
from drivers.node import Action, ActionError, DriverNode, Refused
from drivers.safety import check_toolpath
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


# --- the driver side --------------------------------------------------------------------------------


class RtdeWorker:
    """The driver's handle on one child: start with a deadline, call with deadlines, kill."""

    def __init__(self, host: str, frequency: float, control: bool, io: bool, watchdog_hz: float = 0.0,
                 emergency_stop: Callable[[], None] | None = None) -> None:
        self.host, self.frequency, self.control, self.io = host, frequency, control, io
        self.watchdog_hz = watchdog_hz
        # Called before the child is killed while it may be moving the arm (the dashboard's stop).
        self.emergency_stop = emergency_stop
        ctx = mp.get_context("spawn")  # never fork a process that has zenoh threads
        self.shared = _Shared(ctx.Array("d", S_LEN, lock=False), ctx.Value("q", 0, lock=False))
        self._ctx = ctx
        self._proc: Any = None
        self._conn: Connection | None = None
        self._lock = threading.Lock()  # one call at a time
        self.busy = ""

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def start(self, timeout_s: float) -> float:
        """Start the child and connect; returns the seconds it took. A hang past timeout_s kills it."""
        t0 = time.monotonic()
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(
            target=_worker_main,
            args=(child, self.shared, self.host, self.frequency, self.control, self.io, self.watchdog_hz),
            name=f"ur_rtde {self.host}", daemon=True,
        )
        self._proc.start()
        child.close()
        self._conn = parent
        status, result = self._wait("connect", timeout_s)
        if status != "ok":
            self.kill()
            raise WorkerError(_explain_connect(self.host, str(result)))
        return time.monotonic() - t0

    def _wait(self, op: str, timeout_s: float, kill_on_timeout: bool = True) -> tuple[str, Any]:
        conn, proc = self._conn, self._proc  # kill() from another thread may clear them meanwhile
        if conn is None:
            return "error", f"the ur_rtde process is gone ({op})"
        try:
            if conn.poll(timeout_s):
                return conn.recv()
        except (EOFError, OSError):
            code = proc.exitcode if proc is not None else None
            return "error", f"the ur_rtde process ended during {op} (exit {code})"
        if not kill_on_timeout:
            raise WorkerError(f"no answer from the UR at {self.host} to {op} within {timeout_s:.2f} s")
        self.kill(stop_first=op != "connect")
        raise WorkerError(f"no answer from the UR at {self.host} to {op} within {timeout_s:.1f} s "
                          "(controller hung or unreachable): ur_rtde process killed")

    def call(self, op: str, deadline_s: float, lock_timeout_s: float = 1.0, kill_on_timeout: bool = True,
             **kw: Any) -> dict[str, Any]:
        if not self.alive or self._conn is None:
            raise WorkerError(f"not connected to the UR at {self.host}")
        if not self._lock.acquire(timeout=lock_timeout_s):
            raise WorkerError(f"the UR link is busy with {self.busy or 'another call'}")
        try:
            self.busy = op
            try:
                self._conn.send((op, kw))
                status, result = self._wait(op, deadline_s, kill_on_timeout)
            except (BrokenPipeError, OSError) as e:
                raise WorkerError(f"the ur_rtde process is gone: {e}") from None
            finally:
                self.busy = ""
        finally:
            self._lock.release()
        if status != "ok":
            raise WorkerError(str(result))
        return result

    def request_stop(self) -> None:
        """Makes a running motion loop in the child stop at its next cycle (no round trip)."""
        self.shared.stop_gen.value += 1

    @property
    def stop_gen(self) -> int:
        return int(self.shared.stop_gen.value)

    def snapshot(self) -> np.ndarray | None:
        """A consistent copy of the shared state (seqlock), or None if the child never wrote one."""
        s = self.shared.state
        for _ in range(100):
            a = s[S_SEQ]
            if a % 2 == 0:
                copy = np.array(s[:], dtype=float)
                if s[S_SEQ] == a:
                    return copy if a > 0 else None
            time.sleep(0)
        return None

    def close(self, timeout_s: float = 3.0) -> None:
        if self.alive:
            with contextlib.suppress(WorkerError):
                self.call("close", timeout_s)
        self.kill()

    def kill(self, stop_first: bool = False) -> None:
        """End the child. With `stop_first` (it may be moving the arm) the emergency stop goes out first."""
        proc, self._proc = self._proc, None
        if proc is not None:
            if proc.is_alive():
                if stop_first and self.emergency_stop is not None:
                    self.emergency_stop()
                proc.kill()
            proc.join(timeout=2.0)
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None


def _explain_connect(host: str, reason: str) -> str:
    if "ModuleNotFoundError" in reason or "ImportError" in reason:
        return f"ur_rtde is not installed ({reason}): pip install '.[cell]'"
    if "remote control" in reason:
        return (f"the UR at {host} is in local control: switch it to Remote Control on the teach pendant "
                "(the icon at the top right), then connect again")
    if "Could not connect" in reason:
        return f"cannot reach the UR controller at {host} (nothing answers on port 30004: wrong address or robot off)"
    if "End of file" in reason or "reset by peer" in reason:
        return f"cannot reach the UR controller at {host} (it closed the connection: {reason})"
    return f"the UR controller at {host} refused the connection: {reason}"


def dashboard_stop(host: str, timeout_s: float = 1.0) -> str:
    """Stop the program through the dashboard server (29999), without ur_rtde; '' if it worked."""
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            f = s.makefile("rwb", buffering=0)
            f.readline()  # "Connected: Universal Robots Dashboard Server"
            f.write(b"stop\n")
            reply = f.readline().decode(errors="replace").strip()
            return "" if reply.lower().startswith("stopped") else f"dashboard answered {reply!r}"
    except OSError as e:
        return f"dashboard stop failed: {e}"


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
                self.connect_s = w.start(self.cfg.connect_timeout_s)
            except WorkerError as e:
                raise ActionError(str(e)) from None
            # The first state arrives within a cycle or two; the monitor then watches it.
            deadline = time.monotonic() + min(1.0, self.cfg.connect_timeout_s)
            while w.snapshot() is None and time.monotonic() < deadline:
                time.sleep(0.005)
            self.monitor.problem = ""
            self.monitor._last_stamp = (-1.0, time.monotonic())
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
        job = (self.node._armed_job or "") if self.node is not None else ""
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
