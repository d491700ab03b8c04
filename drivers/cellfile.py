"""The cell file (plans/cell.toml) -> typed config; every error names the file, the key and what was expected.

The cell file says where the devices are and how the cell is built: the UR's
address, its home pose, the frame that maps a toolpath (y, z in mm at the
wheel) to TCP poses, the arm's own limits, which UR digital IO pins drive and
sense the gripper, and the Vicon's address, subject and snapshot rules.
A job plan says what to make; the cell file says with what.

The toolpath frame: a toolpath point (y, z) in mm is the TCP pose
    position = origin_m + (y / 1000) * y_axis + (z / 1000) * z_axis,  rotation = tcp_rotvec
with y_axis and z_axis orthonormal unit vectors in the robot base (the wheel's
rolling direction and the strip's out-of-plane direction). The TCP keeps one
orientation during a pass: the strip moves in the y-z plane only (docs/method.md).
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

from cellrt.errors import BadInput

PosFloat = Annotated[float, Meta(gt=0)]
Vec3 = Annotated[list[float], Meta(min_length=3, max_length=3)]
Pose6 = Annotated[list[float], Meta(min_length=6, max_length=6)]
Pin = Annotated[int, Meta(ge=0, le=7)]  # the UR's standard digital IO: 8 outputs, 8 inputs
Host = Annotated[str, Meta(min_length=1, max_length=253, pattern=r"^[A-Za-z0-9_.:-]+$")]


class _S(Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class CellSection(_S, kw_only=True):
    id: Annotated[str, Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")] = "cell1"
    description: str = ""
    # The cell's bus config (JSON5: TLS, mTLS, access control; docs/security.md), relative to this
    # file; empty: the default one-host bus with credentials made at launch.
    bus_config: str = ""


class ToolpathFrame(_S, kw_only=True):
    origin_m: Vec3
    y_axis: Vec3 = msgspec.field(default_factory=lambda: [0.0, 1.0, 0.0])
    z_axis: Vec3 = msgspec.field(default_factory=lambda: [0.0, 0.0, 1.0])
    tcp_rotvec: Vec3 = msgspec.field(default_factory=lambda: [0.0, math.pi, 0.0])

    def pose(self, y_mm: float, z_mm: float) -> list[float]:
        """The TCP pose (m, rotation vector) of toolpath point (y, z) in mm."""
        p = np.asarray(self.origin_m) + y_mm / 1000.0 * np.asarray(self.y_axis) + z_mm / 1000.0 * np.asarray(self.z_axis)
        return [float(p[0]), float(p[1]), float(p[2]), *map(float, self.tcp_rotvec)]

    def yz(self, pose: list[float] | np.ndarray) -> tuple[float, float]:
        """Toolpath coordinates (y, z) in mm of a TCP pose (its position only)."""
        d = np.asarray(pose[:3], dtype=float) - np.asarray(self.origin_m)
        return float(d @ np.asarray(self.y_axis)) * 1000.0, float(d @ np.asarray(self.z_axis)) * 1000.0


class ArmSection(_S, kw_only=True):
    host: Host
    frequency_hz: Annotated[float, Meta(ge=10, le=500)] = 500.0
    # ur_rtde has no timeout of its own on its constructors and most calls (docs/libraries.md): these are ours.
    connect_timeout_s: PosFloat = 10.0
    call_timeout_s: PosFloat = 2.0
    # No fresh robot state for this long means a frozen stream or a dead controller: a fault.
    stale_state_s: PosFloat = 0.25
    # While streaming, servoL is sent only on fresh state: a state older than this (1.5 periods at
    # 500 Hz) stops the stream at that cycle, before the next servoL goes out on blind data.
    servo_stale_s: Annotated[float, Meta(gt=0, le=1.0)] = 0.003
    # A force or pose reading identical for this long while the TCP is commanded to move is a stuck
    # sensor or a stuck state: a real UR's estimated TCP force never repeats that long.
    stuck_sensor_s: Annotated[float, Meta(ge=0.01, le=2.0)] = 0.1
    # ur_rtde's RTDE watchdog: the controller stops the program when the driver's heartbeat (every
    # command, or kickWatchdog) is slower than this, so a dead or hung driver cannot leave it moving.
    watchdog_hz: Annotated[float, Meta(ge=2, le=250)] = 10.0
    # A stop (servoStop/stopL) that ur_rtde has not confirmed within this is sent again through the
    # dashboard (its own connection), before anything is killed.
    stop_deadline_s: Annotated[float, Meta(ge=0.01, le=1.0)] = 0.2
    home_pose: Pose6
    home_speed_m_s: Annotated[float, Meta(gt=0, le=0.5)] = 0.05
    home_acceleration_m_s2: Annotated[float, Meta(gt=0, le=2.0)] = 0.3
    home_timeout_s: PosFloat = 60.0
    stream_speed_mm_s: Annotated[float, Meta(gt=0, le=500)] = 10.0
    servo_lookahead_s: Annotated[float, Meta(ge=0.03, le=0.2)] = 0.1
    servo_gain: Annotated[float, Meta(ge=100, le=2000)] = 300.0
    # "absolute": sleep to t0 + i/f (no drift, no busy spin); "ur_rtde": initPeriod/waitPeriod.
    servo_timing: Literal["absolute", "ur_rtde"] = "absolute"
    # SCHED_FIFO priority of the streaming loop (0 = normal); used only where the OS permits it.
    rt_priority: Annotated[int, Meta(ge=0, le=99)] = 80
    settle_tolerance_mm: PosFloat = 0.2
    start_tolerance_mm: PosFloat = 0.5
    stop_deceleration_m_s2: Annotated[float, Meta(gt=0, le=10)] = 2.0
    force_limit_n: PosFloat = 600.0
    z_min_mm: float = -60.0
    z_max_mm: float = 20.0
    toolpath_frame: ToolpathFrame


class GripperSection(_S, kw_only=True):
    host: str = ""  # default: the arm's controller (the gripper is wired to its IO)
    reference_output: Pin = 0
    free_output: Pin = 1
    reference_input: Pin = 0
    free_input: Pin = 1
    # The gripper's closed sensors read high when closed; set false for normally-closed sensors.
    input_high_when_closed: bool = True
    confirm_timeout_s: PosFloat = 2.0
    connect_timeout_s: PosFloat = 10.0
    call_timeout_s: PosFloat = 2.0


class ViconSection(_S, kw_only=True):
    host: Host
    # How Tracker is set up to label the markers (docs/drivers.md):
    #   coupon:     the whole strip (T1L..T8R, G1..G3) as one subject, `subject`;
    #   pairs:      one small rigid subject per tracker pair (T1..T8) and one for the gripper markers;
    #   unlabelled: only the gripper is a subject; the strip's markers come unlabelled and are named
    #               by the geometry (nearest expected position: the previous capture, else the layout).
    mode: Literal["coupon", "pairs", "unlabelled"] = "coupon"
    subject: Annotated[str, Meta(min_length=1, max_length=64)] = "coupon"
    gripper_subject: Annotated[str, Meta(min_length=1, max_length=64)] = "gripper"
    connect_timeout_s: PosFloat = 5.0
    frame_timeout_s: PosFloat = 1.0
    # After a server restart the driver connects again, retrying with backoff for this long.
    reconnect_timeout_s: PosFloat = 5.0
    # The released strip springs back and rings: wait this long (in frames at the server's own rate).
    settle_s: Annotated[float, Meta(ge=0, le=10)] = 0.2
    occlusion_retries: Annotated[int, Meta(ge=0, le=20)] = 3
    outlier_mm: PosFloat = 1.5
    max_spread_mm: PosFloat = 1.0
    # More of the samples than this rejected as outliers means no average is trustworthy.
    max_rejected_fraction: Annotated[float, Meta(ge=0, le=0.5)] = 0.1
    # A strip moving faster than this (the mean marker velocity over the capture) is not a snapshot.
    max_speed_mm_s: PosFloat = 5.0
    # unlabelled: the farthest a marker may be from where it is expected and still get that label.
    assign_gate_mm: PosFloat = 15.0
    max_frames: Annotated[int, Meta(ge=1, le=1000)] = 1000


class CellFile(_S, kw_only=True):
    cell: CellSection = msgspec.field(default_factory=CellSection)
    arm: ArmSection
    gripper: GripperSection = msgspec.field(default_factory=GripperSection)
    vicon: ViconSection
    path: str = ""
    text: str = ""

    @property
    def gripper_host(self) -> str:
        return self.gripper.host or self.arm.host

    @property
    def bus_config(self) -> str | None:
        """The [cell] bus_config file, relative to the cell file; None when it names none."""
        if not self.cell.bus_config:
            return None
        p = Path(self.cell.bus_config)
        return str(p if p.is_absolute() or not self.path else Path(self.path).parent / p)


def loads(text: str, where: str = "cell file") -> CellFile:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BadInput(where, f"not valid TOML: {e}") from None
    for key in ("path", "text"):
        if key in raw:
            raise BadInput(f"{where}: {key}", "unknown key")
    from cellrt.plan import convert  # here, not at the top: a driver's start-up needs no plan module

    cell = convert(raw, CellFile, where)
    _check(cell, where)
    return cell


def load(path: str | Path) -> CellFile:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise BadInput(str(p), "cell file not found") from None
    except (IsADirectoryError, UnicodeDecodeError) as e:
        raise BadInput(str(p), f"cannot read the cell file: {e}") from None
    cell = loads(text, str(p))
    cell.path, cell.text = str(p), text
    return cell


def _check(cell: CellFile, where: str) -> None:
    """Cross-field rules msgspec cannot say."""
    for name, values in _finite_fields(cell):
        if not all(math.isfinite(v) for v in values):
            raise BadInput(f"{where}: {name}", "values must be finite numbers")
    a, f = cell.arm, cell.arm.toolpath_frame
    if not a.z_min_mm < a.z_max_mm:
        raise BadInput(f"{where}: arm.z_min_mm", f"must be below arm.z_max_mm ({a.z_max_mm})")
    if not a.z_min_mm <= 0.0 <= a.z_max_mm:
        raise BadInput(f"{where}: arm", "every toolpath starts at z = 0, so [z_min_mm, z_max_mm] must contain 0")
    y, z = np.asarray(f.y_axis), np.asarray(f.z_axis)
    for key, v in (("y_axis", y), ("z_axis", z)):
        if abs(np.linalg.norm(v) - 1.0) > 1e-3:
            raise BadInput(f"{where}: arm.toolpath_frame.{key}", f"must be a unit vector (its length is {np.linalg.norm(v):.4f})")
    if abs(float(y @ z)) > 1e-3:
        raise BadInput(f"{where}: arm.toolpath_frame", f"y_axis and z_axis must be orthogonal (dot product {float(y @ z):.4f})")
    if np.linalg.norm(np.asarray(a.home_pose[:3])) > 2.0:
        raise BadInput(f"{where}: arm.home_pose", "the position is more than 2 m from the robot base: give metres, not mm")
    if np.linalg.norm(np.asarray(f.origin_m)) > 2.0:
        raise BadInput(f"{where}: arm.toolpath_frame.origin_m", "more than 2 m from the robot base: give metres, not mm")
    g = cell.gripper
    if g.reference_output == g.free_output:
        raise BadInput(f"{where}: gripper.free_output", "the two ends need different digital outputs")
    if g.reference_input == g.free_input:
        raise BadInput(f"{where}: gripper.free_input", "the two ends need different digital inputs")


def _finite_fields(cell: CellFile) -> list[tuple[str, list[float]]]:
    a = cell.arm
    out: list[tuple[str, list[float]]] = [("arm.home_pose", a.home_pose)]
    for k in ("origin_m", "y_axis", "z_axis", "tcp_rotvec"):
        out.append((f"arm.toolpath_frame.{k}", getattr(a.toolpath_frame, k)))
    for k in ("z_min_mm", "z_max_mm", "force_limit_n", "stream_speed_mm_s"):
        out.append((f"arm.{k}", [getattr(a, k)]))
    return out
