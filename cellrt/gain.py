"""Adapting two numbers instead of a matrix: how much the strip forms, and from what depth on.

The paper's RLS corrects the whole B (d_z x 5) from one measured cycle at a time: each update is
rank one along the applied move, fitted to a residual that also holds A's error and the scatter, so
a small late move (where the residual is mostly scatter) can turn B along directions the next move
uses. What the DOE twin gets wrong on a new coupon is mostly how *much* the strip forms (a stiffer
lot, hardening) and from which depth on (the forming threshold rises as the strip hardens), not
which shape a toolpath makes. Mode "gain" (`[adaptation] mode`) therefore keeps B's shape and learns

    a gain g (B = g B_0) and the threshold T (cellrt/threshold.py)

from every measured cycle k of the job, with the base twin's predicted change of the applied move
dp_k = predict_0(x_k, u_k) - predict_0(x_k, 0) (taken as linear in the move's scale, so the part of
it beyond T is alpha_k(T) dp_k with alpha = (1 - T / D_k)+, D_k the move's depth) and the measured
change dm_k = x_{k+1} - predict_0(x_k, 0):

    (g, T) = argmin  sum_k w_k |dm_k - g alpha_k(T) dp_k|^2 / s^2  +  ((T - T_0) / sigma_T)^2

with recency weights w_k = forgetting^(n-1-k) (the threshold rises as the strip hardens), s the
cycle scatter, T on a 0.25 mm grid, g in closed form for each T and bounded. With `model_error`
rho, each cycle's weight is also divided by 1 + (rho max|dm_k| / s)^2: the residual of a cycle
is the scatter plus the twin's own error, and that error grows with how much the cycle formed.
Weighed by the scatter alone, one pass that formed 15 % (2 mm at the tip) less than predicted
reads as a threshold 2 to 3 mm off, and the finishing move planned on that estimate overshoots. A
move that formed nothing is data too: it says T >= its depth. Two numbers from every cycle: the
estimate cannot wander off along directions no move excited.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cellrt.threshold import depth_mm
from cellrt.twin import dead_zone
from cellrt.twin.lift import Twin

SCATTER_MM = 0.5  # the cycle-to-cycle scatter of a tracker (the paper's repeatability: 99 % within 1.5 mm)
THRESHOLD_SIGMA_MM = 2.0  # how far the prior threshold may be off before the data must say so
T_GRID_MM = np.arange(0.0, 45.25, 0.25)


@dataclass
class GainEstimate:
    base: Twin
    lo: float = 0.3
    hi: float = 3.0
    threshold_prior_mm: float = 0.0
    forgetting: float = 0.7
    gain_sigma: float | None = None  # the gain's prior spread around 1 (None: no prior)
    threshold_sigma_mm: float = THRESHOLD_SIGMA_MM
    model_error: float = 0.0  # the twin's relative error on a cycle's change (the module's rho)
    samples: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)  # (D, dp, dm)
    gain: float = 1.0
    threshold_mm: float = 0.0

    def __post_init__(self) -> None:
        self.threshold_mm = self.threshold_prior_mm

    def add(self, x_prev_mm: np.ndarray, u_applied_mm: np.ndarray, x_meas_mm: np.ndarray) -> bool:
        """One measured cycle; returns whether it changed the estimate."""
        u = np.asarray(u_applied_mm, dtype=float)
        d = depth_mm(u)
        if d <= 0.0:
            return False
        x_prev = np.asarray(x_prev_mm, dtype=float)
        free = self.base.predict(x_prev, np.zeros_like(u))
        dp = self.base.predict(x_prev, u) - free
        dm = np.asarray(x_meas_mm, dtype=float) - free
        self.samples.append((d, dp, dm))
        self.gain, self.threshold_mm = self.fit()
        return True

    def fit(self) -> tuple[float, float]:
        depth = np.array([s[0] for s in self.samples])
        dp = np.stack([s[1] for s in self.samples])  # (n, 8)
        dm = np.stack([s[2] for s in self.samples])
        w = cycle_weights(dm, self.forgetting, self.model_error)
        alpha = np.clip(1.0 - T_GRID_MM[:, None] / depth[None, :], 0.0, None)  # (grid, n)
        # The part beyond T is alpha dp: its products with itself and dm, per candidate T.
        pp = alpha * alpha * (dp * dp).sum(axis=1)
        pm = alpha * (dp * dm).sum(axis=1)
        return grid_fit(pp, pm, (dm * dm).sum(axis=1), w, T_GRID_MM, self)


def cycle_weights(dm: np.ndarray, forgetting: float, model_error: float) -> np.ndarray:
    """(n,) the fit's weight of each measured cycle, dm (n, 8) their measured changes: the recency
    weight, over the cycle's variance in units of the scatter's (scatter plus the twin's error)."""
    n = len(dm)
    recency = forgetting ** (n - 1 - np.arange(n))
    return recency / (1.0 + (model_error * np.abs(dm).max(axis=1) / SCATTER_MM) ** 2)


def grid_fit(pp: np.ndarray, pm: np.ndarray, mm: np.ndarray, w: np.ndarray, grid_mm: np.ndarray,
             est: GainEstimate | LocalGainEstimate) -> tuple[float, float]:
    """(g, T) of the least cost over the threshold grid, g in closed form for each T.

    pp, pm: (grid, n) the products dp.dp and dp.dm of each cycle's predicted change at each
    candidate T; mm (n,) dm.dm; w (n,) the recency weights. The cost is the weighted residual in
    units of the scatter plus the threshold's prior and, with `gain_sigma`, the gain's."""
    num = (w * pm).sum(axis=1)
    den = (w * pp).sum(axis=1)
    # With a prior g ~ N(1, gain_sigma^2) the closed form is the regularised one.
    k = 0.0 if est.gain_sigma is None else (SCATTER_MM / est.gain_sigma) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        g = np.where(den + k > 1e-12, (num + k) / (den + k), 1.0)
    g = np.clip(g, est.lo, est.hi)
    resid = (w * (mm - 2.0 * g[:, None] * pm + g[:, None] ** 2 * pp)).sum(axis=1)
    cost = resid / SCATTER_MM**2 + ((grid_mm - est.threshold_prior_mm) / est.threshold_sigma_mm) ** 2
    if est.gain_sigma is not None:
        cost = cost + ((g - 1.0) / est.gain_sigma) ** 2
    i = int(np.argmin(cost))
    return float(g[i]), float(grid_mm[i])


LOCAL_T_GRID_MM = np.arange(0.0, 20.25, 0.25)


@dataclass
class LocalGainEstimate:
    """The gain and the fresh strip's threshold T_0 for a twin of the local input (cellrt/twin/dead_zone.py).

    The same fit as `GainEstimate`, with the predicted change of each measured cycle k taken at the
    input the local model gives for candidate T_0: the part's whole toolpath history up to k (every
    cycle that ran, measured into the fit or not) sets each point's hardening memory, so dp_k
    depends on T_0 through the earlier cycles too. dp_k(T_0) = predict_0(x_k, e_k(T_0)) - free_k,
    exact for each T_0 on the grid (no linearity in the move's scale assumed); g in closed form."""

    base: Twin
    hardening: float
    lo: float = 0.3
    hi: float = 3.0
    threshold_prior_mm: float = 0.0
    forgetting: float = 0.7
    gain_sigma: float | None = None
    threshold_sigma_mm: float = THRESHOLD_SIGMA_MM
    model_error: float = 0.0
    samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (dp over the grid, dm)
    gain: float = 1.0
    threshold_mm: float = 0.0

    def __post_init__(self) -> None:
        self.threshold_mm = self.threshold_prior_mm

    def add(self, x_prev_mm: np.ndarray, toolpaths_mm: list[np.ndarray], x_meas_mm: np.ndarray) -> bool:
        """One measured cycle: the shape before it, every toolpath the part ran up to and including
        this cycle's (20 points each, in order), the shape after. Returns whether it changed the estimate."""
        if not toolpaths_mm or not np.any(toolpaths_mm[-1]):
            return False
        history = np.asarray(toolpaths_mm, dtype=float)  # (k, 20)
        eff = dead_zone.part_inputs(history, LOCAL_T_GRID_MM, self.hardening)[:, -1, :]  # (grid, 5)
        z = self.base.lift(np.asarray(x_prev_mm, dtype=float))
        free = self.base.decode(self.base.step(z, np.zeros(eff.shape[-1])))
        dp = self.base.decode(self.base.step(z[None, :], eff)) - free  # (grid, 8)
        self.samples.append((dp, np.asarray(x_meas_mm, dtype=float) - free))
        self.gain, self.threshold_mm = self.fit()
        return True

    def fit(self) -> tuple[float, float]:
        dp = np.stack([s[0] for s in self.samples], axis=1)  # (grid, n, 8)
        dm = np.stack([s[1] for s in self.samples])  # (n, 8)
        w = cycle_weights(dm, self.forgetting, self.model_error)
        return grid_fit((dp * dp).sum(axis=2), (dp * dm[None]).sum(axis=2), (dm * dm).sum(axis=1), w,
                        LOCAL_T_GRID_MM, self)
