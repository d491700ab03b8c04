"""Adapting one number instead of a matrix: a scalar gain on the twin's input response.

The paper's RLS corrects the whole B (d_z x 5) from one measured cycle at a time: each update is
rank one along the applied move, fitted to a residual that also holds A's error and the scatter, so
a small late move (where the residual is mostly scatter) can turn B along directions the next move
uses. What the DOE twin gets wrong on a new coupon is mostly how *much* the strip forms (a stiffer
lot, hardening, the threshold), not which shape a toolpath makes. Mode "gain" (`[adaptation] mode`)
therefore keeps B's shape and learns its scale:

    dp_k = predict_0(x_k, u_k) - predict_0(x_k, 0)   the base twin's predicted change from the move
    dm_k = x_{k+1} - predict_0(x_k, 0)              the measured change beyond the free response
    g    = clip(sum_k dp_k . dm_k / sum_k dp_k . dp_k, gain_min, gain_max),   B = g B_0

over the job's moves that the twin predicted to change the strip by more than the tolerance (the
others are mostly scatter). One parameter from every such cycle: the estimate cannot wander off
along directions no move excited, and it is bounded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cellrt.twin.lift import Twin


@dataclass
class GainEstimate:
    base: Twin
    lo: float = 0.3
    hi: float = 3.0
    min_change_mm: float = 1.5  # a move predicted to change the strip less than this is not used
    num: float = 0.0
    den: float = 0.0
    samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    @property
    def gain(self) -> float:
        return 1.0 if self.den <= 0.0 else float(np.clip(self.num / self.den, self.lo, self.hi))

    def add(self, x_prev_mm: np.ndarray, u_model: np.ndarray, x_meas_mm: np.ndarray) -> bool:
        """One measured cycle; returns whether it was used (then `gain` may have changed)."""
        free = self.base.predict(np.asarray(x_prev_mm, dtype=float), np.zeros_like(u_model))
        dp = self.base.predict(np.asarray(x_prev_mm, dtype=float), np.asarray(u_model, dtype=float)) - free
        if float(np.max(np.abs(dp))) <= self.min_change_mm:
            return False
        dm = np.asarray(x_meas_mm, dtype=float) - free
        self.num += float(dp @ dm)
        self.den += float(dp @ dp)
        self.samples.append((dp, dm))
        return True
