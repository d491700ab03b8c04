"""Bus round trip between two processes through the router: p50/p99 for 100 B and 20 kB payloads.

Raw payloads (no message encoding), ping-pong: the echo process republishes
what it hears. The figure is what one command/reply costs the runtime on this
machine's loopback, before any JSON.

The headline figures run on the default bus as a launcher makes it: per-node
user/password authentication and the access rules on the router (cellrt/bus/authority.py,
with two bench identities that may only ping and echo). Baselines in the same run: the
same 100 B round trip on a router without authentication or rules (what security
costs), with no CPU wake-latency request (cellrt/bus/cpu_latency.py: what the nodes hold by
default), one hop with no router between the two processes, and the floor: the same
round trip between three processes that use eclipse-zenoh alone (no cellrt code at all:
a plain router, a plain echo, a plain pinger), which is what the library costs on this
machine. `cellrt_overhead_x` is the headline over that floor.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from cellrt.benchmarks import procs
from cellrt.bus import authority, cpu_latency
from cellrt.bus.session import Bus, BusConfig

CELL = "bench"
NO_REQUEST = {cpu_latency.ENV: "off"}
# The bench's two identities: exactly what a ping and its echo need, nothing else.
ROLES = {
    "pinger": authority.Role(publish=("echo/ping",), token=False),
    "echo": authority.Role(publish=("echo/pong",)),
}


def _echo(ep: str, config: str = "") -> None:
    from cellrt.bus.session import terminate_on_signals

    cfg = BusConfig.from_file(config) if config else BusConfig.client(ep)
    with terminate_on_signals() as stop, Bus(cfg, CELL, "echo") as bus:
        pong = bus.session.declare_publisher(f"cell/{CELL}/echo/pong")
        bus.session.declare_subscriber(f"cell/{CELL}/echo/ping", lambda s: pong.put(s.payload))
        bus.declare_alive()
        print("ready", flush=True)
        stop.wait()
        pong.undeclare()


def _bare_config(ep: str, mode: str):
    """A zenoh config with nothing of cellrt in it: `mode` on `ep`, no scouting."""
    import json

    import zenoh

    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", json.dumps([ep]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


def _bare(role: str, ep: str) -> None:
    """The floor's router or echo: eclipse-zenoh only, stopped by SIGTERM (the session closes
    in `with`, since a process that exits with an open session hangs)."""
    import signal

    import zenoh

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(_bare_config(ep, "router" if role == "bare-router" else "client")) as s:
        if role == "bare-echo":
            pong = s.declare_publisher(f"cell/{CELL}/echo/pong")
            s.declare_subscriber(f"cell/{CELL}/echo/ping", lambda x: pong.put(x.payload))
        print("ready", flush=True)
        stop.wait()


def _bare_rtt(report, n: int) -> list[float]:
    import zenoh

    ep = procs.free_endpoint()
    router = procs.spawn("-m", "cellrt.benchmarks.bus", "bare-router", ep, env=NO_REQUEST)
    with procs.children(router):
        procs.wait_listening(ep)
        echo = procs.spawn("-m", "cellrt.benchmarks.bus", "bare-echo", ep, env=NO_REQUEST)
        with procs.children(echo):
            if echo.stdout.readline().strip() != b"ready":
                raise RuntimeError("bare echo did not start")
            report("bus: 100 B round trips, eclipse-zenoh alone (the floor)")
            with zenoh.open(_bare_config(ep, "client")) as s:
                return _ping_pong(s, 100, n)


def _ping_pong(session, size: int, n: int) -> list[float]:
    got = threading.Event()
    sub = session.declare_subscriber(f"cell/{CELL}/echo/pong", lambda s: got.set())
    ping = session.declare_publisher(f"cell/{CELL}/echo/ping")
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
    sub.undeclare()
    return out


@contextlib.contextmanager
def _secured_router(env: dict[str, str] | None) -> Iterator[tuple[str, authority.CellCredentials]]:
    ep = procs.free_endpoint()
    with authority.CellCredentials.create(CELL, ep, ROLES) as creds:
        p = procs.spawn("-m", "cellrt.cli", "router", "--bus-config", str(creds.router_config), env=env)
        try:
            procs.wait_listening(ep)
            yield ep, creds
        finally:
            procs.stop(p)


def _through_router(report, sizes: list[tuple[str, int, int]], env: dict[str, str] | None,
                    secured: bool = True) -> dict[str, list]:
    """Round trips pinger -> router -> echo -> router -> pinger, all three processes asking for
    the wake-latency request or (env=NO_REQUEST) none of them; on the default (authenticated,
    access-controlled) bus, or with `secured=False` on a router that admits anyone."""
    out: dict[str, list] = {}
    with contextlib.ExitStack() as stack:
        if secured:
            ep, creds = stack.enter_context(_secured_router(env))
            echo_args, cfg = [str(creds.config("echo"))], BusConfig.from_file(creds.config("pinger"))
        else:
            ep = stack.enter_context(procs.router(env))
            echo_args, cfg = [], BusConfig.client(ep)
        echo = procs.spawn("-m", "cellrt.benchmarks.bus", "echo", ep, *echo_args, env=env)
        with procs.children(echo):
            if echo.stdout.readline().strip() != b"ready":
                raise RuntimeError("echo peer did not start")
            if env:
                cfg.wake_latency_us = None
            with Bus(cfg, CELL, "pinger") as bus:
                for label, size, n in sizes:
                    report(f"bus: {label} round trips")
                    out[label] = _ping_pong(bus.session, size, n)
    return out


def idle_driver() -> str:
    """The kernel's CPU idle driver: what the wake-latency request can act on. `haltpoll` or
    `intel_idle` have states to keep the CPUs out of; `none` (a VM whose guest only halts)
    has nothing, so the request cannot shorten a wake-up there."""
    try:
        return Path("/sys/devices/system/cpu/cpuidle/current_driver").read_text().strip() or "none"
    except OSError:
        return "unknown"


def run(report) -> dict[str, float]:
    report(f"bus: CPU idle driver {idle_driver()}")
    # The baseline first, while no process of this run holds a request (the kernel honours the
    # strictest holder on the machine: another cell process running now would blur it).
    free = _through_router(report, [("100 B, no wake-latency request", 100, 3000)], NO_REQUEST)
    floor = _bare_rtt(report, 3000)
    held = _through_router(report, [("100 B", 100, 3000), ("20 kB", 20_000, 1000)], None)
    open_bus = _through_router(report, [("100 B, unauthenticated", 100, 3000)], None, secured=False)
    # One hop: the pinger itself hosts the router.
    ep2 = procs.free_endpoint()
    with Bus(BusConfig.router(ep2), CELL, "pinger") as bus:
        request = cpu_latency.held()
        echo = procs.spawn("-m", "cellrt.benchmarks.bus", "echo", ep2)
        with procs.children(echo):
            if echo.stdout.readline().strip() != b"ready":
                raise RuntimeError("echo peer did not start")
            report("bus: 100 B round trips, direct link")
            direct = _ping_pong(bus.session, 100, 3000)
    small, large = held["100 B"], held["20 kB"]
    base = free["100 B, no wake-latency request"]
    return {
        "rtt_100B_p50_us": procs.percentile(small, 50),
        "rtt_100B_p99_us": procs.percentile(small, 99),
        "rtt_20kB_p50_us": procs.percentile(large, 50),
        "rtt_20kB_p99_us": procs.percentile(large, 99),
        "rtt_100B_no_wake_request_p50_us": procs.percentile(base, 50),
        "rtt_100B_unauthenticated_p50_us": procs.percentile(open_bus["100 B, unauthenticated"], 50),
        "auth_overhead_us": procs.percentile(small, 50) - procs.percentile(open_bus["100 B, unauthenticated"], 50),
        "wake_request_speedup_x": procs.percentile(base, 50) / procs.percentile(small, 50),
        "wake_request_held": int(request is not None),
        "rtt_100B_direct_p50_us": procs.percentile(direct, 50),
        "rtt_100B_bare_zenoh_p50_us": procs.percentile(floor, 50),
        "cellrt_overhead_x": procs.percentile(small, 50) / procs.percentile(floor, 50),
    }


if __name__ == "__main__":
    if sys.argv[1] == "echo":
        _echo(sys.argv[2], sys.argv[3] if len(sys.argv) > 3 else "")
    elif sys.argv[1] in ("bare-router", "bare-echo"):
        _bare(sys.argv[1], sys.argv[2])
