"""The surrogate plant: one forming cycle, one measurement, and the whole simulated DOE.

Figures: ``cycle_us`` (median of one `Plant.run_cycle` + `deflection_mm`),
``measure_us`` (median of one snapshot through markers (10 frames averaged) and
cellrt.geometry), ``doe_simulate_s`` (80 parts x 6 cycles, every snapshot
measured through markers and geometry, best of 3).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def _median_us(fn: Callable[[], object], n: int) -> float:
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        ts[i] = time.perf_counter() - t0
    return float(np.median(ts) * 1e6)


def run(report: Callable[[str], None]) -> dict[str, float]:
    from cellrt import doe
    from fakes.plant import Plant

    d = doe.design(0)
    plant = Plant(seed=0, coupon=0)
    z = d.toolpaths_mm[0, 0]

    def cycle() -> None:
        plant.run_cycle(z)
        plant.deflection_mm()

    cycle_us = _median_us(cycle, 2000)
    report(f"bench plant: cycle {cycle_us:.1f} us")
    rng = np.random.default_rng(0)
    measure_us = _median_us(lambda: doe.measure(plant, rng), 500)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        doe.simulate(d)
        best = min(best, time.perf_counter() - t0)
    report(f"bench plant: DOE 80 x 6 simulated in {best:.3f} s")
    return {"cycle_us": cycle_us, "measure_us": measure_us, "doe_simulate_s": best}
