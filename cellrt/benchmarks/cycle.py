"""Computation per cycle, and a whole dry run.

cycle: snapshot in -> next toolpath out, on the runtime's own decision code: geometry (markers ->
    deflection), then the FormingController the runtime uses (lift, trigger check, RLS update of B,
    re-condense, MPC solve, the toolpath check), measured over many cycles of markers from the
    surrogate plant, on the default plan and twin; with the MPC solve alone on the real twin's QPs,
    and how many of them DAQP left to OSQP. Publishing the records is the bus benchmark's figure.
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
    from cellrt import geometry
    from cellrt import messages as m
    from cellrt import plan as planlib
    from cellrt.cycle.controller import FormingController
    from cellrt.twin import twinfile
    from fakes.plant import Plant

    plan = planlib.load(PLAN)
    twin = twinfile.load(plan.twin_path)
    rng = np.random.default_rng(0)
    ctl = FormingController(plan, twin, adapt=True)

    def measure(plant: Plant) -> np.ndarray:
        markers = [m.Marker(label=k, position_mm=list(map(float, p)), occluded=o) for k, p, o in plant.markers(rng)]
        return geometry.deflection_from_markers(markers)[0]

    times: list[float] = []
    plant = Plant(seed=0)
    # The first capture and plan (no update yet), as at the start of a job.
    ctl.observe(measure(plant))
    moves = [ctl.plan_next()]  # every MPC answer, to count those DAQP could not give (OSQP took over)
    for i in range(n):
        if i % 6 == 0:
            plant = Plant(seed=i)
        plant.run_cycle(ctl.toolpath_applied)
        t0 = time.perf_counter()
        ctl.observe(measure(plant))
        ctl.begin_cycle()
        ctl.update()
        moves.append(ctl.plan_next())
        times.append((time.perf_counter() - t0) * 1e3)
    report(f"cycle: {n} cycles computed")
    solves = [mv.result for mv in moves]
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
