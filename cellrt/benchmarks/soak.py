"""Soak: many jobs in one process tree, and many command round trips under CPU load.

- jobs: consecutive dry runs through `cellrt.dryrun.run_job` in this process
  (quiet; each starts and stops its own router, recorder and fake cell). After
  a warm-up job, the parent's open files, threads and RSS are taken, and again
  after the last job: a leak of sessions, files, threads or memory per job
  shows as growth. Figures: fd_growth, thread_growth, rss_growth_bytes.
- round trips: `Commander.send(ping)` to a fake driver process (through a
  router), one after another, while 2 busy-loop processes load both cores.
  A reply that does not come within its 2 s deadline is lost. Figures:
  round_trips_lost (of 1000), round_trip_p99_ms.
- temp_dirs_left: temporary directories the measured jobs left behind (0: each job cleans up).
"""

from __future__ import annotations

import contextlib
import gc
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import psutil

from cellrt.benchmarks import procs

ROOT = Path(__file__).resolve().parents[2]
PLAN = ROOT / "plans" / "large-deformation.toml"


@dataclass
class Usage:
    fds: int
    threads: int
    rss_bytes: int

    @classmethod
    def now(cls) -> Usage:
        gc.collect()
        p = psutil.Process()
        return cls(p.num_fds(), p.num_threads(), p.memory_info().rss)


@dataclass
class SoakResult:
    before: Usage
    after: Usage
    codes: list[int] = field(default_factory=list)
    walls_s: list[float] = field(default_factory=list)
    per_job: list[Usage] = field(default_factory=list)
    temp_left: list[str] = field(default_factory=list)  # what the measured jobs left in the temp dir

    @property
    def figures(self) -> dict[str, float]:
        return {
            "rss_growth_bytes": self.after.rss_bytes - self.before.rss_bytes,
            "fd_growth": self.after.fds - self.before.fds,
            "thread_growth": self.after.threads - self.before.threads,
            "temp_dirs_left": len(self.temp_left),
        }


def soak_jobs(n: int, log_dir: Path, warmup: int = 1, report: Callable[[str], None] = lambda s: None) -> SoakResult:
    """`warmup` + `n` dry runs in this process; usage after the warm-up and after the last.

    The jobs' temporary files go to a private temp dir (tempfile.tempdir, restored after), so what
    they leave behind is counted exactly, whatever else runs on the machine.
    """
    from cellrt.dryrun import DryRunOptions, run_job

    def one(i: int) -> tuple[int, float]:
        opts = DryRunOptions(plan=str(PLAN), log=str(log_dir / f"soak-{i:03d}.mcap"), seed=i, quiet=True)
        code, _result, _path, wall = run_job(opts)
        return code, wall

    temp = log_dir / "tmp"
    temp.mkdir(parents=True, exist_ok=True)
    saved = tempfile.tempdir
    tempfile.tempdir = str(temp)
    try:
        for i in range(warmup):
            one(1000 + i)
        warm_left = set(os.listdir(temp))
        res = SoakResult(Usage.now(), Usage.now())
        for i in range(n):
            code, wall = one(i)
            res.codes.append(code)
            res.walls_s.append(wall)
            res.per_job.append(Usage.now())
            u = res.per_job[-1]
            report(f"soak: job {i + 1}/{n}: exit {code}, {wall:.1f} s; fds {u.fds}, threads {u.threads}, "
                   f"rss {u.rss_bytes / 2**20:.1f} MiB")
    finally:
        tempfile.tempdir = saved
    res.after = res.per_job[-1] if res.per_job else res.before
    res.temp_left = sorted(set(os.listdir(temp)) - warm_left)
    return res


@contextlib.contextmanager
def busy_cores(n: int = 2) -> Iterator[list[subprocess.Popen]]:
    """n processes that spin a core each, always stopped."""
    ps = [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL,
                           start_new_session=True) for _ in range(n)]
    try:
        yield ps
    finally:
        for p in ps:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@dataclass
class RoundTrips:
    sent: int
    lost: int
    times_ms: list[float]
    errors: list[str]

    @property
    def p99_ms(self) -> float:
        return procs.percentile(self.times_ms, 99)


def round_trips(n: int = 1000, load: int = 2, node: str = "gripper", timeout_s: float = 2.0) -> RoundTrips:
    """n pings to a fake driver process over a router, with `load` busy cores."""
    from cellrt.bus.session import Bus, BusConfig
    from cellrt.clients import Commander, DeviceError

    with procs.router() as ep:
        drv = procs.spawn("-m", "fakes.run", node, "--bus", ep, "--cell-id", "soak")
        with procs.children(drv), Bus(BusConfig.client(ep), "soak", "runtime") as bus:
            if bus.wait_for({node}, 15.0):
                raise RuntimeError(f"the fake {node} did not come up")
            cmd = Commander(bus, "soak-round-trips")
            times, errors = [], []
            with busy_cores(load):
                time.sleep(0.5)  # let the load take the cores
                for _ in range(n):
                    t0 = time.perf_counter()
                    try:
                        cmd.send(node, "ping", timeout_s)
                    except DeviceError as e:
                        errors.append(str(e))
                        continue
                    times.append((time.perf_counter() - t0) * 1e3)
    return RoundTrips(n, len(errors), times, errors)


def run(report) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="cellrt-bench-soak-") as d:
        res = soak_jobs(20, Path(d), report=report)
    bad = [c for c in res.codes if c not in (0, 3)]  # each job runs to its end (met or not), none faults
    if bad:
        raise RuntimeError(f"soak: dry runs exited {bad}")
    figures: dict[str, float] = dict(res.figures)
    report(f"soak: before {res.before}, after {res.after}")
    rt = round_trips(1000)
    report(f"soak: {rt.sent} pings under 2-core load: {rt.lost} lost, p99 {rt.p99_ms:.2f} ms")
    figures["round_trips_lost"] = rt.lost
    figures["round_trip_p99_ms"] = rt.p99_ms
    return figures
