"""Benchmark: the paper's whole DOE through the runtime on the fake cell, and a twin from its logs
(`cellrt bench --only campaign`).

Figures:
- doe_80x6_wall_s: `cellrt dry-run plans/doe.toml` at full speed (motions take no time), 80 parts x 6
  cycles, process start-up, the per-part logs and the manifest included (not the audit: `cellrt audit
  FOLDER` reads every log on its own)
  (target <= 300 s);
- per_cycle_overhead_ms: the median, over the parts, of each part's median time from one open-loop
  cycle's `plan` to the next: with motions that take no time this is all runtime, bus, driver and
  recorder overhead (fake world included);
- per_part_s: the mean wall time of a part (coupon swap, preflight, initial capture, 6 cycles);
- startup_and_close_s: what the campaign spends outside its parts (processes up and down, audit);
- load_from_logs_s: reading the 80 part logs into a training set (`cellrt.campaign.dataset(FOLDER)`);
- train_from_logs_s: `cellrt train FOLDER --out TWIN --config plans/twins/train.toml`, one replicate
  (loading included; torch's import included).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PLAN = "plans/doe.toml"
TRAIN_CONFIG = "plans/twins/train.toml"


def _cellrt(*args: str, timeout: float) -> tuple[float, subprocess.CompletedProcess]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", *args], capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"cellrt {args[0]} failed (exit {r.returncode}): {r.stderr.strip().splitlines()[-1:]}")
    return wall, r


def run(report) -> dict[str, float]:
    from cellrt import campaign

    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "doe"
        report("bench campaign: the DOE, 80 parts x 6 cycles, on the fake cell")
        wall, _ = _cellrt("dry-run", PLAN, "--out", str(folder), "--campaign-id", "bench", "--quiet", timeout=1200)
        man = json.loads((folder / "manifest.json").read_text())
        entries = man["entries"]
        done = [e for e in entries if e["outcome"] == "done"]
        if len(done) != man["parts"]:
            raise RuntimeError(f"only {len(done)} of {man['parts']} parts done")
        report(f"bench campaign: {wall:.1f} s")
        t0 = time.perf_counter()
        data = campaign.dataset(folder)
        load_s = time.perf_counter() - t0
        report(f"bench campaign: train from {data.n_parts} part logs")
        train_s, _ = _cellrt("train", str(folder), "--out", str(Path(d) / "bench.twin.npz"), "--config", TRAIN_CONFIG,
                             "--quiet", timeout=1200)
    parts_s = sum(e["wall_s"] for e in entries)
    return {
        "doe_80x6_wall_s": wall,
        "per_cycle_overhead_ms": statistics.median(e["cycle_ms_median"] for e in done),
        "per_part_s": parts_s / len(entries),
        "startup_and_close_s": wall - parts_s,
        "load_from_logs_s": load_s,
        "train_from_logs_s": train_s,
    }
