"""Fake driver backends: the same contracts as the real devices, acting on the fake world's plant.

Each runs in its own driver process under drivers/node.py. They check what a
real device would refuse (an envelope, a force limit, occluded markers) so that
the runtime's error paths run in every dry run, not only on the cell.

Time: `speed` = 0 runs as fast as possible; `speed` = X makes a motion take its
nominal duration / X (1 = real time).
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from cellrt import contracts as c
from cellrt import geometry
from cellrt import messages as m
from cellrt.bus.session import Bus
from drivers.node import Action, ActionError, DriverNode, Refused
from drivers.safety import check_toolpath
from fakes.world import PlantLink

# Nominal durations on the cell (s); a fake motion takes these / speed.
HOME_S = 4.0
PASS_S = 12.0  # 120 mm at 10 mm/s
GRIP_S = 0.5
FRAME_PERIOD_S = 0.01  # a 100 Hz Vicon
HOME_POSE = [0.40, -0.20, 0.30, 0.0, 3.1416, 0.0]  # TCP in the robot base (m, rad)


def _sleep(node: DriverNode, seconds: float) -> None:
    """Wait as a motion would, ending early (and failing) if the node is told to stop."""
    if node.stop_requested.wait(seconds) if seconds > 0 else node.stop_requested.is_set():
        raise ActionError("stopped")


class FakeArm:
    """A UR arm that streams toolpaths forward and back; the forming happens in the world."""

    def __init__(self, node: DriverNode, bus: Bus, speed: float, z_limits_mm: tuple[float, float]) -> None:
        self.node, self.link, self.speed = node, PlantLink(bus, "arm"), speed
        self.z_limits_mm = z_limits_mm
        self.pose = list(HOME_POSE)
        self.force = [0.0] * 6
        self.mode = 7  # RUNNING
        self.safety = 1  # NORMAL
        self.moving = False
        self._pending: m.Toolpath | None = None
        self._lock = threading.Lock()

    def actions(self) -> dict[str, Action]:
        return {c.ARM_HOME: self.home, c.ARM_RUN_TOOLPATH: self.run_toolpath}

    def _duration(self, nominal_s: float) -> float:
        return nominal_s / self.speed if self.speed > 0 else 0.0

    def home(self, cmd: m.Command) -> dict[str, Any]:
        self.moving = True
        try:
            _sleep(self.node, self._duration(HOME_S))
            self.pose = list(HOME_POSE)
            self.force = [0.0] * 6
        finally:
            self.moving = False
        return {"pose": self.pose}

    def run_toolpath(self, cmd: m.Command) -> dict[str, Any]:
        tp = cmd.toolpath
        if tp is None:
            raise Refused("run_toolpath needs a toolpath")
        args: c.RunToolpathArgs = c.args_of(cmd)
        check_toolpath(tp, *self.z_limits_mm)  # defence in depth: the runtime checked it too
        direction = args.pass_
        limit = args.force_limit_n if args.force_limit_n is not None else 1e9
        z = np.asarray(tp.z_mm)
        y = np.asarray(tp.y_mm)
        order = range(len(z)) if direction == "forward" else range(len(z) - 1, -1, -1)
        step_s = self._duration(PASS_S) / len(z)
        peak = 0.0
        self.moving = True
        try:
            for i in order:
                f = 150.0 + 0.8 * abs(z[i])
                peak = max(peak, f)
                with self._lock:
                    self.pose = [HOME_POSE[0], HOME_POSE[1] + y[i] / 1000, HOME_POSE[2] + z[i] / 1000, *HOME_POSE[3:]]
                    self.force = [0.0, 0.0, f, 0.0, 0.0, 0.0]
                if f > limit:
                    raise ActionError(f"TCP force {f:.0f} N over the limit {limit:.0f} N at point {i}: arm stopped")
                _sleep(self.node, step_s)
            if direction == "return":
                # A cycle is the forward and the return pass; the strip is formed when both are done.
                res = self.link.call("form", toolpath=tp)
                peak = max(peak, float(res["max_force_n"]))
        except RuntimeError as e:
            raise ActionError(str(e)) from None
        finally:
            self.moving = False
            self.force = [0.0] * 6
        return {"points": len(z), "max_force_n": peak, "duration_s": step_s * len(z)}

    def stop(self) -> None:
        self.moving = False

    def state(self) -> m.RobotState:
        with self._lock:
            return m.RobotState(
                tcp_pose=list(self.pose),
                joints=[0.0, -1.57, 1.57, -1.57, -1.57, 0.0],
                tcp_force=list(self.force),
                robot_mode=self.mode,
                safety_mode=self.safety,
                program_running=self.moving,
            )

    def close(self) -> None:
        pass


class FakeVicon:
    """A Vicon that averages K frames of the world's markers into a snapshot."""

    def __init__(self, node: DriverNode, bus: Bus, speed: float, retries: int = 3) -> None:
        self.node, self.link, self.speed, self.retries = node, PlantLink(bus, "vicon"), speed, retries
        self.frame_number = 0
        self.last_frame: list[m.Marker] = []

    def actions(self) -> dict[str, Action]:
        return {c.VICON_CAPTURE: self.capture}

    def capture(self, cmd: m.Command) -> dict[str, Any]:
        k = c.args_of(cmd).frames
        needed = set(geometry.DEFAULT_LAYOUT.labels)
        tries = 0
        for tries in range(1, self.retries + 2):  # noqa: B007 - reported after the loop
            try:
                frames = self.link.call("frames", frames=k)["frames"]
            except RuntimeError as e:
                raise ActionError(str(e)) from None
            if self.speed > 0:
                _sleep(self.node, k * FRAME_PERIOD_S / self.speed)
            self.frame_number += k
            mean, spread = geometry.average_markers(frames)
            missing = sorted(needed - set(mean))
            if not missing:
                break
        else:
            raise ActionError(f"markers occluded in all {self.retries + 1} tries: {', '.join(missing)}")
        markers = [m.Marker(label=k_, position_mm=[float(v) for v in p]) for k_, p in sorted(mean.items())]
        self.last_frame = markers
        try:
            deflection, _ = geometry.deflection_from_markers(mean)
        except Exception as e:
            raise ActionError(f"markers do not make a coupon frame: {e}") from None
        snap = m.Snapshot(
            deflection_mm=[float(v) for v in deflection],
            frames=k,
            spread_mm={k_: round(v, 4) for k_, v in spread.items()},
            markers=markers,
        )
        return {"snapshot": m.to_builtins(snap), "attempts": tries}

    def stop(self) -> None:
        pass

    def state(self) -> m.MarkerFrame | None:
        if not self.last_frame:
            return None
        return m.MarkerFrame(frame_number=self.frame_number, markers=self.last_frame)

    def close(self) -> None:
        pass


