"""Koopman MPC for the toolpath: the condensed QP that runs in production (docs/method.md, the planner).

The problem (the paper's, plus the physical limits it leaves implicit)
---------------------------------------------------------------------
Indexing. ``z_0`` is the lift of the *measured* shape, psi(x_measured): a constant, not a
decision variable. Move ``k`` (k = 0..N-1) is the toolpath of cycle k; its Chebyshev
coefficients ``c_k`` (mm, T0..T{p-1}) drive ``z_k`` to

    z_{k+1} = A z_k + B u~_k,      u~_k = c_k / u_scale   (elementwise; the twin's input scaling)

so ``z_1..z_N`` are predictions and the plan is ``c_0..c_{N-1}``; only ``c_0`` is applied
(receding horizon) and the problem is solved again after the next measured cycle.

    J = sum_{k=0}^{N-1} [(z_k - z_r)' Q (z_k - z_r) + u~_k' R u~_k] + (z_N - z_r)' Q_N (z_N - z_r)

with z_r = psi(target), Q = diag(1 x (d_z-4), 20, 10, 10, 1), Q_N = 0.1 Q, R = 1e-5 I (on the
model's input u~, as in the paper). The k = 0 state term is constant: it is part of the reported
objective and has no effect on the plan. Per move, on the coefficients in mm:

    h2      c1' c_k = 0,  c1 = T_n(-1) = (1, -1, 1, -1, 1)       the path starts at z = 0
    g2      1' c_k <= -margin   (T_n(1) = 1)                      the path ends below its start
    box     c_min <= c_k <= c_max                                 the paper's g1, here in mm
    envelope z_min(y) <= (basis() c_k)(y) <= z_max(y) at all 20 points of the toolpath grid
    change  |(basis() c_0)(y) - z_prev(y)| <= max_change at all 20 points, FIRST MOVE ONLY:
            it limits what the arm does next relative to what it did last cycle; later moves are
            re-planned against their own predecessor when they become the first move.

Exact h2 by elimination
-----------------------
c1[0] = T_0(-1) = 1, so h2 fixes c_k[0] = -c1[1:]' c_k[1:]: c_k = E w_k with w_k = c_k[1:] (mm) and
E = [-c1[1:]'; I_{p-1}]. c1' E = 0 with entries 0/+-1 only, so the start of every planned path is 0
to floating-point rounding (~1e-15 mm), whatever the solver's tolerance. The decision variables are
W = [w_0; ...; w_{N-1}] (N (p-1) = 24 at paper size).

Condensed form (states eliminated)
----------------------------------
Let G = diag(1/u_scale) E (p x m, m = p - 1) and M_j = A^j B G (d_z x m) for j = 0..N-1, made by
M_j = A M_{j-1}: N-1 products of A with m columns, never a dense power of A. The free response
f_k = A^k z_0 takes N mat-vecs. Then

    z_k = f_k + sum_{j=0}^{k-1} M_{k-1-j} w_j = f_k + Gamma_k W,   Gamma_k = [M_{k-1} ... M_0 0 ... 0]

    J(W) = W' H W + 2 g' W + const,
    H = sum_{k=1}^{N} Gamma_k' Q_k Gamma_k + blockdiag(G' R G, ..., G' R G)
    g = sum_{k=1}^{N} Gamma_k' Q_k (f_k - z_r),                Q_k = Q (k < N), Q_N (k = N).

Gamma_k' Q Gamma_k is the leading k x k block of Ms' Q Ms (Ms = [M_0 ... M_{N-1}]) with its block
order reversed, so H needs only two Gram products Ms' Q Ms and Ms' Q_N Ms (N m x N m); g needs
Ms' [Q (f_1 - z_r), ..., Q_N (f_N - z_r)] (N m x N). Q, Q_N, R are diagonal.

The QP is min 1/2 W' P W + q' W with P = 2H, q = 2g, and the constraint rows of each move mapped
through E (block diagonal, constant). When RLS changes B, only M, H change: ``set_b`` recomputes
them; when z_0 or z_r change, only q changes; the change bound moves the bounds.

Solvers. The condensed QP is small and dense (24 variables, 144 rows at paper size): the case
active-set methods are made for. The default, DAQP (a dual active-set solver), solves it exactly
(the KKT system of the optimal active set) in about 10-30 iterations, warm-started from the
previous plan's multipliers shifted by one move. Its answer is used only when `kkt_residual`
verifies it; otherwise (iteration limit, cycling, an infeasible problem, a failed check) the same
solve goes on OSQP, which also leads to the diagnosis below, and `MpcResult.fallback` says why.
`solver="osqp"` (plan: `[mpc] solver = "osqp"`) uses OSQP alone, the paper's solver. On OSQP, P is
stored as its full upper triangle so the sparsity pattern never changes (``update(Px=...)`` after
set_b), and each solve is warm-started from the previous plan shifted by one move.

Exactness on OSQP without a tight ADMM tolerance: OSQP's polish solves the KKT system of the active set
that ADMM suggests, which is exact once that set is right. Each solve runs ADMM to a loose tolerance,
polishes, and checks the KKT conditions itself (`kkt_residual`; sufficient for optimality of a
convex QP); only when they fail does ADMM go on, from where it stopped, to the next tolerance of
`DEFAULT_EPS_STAGES`. The last stage's answer is accepted as OSQP gives it, and
`MpcResult.kkt_residual` says how exact it is. Predicted physical shapes are y = C_out z + c0_out.

Rows that the elimination makes redundant are left out rather than duplicated (duplicate active
rows hurt OSQP's polish): the envelope at y = 0 (it is z = 0 by h2; checked by logic instead), and
g2, which is the same row as the envelope at y = 120 mm (T_n(1) = 1) and becomes its upper bound.

Infeasible or unsolved problems raise `MpcInfeasible` / `MpcError` naming the constraint groups that
conflict (found by small LP feasibility checks on one move's coefficients: with no state
constraints the QP is feasible exactly when each move's polytope is non-empty). There is no
fallback toolpath.

The paper's sparse form (states as variables) lives in `cellrt.mpc_sparse` as the test oracle and
the benchmark's baseline.
"""

