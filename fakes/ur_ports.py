"""The fake UR controller's text ports; each turns a line into calls on the Controller
(fakes/ur_controller.py).

- The script port 30003: a `def ...: ... end` upload starts "the program", i.e. the controller's
  emulation of ur_rtde's control script (in local control an upload is ignored, as on the robot);
  a bare `stopl` / `stopj` / `halt` line stops the arm.
- The dashboard on 29999 (a few text commands; ur_rtde 1.6.5 only asks it on PolyScope >= 10).
- A control port (default 30010) of ours, one text command per line, for fault injection and
  statistics: `pstop`, `estop`, `clear`, `drop`, `restore`, `freeze` / `unfreeze` (the whole controller
  hangs), `freeze_state` / `freeze_state off` (only the state stream stops; commands are still taken),
  `after_freeze` (JSON: ms from freeze_state to the last servoL and to the first stop command),
  `remote off` / `remote on` (remote control on the pendant), `stuck force` / `stuck pose` / `stuck off`
  (that reading stays as it is), `silent`, `force N`, `gripper_stuck`, `status` (one JSON line),
  `commands` (the command register's last values), `servo_periods` (JSON list of ms between servoL
  packages).
"""

from __future__ import annotations

import json
import logging
import re
import socket
import time
from typing import TYPE_CHECKING, Any

from fakes.rtde_codec import PLAYING, SAFETY_NORMAL, STOPPED
from fakes.wire import serve_control_lines

if TYPE_CHECKING:
    from fakes.ur_controller import Controller

log = logging.getLogger("cellrt.fake.ur")


def serve_script(ctl: Controller, sock: socket.socket, peer: Any) -> None:
    """The script port: a `def ...: ... end` upload starts the program; a bare stopl/stopj/halt stops the arm."""
    buf = ""
    with sock:
        sock.settimeout(0.5)
        while not ctl.stop.is_set() and not ctl.dropped:
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buf += data.decode(errors="replace")
            if buf.lstrip().startswith("def ") or buf.lstrip().startswith("sec "):
                if re.search(r"^end\s*$", buf, re.M):
                    if not ctl.remote_control:
                        # As on the robot: in local control, programs sent over the network are ignored.
                        log.warning("control script ignored: the controller is in local control")
                        buf = ""
                        continue
                    log.info("control script uploaded (%d bytes): program running", len(buf))
                    with ctl.lock:
                        ctl.watchdog_s = None
                        ctl.halt()
                        ctl.executing = ctl.pending_done = False
                        ctl.out_int[0] = 1
                        if ctl.safety_mode == SAFETY_NORMAL:
                            ctl.runtime_state = PLAYING
                    buf = ""
            else:
                lines, _, buf = buf.rpartition("\n")
                for line in lines.splitlines():
                    if re.match(r"\s*(stopl|stopj|halt)\b", line):
                        with ctl.lock:
                            ctl.count_stop("script")
                            ctl.halt()

def serve_dashboard(ctl: Controller, sock: socket.socket, peer: Any) -> None:
    with sock, sock.makefile("rwb", buffering=0) as f:
        f.write(b"Connected: Universal Robots Dashboard Server\n")
        for raw in f:
            line = raw.decode(errors="replace").strip()
            reply = dashboard_reply(ctl, line.lower())
            f.write((reply + "\n").encode())
            if line.lower() == "quit":
                return

def dashboard_reply(ctl: Controller, cmd: str) -> str:
    with ctl.lock:
        if cmd == "polyscopeversion":
            return "URSoftware {}.{}.{}.{} (Jun 02 2025)".format(*ctl.version)
        if cmd == "get serial number":
            return "20205500000"
        if cmd == "is in remote control":
            return "true" if ctl.remote_control else "false"
        if cmd == "robotmode":
            return "Robotmode: RUNNING"
        if cmd == "safetystatus" or cmd == "safetymode":
            return "Safetystatus: " + {1: "NORMAL", 3: "PROTECTIVE_STOP", 7: "ROBOT_EMERGENCY_STOP"}[ctl.safety_mode]
        if cmd == "running":
            return f"Program running: {'true' if ctl.runtime_state == PLAYING else 'false'}"
        if cmd == "programstate":
            return "PLAYING rtde_control" if ctl.runtime_state == PLAYING else "STOPPED <unnamed>"
        if cmd == "stop":
            ctl.count_stop("dashboard")
            ctl.halt()
            ctl.runtime_state = STOPPED
            return "Stopped"
        if cmd == "unlock protective stop":
            ctl.clear()
            return "Protective stop releasing"
        if cmd in ("close safety popup", "close popup"):
            return "closing safety popup"
        if cmd == "power on":
            return "Powering on"
        if cmd == "brake release":
            return "Brake releasing"
        if cmd == "quit":
            return "Disconnected"
    return f"could not understand: '{cmd}'"

