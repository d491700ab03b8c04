"""Start and always stop the processes a test needs (router, recorder, peers)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

from cellrt import launch

ROOT = Path(__file__).resolve().parent.parent
_live: list[subprocess.Popen] = []


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def spawn(args: list[str], **kw) -> subprocess.Popen:
    """A child in its own process group, so stop() reaches whatever it started."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", **kw.pop("env", {}))
    p = subprocess.Popen(
        args,
        cwd=kw.pop("cwd", ROOT),
        env=env,
        stdout=kw.pop("stdout", subprocess.PIPE),
        stderr=kw.pop("stderr", subprocess.PIPE),
        start_new_session=True,
        **kw,
    )
    _live.append(p)
    return p


def cellrt(*args: str, **kw) -> subprocess.Popen:
    return spawn([sys.executable, "-m", "cellrt.cli", *args], **kw)


def stop(p: subprocess.Popen, timeout: float = 8.0) -> int:
    """SIGTERM, then SIGKILL of the whole group if it does not end in time."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            kill(p)
    for f in (p.stdout, p.stderr):
        if f:
            f.close()
    if p in _live:
        _live.remove(p)
    return p.returncode


def kill(p: subprocess.Popen, sig: int = signal.SIGKILL) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass
    if sig == signal.SIGKILL:
        p.wait(timeout=10)


def stop_all() -> None:
    for p in list(_live):
        if p.poll() is None and p.pid:
            try:
                os.killpg(p.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        stop(p, timeout=3.0)


def wait_port(ep: str, timeout: float = 10.0) -> None:
    if not launch.wait_listening(*launch.endpoint_address(ep), timeout, poll_s=0.05):
        raise TimeoutError(f"nothing listens on {ep}")


def start_router(ep: str) -> subprocess.Popen:
    p = cellrt("router", "--bus", ep)
    wait_port(ep)
    return p