from __future__ import annotations

import itertools
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from cellrt.errors import BadInput, CellrtError
from cellrt.twin import chebyshev

log = logging.getLogger("cellrt.mpc")

PAPER_REDUCED_WEIGHTS = (20.0, 10.0, 10.0, 1.0)
PAPER_HORIZON = 6
PAPER_R = 1e-5
PAPER_TERMINAL_FACTOR = 0.1

# OSQP settings of the condensed form (its eps comes from DEFAULT_EPS_STAGES; the sparse form has
# its own, cellrt.mpc_sparse.SPARSE_OSQP).
DEFAULT_OSQP: dict[str, Any] = {
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "max_iter": 20000,
    "polishing": True,
    "polish_refine_iter": 5,
    "warm_starting": True,
    "verbose": False,
}

# Constraint group names, as they appear in error messages.
H2 = "h2 (path starts at z = 0)"
G2 = "g2 (path ends below its start by the margin)"
BOX = "coefficient box"
ENVELOPE = "envelope"
CHANGE = "change bound (first move vs previous toolpath)"


class MpcError(CellrtError):
    """The MPC could not produce a plan (the solver did not converge): the job must not move."""

    exit_code = 1

    def __init__(self, message: str, *, status: str = "", conflicts: tuple[str, ...] = ()) -> None:
        self.status = status
        self.conflicts = conflicts
        super().__init__(message)


class MpcInfeasible(MpcError):
    """The constraints admit no toolpath; `conflicts` names the groups that clash.

    Exit 2: the limits given (plan envelope, box, margin, change bound) are inconsistent; nothing moved.
    """

    exit_code = 2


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


