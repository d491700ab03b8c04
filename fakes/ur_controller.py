"""A fake UR controller on loopback, so the real ur_rtde (RTDEReceive/Control/IO) runs against it.

    python -m fakes.ur_controller --host 127.0.0.7 [--bus EP --cell-id ID] [--frame JSON] [--pins R,F,R,F]

What it speaks (docs/libraries.md: ur-rtde 1.6.5, and ur_rtde's sources):
- RTDE on 30004 (the wire format: fakes/rtde_codec.py): controller version (we report a current
  5.23 by default, so ur_rtde asks the dashboard for remote control and the serial number as it
  does on a real arm; --version picks another). Outputs stream at the controller's 500 Hz (or the
  recipe's divisor of it) to every started connection; inputs write the controller's registers
  and the standard digital outputs (RTDEIOInterface needs no program for that).
- The control script's register handshake, once a script is uploaded on 30003: the command id in
  input_int_register_0, arguments in input double registers 0..17, async flag in input int 1; the
  answer in output_int_register_0 (1 ready, 2 done). Realtime commands (servoL/J, speedL/J) are
  taken every cycle and answered "ready"; other commands run once per id and answer "done"
  when finished (a synchronous moveL when the TCP arrives), cleared by a 0.
- The script port, the dashboard on 29999 and our control port (default 30010) for fault
  injection and statistics: fakes/ur_ports.py.
- The RTDE watchdog: ur_rtde's setWatchdog (command 35, min frequency in input double 0) arms it;
  from then on input_int_register_0 must be written at least that often (every command and every
  kickWatchdog writes it) or the program stops, as rtde_set_watchdog does on the robot.
- The arm starts away from home (START_OFFSET_M), and its TCP force carries sensor noise.

The arm: the TCP follows moveL / servoL / speedL targets at bounded speed (no dynamics);
joints are a fixed linear map of the pose (enough for moveJ and for the state to look alive).

Coupling to the plant (the fake world, over the bus like fakes/backends.FakeArm): the gripper's
digital outputs call the world's `hold` and, once it answered, the gripper's "closed" inputs
follow (the confirmation the gripper driver waits for); and when the TCP completes a return pass
in the toolpath frame while the strip is held (y from ~0 to ~120 mm and back), the world's
`form` runs with the toolpath the TCP actually followed. Both go through one ordered queue, so a
release after a return pass reaches the world after its `form`. TCP force: while the strip is
held, the wheel's pinch plus the bending stiffness times |z| (the world's own law), plus any
injected extra force.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import queue
import socket
import struct
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fakes import ur_ports
from fakes.rtde_codec import (
    BIT_EMERGENCY,
    BIT_NORMAL,
    BIT_PROTECTIVE,
    MODE_RUNNING,
    PAUSED,
    PERIOD_S,
    PLAYING,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE,
    SAFETY_ROBOT_EMERGENCY,
    STOPPED,
    Conn,
    answer,
    pack,
)
from fakes.wire import accept_loop, recv_exact, serve_until

log = logging.getLogger("cellrt.fake.ur")

RTDE_PORT = 30004
SCRIPT_PORT = 30003
DASHBOARD_PORT = 29999
CONTROL_PORT = 30010
# A current PolyScope 5: ur_rtde asks the dashboard whether remote control is on (5.6 and later) and
# for the serial number, and chooses its register layout and variables by this version.
VERSION = (5, 23, 0, 12345)
# Where the TCP is when the controller starts (m, relative to the toolpath frame's origin): away from
# home, as a real arm is after the operator jogged it, so the first home is a real motion.
START_OFFSET_M = (0.05, 0.08, 0.10)
FORCE_NOISE_N = 0.5  # a real UR's TCP force is estimated from joint currents: never two readings alike

# Fake kinematics: joints are a fixed invertible linear map of the pose around home (no arm geometry).
HOME_Q = np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0])
_J = np.diag([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])


@dataclass
class Frame:
    """The toolpath frame (drivers/cellfile.ToolpathFrame) as the controller needs it."""

    origin_m: np.ndarray = field(default_factory=lambda: np.array([0.40, -0.20, 0.30]))
    y_axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    z_axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))

    def yz(self, pos: np.ndarray) -> tuple[float, float]:
        d = pos - self.origin_m
        return float(d @ self.y_axis) * 1000.0, float(d @ self.z_axis) * 1000.0


@dataclass
class Pins:
    reference_out: int = 0
    free_out: int = 1
    reference_in: int = 0
    free_in: int = 1


class Controller:
    def __init__(self, host: str, frame: Frame, pins: Pins, plant: Any = None, control_port: int = CONTROL_PORT,
                 max_speed_m_s: float = 1.0, version: tuple[int, int, int, int] = VERSION,
                 start_offset_m: tuple[float, float, float] = START_OFFSET_M, force_noise_n: float = FORCE_NOISE_N,
                 seed: int = 0) -> None:
        self.host, self.frame, self.pins, self.plant = host, frame, pins, plant
        self.control_port = control_port
        self.max_speed = max_speed_m_s
        self.version = version
        self.remote_control = True
        self.lock = threading.RLock()
        self.t0 = time.monotonic()
        self.pose = np.array([*(frame.origin_m + np.asarray(start_offset_m)), 0.0, math.pi, 0.0])
        self.target = self.pose.copy()
        self.velocity = np.zeros(6)
        self.speed = 0.0  # bound of the current motion (m/s)
        self.mode = "idle"  # idle | linear | servo | speed
        self.robot_mode = MODE_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.runtime_state = STOPPED
        self.inputs: dict[str, Any] = {}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.do_bits = 0
        self.di_bits = 0
        self.extra_force = 0.0
        self.force = np.zeros(6)
        self.force_noise_n = force_noise_n
        self.rng = np.random.default_rng(seed)
        # a stuck sensor: the reported force (or TCP pose) stays at one reading while the arm moves
        self.stuck_force: np.ndarray | None = None
        self.stuck_pose: np.ndarray | None = None
        # the RTDE watchdog (rtde_set_watchdog on input_int_register_0, set through ur_rtde's setWatchdog):
        # no update of that register for 1 / min_frequency stops the program
        self.watchdog_s: float | None = None
        self.reg0_at = time.monotonic()
        self.watchdog_trips = 0
        self.commands: deque[int] = deque(maxlen=200)  # the command register's changes, newest last
        # a frozen state stream: nothing is sent, commands are still taken (stamped for the benchmark)
        self.state_frozen_at: float | None = None
        self.last_servo_at = 0.0
        self.first_stop_after_freeze: float | None = None
        # script emulation
        self.executing = False
        self.pending_done = False
        self.current_cmd = 0
        # faults
        self.frozen = False
        self.dropped = False
        self.silent = False
        self.gripper_stuck = False
        # statistics
        self.stops = 0  # stop commands received (stopL/J, servoStop, speedStop, dashboard stop, script stopl)
        self.stop_log: deque[tuple[float, str]] = deque(maxlen=64)  # (wall time, how) of each stop received
        self.servo_arrivals: deque[float] = deque(maxlen=20000)
        self.ticks = 0
        self.overruns = 0
        self.pstop_at: float | None = None
        # the pass the TCP is making in the toolpath frame (for the world's `form`)
        self._pass: list[tuple[float, float]] = []
        self._pass_state = "idle"  # idle | forward | back
        self.cycles_formed = 0
        self.conns: list[Conn] = []
        self.listeners: dict[int, socket.socket] = {}
        self.stop = threading.Event()
        self._plant_q: queue.Queue[tuple[str, dict[str, Any]]] = queue.Queue()

    # --- running -------------------------------------------------------------------------

    def start(self) -> None:
        for port, handler in ((RTDE_PORT, self._rtde_client), (SCRIPT_PORT, self._script_client),
                              (DASHBOARD_PORT, self._dashboard_client), (self.control_port, self._control_client)):
            self._listen(port, handler)
        threading.Thread(target=self._tick_loop, name="tick", daemon=True).start()
        threading.Thread(target=self._plant_worker, name="plant", daemon=True).start()
        log.info("fake UR controller on %s (RTDE %d, script %d, dashboard %d, control %d)", self.host, RTDE_PORT,
                 SCRIPT_PORT, DASHBOARD_PORT, self.control_port)

    def _listen(self, port: int, handler: Any) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(16)
        self.listeners[port] = s
        threading.Thread(target=self._accept, args=(s, handler), name=f"accept-{port}", daemon=True).start()

    def _accept(self, s: socket.socket, handler: Any) -> None:
        accept_loop(s, self.stop, handler)

    def close(self) -> None:
        self.stop.set()
        for s in self.listeners.values():
            with contextlib.suppress(OSError):
                s.close()
        for c in list(self.conns):
            c.close()

    # --- RTDE ----------------------------------------------------------------------------

    def _rtde_client(self, sock: socket.socket, peer: Any) -> None:
        if self.dropped:
            sock.close()
            return
        conn = Conn(sock, peer)
        with self.lock:
            self.conns.append(conn)
        # The reader stamps servo arrivals: where the OS permits, let it wake at once (it only blocks on recv).
        with contextlib.suppress(OSError, AttributeError):
            import os

            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
        try:
            while conn.alive and not self.stop.is_set():
                head = recv_exact(sock, 3)
                if head is None:
                    break
                size, cmd = struct.unpack(">HB", head)
                body = recv_exact(sock, size - 3) if size > 3 else b""
                if body is None:
                    break
                if self.silent or self.frozen:
                    continue  # a hung controller: reads, never answers
                answer(conn, cmd, body, self.version, self._inputs)
        finally:
            conn.close()
            with self.lock:
                if conn in self.conns:
                    self.conns.remove(conn)

    def _inputs(self, values: dict[str, Any]) -> None:
        with self.lock:
            self.inputs.update(values)
            if "standard_digital_output_mask" in values:
                mask, val = values["standard_digital_output_mask"], values.get("standard_digital_output", 0)
                before = self.do_bits
                self.do_bits = (self.do_bits & ~mask) | (val & mask)
                if self.do_bits != before:
                    self._gripper_changed()
            if "input_int_register_0" in values:
                self.reg0_at = time.monotonic()
                if not self.commands or self.commands[-1] != values["input_int_register_0"]:
                    self.commands.append(int(values["input_int_register_0"]))
                if values["input_int_register_0"] == 24:
                    self.servo_arrivals.append(time.perf_counter())
                    self.last_servo_at = time.time()

    def _outputs(self) -> dict[str, Any]:
        """Every output variable's value now (only what recipes ask for is packed)."""
        q = HOME_Q + _J @ (self.pose - np.array([*self.frame.origin_m, 0.0, math.pi, 0.0]))
        status = 1 | (2 if self.runtime_state == PLAYING else 0)
        safety_bits = 1 << {SAFETY_NORMAL: BIT_NORMAL, SAFETY_PROTECTIVE: BIT_PROTECTIVE}.get(self.safety_mode, BIT_EMERGENCY)
        out: dict[str, Any] = {
            "timestamp": time.monotonic() - self.t0,
            "actual_q": list(q), "target_q": list(q),
            "actual_TCP_pose": list(self.pose if self.stuck_pose is None else self.stuck_pose),
            "target_TCP_pose": list(self.target if self.mode in ("linear", "servo") else self.pose),
            "actual_TCP_speed": list(self.velocity), "target_TCP_speed": list(self.velocity),
            "actual_TCP_force": list(self.force), "ft_raw_wrench": list(self.force),
            "actual_digital_input_bits": self.di_bits, "actual_digital_output_bits": self.do_bits,
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode, "joint_mode": [253] * 6,
            "runtime_state": self.runtime_state, "robot_status_bits": status, "safety_status_bits": safety_bits,
            "speed_scaling": 1.0, "target_speed_fraction": 1.0, "joint_temperatures": [30.0] * 6,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0, "actual_joint_voltage": [48.0] * 6,
            "actual_execution_time": 0.1,
        }
        for i in range(48):
            out[f"output_int_register_{i}"] = self.out_int[i]
            out[f"output_double_register_{i}"] = self.out_double[i]
        return out

    def _broadcast(self) -> None:
        if not self.conns:
            return
        values = self._outputs()
        for conn in list(self.conns):
            if not conn.started:
                continue
            for rid, names, fmt, divisor in conn.outputs:
                if self.ticks % divisor:
                    continue
                if not conn.send(pack(rid, names, fmt, values), block=False):
                    break

    # --- the control script's handshake and the arm ------------------------------------------

    def _tick_loop(self) -> None:
        next_t = time.perf_counter()
        while not self.stop.is_set():
            next_t += PERIOD_S
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                self.overruns += 1
                if delay < -0.05:  # far behind (the machine was busy): do not try to catch up
                    next_t = time.perf_counter()
            if self.frozen:
                continue
            try:
                with self.lock:
                    self.ticks += 1
                    self._watchdog()
                    if self.runtime_state == PLAYING and self.safety_mode == SAFETY_NORMAL:
                        self._script_step()
                    self._move()
                    self._update_force()
                    self._track_pass()
                    if self.state_frozen_at is None:
                        self._broadcast()
            except Exception:  # a bug here must not look like a frozen controller: say it, go on
                log.exception("controller tick failed")

    def _watchdog(self) -> None:
        if self.watchdog_s is None or self.runtime_state != PLAYING:
            return
        if time.monotonic() - self.reg0_at > self.watchdog_s:
            log.warning("RTDE watchdog: input_int_register_0 not updated for %.0f ms: program stopped",
                        (time.monotonic() - self.reg0_at) * 1e3)
            self.watchdog_trips += 1
            self.watchdog_s = None
            self.halt()
            self.runtime_state = STOPPED

    def _reg(self, kind: str, i: int) -> Any:
        return self.inputs.get(f"input_{kind}_register_{i}", 0 if kind == "int" else 0.0)

    def _pose_arg(self) -> np.ndarray:
        return np.array([self._reg("double", i) for i in range(6)], dtype=float)

    def _script_step(self) -> None:
        cmd = int(self._reg("int", 0))
        if cmd in (24, 11, 9, 10, 6, 25, 26, 27, 38, 58):
            self._realtime(cmd)
            self.out_int[0] = 1
        elif cmd == 0:
            self.executing = False
            self.pending_done = False
            self.out_int[0] = 1
        else:
            if not self.executing:
                self.executing = True
                self.current_cmd = cmd
                self._command(cmd)
            if self.pending_done and self.mode == "idle":
                self.pending_done = False
                self.out_int[0] = 2

    def _realtime(self, cmd: int) -> None:
        if cmd == 24:  # servoL: pose, speed, acceleration, time, lookahead, gain
            self.target = self._pose_arg()
            self.mode = "servo"
            self.speed = self.max_speed
        elif cmd == 11:  # servoJ
            self.target = self._pose_from_q(self._pose_arg())
            self.mode = "servo"
            self.speed = self.max_speed
        elif cmd == 10:  # speedL
            self.velocity = self._pose_arg()
            self.mode = "speed"
        # others (speedJ, force mode, ...) are accepted and ignored

    def _pose_from_q(self, q: np.ndarray) -> np.ndarray:
        return np.array([*self.frame.origin_m, 0.0, math.pi, 0.0]) + np.linalg.solve(_J, q - HOME_Q)

    def _command(self, cmd: int) -> None:
        if cmd in (1, 3):  # moveJ / moveL: target, speed, acceleration, async
            target = self._pose_arg()
            self.target = self._pose_from_q(target) if cmd == 1 else target
            self.speed = min(max(float(self._reg("double", 6)), 1e-4), self.max_speed)
            self.mode = "linear"
            if int(self._reg("int", 1)) == 1:
                self.out_int[0] = 2  # async: done at once, the motion goes on
            else:
                self.pending_done = True
        elif cmd in (15, 16, 33, 34):  # speedStop, servoStop, stopL, stopJ
            self.count_stop("rtde")
            if self.state_frozen_at is not None and self.first_stop_after_freeze is None:
                self.first_stop_after_freeze = time.time()
            self.halt()
            self.out_int[0] = 2
        elif cmd == 31:  # triggerProtectiveStop
            self.protective_stop()
        elif cmd == 35:  # setWatchdog: min frequency in input double 0
            self.watchdog_s = 1.0 / max(float(self._reg("double", 0)), 1e-3)
            self.reg0_at = time.monotonic()
            self.out_int[0] = 2
        elif cmd == 47:  # isSteady
            self.out_int[1] = 1 if self.mode == "idle" else 0
            self.out_int[0] = 2
        elif cmd == 255:  # stopScript
            self.halt()
            self.runtime_state = STOPPED
        else:
            self.out_int[0] = 2  # anything else: accepted, nothing to emulate

    def count_stop(self, how: str) -> None:
        self.stops += 1
        self.stop_log.append((time.time(), how))

    def halt(self) -> None:
        self.mode = "idle"
        self.target = self.pose.copy()
        self.velocity = np.zeros(6)

    def _move(self) -> None:
        before = self.pose.copy()
        if self.mode in ("linear", "servo"):
            d = self.target[:3] - self.pose[:3]
            dist = float(np.linalg.norm(d))
            step = self.speed * PERIOD_S
            if dist <= step:
                self.pose = self.target.copy()
                if self.mode == "linear":
                    self.mode = "idle"
            else:
                self.pose[:3] += d / dist * step
                self.pose[3:] = self.target[3:]
        elif self.mode == "speed":
            self.pose[:3] += self.velocity[:3] * PERIOD_S
        self.velocity = (self.pose - before) / PERIOD_S if self.mode != "speed" else self.velocity

    # --- plant coupling -------------------------------------------------------------------

    def _held(self) -> tuple[bool, bool]:
        return bool(self.do_bits >> self.pins.reference_out & 1), bool(self.do_bits >> self.pins.free_out & 1)

    def _update_force(self) -> None:
        from fakes.world import BEND_STIFFNESS_N_PER_MM, PINCH_FORCE_N

        ref, free = self._held()
        y, z = self.frame.yz(self.pose[:3])
        in_wheel = (ref or free) and -5.0 <= y <= 125.0
        f = PINCH_FORCE_N + BEND_STIFFNESS_N_PER_MM * abs(z) if in_wheel else 0.0
        if self.stuck_force is not None:
            self.force = self.stuck_force
            return
        noise = self.rng.normal(0.0, self.force_noise_n, 6) if self.force_noise_n > 0 else np.zeros(6)
        self.force = np.array([0.0, 0.0, f + self.extra_force, 0.0, 0.0, 0.0]) + noise

    def _track_pass(self) -> None:
        """Watch the TCP in the toolpath frame; a completed forward + return pass forms the strip."""
        ref, free = self._held()
        y, z = self.frame.yz(self.pose[:3])
        if not (ref and free):
            self._pass_state, self._pass = "idle", []
            return
        if self._pass_state == "idle":
            if abs(y) < 0.5:
                self._pass = [(y, z)]
            elif self._pass and y > 0.5:
                self._pass_state = "forward"
        if self._pass_state == "forward":
            if y >= self._pass[-1][0]:
                self._pass.append((y, z))
            if y >= 119.5:
                self._pass_state = "back"
        elif self._pass_state == "back" and y <= 0.5:
            ys = np.array([p[0] for p in self._pass])
            zs = np.array([p[1] for p in self._pass])
            grid = np.linspace(0.0, 120.0, 20)
            z_path = np.interp(grid, ys, zs)
            z_path[0] = 0.0
            self._pass_state, self._pass = "idle", [(y, z)]
            self.cycles_formed += 1
            self._plant_q.put(("form", {"z": z_path.tolist()}))

    def _gripper_changed(self) -> None:
        ref, free = self._held()
        self._plant_q.put(("hold", {"reference": ref, "free": free}))

    def _plant_worker(self) -> None:
        """One ordered queue to the world: a release after a return pass reaches it after the `form`."""
        while not self.stop.is_set():
            try:
                action, args = self._plant_q.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                if self.plant is not None:
                    if action == "form":
                        self.plant.form(args["z"])
                    else:
                        self.plant.hold(args["reference"], args["free"])
            except Exception as e:  # the world is a test fixture; never kill the controller for it
                log.error("plant %s failed: %s", action, e)
            if action == "hold" and not self.gripper_stuck:
                time.sleep(0.02)  # the gripper's jaws take a moment before its sensors switch
                with self.lock:
                    di = self.di_bits
                    for out_pin, in_pin in ((self.pins.reference_out, self.pins.reference_in),
                                            (self.pins.free_out, self.pins.free_in)):
                        bit = 1 << in_pin
                        di = (di | bit) if self.do_bits >> out_pin & 1 else (di & ~bit)
                    self.di_bits = di

    # --- the text ports (fakes/ur_ports.py) ----------------------------------------------------

    def _script_client(self, sock: socket.socket, peer: Any) -> None:
        ur_ports.serve_script(self, sock, peer)

    def _dashboard_client(self, sock: socket.socket, peer: Any) -> None:
        ur_ports.serve_dashboard(self, sock, peer)

    def _control_client(self, sock: socket.socket, peer: Any) -> None:
        ur_ports.serve_control(self, sock, peer)

    def control(self, line: str) -> str:
        return ur_ports.control_reply(self, line)

    # --- faults ---------------------------------------------------------------------------

    def protective_stop(self) -> None:
        with self.lock:
            self.safety_mode = SAFETY_PROTECTIVE
            self.runtime_state = PAUSED
            self.halt()
            self.pstop_at = time.time()
        log.warning("protective stop")

    def emergency_stop(self) -> None:
        with self.lock:
            self.safety_mode = SAFETY_ROBOT_EMERGENCY
            self.runtime_state = STOPPED
            self.halt()

    def clear(self) -> None:
        with self.lock:
            self.safety_mode = SAFETY_NORMAL
            self.extra_force = 0.0
            if self.runtime_state == PAUSED:
                self.runtime_state = STOPPED  # as on the robot: a protective stop ends the program

    def drop(self) -> None:
        """Close every client connection and refuse new ones until `restore`."""
        self.dropped = True
        for port in (RTDE_PORT, SCRIPT_PORT, DASHBOARD_PORT):
            s = self.listeners.pop(port, None)
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        for c in list(self.conns):
            c.close()

    def restore(self) -> None:
        self.dropped = False
        for port, handler in ((RTDE_PORT, self._rtde_client), (SCRIPT_PORT, self._script_client),
                              (DASHBOARD_PORT, self._dashboard_client)):
            if port not in self.listeners:
                self._listen(port, handler)






