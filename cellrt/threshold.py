"""The forming threshold: a toolpath forms the strip only where it goes deeper than a threshold.

Under the wheel the strip yields only where the imposed bending exceeds its yield curvature, so a
toolpath shallower than a threshold depth T leaves no permanent shape, and a deeper one forms in
proportion to the excess. The twin is linear in its input, so when that input is the toolpath
itself it fits the DOE's chord slopes: a deep move after a shallow one forms more than predicted
(overshoot, which cannot be bent back) and a small correction falls inside the dead zone and forms
nothing (stagnation: the same error cycle after cycle while the planner keeps asking for it).

With `[mpc] threshold_mm` the twin's input is the *effective* toolpath, the applied one scaled by
its share beyond the threshold (a shape-preserving dead zone on the toolpath's depth D = max -z):

    u_eff = u (1 - T / D)   for D > T,   0 otherwise

and the planner's move is the effective one: the applied move is its dead-zone inverse
u = u_eff (D_eff + T) / D_eff, pulled back onto the plan's limits (box, envelope, change bound) if
that goes past them (then the prediction is of what the pulled-back move does). RLS learns B from
effective inputs, so it learns the gain beyond the threshold rather than a chord slope.

T starts at the plan's prior and is learned from what a move did: a move of depth D whose tracker
predicted to move most changed less than `threshold_formed_mm` formed nothing, so T >= D (plus that
tracker's scatter margin). Hardening only raises the threshold, so T never falls.

Everything is a function of the applied toolpaths and the measurements, so replay and resume
recompute the same T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellrt.twin import chebyshev


def depth_mm(coeffs_mm: np.ndarray) -> float:
    """How far below its start the toolpath goes (mm, >= 0)."""
    return max(0.0, -float(np.min(chebyshev.evaluate(np.asarray(coeffs_mm, dtype=float)))))


def effective(coeffs_mm: np.ndarray, threshold_mm: float) -> np.ndarray:
    """The part of a toolpath beyond the threshold, as the twin's input (zero inside the dead zone)."""
    u = np.asarray(coeffs_mm, dtype=float)
    d = depth_mm(u)
    if d <= threshold_mm:
        return np.zeros_like(u)
    return u * (1.0 - threshold_mm / d)


def inverse(effective_mm: np.ndarray, threshold_mm: float) -> np.ndarray:
    """The applied toolpath whose effective part is `effective_mm` (0 stays 0: no pass planned)."""
    u = np.asarray(effective_mm, dtype=float)
    d = depth_mm(u)
    if d <= 0.0:
        return u.copy()
    return u * (d + threshold_mm) / d


def max_scale(row_g: np.ndarray, lo: np.ndarray, hi: np.ndarray, coeffs_mm: np.ndarray) -> float:
    """The largest f >= 0 with lo <= row_g (f u) <= hi (rows: one move's constraint rows)."""
    a = row_g @ np.asarray(coeffs_mm, dtype=float)
    f = np.inf
    with np.errstate(divide="ignore", invalid="ignore"):
        pos, neg = a > 1e-12, a < -1e-12
        if pos.any():
            f = min(f, float(np.min(hi[pos] / a[pos])))
        if neg.any():
            f = min(f, float(np.min(lo[neg] / a[neg])))
    return max(f, 0.0)


# The deepening that leaves the shape's higher Chebyshev terms alone: z = -(1 + s) / 2 on s in [-1, 1],
# a ramp from 0 at the start to -1 mm at the end (T0 = T1 = -1/2; it starts at 0, h2).
RAMP = np.array([-0.5, -0.5, 0.0, 0.0, 0.0])


def deepen(planned_mm: np.ndarray, threshold_mm: float, row_g: np.ndarray, lo: np.ndarray,
           hi: np.ndarray) -> np.ndarray:
    """The toolpath to run for the planned effective move: of the inverse (the plan scaled to T
    deeper) and the plan plus T of the ramp (which keeps the box's tight T2..T4 where they are),
    the first if it stays inside the first move's rows (lo <= row_g u <= hi), else the deeper of
    the two pulled back onto them. A plan of no pass stays no pass."""
    planned = np.asarray(planned_mm, dtype=float)
    if depth_mm(planned) <= 0.0:
        return planned.copy()
    scaled = inverse(planned, threshold_mm)
    f = max_scale(row_g, lo, hi, scaled)
    if f >= 1.0:
        return scaled
    scaled = scaled * f
    step = threshold_mm * RAMP[: len(planned)]
    # The largest share s <= 1 of the ramp with lo <= row_g (planned + s step) <= hi (planned is inside).
    a, b = row_g @ planned, row_g @ step
    s = 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        up, down = b > 1e-12, b < -1e-12
        if up.any():
            s = min(s, float(np.min((hi[up] - a[up]) / b[up])))
        if down.any():
            s = min(s, float(np.min((lo[down] - a[down]) / b[down])))
    ramped = planned + max(s, 0.0) * step
    return ramped if depth_mm(ramped) > depth_mm(scaled) + 1e-9 else scaled


@dataclass
class Threshold:
    """The job's estimate of the forming threshold depth (mm)."""

    mm: float
    formed_mm: float | None = None  # a change below this where the most was predicted: nothing formed (None: no learning)
    raised: int = 0  # how many measured cycles raised it

    def learn(self, applied_mm: np.ndarray, x_prev_mm: np.ndarray, predicted_mm: np.ndarray,
              measured_mm: np.ndarray) -> bool:
        """A measured cycle: if the move formed nothing, the threshold is at least its depth.
        Returns whether the estimate rose."""
        dp = np.asarray(predicted_mm, dtype=float) - np.asarray(x_prev_mm, dtype=float)
        dm = np.asarray(measured_mm, dtype=float) - np.asarray(x_prev_mm, dtype=float)
        if self.formed_mm is None:
            return False
        i = int(np.argmax(np.abs(dp)))
        d = depth_mm(applied_mm)
        if abs(dp[i]) <= self.formed_mm or abs(dm[i]) >= self.formed_mm or d + self.formed_mm <= self.mm:
            return False
        self.mm = d + self.formed_mm
        self.raised += 1
        return True
