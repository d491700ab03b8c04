"""Start the processes of a job (router, recorder, fake cell) and always stop them.

Children run in their own process groups so a Ctrl-C in the terminal reaches
the runtime first: it stops the arm and closes the log in order, then stops the
children. Stopping a child is ordered and polite first: its lifeline (stdin, a
pipe: cellrt/bus/lifeline.py) is closed, which ends its main loop as SIGTERM would
(a driver stops its device and disconnects, the recorder closes its log), and
only a child that has not ended within its deadline gets SIGTERM, then SIGKILL.
Signals go to the child process itself: what a child starts in a session of its
own (the UR driver's ur_rtde process) is left to that child to stop. Nothing is
left behind, also when the runtime itself fails: `ProcessGroup` is a context
manager and an atexit hook stops anything still running; when the launcher dies
(even SIGKILL) every lifeline ends and the children stop by themselves.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cellrt.bus import lifeline
from cellrt.errors import CellrtError

log = logging.getLogger("cellrt.launch")
_groups: list[ProcessGroup] = []


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port nobody uses now (for a router of our own)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """`tcp/127.0.0.1:7447` -> ("127.0.0.1", 7447)."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    return host, int(port)


def wait_listening(
    host: str, port: int, timeout_s: float, gone: Callable[[], bool] | None = None, poll_s: float = 0.02
) -> bool:
    """Poll until something accepts TCP connections on host:port: True. False when timeout_s has
    passed or `gone()` says the process that should listen has exited; the caller says which."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex((host, port)) == 0:
                return True
        if gone is not None and gone():
            return False
        time.sleep(poll_s)
    return False


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log_path: Path | None


class ProcessGroup:
    def __init__(self, log_dir: Path | None = None) -> None:
        self.children: list[Child] = []
        self.log_dir = log_dir
        _groups.append(self)

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None) -> Child:
        out: int | object = subprocess.DEVNULL
        log_path = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log_path = self.log_dir / f"{name}.log"
            out = open(log_path, "wb")  # noqa: SIM115 - handed to the child
        main = threading.current_thread() is threading.main_thread()
        proc = subprocess.Popen(
            [sys.executable, *args],
            stdin=subprocess.PIPE,  # the lifeline: lifeline.ask_to_stop writes STOP and closes it
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1", **lifeline.child_env(main), **(env or {})),
        )
        if log_path is not None:
            out.close()  # type: ignore[union-attr]
        child = Child(name, proc, log_path)
        self.children.append(child)
        return child

    def start_cellrt(self, name: str, *args: str) -> Child:
        return self.start(name, ["-m", "cellrt.cli", *args])

    def dead(self) -> list[Child]:
        return [c for c in self.children if c.proc.poll() is not None]

    def tail(self, child: Child, lines: int = 5) -> str:
        if child.log_path is None or not child.log_path.exists():
            return ""
        text = child.log_path.read_text(errors="replace").strip().splitlines()
        return " | ".join(text[-lines:])

    def stop(self, names: list[str] | None = None, grace_s: float = 5.0, term_s: float = 2.0) -> None:
        """Stop the chosen children (default all, newest first): close their lifelines and wait up to
        grace_s for them to end by themselves; only then SIGTERM what is left, and SIGKILL what has
        not ended term_s later."""
        targets = [c for c in reversed(self.children) if names is None or c.name in names]
        for c in targets:
            if c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.proc.pid, signal.SIGCONT)  # a stopped (hung) child cannot act on anything
            _hang_up(c.proc)
        left = _wait_all(targets, grace_s)
        for c in left:
            log.warning("%s did not stop in %.0f s: SIGTERM", c.name, grace_s)
            with contextlib.suppress(ProcessLookupError):
                os.kill(c.proc.pid, signal.SIGTERM)
        for c in _wait_all(left, term_s):
            log.warning("%s did not stop on SIGTERM: killing it", c.name)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(c.proc.pid, signal.SIGKILL)
            c.proc.wait()

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        if self in _groups:
            _groups.remove(self)


def _hang_up(proc: subprocess.Popen) -> None:
    lifeline.ask_to_stop(proc.stdin)


def _wait_all(children: list[Child], timeout_s: float) -> list[Child]:
    """Wait for all of them until one deadline; the ones still running."""
    deadline = time.monotonic() + timeout_s
    left = []
    for c in children:
        try:
            c.proc.wait(timeout=max(0.01, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            left.append(c)
    return left


@atexit.register
def _stop_all() -> None:
    for g in list(_groups):
        g.stop(grace_s=2.0)


def start_router(group: ProcessGroup, endpoint: str, timeout_s: float = 30.0, cell_bus: Any = None) -> None:
    """Start the cell's bus router (`cellrt router`) in `group` and wait until it listens; with a
    `cellrt.bus.cellbus.CellBus`, as its config says (credentials and rules, or the cell file)."""
    group.start_cellrt("router", "router", *(cell_bus.args("router") if cell_bus is not None else ["--bus", endpoint]))
    if wait_listening(*endpoint_address(endpoint), timeout_s, gone=lambda: bool(group.dead()), poll_s=0.05):
        return
    dead = group.dead()
    if dead:
        raise CellrtError(f"the bus router exited: {group.tail(dead[0])}")
    raise CellrtError(f"the bus router did not listen on {endpoint} within {timeout_s:.0f} s")
