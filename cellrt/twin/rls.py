"""Online update of the Koopman control matrix B by recursive least squares (docs/method.md, the online update).

A stays fixed; with e_k = z*_{k+1} - A z_k (z* = lift of the *measured* next shape),
B is the multi-output regression e_k = B u_k + eps, with u the Chebyshev
coefficients (mm, see `Twin`), so P is p x p (5 x 5):

    K = P u / (lambda + u' P u)
    P <- (P - P u u' P / (lambda + u' P u)) / lambda
    B <- B + (e - B u) K'

Defaults lambda = 0.9, P0 = 0.001 I_5 (paper). Without the guard below this is
exactly the minimiser of  sum_k lambda^(n-1-k) |e_k - B u_k|^2 + lambda^n tr((B-B0) P0^-1 (B-B0)')
(k = 0..n-1: the newest residual has weight 1, the prior P0 is forgotten like the data),
which a test checks against the batch solution.

Covariance guard: with forgetting, every update divides P by lambda; directions of
u that the (rare, trigger-gated) updates never excite grow as lambda^-n without
bound ("wind-up"), and one later toolpath along such a direction then gets an
enormous gain. We bound tr(P) by `p_trace_cap` (default 100 tr(P0)) and rescale P
onto the cap when it is exceeded; the gain then stays bounded while P keeps its
shape (the directions it trusts least). Set `p_trace_cap=inf` to turn it off.

Inputs that never vary along a direction (the MPC's h2: every toolpath has c1' u = 0) leave P
along it untouched by the data, so forgetting inflates it by 1/lambda per update until it is most
of the trace and the cap takes it out of the useful directions. With `null_directions` (rows), P
is kept orthogonal to them (P0 = p0 Pi, Pi the projector onto their complement, P <- Pi P Pi after
every update): B along them never changes (no input reaches it) and the cap counts only the
directions inputs can excite.

Triggers: update only when max |measured - predicted| > `error_threshold_mm` (3 mm),
or when the sheet stagnates: max |measured_k+1 - measured_k| < `stagnation_threshold_mm` (3 mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from cellrt.twin.lift import Twin

Trigger = Literal["prediction_error", "stagnation"]


@dataclass(frozen=True)
class RlsConfig:
    forgetting: float = 0.9
    p0: float = 1e-3
    p_trace_cap: float | None = None  # None: 100 * trace(P0)
    error_threshold_mm: float = 3.0
    stagnation_threshold_mm: float = 3.0
    null_directions: tuple[tuple[float, ...], ...] = ()  # input directions no input excites (h2)

    def __post_init__(self) -> None:
        if not 0.0 < self.forgetting <= 1.0:
            raise ValueError(f"forgetting must be in (0, 1], got {self.forgetting}")
        if not self.p0 > 0:
            raise ValueError(f"p0 must be positive, got {self.p0}")


@dataclass(frozen=True)
class Decision:
    """Whether a measured cycle triggers an update, and the two figures that decided it."""

    trigger: Trigger | None
    max_error_mm: float
    max_change_mm: float

    @property
    def update(self) -> bool:
        return self.trigger is not None


def decide(
    measured_mm: np.ndarray,
    predicted_mm: np.ndarray,
    previous_mm: np.ndarray | None,
    error_threshold_mm: float = 3.0,
    stagnation_threshold_mm: float = 3.0,
) -> Decision:
    """The paper's two triggers; the prediction error is named first when both hold.

    `previous_mm` is the measured shape before this cycle (None: no stagnation test).
    """
    measured = np.asarray(measured_mm, dtype=float)
    err = float(np.max(np.abs(measured - np.asarray(predicted_mm, dtype=float))))
    change = (
        math.inf
        if previous_mm is None
        else float(np.max(np.abs(measured - np.asarray(previous_mm, dtype=float))))
    )
    trigger: Trigger | None = None
    if err > error_threshold_mm:
        trigger = "prediction_error"
    elif change < stagnation_threshold_mm:
        trigger = "stagnation"
    return Decision(trigger, err, change)


@dataclass
class Rls:
    """RLS state for B (d_z x p) with covariance P (p x p)."""

    B: np.ndarray
    config: RlsConfig = field(default_factory=RlsConfig)
    P: np.ndarray | None = None
    updates: int = 0
    capped: int = 0  # how many updates hit the trace cap

    def __post_init__(self) -> None:
        self.B = np.array(self.B, dtype=float)
        p = self.B.shape[1]
        self._proj = projector(self.config.null_directions, p)
        self.P = self.config.p0 * self._proj if self.P is None else np.array(self.P, dtype=float)

    @property
    def rank(self) -> int:
        """How many input directions P can learn along (p without null directions)."""
        return int(round(float(np.trace(self._proj))))

    @property
    def trace_cap(self) -> float:
        cap = self.config.p_trace_cap
        return 100.0 * self.config.p0 * self.rank if cap is None else float(cap)

    def update(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One RLS step on residual e (d_z,) = z*_{k+1} - A z_k and regressor u (p,); returns delta B."""
        e = np.asarray(e, dtype=float)
        u = np.asarray(u, dtype=float)
        lam = self.config.forgetting
        P = self.P
        assert P is not None
        pu = P @ u
        denom = lam + float(u @ pu)
        k = pu / denom
        delta = np.outer(e - self.B @ u, k)
        self.B = self.B + delta
        P = (P - np.outer(pu, pu) / denom) / lam
        if self.config.null_directions:
            P = self._proj @ P @ self._proj  # round-off must not grow back along a null direction
        P = 0.5 * (P + P.T)  # keep it symmetric against round-off
        tr = float(np.trace(P))
        if tr > self.trace_cap:
            P *= self.trace_cap / tr
            self.capped += 1
        self.P = P
        self.updates += 1
        return delta

    def update_from_measurement(
        self, twin: Twin, x_prev_mm: np.ndarray, u: np.ndarray, x_meas_mm: np.ndarray
    ) -> np.ndarray:
        """e = lift(x_meas) - A lift(x_prev), with the twin's fixed A; returns delta B."""
        e = twin.lift(x_meas_mm) - twin.A @ twin.lift(x_prev_mm)
        return self.update(e, u)


def projector(directions: tuple[tuple[float, ...], ...], p: int) -> np.ndarray:
    """I - V (V'V)^-1 V' for the rows V of `directions` (the identity without any)."""
    if not directions:
        return np.eye(p)
    v = np.asarray(directions, dtype=float).T  # (p, k)
    if v.shape[0] != p:
        raise ValueError(f"null directions must have {p} entries, got {v.shape[0]}")
    return np.eye(p) - v @ np.linalg.solve(v.T @ v, v.T)


def batch_solution(
    B0: np.ndarray, P0: np.ndarray, es: np.ndarray, us: np.ndarray, forgetting: float
) -> np.ndarray:
    """The weighted least-squares B that n RLS steps reach (test oracle; no trace cap).

    Minimises sum_k lam^(n-1-k) |e_k - B u_k|^2 + lam^n tr((B - B0) P0^-1 (B - B0)'):
    B = (lam^n B0 P0^-1 + sum_k lam^(n-1-k) e_k u_k') (lam^n P0^-1 + sum_k lam^(n-1-k) u_k u_k')^-1,
    and P_n is the inverse of that Gram matrix.
    """
    n = len(us)
    w = forgetting ** (n - 1 - np.arange(n))
    p0_inv = np.linalg.inv(P0)
    gram = forgetting**n * p0_inv + (us * w[:, None]).T @ us
    cross = forgetting**n * B0 @ p0_inv + (es * w[:, None]).T @ us
    return np.linalg.solve(gram.T, cross.T).T
