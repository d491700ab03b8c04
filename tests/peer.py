"""A bus peer for multi-process tests: `python tests/peer.py ROLE ENDPOINT [ARGS]`."""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from samples import all_samples  # noqa: E402

from cellrt import messages as m  # noqa: E402
from cellrt import topics  # noqa: E402
from cellrt.bus.session import Bus, BusConfig, terminate_on_signals  # noqa: E402

CELL = "cell1"


def serve(bus: Bus, stop) -> None:
    """Node 'arm': answers commands; 'sleep' takes args.s seconds; echoes heartbeats ping -> pong."""

    def handle(cmd: m.Command) -> m.Reply:
        if cmd.action == "sleep":
            time.sleep(float(cmd.args.get("s", 1.0)))
        if cmd.action == "refuse":
            return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="refused", reason="not armed")
        return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="done", result={"action": cmd.action})

    bus.serve("arm", handle)
    bus.subscribe(f"cell/{CELL}/test/ping", m.Heartbeat, lambda msg, key: bus.publish(f"cell/{CELL}/test/pong", msg))
    bus.declare_alive()
    print("ready", flush=True)
    while not stop.wait(0.1):
        pass


def publish(bus: Bus, stop, n: str = "100", rate: str = "0") -> None:
    """Publish n rounds of one sample of every type (rate: rounds/s, 0 = as fast as possible)."""
    samples = all_samples()
    keys = {name: f"cell/{CELL}/test/{name.lower()}" for name in samples}
    period = 1.0 / float(rate) if float(rate) > 0 else 0.0
    time.sleep(0.3)  # let the recorder's subscription reach us
    t0 = time.monotonic()
    for i in range(int(n)):
        for name, msg in samples.items():
            bus.publish(keys[name], msg)
        if period:
            time.sleep(max(0.0, t0 + (i + 1) * period - time.monotonic()))
        if stop.is_set():
            break
    print("published", flush=True)
    time.sleep(0.5)


def stream(bus: Bus, stop, rate: str = "500", seconds: str = "10") -> None:
    """Heartbeats with seq 0.. at `rate` Hz for `seconds` (the recorder's loss test)."""
    period = 1.0 / float(rate)
    n = int(float(rate) * float(seconds))
    key = topics.heartbeat_key(CELL, "streamer")
    time.sleep(0.3)
    t0 = time.monotonic()
    for i in range(n):
        bus.publish(key, m.Heartbeat(node="streamer", seq=i))
        time.sleep(max(0.0, t0 + (i + 1) * period - time.monotonic()))
        if stop.is_set():
            break
    print("streamed", n, flush=True)
    time.sleep(0.5)


ROLES = {"serve": serve, "publish": publish, "stream": stream}

if __name__ == "__main__":
    role, ep, *rest = sys.argv[1:]
    with terminate_on_signals() as stop, Bus(BusConfig.client(ep), CELL, "arm" if role == "serve" else role) as bus:
        ROLES[role](bus, stop, *rest)
