"""Approaching the target from the safe side: a strip bent too far cannot be bent back.

The wheel only bends the strip one way (toolpaths go down, h2/g2 and the envelope), so an
overshoot is permanent while an undershoot costs one more cycle. The twin's prediction of what a
toolpath does is uncertain (a linear-in-u model of a process with a forming threshold and
hardening; on a coupon of another lot, off by tens of percent), so a plan that aims straight at the
target overshoots whenever the strip is softer than the twin thinks.

Method "safe" (`[mpc] method = "safe"`) plans toward an intermediate reference instead:

    r_k = x_k + f_k (r - x_k),      f_k = 1 / (1 + rho_k)

per tracker, from the measured shape x_k. rho_k is the relative uncertainty of the twin's predicted
change: the relative error of the last cycle's prediction, |dx_meas - dx_pred| / |dx_pred| at the
tracker that moved most (clipped to [rho_min, rho_max]), and `rho_prior` before the first measured
cycle. If the twin's predicted change is right to within rho, a move planned to cover f of the way
covers at most f (1 + rho) = 1 of it: the strip ends short of the target or on it, never past.
As the twin (with RLS) predicts better, rho falls and the approach speeds up. Method "paper" aims
at r itself (the paper's MPC).

With `[mpc] overshoot_margin_mm`, a planned move is checked against that bound before it runs: if
1 + rho times its predicted change would carry a tracker past the target by more than the margin
(the planned reference is per tracker, the twin's shape of a move is not), the move is planned
again with rho grown (x 1.5 + 0.25) up to `approach_max`.

Everything here is a function of the logged measurements and predictions, so `cellrt replay` and
`cellrt resume` recompute the same references.
"""

from __future__ import annotations

import numpy as np

METHODS = ("paper", "safe")


def relative_error(x_prev_mm: np.ndarray, predicted_mm: np.ndarray, measured_mm: np.ndarray,
                   floor_mm: float) -> float | None:
    """|dx_meas - dx_pred| / |dx_pred| at the tracker whose predicted change is largest; None when
    the twin predicted a change smaller than `floor_mm` (no information on its gain)."""
    dp = np.asarray(predicted_mm, dtype=float) - np.asarray(x_prev_mm, dtype=float)
    dm = np.asarray(measured_mm, dtype=float) - np.asarray(x_prev_mm, dtype=float)
    i = int(np.argmax(np.abs(dp)))
    if abs(dp[i]) < floor_mm:
        return None
    return float(abs(dm[i] - dp[i]) / abs(dp[i]))


def uncertainty(last: float | None, prior: float, lo: float, hi: float) -> float:
    """rho for the next move: the last cycle's relative error, clipped; the prior without one."""
    return float(np.clip(prior if last is None else last, lo, hi))


def pessimistic_pass_mm(measured_mm: np.ndarray, predicted_mm: np.ndarray, target_mm: np.ndarray,
                        rho: float, judged_mm: float) -> float:
    """How far past the target the strip ends if the move does 1 + rho times its predicted change
    (max over the trackers with more than `judged_mm` to go, in the direction they go; <= 0: short
    of it everywhere)."""
    x = np.asarray(measured_mm, dtype=float)
    r = np.asarray(target_mm, dtype=float)
    togo = r - x
    judged = np.abs(togo) > judged_mm
    if not judged.any():
        return -np.inf
    worst = x + (1.0 + rho) * (np.asarray(predicted_mm, dtype=float) - x)
    return float(np.max(((worst - r) * np.sign(togo))[judged]))


def reference(measured_mm: np.ndarray, target_mm: np.ndarray, rho: float) -> np.ndarray:
    """The safe-side reference r_k = x + (r - x) / (1 + rho) (8 trackers, mm)."""
    x = np.asarray(measured_mm, dtype=float)
    return x + (np.asarray(target_mm, dtype=float) - x) / (1.0 + rho)
