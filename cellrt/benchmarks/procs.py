"""Child processes for the benchmarks: a router, a recorder, and bus peers, always stopped."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
from collections.abc import Iterator

from cellrt import launch
from cellrt.launch import free_endpoint

__all__ = ["children", "free_endpoint", "percentile", "router", "spawn", "stop", "wait_listening"]


def spawn(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1", **(env or {})),
    )


def stop(p: subprocess.Popen, timeout: float = 10.0) -> None:
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    if p.stdout:
        p.stdout.close()


def wait_listening(ep: str, timeout: float = 10.0) -> None:
    if not launch.wait_listening(*launch.endpoint_address(ep), timeout, poll_s=0.05):
        raise RuntimeError(f"router did not come up on {ep}")


@contextlib.contextmanager
def router(env: dict[str, str] | None = None) -> Iterator[str]:
    ep = free_endpoint()
    p = spawn("-m", "cellrt.cli", "router", "--bus", ep, env=env)
    try:
        wait_listening(ep)
        yield ep
    finally:
        stop(p)


@contextlib.contextmanager
def children(*procs: subprocess.Popen) -> Iterator[tuple[subprocess.Popen, ...]]:
    try:
        yield procs
    finally:
        for p in procs:
            stop(p)


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    if not s:
        return float("nan")
    i = min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))
    return s[i]
