"""The driver node skeleton: one process per device = this front end + a backend.

The front end does what every device needs and no backend should get wrong
(the PyLabRobot split: the front end validates, the backend talks to the device;
a fake is just another backend):

- joins the bus and holds a liveliness token, so the runtime sees it vanish;
- answers commands (zenoh queries with deadlines) with `done`, `refused` or
  `failed` and a reason;
- refuses commands from a job that did not arm it, stale or duplicate sequence
  numbers, and commands whose deadline has already passed; once armed, it refuses
  to be armed by another job until the arming job disarms it or its runtime leaves
  the bus;
- runs one motion at a time; `stop` is never queued: it reaches the backend at
  once, even while a motion runs, and the running motion ends `failed: stopped`;
- publishes the backend's state at its rate;
- on SIGTERM (or when the bus goes away) stops the device and closes cleanly.

Commands every node understands: `arm` (args: none; binds the node to the
command's job id), `disarm`, `stop`, `ping`. Everything else is a backend action.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from cellrt import contracts as c
from cellrt import messages as m
from cellrt import topics
from cellrt.bus.session import Bus, terminate_on_signals

log = logging.getLogger("cellrt.driver")


class ActionError(Exception):
    """A backend could not do what was asked; the reply is `failed` with this reason."""


class Refused(Exception):
    """A backend will not do what was asked (bad arguments, unsafe); the reply is `refused`."""


Action = Callable[[m.Command], dict[str, Any]]


class Backend(Protocol):
    """What a device backend provides. All methods are called from the node's threads."""

    def actions(self) -> dict[str, Action]:
        """Long-running actions by name (home, run_toolpath, capture, grip, ...)."""
        ...

    def stop(self) -> None:
        """Stop the device now. Must be safe to call at any time, from any thread, repeatedly."""
        ...

    def state(self) -> m.Message | None:
        """The device's current state, published at `state_period_s`; None to publish nothing."""
        ...

    def close(self) -> None:
        """Release the device (after stop)."""
        ...


@dataclass
class NodeStats:
    done: int = 0
    refused: int = 0
    failed: int = 0
    last_refusal: str = ""
    history: list[tuple[str, int, str]] = field(default_factory=list)


