"""Thin proxies the runtime uses to talk to each driver over the bus.

Every command carries the job id, a sequence number that only grows, and a
deadline; a reply that is not `done` raises DeviceError with the device's reason.
The runtime never imports a backend: this is all it knows of the devices.
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import msgspec

from cellrt import contracts as c
from cellrt import messages as m
from cellrt import topics
from cellrt.bus.session import Bus
from cellrt.errors import BadInput, BusError, JobFault


class DeviceError(JobFault):
    """A device answered `refused` or `failed`, or did not answer in time."""

    def __init__(self, node: str, action: str, reason: str) -> None:
        self.node, self.action, self.reason = node, action, reason
        super().__init__(f"{node} {action}: {reason}")


class Commander:
    """Builds commands (job id, seq, deadline) and sends them; one per job."""

    def __init__(self, bus: Bus, job_id: str, cancel: threading.Event | None = None, seq_start: int = 1) -> None:
        self.bus = bus
        self.job_id = job_id
        self.cancel = cancel
        self._seq = itertools.count(seq_start)
        self._lock = threading.Lock()

    def without_cancel(self) -> Commander:
        """The same job and sequence, for the commands that must go out after a cancel (stop, disarm)."""
        other = Commander(self.bus, self.job_id)
        other._seq, other._lock = self._seq, self._lock
        return other

    def command(self, action: str, timeout_s: float, toolpath: m.Toolpath | None = None, **args: Any) -> m.Command:
        with self._lock:
            seq = next(self._seq)
        return m.Command(
            job_id=self.job_id,
            seq=seq,
            deadline_ns=time.time_ns() + int(timeout_s * 1e9),
            action=action,
            toolpath=toolpath,
            args=args,
        )

    def send(self, node: str, action: str, timeout_s: float, toolpath: m.Toolpath | None = None, **args: Any) -> m.Reply:
        cmd = self.command(action, timeout_s, toolpath, **args)
        self.bus.publish(topics.RUNTIME_COMMAND, cmd)
        try:
            # A stop is never cancelled: it is what a cancel is for.
            rep = self.bus.request(node, cmd, timeout_s=timeout_s, cancel=None if action == c.STOP else self.cancel)
        except BusError as e:
            raise DeviceError(node, action, str(e)) from None
        except BadInput as e:
            raise DeviceError(node, action, f"malformed reply: {e}") from None
        self.bus.publish(topics.RUNTIME_REPLY, rep)
        if not rep.ok:
            raise DeviceError(node, action, f"{rep.status}: {rep.reason}")
        return rep


class DeviceClient:
    node = ""

    def __init__(self, commander: Commander) -> None:
        self.cmd = commander

    def arm(self, timeout_s: float = 2.0) -> None:
        self.cmd.send(self.node, c.ARM_JOB, timeout_s)

    def disarm(self, timeout_s: float = 2.0) -> None:
        self.cmd.send(self.node, c.DISARM_JOB, timeout_s)

    def ping(self, timeout_s: float = 2.0) -> m.Reply:
        return self.cmd.send(self.node, c.PING, timeout_s)

    def stop(self, timeout_s: float = 1.0) -> None:
        self.cmd.send(self.node, c.STOP, timeout_s)


class ArmClient(DeviceClient):
    node = topics.ARM

    def home(self, timeout_s: float) -> dict[str, Any]:
        return self.cmd.send(self.node, c.ARM_HOME, timeout_s).result

    def run_toolpath(self, toolpath: m.Toolpath, timeout_s: float, force_limit_n: float, direction: str) -> dict[str, Any]:
        """One pass along the toolpath: `forward` (stream) or `return`."""
        args = c.RunToolpathArgs(pass_=direction, force_limit_n=force_limit_n)
        return self.cmd.send(self.node, c.ARM_RUN_TOOLPATH, timeout_s, toolpath=toolpath, **c.to_wire(args)).result


class ViconClient(DeviceClient):
    node = topics.VICON

    def capture(self, frames: int, timeout_s: float) -> m.Snapshot:
        rep = self.cmd.send(self.node, c.VICON_CAPTURE, timeout_s, **c.to_wire(c.CaptureArgs(frames=frames)))
        try:
            return msgspec.convert(rep.result.get("snapshot"), m.Snapshot)
        except msgspec.ValidationError as e:
            raise DeviceError(self.node, c.VICON_CAPTURE, f"malformed snapshot: {e}") from None


class GripperClient(DeviceClient):
    node = topics.GRIPPER

    def grip(self, end: str, timeout_s: float) -> dict[str, Any]:
        return self.cmd.send(self.node, c.GRIP, timeout_s, **c.to_wire(c.GripperArgs(end=end))).result

    def release(self, end: str, timeout_s: float) -> dict[str, Any]:
        return self.cmd.send(self.node, c.RELEASE, timeout_s, **c.to_wire(c.GripperArgs(end=end))).result