class FakeGripper:
    """The compliant gripper: holds the strip at the reference end and the free end."""

    def __init__(self, node: DriverNode, bus: Bus, speed: float) -> None:
        self.node, self.link, self.speed = node, PlantLink(bus, "gripper"), speed
        self.reference_closed = False
        self.free_closed = False

    def actions(self) -> dict[str, Action]:
        return {c.GRIP: self.grip, c.RELEASE: self.release}

    def _set(self, cmd: m.Command, closed: bool) -> dict[str, Any]:
        end = c.args_of(cmd).end
        ref = closed if end in (c.END_REFERENCE, c.END_BOTH) else self.reference_closed
        free = closed if end in (c.END_FREE, c.END_BOTH) else self.free_closed
        _sleep(self.node, GRIP_S / self.speed if self.speed > 0 else 0.0)
        try:
            res = self.link.call("hold", reference=ref, free=free)
        except RuntimeError as e:
            raise ActionError(str(e)) from None
        self.reference_closed, self.free_closed = res["reference_closed"], res["free_closed"]
        return {"reference_closed": self.reference_closed, "free_closed": self.free_closed}

    def grip(self, cmd: m.Command) -> dict[str, Any]:
        return self._set(cmd, True)

    def release(self, cmd: m.Command) -> dict[str, Any]:
        return self._set(cmd, False)

    def stop(self) -> None:
        pass

    def state(self) -> m.GripperState:
        return m.GripperState(reference_closed=self.reference_closed, free_closed=self.free_closed)

    def close(self) -> None:
        pass
