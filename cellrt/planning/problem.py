"""The planning problem both forms share: weights, limits, results, and one move's constraint rows.

See the package docstring (cellrt/planning/__init__.py) for the problem itself.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellrt.errors import BadInput
from cellrt.planning.diagnosis import Diagnosis
from cellrt.planning.errors import BOX, CHANGE, ENVELOPE, G2, H2, MpcError, MpcInfeasible
from cellrt.planning.osqp_tools import DEFAULT_OSQP
from cellrt.twin import chebyshev

__all__ = ["BOX", "CHANGE", "ENVELOPE", "G2", "H2", "MpcError", "MpcInfeasible"]

PAPER_REDUCED_WEIGHTS = (20.0, 10.0, 10.0, 1.0)
PAPER_HORIZON = 6
PAPER_R = 1e-5
PAPER_TERMINAL_FACTOR = 0.1

@dataclass(frozen=True)
class MpcWeights:
    """Diagonal weights: q (d_z,) for z_1..z_{N-1} (and the constant z_0 term), qn (d_z,) for z_N,
    r (p,) on the model input u~ (not on mm coefficients)."""

    q: np.ndarray
    qn: np.ndarray
    r: np.ndarray


def paper_weights(
    d_z: int,
    p: int = chebyshev.N_TERMS,
    reduced: tuple[float, ...] = PAPER_REDUCED_WEIGHTS,
    terminal_factor: float = PAPER_TERMINAL_FACTOR,
    r: float = PAPER_R,
) -> MpcWeights:
    """Q = diag(1 for the d_z - len(reduced) lifted observables, then `reduced`), Q_N = factor Q, R = r I."""
    if d_z <= len(reduced):
        raise BadInput("mpc.weights", f"d_z = {d_z} must exceed the {len(reduced)} reduced states")
    q = np.concatenate([np.ones(d_z - len(reduced)), np.asarray(reduced, dtype=float)])
    return MpcWeights(q=q, qn=terminal_factor * q, r=np.full(p, float(r)))


@dataclass(frozen=True)
class MpcLimits:
    """Physical limits on every planned toolpath, in mm.

    z_min_mm / z_max_mm: the plan's envelope, a scalar or one value per toolpath point (20).
    coeff_min_mm / coeff_max_mm: box on the Chebyshev coefficients (scalar or (p,)); None = unbounded.
    end_margin_mm: g2 as 1'c <= -margin (the paper's strict 1'u < 0 needs a margin); None drops g2.
    max_change_mm: per-point bound on |z_0(y) - z_prev(y)| for the first move (scalar or (20,));
        None = no bound. Applied only when `solve` is given the previous toolpath.
    """

    z_min_mm: float | np.ndarray = -np.inf
    z_max_mm: float | np.ndarray = np.inf
    coeff_min_mm: float | np.ndarray | None = None
    coeff_max_mm: float | np.ndarray | None = None
    end_margin_mm: float | None = 0.1
    max_change_mm: float | np.ndarray | None = None


@dataclass
class MpcResult:
    """One plan. Row k of `coeffs_mm` / `toolpaths_mm` is move k; only row 0 is applied.

    z_pred[k] is z_k: z_pred[0] is the measured lift z_0, z_pred[k] (k >= 1) the prediction after
    k moves. y_pred = C_out z + c0_out for the same rows (None without C_out).
    """

    coeffs_mm: np.ndarray  # (N, p) Chebyshev coefficients, mm
    u_model: np.ndarray  # (N, p) u~ = coeffs_mm / u_scale: what B multiplies
    toolpaths_mm: np.ndarray  # (N, 20) basis() @ coeffs, mm
    z_pred: np.ndarray  # (N + 1, d_z)
    y_pred: np.ndarray | None  # (N + 1, n_out) or None
    objective: float  # the paper's J, including the constant z_0 term
    status: str
    iterations: int
    solve_ms: float  # wall time of the whole solve call (building q, bounds, the solver, checks)
    solver_ms: float = 0.0  # the QP solver's own run time (OSQP: all stages)
    polished: bool = False  # OSQP's polish succeeded (on the last stage run)
    stages: int = 1  # ADMM tolerance stages used (condensed form on OSQP)
    kkt_residual: float = float("nan")  # relative KKT violation of the answer (condensed form)
    solver: str = "osqp"  # the solver that gave this answer
    fallback: str = ""  # why the production solver's answer was not used (then OSQP's is)

    @property
    def first_coeffs_mm(self) -> np.ndarray:
        return self.coeffs_mm[0]

    @property
    def first_toolpath_mm(self) -> np.ndarray:
        return self.toolpaths_mm[0]


# --------------------------------------------------------------------------------------------------
# Validation and the constraint rows shared by the condensed and the sparse forms


def _vector(value: Any, n: int, where: str, *, allow_inf: bool = False) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise BadInput(where, f"expected a scalar or {n} values, got shape {arr.shape}")
    if np.isnan(arr).any() or (not allow_inf and not np.isfinite(arr).all()):
        raise BadInput(where, "must be finite" if not allow_inf else "must not be NaN")
    return arr


def _matrix(value: Any, shape: tuple[int | None, int | None], where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = " x ".join("?" if s is None else str(s) for s in shape)
        raise BadInput(where, f"expected a {want} matrix, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise BadInput(where, "must be finite")
    return np.ascontiguousarray(arr)


def reduction_matrix(p: int) -> np.ndarray:
    """E (p x p-1): c = E w with w = c[1:] gives c1' c = 0 exactly (entries 0 and +-1)."""
    c1 = chebyshev.start_row(p)
    e = np.zeros((p, p - 1))
    e[0, :] = -c1[1:] / c1[0]  # c1[0] = T0(-1) = 1: the division is exact
    e[1:, :] = np.eye(p - 1)
    return e


