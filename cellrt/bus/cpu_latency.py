"""A CPU wake-up latency request (Linux PM QoS), held while this process has the bus open.

Why: a bus round trip is a chain of thread wake-ups across processes (publisher,
router, subscriber and back). An idle CPU sleeps, and waking it costs its exit
latency; on a VM (haltpoll) or a PC with deep C-states that is tens of
microseconds per wake-up, several per round trip. Measured on a 2-core VM: a
100 B round trip through the router takes 320-410 us with the CPUs free to
sleep and 85-100 us with this request held (`cellrt bench --only bus` measures
both in one run). Real-time setups (cyclictest, robot controllers) make the
same request.

Writing a bound in microseconds to /dev/cpu_dma_latency keeps every CPU out of
idle states slower than that for as long as the file stays open; the kernel
honours the smallest request of all holders and drops ours when the process
exits, however it exits, so a crash never leaves the machine pinned. The price
is power: idle CPUs poll instead of sleeping while a cell process runs.

Opening the file needs root or a udev rule (docs/latency.md). Without it the bus
works, only slower; `held()` says which, and jobs record it in their metadata.
"""

from __future__ import annotations

import logging
import os
import struct
import threading

from cellrt.errors import BadInput

log = logging.getLogger("cellrt.bus.cpu_latency")

DEVICE = "/dev/cpu_dma_latency"
ENV = "CELLRT_CPU_WAKE_LATENCY_US"
DEFAULT_US = 0  # no idle state slower than "poll": the cell's processes are few and short-lived

_lock = threading.Lock()
_fd: int | None = None
_held_us: int | None = None
_users = 0
_warned = False


def default_request() -> int | None:
    """The request a node makes unless its cell file says otherwise: $CELLRT_CPU_WAKE_LATENCY_US
    (microseconds, or `off`), else 0."""
    raw = os.environ.get(ENV, "").strip().lower()
    if not raw:
        return DEFAULT_US
    if raw in ("off", "none", "no"):
        return None
    if raw.isdigit() and int(raw) <= 10_000:
        return int(raw)
    raise BadInput(f"${ENV}", f"expected microseconds from 0 to 10000 or 'off', got {raw!r}")


def acquire(us: int | None) -> bool:
    """Add one user of the request (None: this user asks for nothing). True if a request is held."""
    global _fd, _held_us, _users, _warned
    if us is None:
        return held()
    with _lock:
        _users += 1
        if _fd is not None:
            if us < (_held_us or 0):  # a stricter user tightens the process's request
                os.write(_fd, struct.pack("i", us))
                _held_us = us
            return True
        try:
            fd = os.open(DEVICE, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as e:
            if not _warned:
                _warned = True
                log.info("no CPU wake-latency request (%s: %s): bus round trips may be slower", DEVICE, e.strerror)
            return False
        try:
            os.write(fd, struct.pack("i", us))
        except OSError as e:
            os.close(fd)
            log.info("the kernel refused a CPU wake-latency request of %d us: %s", us, e.strerror)
            return False
        _fd, _held_us = fd, us
        return True


def release(us: int | None) -> None:
    """Drop one user added by `acquire(us)`; the request ends with its last user."""
    global _fd, _held_us, _users
    if us is None:
        return
    with _lock:
        _users = max(0, _users - 1)
        if _users == 0 and _fd is not None:
            fd, _fd, _held_us = _fd, None, None
            os.close(fd)


def held() -> int | None:
    """The request this process holds (us), or None."""
    with _lock:
        return _held_us if _fd is not None else None
