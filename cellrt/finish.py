"""The finishing move: the toolpath that minimises the predicted largest tracker error.

The job succeeds when every tracker is within the tolerance of its target; the MPC minimises a sum
of squares over the horizon, and aims short (cellrt/approach.py). Near the end that mismatch
matters: a strip that only bends one way, with the error left at a middle tracker, has a
toolpath that brings every tracker within the tolerance (a small bend near the start of the
path), but the sum of squares prefers one that fixes the middle tracker and carries the tip past
its target by more than the tolerance. So with a twin of the local input the planner also solves

    min_c max_i |x_1,i(c) - r_i|   subject to the first move's limits (box, envelope, h2)

for the next shape x_1(c) = decode(A z_0 + B e(c)), e the local input map (cellrt/twin/dead_zone.py).
On one piece of e (the same points beyond their threshold) the map is affine and the decoder is
linearised at the current point, so each step is a linear program; the piece is updated from the
answer and the step repeated until the piece stays the same. Every candidate is scored with the
exact map and the twin's own decoder; the best one is returned with its predicted shape. The
linear program is solved as a QP with a small ridge on the step (DAQP, the MPC's solver: exact,
deterministic, and a hundredth of the time HiGHS takes on 5 variables), which also makes its
answer unique.
"""

from __future__ import annotations

import daqp
import numpy as np

from cellrt.twin import dead_zone
from cellrt.twin.lift import Twin

ITERATIONS = 4
STEP_MM = 1e-3  # finite-difference step of the decoder's linearisation (coefficient mm)
INF = 1e30  # DAQP's infinite bound
RIDGE = 1e-4  # per mm^2 of the step and of the error bound: small beside the mm of the objective


def predict(twin: Twin, z0: np.ndarray, coeffs_mm: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """The twin's next shape after the toolpath `coeffs_mm`, through the exact local input map."""
    return twin.decode(twin.step(z0, dead_zone.effective(coeffs_mm, thresholds_mm)))


def finishing_move(twin: Twin, z0: np.ndarray, target_mm: np.ndarray, thresholds_mm: np.ndarray,
                   start_mm: np.ndarray, reduction: np.ndarray, row_g: np.ndarray, lo: np.ndarray,
                   hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(coefficients, predicted shape, predicted max error) of the best finishing move found from
    `start_mm` (a toolpath inside the rows), or None if no step found one that forms at all.
    reduction: c = start + reduction @ dw keeps h2 (the path starts at z = 0); rows lo <= row_g c <= hi."""
    target = np.asarray(target_mm, dtype=float)
    c = np.asarray(start_mm, dtype=float)
    best: tuple[np.ndarray, np.ndarray, float] | None = None
    n_free = reduction.shape[1]
    for _ in range(ITERATIONS):
        m, o = dead_zone.linearize(c, thresholds_mm)
        if not m.any():
            break
        x1 = twin.decode(twin.step(z0, m @ c + o))
        probes = (c[:, None] + STEP_MM * reduction).T @ m.T + o  # (n_free, 5): one step along each free term
        jac = ((twin.decode(twin.step(z0[None, :], probes)) - x1) / STEP_MM).T  # (8, n_free)
        gap = target - x1
        rc = row_g @ c
        ones = np.ones((len(target), 1))
        a = np.vstack([np.hstack([jac, -ones]), np.hstack([-jac, -ones]),
                       np.hstack([row_g @ reduction, np.zeros((len(hi), 1))]), np.eye(n_free + 1)[-1:]])
        upper = np.concatenate([gap, -gap, hi - rc, [INF]])
        lower = np.concatenate([np.full(2 * len(gap), -INF), lo - rc, [0.0]])
        cost = np.zeros(n_free + 1)
        cost[-1] = 1.0
        x, _, flag, _ = daqp.solve(RIDGE * np.eye(n_free + 1), cost, a, upper, lower,
                                   np.zeros(len(upper), dtype=np.intc))
        if int(flag) != 1:
            break
        key = dead_zone.active(c, thresholds_mm)
        c = c + reduction @ np.asarray(x[:n_free], dtype=float)
        pred = predict(twin, z0, c, thresholds_mm)
        err = float(np.max(np.abs(pred - target)))
        if best is None or err < best[2]:
            best = (c.copy(), pred, err)
        if np.array_equal(dead_zone.active(c, thresholds_mm), key):
            break
    return best
