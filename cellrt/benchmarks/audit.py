"""`cellrt audit`: the time to audit a 6-cycle log, and the memory to audit a ~1 GB one.

- six_cycle_s: `python -m cellrt.cli audit LOG --json` on the log of a real 6-cycle dry run,
  process start-up included (median of 3; target <= 2 s).
- peak_rss_1GB_bytes: the audit's peak RSS on a synthetic ~1 GB log (target < 300 MB, i.e. it
  streams): the dry run's messages plus a dense Vicon marker stream (MarkerFrames of 2000
  random markers, ~170 kB of JSON each, one zstd chunk each), written with the recorder's
  McapSink. The audit runs in a child of a small wrapper process, so RUSAGE_CHILDREN sees
  only the audit. `audit_1GB_s` is that audit's wall time, `log_bytes` the file's size.
  CELLRT_BENCH_AUDIT_MB sets the size (default 1024) where disk or time is short.
- crc_overhead_x: the audit of that big log with every CRC checked (chunks, attachments, the
  data section: what `cellrt audit` does) over the same audit with the checks off, in this
  process (median of 3 each, target <= 1.5).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PLAN = "plans/large-deformation.toml"
_WRAPPER = (
    "import resource, subprocess, sys, time\n"
    "t = time.perf_counter()\n"
    "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)\n"
    "wall = time.perf_counter() - t\n"
    "print(r.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024, wall)\n"
    "sys.stderr.write(r.stderr.decode()[-500:])\n"
)


def _dry_run(out: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", PLAN, "--quiet", "--log", str(out)],
                       capture_output=True, text=True, timeout=300)
    if r.returncode not in (0, 1) or not out.exists():
        raise RuntimeError(f"dry-run failed: {r.stderr.strip().splitlines()[-1:]}")


def _audit_s(log: Path) -> tuple[float, int]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "audit", str(log), "--json"],
                       capture_output=True, text=True, timeout=120)
    wall = time.perf_counter() - t0
    if r.returncode not in (0, 1):
        raise RuntimeError(f"audit failed: {r.stderr.strip()}")
    return wall, len(json.loads(r.stdout)["cycles"])


def _frames(n: int, markers: int, seed: int = 0) -> list[bytes]:
    """n distinct MarkerFrame payloads of `markers` random markers (JSON, as on the bus)."""
    import numpy as np

    from cellrt import messages as m

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pos = rng.normal(0.0, 300.0, (markers, 3))
        ms = [m.Marker(label=f"M{j}", position_mm=p.tolist()) for j, p in enumerate(pos)]
        out.append(m.encode(m.MarkerFrame(frame_number=i, subject="cloud", markers=ms)))
    return out


def make_big_log(job_log: Path, out: Path, target_bytes: int) -> int:
    """The job's messages with a dense Vicon stream in between, until the file is ~target_bytes."""
    from cellrt.logs.logread import iter_log
    from cellrt.logs.recorder import McapSink

    job = list(iter_log(job_log))
    pool = _frames(24, 2000)
    sink = McapSink(out, flush_period_s=3600.0)
    key = f"cell/{job[0].topic.split('/')[1]}/vicon/frame"
    t = job[0].log_time_ns
    written_frames = 0
    per_msg = 1
    for i, msg in enumerate(job):
        sink.write(msg.topic, msg.type_name, msg.data, msg.log_time_ns, msg.publish_time_ns)
        if i == 0:
            continue
        for _ in range(per_msg):
            t += 1000
            sink.write(key, "MarkerFrame", pool[written_frames % len(pool)], t)
            written_frames += 1
        if i == 1:  # scale the stream so that the file reaches the target
            size = max(sink.part.stat().st_size, 1)
            per_msg = max(1, int(target_bytes / size / len(job)))
    sink.close()
    return out.stat().st_size


def _peak_rss(log: Path) -> tuple[int, float]:
    r = subprocess.run([sys.executable, "-c", _WRAPPER, sys.executable, "-m", "cellrt.cli", "audit", str(log), "--json"],
                       capture_output=True, text=True, timeout=600)
    code, rss, wall = r.stdout.split()
    if int(code) not in (0, 1):
        raise RuntimeError(f"audit of the big log failed: {r.stderr.strip()}")
    return int(rss), float(wall)


def run(report) -> dict[str, float]:
    target_mb = float(os.environ.get("CELLRT_BENCH_AUDIT_MB", "1024"))
    with tempfile.TemporaryDirectory(prefix="cellrt-bench-audit-") as d:
        tmp = Path(d)
        job = tmp / "six.mcap"
        report("audit: a 6-cycle dry run")
        _dry_run(job)
        times, cycles = [], 0
        for _ in range(3):
            s, cycles = _audit_s(job)
            times.append(s)
        report(f"audit: {cycles}-cycle log audited in {statistics.median(times):.2f} s (median of 3)")
        big = tmp / "big.mcap"
        t0 = time.perf_counter()
        size = make_big_log(job, big, int(target_mb * 1024 * 1024))
        report(f"audit: synthetic log of {size / 2**20:.0f} MiB written in {time.perf_counter() - t0:.1f} s")
        rss, wall = _peak_rss(big)
        report(f"audit: big log audited in {wall:.1f} s, peak RSS {rss / 2**20:.0f} MiB")
        with_crc, without = _crc_times(big)
        report(f"audit: big log {with_crc:.1f} s with CRC checks, {without:.1f} s without")
    return {
        "six_cycle_s": statistics.median(times),
        "six_cycle_cycles": cycles,
        "peak_rss_1GB_bytes": rss,
        "audit_1GB_s": wall,
        "log_bytes": size,
        "audit_1GB_crc_s": with_crc,
        "audit_1GB_no_crc_s": without,
        "crc_overhead_x": with_crc / without,
    }


def _crc_times(log: Path) -> tuple[float, float]:
    from cellrt.logs import audit

    def timed(validate: bool) -> float:
        t0 = time.perf_counter()
        audit.audit(log, validate_crcs=validate)
        return time.perf_counter() - t0

    runs = {True: [], False: []}
    for _ in range(3):  # interleaved, so a change in the machine's load hits both alike
        for validate in (True, False):
            runs[validate].append(timed(validate))
    return statistics.median(runs[True]), statistics.median(runs[False])
