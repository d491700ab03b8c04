"""The ur_rtde child process seen from the driver: start, call with deadlines, kill; the dashboard stop.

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
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
import weakref
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

import numpy as np

from cellrt.bus import lifeline
from drivers.rtde_child import DASHBOARD_PORT, S_LEN, S_SEQ, WorkerError, _Shared, _worker_main

log = logging.getLogger("cellrt.driver.ur")

# Orphaned, a driver's own shutdown may hang on its child (a close to a dying controller); the
# lifeline's backstop then kills every live child with the driver, so that nothing outlives the
# launcher. A weak set: a driver that reconnects drops its old workers, and they must not be kept.
_workers: weakref.WeakSet[RtdeWorker] = weakref.WeakSet()


def _kill_workers_now() -> None:
    for w in list(_workers):
        w._kill_now()


lifeline.at_backstop(_kill_workers_now)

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
        _workers.add(self)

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

    def _kill_now(self) -> None:
        proc = self._proc
        if proc is not None and proc.pid is not None:
            with contextlib.suppress(OSError):
                os.kill(proc.pid, signal.SIGKILL)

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


def start_worker(worker: RtdeWorker, connect_timeout_s: float) -> float:
    """Start `worker` within the cell's connect deadline and wait for its first robot state.

    Returns the connect time (s); WorkerError when the controller cannot be reached in time.
    """
    connect_s = worker.start(connect_timeout_s)
    # The first state arrives within a cycle or two; the monitor then watches it.
    deadline = time.monotonic() + min(1.0, connect_timeout_s)
    while worker.snapshot() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    return connect_s
