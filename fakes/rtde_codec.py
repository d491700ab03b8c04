"""The RTDE wire format as a UR controller speaks it, for the fake controller (fakes/ur_controller.py).

A message is uint16 size + uint8 command, big-endian payload: protocol version (V), controller
version (v), output and input recipe setup (O, I: generic, from the tables of variable types below),
start/pause (S, P) and data packages (U) both ways. `Conn` is one client connection with its
recipes; `answer` handles one client message; `pack` is one output data package of a recipe.
Nothing here knows the arm: the controller gives the values.
"""

from __future__ import annotations

import logging
import re
import socket
import struct
import threading
from collections.abc import Callable
from typing import Any

from fakes.wire import close_socket

log = logging.getLogger("cellrt.fake.ur")

PERIOD_S = 0.002  # 500 Hz, an e-Series controller: the output stream's base rate

# RTDE commands
VERSION_CMD, CONTROLLER_VERSION, OUTPUTS, INPUTS, START, PAUSE, DATA, MESSAGE = 86, 118, 79, 73, 83, 80, 85, 77

# runtime_state, robot_mode, safety_mode values and status bits (as the controller defines them)
STOPPED, PLAYING, PAUSED = 1, 2, 4
MODE_RUNNING = 7
SAFETY_NORMAL, SAFETY_PROTECTIVE, SAFETY_ROBOT_EMERGENCY = 1, 3, 7
BIT_NORMAL, BIT_PROTECTIVE, BIT_EMERGENCY = 0, 2, 7

_TYPES = {
    "BOOL": ">B", "UINT8": ">B", "UINT32": ">I", "UINT64": ">Q", "INT32": ">i", "DOUBLE": ">d",
    "VECTOR3D": ">3d", "VECTOR6D": ">6d", "VECTOR6INT32": ">6i", "VECTOR6UINT32": ">6I",
}
_OUTPUT_TYPES = {
    "timestamp": "DOUBLE", "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "safety_mode": "INT32",
    "joint_mode": "VECTOR6INT32", "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32", "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "actual_tool_accelerometer": "VECTOR3D", "payload_cog": "VECTOR3D", "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D", "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
    "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "payload": "DOUBLE", "tool_mode": "UINT32",
}
_VEC6 = ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q", "actual_qd",
         "actual_qdd", "actual_current", "actual_moment", "joint_control_output", "actual_TCP_pose",
         "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed", "joint_temperatures",
         "actual_joint_voltage", "ft_raw_wrench", "payload_inertia", "actual_current_as_torque")
_OUTPUT_TYPES.update({k: "VECTOR6D" for k in _VEC6})
_INPUT_TYPES = {
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D", "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
}


def _variable_type(name: str, table: dict[str, str], side: str) -> str:
    """A recipe variable's type: from the table, or a register (`<side>_int_register_<n>`, ...)."""
    if name in table:
        return table[name]
    if re.fullmatch(side + r"_int_register_([0-9]|[1-3][0-9]|4[0-7])", name):
        return "INT32"
    if re.fullmatch(side + r"_double_register_([0-9]|[1-3][0-9]|4[0-7])", name):
        return "DOUBLE"
    if re.fullmatch(side + r"_bit_register_\d+", name):
        return "BOOL"
    return "NOT_FOUND"


def output_type(name: str) -> str:
    return _variable_type(name, _OUTPUT_TYPES, "output")


def input_type(name: str) -> str:
    return _variable_type(name, _INPUT_TYPES, "input")


ZERO: dict[str, Any] = {"VECTOR3D": [0.0] * 3, "VECTOR6D": [0.0] * 6, "VECTOR6INT32": [0] * 6, "VECTOR6UINT32": [0] * 6,
                         "DOUBLE": 0.0}


def recipe_struct(types: list[str]) -> struct.Struct:
    return struct.Struct(">" + "".join(_TYPES[t][1:] for t in types))


def frame(cmd: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), cmd) + payload


def flatten(values: list[Any]) -> list[Any]:
    out: list[Any] = []
    for v in values:
        if isinstance(v, list | tuple):
            out.extend(v)
        else:
            out.append(v)
    return out


