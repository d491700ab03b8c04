"""Bus round trip between two processes through the router: p50/p99 for 100 B and 20 kB payloads.

Raw payloads (no message encoding), ping-pong: the echo process republishes
what it hears. The figure is what one command/reply costs the runtime on this
machine's loopback, before any JSON.
"""

from __future__ import annotations

import sys
import threading
import time

from cellrt.benchmarks import procs
from cellrt.bus import Bus, BusConfig

CELL = "bench"


def _echo(ep: str) -> None:
    from cellrt.bus import terminate_on_signals

    with terminate_on_signals() as stop, Bus(BusConfig.client(ep), CELL, "echo") as bus:
        pong = bus.session.declare_publisher(f"cell/{CELL}/echo/pong")
        bus.session.declare_subscriber(f"cell/{CELL}/echo/ping", lambda s: pong.put(s.payload))
        bus.declare_alive()
        print("ready", flush=True)
        stop.wait()
        pong.undeclare()


def _rtt(bus: Bus, size: int, n: int) -> list[float]:
    got = threading.Event()
    bus.session.declare_subscriber(f"cell/{CELL}/echo/pong", lambda s: got.set())
    ping = bus.session.declare_publisher(f"cell/{CELL}/echo/ping")
    payload = b"x" * size
    for _ in range(50):  # warm the route
        got.clear()
        ping.put(payload)
        got.wait(2.0)
    out: list[float] = []
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter_ns()
        ping.put(payload)
        if not got.wait(2.0):
            raise RuntimeError("echo did not answer within 2 s")
        out.append((time.perf_counter_ns() - t0) / 1e3)
    ping.undeclare()
    return out


def run(report) -> dict[str, float]:
    with procs.router() as ep:
        echo = procs.spawn("-m", "cellrt.benchmarks.bus", "echo", ep)
        with procs.children(echo):
            if echo.stdout.readline().strip() != b"ready":
                raise RuntimeError("echo peer did not start")
            with Bus(BusConfig.client(ep), CELL, "pinger") as bus:
                report("bus: 100 B round trips")
                small = _rtt(bus, 100, 3000)
                report("bus: 20 kB round trips")
                large = _rtt(bus, 20_000, 1000)
        # Baseline in the same run: one hop, the pinger itself hosts the router.
        ep2 = procs.free_endpoint()
        with Bus(BusConfig.router(ep2), CELL, "pinger") as bus:
            echo = procs.spawn("-m", "cellrt.benchmarks.bus", "echo", ep2)
            with procs.children(echo):
                if echo.stdout.readline().strip() != b"ready":
                    raise RuntimeError("echo peer did not start")
                report("bus: 100 B round trips, direct link")
                direct = _rtt(bus, 100, 3000)
    return {
        "rtt_100B_direct_p50_us": procs.percentile(direct, 50),
        "rtt_100B_p50_us": procs.percentile(small, 50),
        "rtt_100B_p99_us": procs.percentile(small, 99),
        "rtt_20kB_p50_us": procs.percentile(large, 50),
        "rtt_20kB_p99_us": procs.percentile(large, 99),
    }


if __name__ == "__main__":
    if sys.argv[1] == "echo":
        _echo(sys.argv[2])