class _Problem:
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

    def _groups(self, first: bool, z_prev: np.ndarray | None) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Each constraint group of one move as lo <= G c <= hi (an equality has lo = hi)."""
        groups = {H2: (self.c1[None, :], np.zeros(1), np.zeros(1)),
                  ENVELOPE: (self.basis, self.z_min, self.z_max)}
        if self.margin is not None:
            groups[G2] = (self.ones[None, :], np.array([-np.inf]), np.array([-self.margin]))
        if self.has_box:
            groups[BOX] = (np.eye(self.p), self.c_min, self.c_max)
        if first and z_prev is not None:
            assert self.max_change is not None
            groups[CHANGE] = (self.basis, z_prev - self.max_change, z_prev + self.max_change)
        return groups

    @staticmethod
    def _feasible(parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], p: int) -> bool:
        from scipy.optimize import linprog  # only on the failure path and at construction

        g = np.vstack([pt[0] for pt in parts])
        lo = np.concatenate([pt[1] for pt in parts])
        hi = np.concatenate([pt[2] for pt in parts])
        if (lo > hi).any():
            return False
        eq = lo == hi
        up = ~eq & np.isfinite(hi)
        dn = ~eq & np.isfinite(lo)
        a_ub = np.vstack([g[up], -g[dn]])
        b_ub = np.concatenate([hi[up], -lo[dn]])
        res = linprog(
            np.zeros(p),
            A_ub=a_ub if a_ub.size else None,
            b_ub=b_ub if a_ub.size else None,
            A_eq=g[eq] if eq.any() else None,
            b_eq=lo[eq] if eq.any() else None,
            bounds=[(None, None)] * p,
            method="highs",
        )
        return res.status != 2  # 2 = infeasible; 0 = a point was found

    def conflicts(self, first: bool, z_prev: np.ndarray | None) -> list[tuple[str, ...]]:
        """Minimal sets of constraint groups (on one move) that admit no coefficients."""
        groups = self._groups(first, z_prev)
        names = list(groups)
        if self._feasible(list(groups.values()), self.p):
            return []
        found: list[tuple[str, ...]] = []
        for size in range(1, len(names) + 1):
            for subset in itertools.combinations(names, size):
                if any(set(f) <= set(subset) for f in found):
                    continue  # not minimal
                if not self._feasible([groups[s] for s in subset], self.p):
                    found.append(subset)
        return found

    def _detail(self, subset: tuple[str, ...], z_prev: np.ndarray | None) -> str:
        """A pointwise explanation for the conflicts that have one; '' otherwise."""
        s = set(subset)
        y = self.y_mm
        if s == {ENVELOPE}:
            i = int(np.argmax(self.z_min > self.z_max))
            return f"z_min {self.z_min[i]:g} > z_max {self.z_max[i]:g} mm at y = {y[i]:g} mm"
        if s == {ENVELOPE, H2}:
            return f"at y = 0 mm the envelope [{self.z_min[0]:g}, {self.z_max[0]:g}] mm excludes z = 0"
        if s == {ENVELOPE, G2}:
            return (f"at y = {y[-1]:g} mm the envelope's lower bound {self.z_min[-1]:g} mm is above the "
                    f"end limit -{self.margin:g} mm")
        if z_prev is not None and self.max_change is not None:
            lo, hi = z_prev - self.max_change, z_prev + self.max_change
            if s == {CHANGE, H2}:
                return (f"the previous toolpath starts at {z_prev[0]:g} mm, more than "
                        f"{self.max_change[0]:g} mm from z = 0")
            if s == {CHANGE, G2}:
                return f"the previous toolpath ends at {z_prev[-1]:g} mm; -{self.margin:g} mm is out of reach"
            if s == {CHANGE, ENVELOPE}:
                bad = np.flatnonzero((lo > self.z_max) | (hi < self.z_min))
                if bad.size:
                    i = int(bad[0])
                    return (f"at y = {y[i]:g} mm the previous toolpath {z_prev[i]:g} mm +- "
                            f"{self.max_change[i]:g} mm misses the envelope [{self.z_min[i]:g}, "
                            f"{self.z_max[i]:g}] mm")
        return ""

    def diagnose(self, z_prev: np.ndarray | None) -> tuple[list[tuple[str, ...]], str]:
        """(minimal conflicting group sets, one-line explanation); empty when every move is feasible.

        Without a change bound all moves share one polytope; with one, the first move has its own."""
        if z_prev is not None:
            checks = [(True, "first move")] + ([(False, "later moves")] if self.n > 1 else [])
        else:
            checks = [(False, "every move")]
        pieces: list[str] = []
        found: list[tuple[str, ...]] = []
        for first, label in checks:
            for subset in self.conflicts(first, z_prev):
                if subset in found:
                    continue
                found.append(subset)
                detail = self._detail(subset, z_prev)
                what = " conflicts with ".join(subset) if len(subset) > 1 else f"{subset[0]} is empty"
                pieces.append(f"{label}: {what}" + (f" ({detail})" if detail else ""))
        return found, "; ".join(pieces)

    def raise_if_infeasible(self, z_prev: np.ndarray | None, status: str = "infeasible") -> None:
        found, text = self.diagnose(z_prev)
        if found:
            flat = tuple(sorted({g for s in found for g in s}))
            raise MpcInfeasible(f"MPC infeasible: {text}", status=status, conflicts=flat)

    def fail(self, status: str, iterations: int, z_prev: np.ndarray | None) -> None:
        """The solver gave no solution: name the conflict if there is one, else say it did not converge."""
        self.raise_if_infeasible(z_prev, status)
        raise MpcError(
            f"MPC did not converge: OSQP status '{status}' after {iterations} iterations "
            "(every constraint group is feasible; the problem may be badly scaled)",
            status=status,
        )

    # -- results -------------------------------------------------------------------------------------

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


_INFEASIBLE = {
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE),
    int(osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE),
}
_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_POLISH_NOT_NEEDED = 2  # OSQP 1.x info.status_polish: 1 done, -1 failed, 0 off, 2 no active row


def _solved(info: Any) -> bool:
    return int(info.status_val) == _SOLVED


def osqp_info(info: Any) -> dict[str, Any]:
    """What an MpcResult reports of an OSQP run (the keyword arguments of `_Problem.result`)."""
    return {"status": str(info.status), "iterations": int(info.iter), "solver_ms": float(info.run_time) * 1e3,
            "polished": int(info.status_polish) == 1}


def _upper_pattern(n: int) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
    """A CSC matrix holding every upper-triangle entry of an n x n matrix (explicit zeros kept, so
    the pattern never changes), and the (row, col) of each stored entry in CSC order (for Px)."""
    cols = np.concatenate([np.full(j + 1, j) for j in range(n)])
    rows = np.concatenate([np.arange(j + 1) for j in range(n)])
    indptr = np.concatenate([[0], np.cumsum(np.arange(1, n + 1))])
    mat = sp.csc_matrix((np.zeros(rows.size), rows, indptr), shape=(n, n))
    return mat, rows, cols


# ADMM converges slowly here (the 19 envelope rows of a move live in a 4-dimensional space), but
# polish finds the exact optimum as soon as ADMM has the active set right, long before a tight
# tolerance is met: on the benchmark's closed loop about 3 solves in 4 are exact after the 1e-3 stage,
# and a 1e-2 first stage cost more than it saved. The last stage's answer is OSQP's at eps 1e-8,
# accepted even unpolished (MpcResult.kkt_residual then says how far from exact it is).
DEFAULT_EPS_STAGES: tuple[float, ...] = (1e-3, 1e-5, 1e-8)
KKT_TOL = 1e-9  # relative; polish reaches ~1e-14 when the active set is right

# The condensed QP's production solver. The condensed QP is small and dense (24 variables, 144
# rows at paper size), the case active-set methods are made for: DAQP (a dual active-set solver)
# solves the benchmark problem exactly in about 30 iterations and 0.06 ms, where OSQP's ADMM needs
# about 150-200 iterations just to find the active set for its polish (the 19 envelope rows of a
# move are nearly parallel in 4 dimensions, a degenerate vertex for ADMM), and 2600-10000 on the
# real twin. OSQP stays: the paper's sparse form runs on it, `solver="osqp"` runs the condensed
# form on it, and it takes over whenever DAQP's answer is not a verified optimum.
SOLVERS = ("daqp", "osqp")
DEFAULT_SOLVER = "daqp"
# primal_tol: constraint violation allowed (mm, on rows of size ~1); the KKT check then proves it.
DEFAULT_DAQP: dict[str, Any] = {"primal_tol": 1e-9, "iter_limit": 1000}
_DAQP_STATUS = {1: "solved", 2: "solved (soft)", -1: "primal infeasible", -2: "cycling", -3: "unbounded",
                -4: "iteration limit", -5: "nonconvex", -6: "initial working set overdetermined"}


class CondensedMpc(_Problem):
    """The production MPC: states eliminated, N (p-1) variables, DAQP in front of OSQP (set up once).

    Args (units): A (d_z x d_z), B (d_z x p) of the twin, acting on u~ = coeffs_mm / u_scale;
    horizon N; limits in mm (`MpcLimits`); weights (`MpcWeights`, default the paper's);
    u_scale (p,) mm per model unit (default ones); c_out (n_out x d_z), c0_out (n_out,) mm for the
    reported physical predictions y = c_out z + c0_out; solver: "daqp" (default) or "osqp" (see
    `DEFAULT_SOLVER`); daqp_settings override `DEFAULT_DAQP`; osqp_settings override `DEFAULT_OSQP`;
    eps_stages: the ADMM tolerances OSQP tries in turn (see `DEFAULT_EPS_STAGES`).
    """

    def __init__(
        self,
        a: np.ndarray,
        b: np.ndarray,
        *,
        solver: str = DEFAULT_SOLVER,
        daqp_settings: Mapping[str, Any] | None = None,
        eps_stages: tuple[float, ...] = DEFAULT_EPS_STAGES,
        **kwargs: Any,
    ) -> None:
        super().__init__(a, b, **kwargs)
        if solver not in SOLVERS:
            raise BadInput("mpc.solver", f"expected one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver = solver
        self.daqp_settings = {**DEFAULT_DAQP, **dict(daqp_settings or {})}
        if not eps_stages or any(not (0 < e < 1) for e in eps_stages):
            raise BadInput("mpc.eps_stages", f"expected tolerances in (0, 1), got {eps_stages!r}")
        self.eps_stages = tuple(float(e) for e in eps_stages)
        self.e = reduction_matrix(self.p)
        self.m = self.p - 1
        self.nv = self.n * self.m
        # G = diag(1/u_scale) E: model input per mm of the free coefficients.
        self.gmat = self.e / self.u_scale[:, None]
        self.r_w = self.gmat.T @ (self.r[:, None] * self.gmat)  # G' R G, (m x m)
        self._index_maps()
        self._p_pattern, self._p_rows, self._p_cols = _upper_pattern(self.nv)
        self._condense()

        # Constraint rows of all moves on W (block diagonal, constant: B does not enter).
        self._c_dense = np.ascontiguousarray(np.kron(np.eye(self.n), self.row_g @ self.e))
        self._sense = np.zeros(self._c_dense.shape[0], dtype=np.intc)
        a_qp = sp.csc_matrix(self._c_dense)
        self._solver = osqp.OSQP()
        p_mat = self._p_pattern.copy()
        p_mat.data = self._px()
        # OSQP's update() writes into the matrices given to setup: it gets copies nobody else holds.
        self._solver.setup(p_mat, np.zeros(self.nv), a_qp.copy(), self._lo.copy(), self._hi.copy(),
                           **{**self.settings, "eps_abs": self.eps_stages[0], "eps_rel": self.eps_stages[0]})
        self._eps = self.eps_stages[0]
        self._bounds_default = True  # OSQP holds the bounds without the change bound
        self._osqp_p_stale = False  # set_b changed P and OSQP has not been told yet
        self._x_prev: np.ndarray | None = None
        self._y_prev: np.ndarray | None = None

    # -- condensing ----------------------------------------------------------------------------------

    def _index_maps(self) -> None:
        """Index maps for Gamma W and its adjoint Gamma' v without forming Gamma.

        Gamma_k W = Ms[:, :k m] @ [w_{k-1}; ...; w_0], so with T (N m x N), T[a m + t, k-1] =
        W[(k-1-a) m + t] for a < k (zero elsewhere), the forced response of all k is Ms @ T."""
        n, m = self.n, self.m
        dst, src = [], []
        rev = []
        for k in range(1, n + 1):
            blocks = []
            for a in range(k):
                for t in range(m):
                    dst.append((a * m + t) * n + (k - 1))
                    src.append((k - 1 - a) * m + t)
                blocks.append(np.arange((k - 1 - a) * m, (k - a) * m))
            rev.append(np.concatenate(blocks))
        self._dst = np.array(dst)
        self._src = np.array(src)
        self._rev = rev  # rev[k-1]: the block order of Gamma_k (for H)

    def _condense(self) -> None:
        """M_j = A^j B G by M_j = A M_{j-1} (no dense powers of A), then H from two Gram products."""
        m, n = self.m, self.n
        ms = np.empty((self.d_z, n * m))
        ms[:, :m] = self.b @ self.gmat
        for j in range(1, n):
            ms[:, j * m:(j + 1) * m] = self.a @ ms[:, (j - 1) * m:j * m]
        self.ms = ms
        gram = ms.T @ (self.q[:, None] * ms)
        gram_n = ms.T @ (self.qn[:, None] * ms)
        h = np.kron(np.eye(n), self.r_w)
        for k in range(1, n + 1):
            idx = self._rev[k - 1]
            h[: k * m, : k * m] += (gram if k < n else gram_n)[np.ix_(idx, idx)]
        self.h = 0.5 * (h + h.T)  # exact symmetry: OSQP reads only the upper triangle
        self._p_dense = np.ascontiguousarray(2.0 * self.h)

    def _px(self) -> np.ndarray:
        return np.ascontiguousarray(self._p_dense[self._p_rows, self._p_cols])

    def set_b(self, b: np.ndarray) -> None:
        """A new B (after an RLS update): re-condense and update P in place (same sparsity pattern).
        The constraint matrix does not depend on B; the warm start is kept."""
        self.b = _matrix(b, (self.d_z, self.p), "mpc.B")
        self._condense()
        if self.solver == "osqp":
            self._solver.update(Px=self._px())
        else:  # DAQP takes P at every solve; OSQP, the fallback, is told when it is needed
            self._osqp_p_stale = True

    def free_response(self, z0: np.ndarray) -> np.ndarray:
        """F[k] = A^k z0 for k = 0..N, by N mat-vecs."""
        free = np.empty((self.n + 1, self.d_z))
        free[0] = z0
        for k in range(1, self.n + 1):
            free[k] = self.a @ free[k - 1]
        return free

    def linear_term(self, free: np.ndarray, z_ref: np.ndarray) -> np.ndarray:
        """g = sum_k Gamma_k' Q_k (f_k - z_r), through Ms' and the adjoint of the index map."""
        e = free[1:] - z_ref
        e[:-1] *= self.q
        e[-1] *= self.qn
        ys = self.ms.T @ e.T  # (N m, N): column k-1 is Ms' Q_k (f_k - z_r)
        return np.bincount(self._src, weights=ys.ravel()[self._dst], minlength=self.nv)

    def predict(self, w: np.ndarray, free: np.ndarray) -> np.ndarray:
        """z_k = f_k + Gamma_k W for k = 0..N, (N+1, d_z)."""
        t = np.zeros(self.nv * self.n)
        t[self._dst] = w[self._src]
        z = free.copy()
        z[1:] += (self.ms @ t.reshape(self.nv, self.n)).T
        return z

    # -- solving -------------------------------------------------------------------------------------

    def solve(
        self,
        z0: np.ndarray,
        z_ref: np.ndarray,
        *,
        z_prev_mm: np.ndarray | None = None,
        warm_start: bool = True,
    ) -> MpcResult:
        """Plan N moves from the measured lift z0 toward z_ref = lift(target).

        z_prev_mm: the previous cycle's toolpath (20 points, mm), for the change bound (if the limits
        have one; None on the first cycle). warm_start: start the solver from the previous plan
        shifted by one move (DAQP: its active set; OSQP: its iterate), else from nothing.
        Raises MpcInfeasible (constraints conflict) or MpcError (no convergence); never a fallback.
        """
        t0 = time.perf_counter()
        z0, z_ref = self.check_state(z0, z_ref)
        z_prev = self._z_prev(z_prev_mm)
        if self.quick_check(z_prev):
            self.raise_if_infeasible(z_prev)
        free = self.free_response(z0)
        q = 2.0 * self.linear_term(free, z_ref)
        lo, hi = self.bounds(z_prev)
        answer = self._daqp_solve(q, lo, hi, warm_start) if self.solver == "daqp" else ""
        if isinstance(answer, str):  # OSQP alone, or DAQP's answer could not be used (why)
            if answer:
                log.warning("MPC: %s; solving with OSQP instead", answer)
            w, y, meta = self._osqp_solve(q, lo, hi, z_prev, warm_start)
            meta["fallback"] = answer
        else:
            w, y, meta = answer
        self._x_prev = self._shift(w, self.m)
        self._y_prev = self._shift(y, self.m_move)
        coeffs = w.reshape(self.n, self.m) @ self.e.T  # c_k = E w_k: h2 holds to rounding
        return self.result(coeffs, self.predict(w, free), z_ref, t0, **meta)

    def _osqp_solve(
        self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, z_prev: np.ndarray | None, warm_start: bool
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """The QP on OSQP: (w, multipliers, what the result reports); raises if it has no answer."""
        if self._osqp_p_stale:
            self._solver.update(Px=self._px())
            self._osqp_p_stale = False
        if z_prev is not None or not self._bounds_default:
            self._solver.update(q=q, l=lo, u=hi)
            self._bounds_default = z_prev is None
        else:
            self._solver.update(q=q)
        if warm_start and self._x_prev is not None:
            self._solver.warm_start(x=self._x_prev, y=self._y_prev)
        elif not warm_start:
            # A cold solve forgets the solver's history, rho included (OSQP adapts it during a
            # solve and keeps it): the same problem then gets the same answer, bit for bit.
            self._solver.update_settings(rho=float(self.settings.get("rho", 0.1)))
            self._solver.warm_start(x=np.zeros(self.nv), y=np.zeros(self.n * self.m_move))
        w, y, info, stages, kkt = self._staged_solve(q, lo, hi, z_prev)
        return w, y, {**osqp_info(info), "stages": stages, "kkt_residual": kkt}

    def _daqp_solve(
        self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, warm_start: bool
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]] | str:
        """The QP on DAQP: (w, multipliers, what the result reports) when the answer is a verified
        optimum, else why not (the caller then solves on OSQP, which also
        diagnoses an infeasible problem). A warm start gives DAQP the shifted previous multipliers,
        i.e. the previous plan's active set; the optimum is unique (P is positive definite), so a
        warm and a cold start agree to rounding."""
        dual = self._y_prev if warm_start and self._y_prev is not None else None
        try:
            x, _, flag, info = daqp.solve(self._p_dense, q, self._c_dense, hi.copy(), lo.copy(),
                                          self._sense.copy(), dual_start=dual, **self.daqp_settings)
        except Exception as e:  # DAQP's own errors (bad settings) must not reach the arm as a plan
            return f"DAQP failed: {type(e).__name__}: {e}"
        status = _DAQP_STATUS.get(int(flag), f"exit flag {flag}")
        if int(flag) != 1:
            return f"DAQP: {status} after {info['iterations']} iterations"
        w, y = np.asarray(x, dtype=float), np.asarray(info["lam"], dtype=float)
        kkt = self.kkt_residual(w, y, q, lo, hi)
        if not kkt <= KKT_TOL:
            return f"DAQP's answer fails the KKT check ({kkt:.1e} > {KKT_TOL:.0e})"
        ms = (float(info["solve_time"]) + float(info["setup_time"])) * 1e3
        return w, y, {"status": status, "iterations": int(info["iterations"]), "solver_ms": ms,
                      "kkt_residual": kkt, "solver": "daqp"}

    def _set_eps(self, eps: float) -> None:
        if eps != self._eps:
            self._solver.update_settings(eps_abs=eps, eps_rel=eps)
            self._eps = eps

    def _staged_solve(
        self, q: np.ndarray, lo: np.ndarray, hi: np.ndarray, z_prev: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, Any, int, float]:
        """ADMM to each tolerance of `eps_stages` in turn (continuing, not restarting) until the
        polished point passes `kkt_residual`; the last stage's plain OSQP answer is accepted as is."""
        iters, run_s = 0, 0.0
        for stage, eps in enumerate(self.eps_stages, start=1):
            self._set_eps(eps)
            res = self._solver.solve(raise_error=False)
            iters += int(res.info.iter)
            run_s += float(res.info.run_time)
            status = int(res.info.status_val)
            if status in _INFEASIBLE:
                break
            if status != _SOLVED:
                continue  # a loose stage that stopped early: the next one goes on from here
            x, y = np.array(res.x), np.array(res.y)
            kkt = self.kkt_residual(x, y, q, lo, hi)
            if kkt > KKT_TOL and int(res.info.status_polish) == _POLISH_NOT_NEEDED:
                # OSQP skips polish when no row is active; the exact answer is then P x = -q.
                x_free = np.linalg.solve(self._p_dense, -q)
                y_free = np.zeros_like(y)
                kkt_free = self.kkt_residual(x_free, y_free, q, lo, hi)
                if kkt_free <= KKT_TOL:
                    x, y, kkt = x_free, y_free, kkt_free
            if kkt <= KKT_TOL or stage == len(self.eps_stages):
                res.info.iter, res.info.run_time = iters, run_s
                return x, y, res.info, stage, kkt
        self._x_prev = self._y_prev = None
        self._set_eps(self.eps_stages[0])
        self.fail(str(res.info.status), iters, z_prev)
        raise AssertionError("unreachable")  # fail() always raises

    def kkt_residual(self, x: np.ndarray, y: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
        """Largest relative violation of the KKT conditions of min 1/2 x'Px + q'x, lo <= Cx <= hi:
        primal feasibility, stationarity Px + q + C'y = 0, and dual signs (y > 0 only on rows at
        their upper bound, y < 0 only at their lower bound; OSQP's convention). 0 = exact optimum;
        these conditions are sufficient for a convex QP, so passing them proves optimality."""
        cx = self._c_dense @ x
        px = self._p_dense @ x
        cty = y @ self._c_dense
        scale_p = 1.0 + np.abs(cx).max()
        scale_d = 1.0 + max(np.abs(px).max(), np.abs(q).max(), np.abs(cty).max())
        primal = max((cx - hi).max(), (lo - cx).max(), 0.0) / scale_p
        stationarity = np.abs(px + q + cty).max() / scale_d
        tol = KKT_TOL * scale_p
        # A multiplier on a row that is not at the matching bound breaks complementary slackness.
        wrong = max((y * (cx < hi - tol)).max(), (-y * (cx > lo + tol)).max(), 0.0) / scale_d
        return float(max(primal, stationarity, wrong))

    def _shift(self, v: np.ndarray, block: int) -> np.ndarray:
        """Receding-horizon warm start: drop move 0, repeat the last move."""
        if self.n == 1:
            return v.copy()
        return np.concatenate([v[block:], v[-block:]])


__all__ = [
    "SOLVERS",
    "CondensedMpc",
    "MpcError",
    "MpcInfeasible",
    "MpcLimits",
    "MpcResult",
    "MpcWeights",
    "paper_weights",
    "reduction_matrix",
]