def unflatten(flat: tuple[Any, ...], types: list[str]) -> list[Any]:
    out, i = [], 0
    for t in types:
        n = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}.get(t, 1)
        out.append(list(flat[i:i + n]) if n > 1 else flat[i])
        i += n
    return out


class Conn:
    """One RTDE client connection: its recipes and whether it streams."""

    def __init__(self, sock: socket.socket, peer: Any) -> None:
        self.sock, self.peer = sock, peer
        self.outputs: list[tuple[int, list[str], struct.Struct, int]] = []  # id, names, struct, tick divisor
        self.inputs: dict[int, tuple[list[str], struct.Struct]] = {}
        self.started = False
        self.setups = 0  # recipe ids count every setup, found or not, as the controller's do
        self.setups_in = 0
        self.lock = threading.Lock()
        self.alive = True

    def send(self, data: bytes, block: bool = True) -> bool:
        try:
            with self.lock:
                if block:
                    self.sock.sendall(data)
                else:
                    # The tick thread never waits on a client: a client that cannot keep up is dropped.
                    n = self.sock.send(data, socket.MSG_DONTWAIT)
                    if n != len(data):
                        raise OSError("client too slow")
            return True
        except OSError:
            self.close()
            return False

    def close(self) -> None:
        self.alive = False
        close_socket(self.sock)


def answer(conn: Conn, cmd: int, body: bytes, version: tuple[int, int, int, int],
           on_inputs: Callable[[dict[str, Any]], None]) -> None:
    """One client message: version and recipe setup answered on `conn`, start/pause, and a data
    package's values handed to `on_inputs` (by variable name)."""
    if cmd == VERSION_CMD:
        conn.send(frame(VERSION_CMD, b"\x01"))
    elif cmd == CONTROLLER_VERSION:
        conn.send(frame(CONTROLLER_VERSION, struct.pack(">IIII", *version)))
    elif cmd == OUTPUTS:
        (freq,) = struct.unpack(">d", body[:8])
        names = [n for n in body[8:].decode().split(",") if n]
        types = [output_type(n) for n in names]
        conn.setups += 1
        rid = conn.setups
        if "NOT_FOUND" not in types:
            divisor = max(1, round((1.0 / PERIOD_S) / max(freq, 1.0)))
            conn.outputs.append((rid, names, recipe_struct(types), divisor))
        else:
            log.warning("output recipe asks for unknown variables: %s",
                        [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"])
        conn.send(frame(OUTPUTS, bytes([rid]) + ",".join(types).encode()))
    elif cmd == INPUTS:
        names = [n for n in body.decode().split(",") if n]
        types = [input_type(n) for n in names]
        conn.setups_in += 1
        rid = conn.setups_in
        if "NOT_FOUND" not in types:
            conn.inputs[rid] = (names, recipe_struct(types))
        else:
            log.warning("input recipe %d asks for unknown variables: %s", rid,
                        [n for n, t in zip(names, types, strict=True) if t == "NOT_FOUND"])
        conn.send(frame(INPUTS, bytes([rid]) + ",".join(types).encode()))
    elif cmd == START:
        conn.started = True
        conn.send(frame(START, b"\x01"))
    elif cmd == PAUSE:
        conn.started = False
        conn.send(frame(PAUSE, b"\x01"))
    elif cmd == DATA:
        rid = body[0]
        recipe = conn.inputs.get(rid)
        if recipe is None:
            return
        names, fmt = recipe
        values = unflatten(fmt.unpack(body[1:1 + fmt.size]), [input_type(n) for n in names])
        on_inputs(dict(zip(names, values, strict=True)))


def pack(rid: int, names: list[str], recipe: struct.Struct, values: dict[str, Any]) -> bytes:
    """One output data package: the recipe's variables from `values` (zero where there is none)."""
    flat = flatten([values.get(n, ZERO.get(output_type(n), 0)) for n in names])
    return frame(DATA, bytes([rid]) + recipe.pack(*flat))
