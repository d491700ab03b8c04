"""Computation per cycle, and a whole dry run.

cycle: snapshot in -> next toolpath out, on the runtime's own code path:
    geometry (markers -> deflection) + lift + trigger check + RLS update of B +
    re-condense + MPC solve + publishing the records on a real bus (in-process router),
measured over many cycles of markers from the surrogate plant, on the default plan and twin;
    with the MPC solve alone on the real twin's QPs, and how many of them DAQP left to OSQP.
dry_run: wall time of `cellrt dry-run` (6 cycles), process start-up included.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cellrt.benchmarks import procs

PLAN = "plans/large-deformation.toml"


def _cycle(report, n: int = 120) -> dict[str, float]:
    from cellrt import messages as m
    from cellrt import plan as planlib
    from cellrt.bus import Bus, BusConfig
    from cellrt.runtime import Runtime
    from cellrt.twin import twinfile
    from fakes.plant import Plant

    plan = planlib.load(PLAN)
    twin = twinfile.load(plan.twin_path)
    ep = procs.free_endpoint()
    rng = np.random.default_rng(0)
    times: list[float] = []
    with Bus(BusConfig.router(ep), plan.job.cell_id, "runtime") as bus:
        rt = Runtime(plan, twin, bus, adapt=True)
        solves: list = []  # every MPC answer, to count those DAQP could not give (OSQP took over)
        solve = rt.mpc.solve

        def counted(*args, **kwargs):
            solves.append(solve(*args, **kwargs))
            return solves[-1]

        rt.mpc.solve = counted
        plant = Plant(seed=0)
        markers = [m.Marker(label=k, position_mm=list(map(float, p)), occluded=o) for k, p, o in plant.markers(rng)]
        rt._capture_snapshot = None
        # The first capture and plan (no update yet), as at the start of a job.
        rt._measured(m.Snapshot(deflection_mm=[0.0] * 8, markers=markers))
        rt._plan()
        for i in range(n):
            if i % 6 == 0:
                plant = Plant(seed=i)
            plant.run_cycle(rt.toolpath_applied)
            markers = [m.Marker(label=k, position_mm=list(map(float, p)), occluded=o) for k, p, o in plant.markers(rng)]
            snap = m.Snapshot(deflection_mm=[0.0] * 8, markers=markers)
            t0 = time.perf_counter()
            rt._measured(snap)
            rt.cycle += 1
            rt._update()
            rt._plan()
            times.append((time.perf_counter() - t0) * 1e3)
    report(f"cycle: {n} cycles computed")
    return {
        "compute_p50_ms": procs.percentile(times, 50),
        "compute_p99_ms": procs.percentile(times, 99),
        "solve_p50_ms": procs.percentile([r.solve_ms for r in solves], 50),
        "solve_max_ms": max(r.solve_ms for r in solves),
        "solver_fallbacks": sum(bool(r.fallback) for r in solves),
    }


def _dry_run(report) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        r = subprocess.run(
            [sys.executable, "-m", "cellrt.cli", "dry-run", PLAN, "--quiet", "--log", str(Path(d) / "bench.mcap")],
            capture_output=True, text=True, timeout=300,
        )
        wall = time.perf_counter() - t0
    if r.returncode not in (0, 1):
        raise RuntimeError(f"dry-run failed: {r.stderr.strip().splitlines()[-1:]}")
    report(f"dry_run: {wall:.1f} s")
    return {"wall_s": wall}


def run(report) -> dict[str, float]:
    return _cycle(report)


def run_dry_run(report) -> dict[str, float]:
    return _dry_run(report)
