"""The one check every toolpath passes before it runs: in the runtime, in the audit, and again in the arm driver.

Defence in depth: the runtime validates each toolpath against the plan's envelope, and each arm
driver validates it again against its own limits before the arm moves (drivers/safety.py), so
neither a planner bug nor a forged command moves the arm outside its envelope. The check lives
here, in cellrt, so the runtime and the audit never import a driver.
"""

from __future__ import annotations

import math

import numpy as np

from cellrt import messages as m
from cellrt.twin.chebyshev import Y_LENGTH_MM, y_grid

START_TOLERANCE_MM = 1e-6
# The planner meets its limits to solver precision; a micrometre is far below what the arm resolves.
ENVELOPE_TOLERANCE_MM = 1e-3


def toolpath_problem(tp: m.Toolpath, z_min_mm: float, z_max_mm: float) -> str:
    """Why this toolpath must not run, or '' if it may."""
    z = np.asarray(tp.z_mm, dtype=float)
    y = np.asarray(tp.y_mm, dtype=float)
    if z.shape != (m.N_TOOLPATH,) or y.shape != (m.N_TOOLPATH,):
        return f"toolpath must have {m.N_TOOLPATH} points"
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(y))):
        return "toolpath has non-finite values"
    if np.any(np.diff(y) <= 0) or y[0] < -1e-9 or y[-1] > Y_LENGTH_MM + 1e-9:
        return f"toolpath y must rise from 0 to {Y_LENGTH_MM:g} mm"
    if not np.allclose(y, y_grid(), atol=1e-6):
        return "toolpath y is not the cell's 20-point grid"
    if abs(z[0]) > START_TOLERANCE_MM:
        return f"toolpath starts at z = {z[0]:.6f} mm, not at 0"
    lo, hi = float(z.min()), float(z.max())
    if lo < z_min_mm - ENVELOPE_TOLERANCE_MM or hi > z_max_mm + ENVELOPE_TOLERANCE_MM:
        i = int(np.argmin(z)) if lo < z_min_mm else int(np.argmax(z))
        return f"toolpath z[{i}] = {z[i]:.3f} mm leaves the envelope [{z_min_mm:g}, {z_max_mm:g}] mm"
    if math.isnan(lo):
        return "toolpath has NaN"
    return ""