class _Problem(Diagnosis):
    """What both forms share: validated data, limits, constraint rows, diagnosis, results."""

    def __init__(
        self,
        a: np.ndarray,
        b: np.ndarray,
        *,
        horizon: int = PAPER_HORIZON,
        limits: MpcLimits | None = None,
        weights: MpcWeights | None = None,
        u_scale: np.ndarray | float | None = None,
        c_out: np.ndarray | None = None,
        c0_out: np.ndarray | None = None,
        osqp_settings: Mapping[str, Any] | None = None,
    ) -> None:
        self.a = _matrix(a, (None, None), "mpc.A")
        d_z = self.a.shape[0]
        if self.a.shape[1] != d_z:
            raise BadInput("mpc.A", f"must be square, got shape {self.a.shape}")
        self.b = _matrix(b, (d_z, None), "mpc.B")
        self.d_z, self.p = d_z, self.b.shape[1]
        if self.p < 2:
            raise BadInput("mpc.B", f"needs at least 2 inputs (Chebyshev terms), got {self.p}")
        if not isinstance(horizon, int | np.integer) or horizon < 1:
            raise BadInput("mpc.horizon", f"must be a positive integer, got {horizon!r}")
        self.n = int(horizon)

        w = weights if weights is not None else paper_weights(d_z, self.p)
        self.q = _vector(w.q, d_z, "mpc.weights.q")
        self.qn = _vector(w.qn, d_z, "mpc.weights.qn")
        self.r = _vector(w.r, self.p, "mpc.weights.r")
        if (self.q < 0).any() or (self.qn < 0).any():
            raise BadInput("mpc.weights", "Q and Q_N must be non-negative")
        if (self.r <= 0).any():
            raise BadInput("mpc.weights.r", "R must be positive definite (the paper's R = 1e-5 I)")

        self.u_scale = _vector(1.0 if u_scale is None else u_scale, self.p, "mpc.u_scale")
        if (self.u_scale <= 0).any():
            raise BadInput("mpc.u_scale", "must be positive")

        self.c_out = None if c_out is None else _matrix(c_out, (None, d_z), "mpc.C_out")
        if c0_out is not None and self.c_out is None:
            raise BadInput("mpc.c0_out", "given without C_out")
        self.c0_out = (
            None
            if self.c_out is None
            else _vector(0.0 if c0_out is None else c0_out, self.c_out.shape[0], "mpc.c0_out")
        )

        self.limits = limits if limits is not None else MpcLimits()
        self.settings = {**DEFAULT_OSQP, **dict(osqp_settings or {})}
        self._check_limits()
        self.basis = np.asarray(chebyshev.basis(chebyshev.N_POINTS, self.p))
        self.y_mm = chebyshev.y_grid()
        self.c1 = chebyshev.start_row(self.p)
        self.ones = chebyshev.end_row(self.p)
        self._build_rows()
        # Without the change bound every move's polytope is fixed: an empty one is a plan error, found
        # here (preflight) rather than at the first solve.
        self.raise_if_infeasible(None)

    # -- limits --------------------------------------------------------------------------------------

    def _check_limits(self) -> None:
        lim, npts = self.limits, chebyshev.N_POINTS
        self.z_min = _vector(lim.z_min_mm, npts, "mpc.limits.z_min_mm", allow_inf=True)
        self.z_max = _vector(lim.z_max_mm, npts, "mpc.limits.z_max_mm", allow_inf=True)
        if (self.z_min == np.inf).any() or (self.z_max == -np.inf).any():
            raise BadInput("mpc.limits", "z_min_mm = +inf or z_max_mm = -inf leaves no toolpath")
        self.c_min = _vector(-np.inf if lim.coeff_min_mm is None else lim.coeff_min_mm, self.p,
                             "mpc.limits.coeff_min_mm", allow_inf=True)
        self.c_max = _vector(np.inf if lim.coeff_max_mm is None else lim.coeff_max_mm, self.p,
                             "mpc.limits.coeff_max_mm", allow_inf=True)
        if (self.c_min == np.inf).any() or (self.c_max == -np.inf).any():
            raise BadInput("mpc.limits", "coeff_min_mm = +inf or coeff_max_mm = -inf leaves no toolpath")
        self.has_box = bool(np.isfinite(self.c_min).any() or np.isfinite(self.c_max).any())
        if lim.end_margin_mm is not None and not np.isfinite(lim.end_margin_mm):
            raise BadInput("mpc.limits.end_margin_mm", "must be finite or None")
        self.margin = None if lim.end_margin_mm is None else float(lim.end_margin_mm)
        self.max_change = (
            None
            if lim.max_change_mm is None
            else _vector(lim.max_change_mm, npts, "mpc.limits.max_change_mm")
        )
        if self.max_change is not None and (self.max_change < 0).any():
            raise BadInput("mpc.limits.max_change_mm", "must be non-negative")

    def _z_prev(self, z_prev_mm: np.ndarray | None) -> np.ndarray | None:
        if z_prev_mm is None:
            return None  # the first cycle: no previous toolpath, no change bound
        z_prev = _vector(z_prev_mm, chebyshev.N_POINTS, "mpc.z_prev_mm")
        return None if self.max_change is None else z_prev  # the plan has no change bound

    def point_bounds(self, z_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Bounds (N, 20) on the toolpath points of each move: envelope, g2 at the end, change on move 0."""
        lo = np.tile(self.z_min, (self.n, 1))
        hi = np.tile(self.z_max, (self.n, 1))
        if self.margin is not None:  # g2 is the end-point row T_n(1) = 1: an upper bound there
            hi[:, -1] = np.minimum(hi[:, -1], -self.margin)
        if z_prev is not None:
            assert self.max_change is not None
            lo[0] = np.maximum(lo[0], z_prev - self.max_change)
            hi[0] = np.minimum(hi[0], z_prev + self.max_change)
        return lo, hi

    def _build_rows(self) -> None:
        """The inequality rows on one move's c: [box (if any); toolpath points 1..19], and their
        bounds for every move without the change bound (constant, so built once)."""
        lo_pts, hi_pts = self.point_bounds(None)
        g, lo, hi = [self.basis[1:]], [lo_pts[:, 1:]], [hi_pts[:, 1:]]
        if self.has_box:
            g.insert(0, np.eye(self.p))
            lo.insert(0, np.tile(self.c_min, (self.n, 1)))
            hi.insert(0, np.tile(self.c_max, (self.n, 1)))
        self._hi_move0 = hi_pts[0].copy()  # a move's upper point bounds, g2 included
        self.row_g = np.vstack(g)  # (m_move, p)
        self.m_move = self.row_g.shape[0]
        self._pt0 = self.p if self.has_box else 0  # where the point rows start within a move
        self._lo = np.ascontiguousarray(np.hstack(lo).ravel())
        self._hi = np.ascontiguousarray(np.hstack(hi).ravel())
        self._lo.setflags(write=False)
        self._hi.setflags(write=False)

    def bounds(self, z_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """lo, hi (N m_move,) of all moves' rows; the change bound tightens move 0's point rows."""
        if z_prev is None:
            return self._lo, self._hi
        assert self.max_change is not None
        lo, hi = self._lo.copy(), self._hi.copy()
        sl = slice(self._pt0, self.m_move)
        lo[sl] = np.maximum(lo[sl], (z_prev - self.max_change)[1:])
        hi[sl] = np.minimum(hi[sl], (z_prev + self.max_change)[1:])
        return lo, hi

    def quick_check(self, z_prev: np.ndarray | None) -> bool:
        """Cheap logic before every solve: True when the first move's change bound empties a point's
        interval or keeps z = 0 out of reach at the start. (Without the change bound every move's
        polytope was proven non-empty at construction.) False does not prove feasibility: the solver
        and, on failure, the LP diagnosis do."""
        if z_prev is None:
            return False
        assert self.max_change is not None
        if abs(z_prev[0]) > self.max_change[0]:
            return True
        # Move 0's point bounds as point_bounds() makes them, for that move only (it runs every solve).
        hi = self._hi_move0
        return bool(((z_prev - self.max_change > hi) | (z_prev + self.max_change < self.z_min)
                     | (self.z_min > hi)).any())

    # -- diagnosis -----------------------------------------------------------------------------------

    def check_state(self, z0: np.ndarray, z_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _vector(z0, self.d_z, "mpc.z0"), _vector(z_ref, self.d_z, "mpc.z_ref")

    def objective(self, z_pred: np.ndarray, u_model: np.ndarray, z_ref: np.ndarray) -> float:
        """The paper's J on a predicted trajectory (z_0 term included)."""
        e = z_pred - z_ref
        e *= e
        return float(e[:-1].sum(axis=0) @ self.q + e[-1] @ self.qn + (u_model * u_model).sum(axis=0) @ self.r)

    def result(
        self,
        coeffs: np.ndarray,
        z_pred: np.ndarray,
        z_ref: np.ndarray,
        t0: float,
        *,
        status: str,
        iterations: int,
        solver_ms: float,
        polished: bool = False,
        stages: int = 1,
        kkt_residual: float = float("nan"),
        solver: str = "osqp",
        fallback: str = "",
    ) -> MpcResult:
        u_model = coeffs / self.u_scale
        y_pred = None if self.c_out is None else z_pred @ self.c_out.T + self.c0_out
        return MpcResult(
            coeffs_mm=coeffs,
            u_model=u_model,
            toolpaths_mm=chebyshev.evaluate(coeffs),  # always basis() @ coeffs
            z_pred=z_pred,
            y_pred=y_pred,
            objective=self.objective(z_pred, u_model, z_ref),
            status=status,
            iterations=iterations,
            solve_ms=(time.perf_counter() - t0) * 1e3,
            solver_ms=solver_ms,
            polished=polished,
            stages=stages,
            kkt_residual=kkt_residual,
            solver=solver,
            fallback=fallback,
        )
