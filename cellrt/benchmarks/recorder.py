"""Recorder throughput, loss at 500 Hz, and data lost when the recorder is SIGKILLed.

Every figure goes through the real path: a publisher process -> router -> the
`cellrt record` process -> an MCAP file, which is then read back.
- write_<size>_per_s: a publisher sends as fast as it can (the bus's BLOCK
  congestion control keeps nothing from being dropped on the way); throughput is
  messages in the file / time between the first and the last one's arrival.
  Publisher and recorder share the 2 cores, so this is a floor for the writer.
- lost_at_500Hz: 10 s of a 500 Hz stream; messages missing from the file.
- lost_on_kill_s: a 500 Hz stream, the recorder SIGKILLed after 3 s; seconds
  between the kill and the newest message readable in the `.part` file.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

from cellrt.benchmarks import procs
from cellrt.bus.session import Bus, BusConfig
from cellrt.logs.logread import LogState, iter_log

CELL = "bench"


def _publisher(ep: str, size: str, n: str, rate: str) -> None:
    from cellrt import messages as m
    from cellrt.bus.session import terminate_on_signals

    with terminate_on_signals() as stop, Bus(BusConfig.client(ep), CELL, "load") as bus:
        key = f"cell/{CELL}/load/heartbeat"
        pad = "x" * max(0, int(size) - 60)
        period = 1.0 / float(rate) if float(rate) > 0 else 0.0
        print("ready", flush=True)
        sys.stdin.readline()  # go
        t0 = time.monotonic()
        for i in range(int(n)):
            bus.publish(key, m.Heartbeat(node="load", seq=i, state=pad))
            if period:
                time.sleep(max(0.0, t0 + (i + 1) * period - time.monotonic()))
            if stop.is_set():
                break
        print("done", flush=True)
        stop.wait(2.0)


def _start_recorder(ep: str, out: Path):
    p = procs.spawn("-m", "cellrt.cli", "record", "--bus", ep, "--cell-id", CELL, "--out", str(out))
    with Bus(BusConfig.client(ep), CELL, "probe") as bus:
        if bus.wait_for({"recorder"}, 15.0):
            procs.stop(p)
            raise RuntimeError("recorder did not come up")
    return p


def _start_publisher(ep: str, size: int, n: int, rate: float):
    import subprocess

    p = subprocess.Popen(
        [sys.executable, "-m", "cellrt.benchmarks.recorder", "publish", ep, str(size), str(n), str(rate)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    if p.stdout.readline().strip() != b"ready":
        raise RuntimeError("publisher did not start")
    time.sleep(0.3)  # let the recorder's subscription reach it
    return p


def _heartbeats(path: Path) -> list[tuple[int, int]]:
    st = LogState(path=path)
    return [(json.loads(x.data)["seq"], x.log_time_ns) for x in iter_log(path, st) if x.type_name == "Heartbeat"]


def _throughput(ep: str, tmp: Path, size: int, n: int) -> float:
    out = tmp / f"tp{size}.mcap"
    rec = _start_recorder(ep, out)
    pub = _start_publisher(ep, size, n, 0)
    with procs.children(rec, pub):
        pub.stdin.write(b"go\n")
        pub.stdin.flush()
        pub.stdout.readline()
        time.sleep(1.0)
        procs.stop(rec, timeout=60)
    beats = _heartbeats(out)
    if len(beats) < 2:
        return 0.0
    span = (beats[-1][1] - beats[0][1]) / 1e9
    return len(beats) / span if span > 0 else 0.0


def _loss_at(ep: str, tmp: Path, rate: float, seconds: float) -> int:
    out = tmp / "stream.mcap"
    n = int(rate * seconds)
    rec = _start_recorder(ep, out)
    pub = _start_publisher(ep, 200, n, rate)
    with procs.children(rec, pub):
        pub.stdin.write(b"go\n")
        pub.stdin.flush()
        pub.stdout.readline()
        time.sleep(0.5)
        procs.stop(rec)
    seqs = {s for s, _ in _heartbeats(out)}
    return n - len(seqs & set(range(n)))


def _lost_on_kill(ep: str, tmp: Path) -> float:
    out = tmp / "kill.mcap"
    rec = _start_recorder(ep, out)
    pub = _start_publisher(ep, 200, 500 * 30, 500)
    with procs.children(rec, pub):
        pub.stdin.write(b"go\n")
        pub.stdin.flush()
        time.sleep(3.0)
        t_kill = time.time_ns()
        os.killpg(rec.pid, signal.SIGKILL)
        rec.wait()
    beats = _heartbeats(out.with_name(out.name + ".part"))
    return (t_kill - beats[-1][1]) / 1e9 if beats else float("inf")


def run(report) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d, procs.router() as ep:
        tmp = Path(d)
        report("recorder: 200 B throughput")
        small = _throughput(ep, tmp, 200, 100_000)
        report("recorder: 10 kB throughput")
        large = _throughput(ep, tmp, 10_000, 20_000)
        report("recorder: 10 s at 500 Hz")
        lost = _loss_at(ep, tmp, 500, 10)
        report("recorder: SIGKILL mid-stream")
        kill_s = _lost_on_kill(ep, tmp)
    return {
        "write_200B_per_s": small,
        "write_10kB_per_s": large,
        "lost_at_500Hz": lost,
        "lost_on_kill_s": kill_s,
    }


if __name__ == "__main__":
    if sys.argv[1] == "publish":
        _publisher(*sys.argv[2:6])