def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="fakes.ur_controller")
    p.add_argument("--host", required=True, help="loopback address to serve on, e.g. 127.0.0.7")
    p.add_argument("--control-port", type=int, default=CONTROL_PORT)
    p.add_argument("--bus", help="router endpoint: couple to the fake world (form, hold)")
    p.add_argument("--bus-config", metavar="FILE", help="the cell\'s bus config for this process")
    p.add_argument("--cell-id", default="cell1")
    p.add_argument("--frame", default="", help='toolpath frame as JSON {"origin_m": [...], "y_axis": [...], "z_axis": [...]}')
    p.add_argument("--pins", default="0,1,0,1", help="gripper pins: reference out, free out, reference in, free in")
    p.add_argument("--max-speed", type=float, default=1.0, help="TCP speed bound (m/s)")
    p.add_argument("--version", default=".".join(map(str, VERSION)), help="PolyScope version to report, e.g. 5.4.0.0")
    p.add_argument("--start-offset", default=json.dumps(START_OFFSET_M),
                   help="JSON [dx, dy, dz] (m): where the TCP starts, from the toolpath frame's origin")
    p.add_argument("--local-control", action="store_true", help="start in local control (remote control off)")
    a = p.parse_args(argv)
    from cellrt.bus.session import Bus, BusConfig, terminate_on_signals
    from cellrt.log import setup_logging

    setup_logging()
    fr = json.loads(a.frame) if a.frame else {}
    frame = Frame(**{k: np.asarray(fr[k], dtype=float) for k in ("origin_m", "y_axis", "z_axis") if k in fr})
    pins = Pins(*[int(x) for x in a.pins.split(",")])
    with terminate_on_signals() as stop, contextlib.ExitStack() as stack:
        plant = None
        if a.bus or a.bus_config:
            bus = stack.enter_context(Bus(BusConfig.given(a.bus, a.bus_config), a.cell_id, "ur-controller"))
            from fakes.world import ArmCoupling

            plant = ArmCoupling(bus, "ur-controller")
        v = [int(x) for x in (a.version.split(".") + ["0"] * 4)[:4]]
        dx, dy, dz = (float(x) for x in json.loads(a.start_offset))
        ctl = Controller(a.host, frame, pins, plant, a.control_port, a.max_speed, (v[0], v[1], v[2], v[3]), (dx, dy, dz))
        ctl.remote_control = not a.local_control
        serve_until(stop, ctl, a.host)
    return 0


if __name__ == "__main__":
    logging.captureWarnings(True)
    sys.exit(main())
