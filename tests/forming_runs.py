"""A forming job's decisions run on the surrogate plant in one process, for tests of the controller."""

from __future__ import annotations

import numpy as np

from cellrt.twin import chebyshev


def toolpath(*c: float) -> np.ndarray:
    """Chebyshev coefficients with T1.. as given and T0 so that the path starts at z = 0 (h2)."""
    u = np.array([0.0, *c])
    u[0] = -float(chebyshev.start_row()[1:] @ u[1:])
    return u


def formed_history(ctl, plant, cycles: int):
    """Run a FormingController on a surrogate plant for `cycles` cycles, as the runtime does (plan,
    run, measure, update), and return what a resumed job reads from its log: (measured shapes
    0..cycles, toolpaths with None for cycle 0, B after each cycle's update where there was one)."""
    ctl.observe(plant.deflection_mm())
    measured, toolpaths, b_after = [ctl.x.copy()], [None], {}
    for _ in range(cycles):
        move = ctl.plan_next()
        ctl.begin_cycle()
        plant.run_cycle(move.toolpath_mm)
        ctl.observe(plant.deflection_mm())
        if ctl.update().updated:
            b_after[ctl.cycle] = ctl.twin.B.copy()
        measured.append(np.asarray(ctl.x).copy())
        toolpaths.append(move.toolpath_mm.copy())
    return measured, toolpaths, b_after