class DriverNode:
    def __init__(
        self,
        bus: Bus,
        backend: Backend,
        state_topic: topics.Topic | None = None,
        state_period_s: float = 0.1,
    ) -> None:
        self.bus = bus
        self.backend = backend
        self.state_topic = state_topic
        self.state_period_s = state_period_s
        self.stats = NodeStats()
        self._armed_job: str | None = None
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()
        self._motion = threading.Lock()
        self._busy: str = ""
        self._stopped = threading.Event()  # set by `stop` to abort the running motion
        self._actions = backend.actions()

    # --- command handling --------------------------------------------------------

    def _reply(self, cmd: m.Command, status: str, reason: str = "", result: dict[str, Any] | None = None) -> m.Reply:
        if status == "done":
            self.stats.done += 1
        elif status == "refused":
            self.stats.refused += 1
            self.stats.last_refusal = reason
        else:
            self.stats.failed += 1
        self.stats.history.append((cmd.action, cmd.seq, status))
        if status != "done":
            log.warning("%s %s #%d: %s", status, cmd.action, cmd.seq, reason)
        return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status=status, reason=reason, result=result or {})

    def _admit(self, cmd: m.Command) -> str:
        """Why a command must be refused, or '' to accept it."""
        if cmd.deadline_ns <= time.time_ns():
            return "deadline already passed"
        with self._lock:
            last = self._last_seq.get(cmd.job_id, -1)
            if cmd.seq <= last:
                return f"stale or duplicate sequence number {cmd.seq} (last was {last})"
            if cmd.action not in ("arm", "ping", "stop") and self._armed_job != cmd.job_id:
                armed = self._armed_job or "no job"
                return f"job {cmd.job_id} did not arm this node (armed: {armed})"
            self._last_seq[cmd.job_id] = cmd.seq
        return ""

    def handle(self, cmd: m.Command) -> m.Reply:
        if cmd.action == "stop":
            # Never refused for staleness or arming: any doubt must be able to stop the device.
            self._stopped.set()
            try:
                self.backend.stop()
            except Exception as e:
                return self._reply(cmd, "failed", f"stop failed: {e}")
            with self._lock:
                self._last_seq[cmd.job_id] = max(cmd.seq, self._last_seq.get(cmd.job_id, -1))
            return self._reply(cmd, "done", result={"stopped": True})
        why = self._admit(cmd)
        if why:
            return self._reply(cmd, "refused", why)
        if cmd.action == "ping":
            return self._reply(cmd, "done", result={"armed": self._armed_job or ""})
        if cmd.action == "arm":
            with self._lock:
                # One job at a time: another job takes the node only after the job that armed it
                # disarms it, or after its runtime has vanished from the bus (`_on_alive`).
                if self._armed_job not in (None, cmd.job_id):
                    busy = f" (busy with {self._busy})" if self._busy else ""
                    return self._reply(cmd, "refused", f"armed by job {self._armed_job}{busy}: that job must "
                                       "disarm it first, or its runtime leave the bus")
                self._armed_job = cmd.job_id
            return self._reply(cmd, "done")
        if cmd.action == "disarm":
            with self._lock:
                self._armed_job = None
            return self._reply(cmd, "done")
        action = self._actions.get(cmd.action)
        if action is None:
            return self._reply(cmd, "refused", f"unknown action {cmd.action!r} (known: {', '.join(sorted(self._actions))})")
        if cmd.action in c.ARGS:  # a device action: the contract's check, the same for every backend behind it
            try:
                c.args_of(cmd)
            except c.BadArgs as e:
                return self._reply(cmd, "refused", str(e))
        if not self._motion.acquire(blocking=False):
            return self._reply(cmd, "refused", f"busy with {self._busy}")
        try:
            self._busy = cmd.action
            self._stopped.clear()
            result = action(cmd)
            if self._stopped.is_set():
                return self._reply(cmd, "failed", "stopped")
            return self._reply(cmd, "done", result=result)
        except (Refused, c.BadArgs) as e:
            return self._reply(cmd, "refused", str(e))
        except ActionError as e:
            return self._reply(cmd, "failed", str(e))
        finally:
            self._busy = ""
            self._motion.release()

    @property
    def armed_job(self) -> str:
        """The job this node is armed for ('' when none)."""
        return self._armed_job or ""

    @property
    def stop_requested(self) -> threading.Event:
        """Backends poll this inside long motions to end them early."""
        return self._stopped

    # --- running ---------------------------------------------------------------------

    def _publish_state(self) -> None:
        if self.state_topic is None:
            return
        try:
            st = self.backend.state()
            if st is not None:
                self.bus.publish(self.state_topic, st)
        except Exception as e:
            log.warning("state publish failed: %s", e)

    def _on_alive(self, node: str, alive: bool) -> None:
        # Watchdog: the runtime that commands this node vanished (crashed, hung past its lease, or
        # cut off by the network) while a motion runs. Nobody is left to stop it, so stop it here:
        # a runtime's death is a doubt like any other (tests/faults/test_fault_runtime.py kills one mid-pass).
        if node == topics.RUNTIME and not alive:
            with self._lock:
                released, self._armed_job = self._armed_job, None
            if released:
                log.warning("the runtime of job %s left the bus: disarmed", released)
        if node == topics.RUNTIME and not alive and self._busy:
            log.error("the runtime vanished from the bus during %s: stopping", self._busy)
            self._stopped.set()
            try:
                self.backend.stop()
            except Exception as e:
                log.error("stop after the runtime vanished failed: %s", e)

    def serve_forever(self, stop: threading.Event) -> None:
        self.bus.serve(self.bus.node, self.handle)
        self.bus.watch_alive(self._on_alive)
        self.bus.declare_alive()
        log.info("%s driver ready on cell %s", self.bus.node, self.bus.cell_id)
        try:
            while not stop.wait(self.state_period_s):
                self._publish_state()
        finally:
            try:
                self.backend.stop()
                self._publish_state()  # the log's last word on the device: stopped
            finally:
                self.backend.close()


def make_node(bus: Bus, make_backend: Callable[[DriverNode], Backend], **kw: Any) -> DriverNode:
    """A node with its backend; the backend is made after the node because it may need the node's stop event."""
    node = DriverNode(bus, _Deferred(), **kw)
    node.backend = make_backend(node)
    node._actions = node.backend.actions()
    return node


def run_node(bus: Bus, make_backend: Callable[[DriverNode], Backend], **kw: Any) -> int:
    """The main of a driver process: open the bus, serve until SIGTERM/SIGINT, always close."""
    with terminate_on_signals() as stop, bus:
        make_node(bus, make_backend, **kw).serve_forever(stop)
    return 0


class _Deferred:
    """Placeholder until the real backend exists (backends may need the node's stop event)."""

    def actions(self) -> dict[str, Action]:
        return {}

    def stop(self) -> None:
        pass

    def state(self) -> None:
        return None

    def close(self) -> None:
        pass