def serve_control(ctl: Controller, sock: socket.socket, peer: Any) -> None:
    serve_control_lines(sock, lambda line: control_reply(ctl, line))

def control_reply(ctl: Controller, line: str) -> str:
    """One line of the control port (the commands: the module doc)."""
    word, _, arg = line.partition(" ")
    if word == "pstop":
        ctl.protective_stop()
    elif word == "estop":
        ctl.emergency_stop()
    elif word == "clear":
        ctl.clear()
    elif word == "drop":
        ctl.drop()
    elif word == "restore":
        ctl.restore()
    elif word == "freeze":
        ctl.frozen = True
    elif word == "unfreeze":
        ctl.frozen = False
    elif word == "freeze_state":  # the state stream stops; commands are still taken
        with ctl.lock:
            if arg == "off":
                ctl.state_frozen_at = None
            else:
                ctl.state_frozen_at, ctl.first_stop_after_freeze = time.time(), None
    elif word == "after_freeze":  # ms from freeze_state to the last servoL and to the first stop command
        with ctl.lock:
            t0 = ctl.state_frozen_at
            if t0 is None:
                return "error the state stream is not frozen"
            stop = ctl.first_stop_after_freeze
            return json.dumps({"last_servo_ms": (ctl.last_servo_at - t0) * 1e3,
                               "stop_ms": None if stop is None else (stop - t0) * 1e3})
    elif word == "remote":  # remote control on the teach pendant: `remote off` = local control
        ctl.remote_control = arg != "off"
    elif word == "stuck":  # `stuck force` / `stuck pose`: that reading stays as it is now; `stuck off`
        with ctl.lock:
            if arg == "force":
                ctl.stuck_force = ctl.force.copy()
            elif arg == "pose":
                ctl.stuck_pose = ctl.pose.copy()
            else:
                ctl.stuck_force = ctl.stuck_pose = None
    elif word == "silent":
        ctl.silent = arg != "off"
    elif word == "gripper_stuck":
        ctl.gripper_stuck = arg != "off"
    elif word == "force":
        with ctl.lock:
            ctl.extra_force = float(arg)
    elif word == "status":
        with ctl.lock:
            y, z = ctl.frame.yz(ctl.pose[:3])
            return json.dumps({
                "pose": ctl.pose.tolist(), "y_mm": y, "z_mm": z, "mode": ctl.mode,
                "runtime_state": ctl.runtime_state, "safety_mode": ctl.safety_mode, "do": ctl.do_bits,
                "di": ctl.di_bits, "connections": len(ctl.conns), "ticks": ctl.ticks,
                "overruns": ctl.overruns, "cycles_formed": ctl.cycles_formed, "pstop_at": ctl.pstop_at, "stops": ctl.stops,
                "watchdog_s": ctl.watchdog_s, "watchdog_trips": ctl.watchdog_trips,
                "remote_control": ctl.remote_control, "version": ".".join(map(str, ctl.version)),
                "stop_log": list(ctl.stop_log),
            })
    elif word == "commands":  # JSON list of the command register's last values (changes only)
        return json.dumps(list(ctl.commands))
    elif word == "servo_periods":
        t = list(ctl.servo_arrivals)
        ctl.servo_arrivals.clear()
        return json.dumps([round((b - a) * 1e3, 4) for a, b in zip(t, t[1:], strict=False)])
    else:
        return f"error unknown command {word!r}"
    return "ok"
