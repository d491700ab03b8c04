"""The production MPC: the condensed QP (states eliminated), DAQP in front of OSQP.

See the package docstring (cellrt/planning/__init__.py) for the derivation and the choice of solver.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from typing import Any

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

from cellrt.errors import BadInput
from cellrt.planning.osqp_tools import (
    _INFEASIBLE,
    _POLISH_NOT_NEEDED,
    _SOLVED,
    _upper_pattern,
    osqp_info,
)
from cellrt.planning.problem import MpcResult, _matrix, _Problem, reduction_matrix

log = logging.getLogger("cellrt.mpc")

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
        bound_scale: float = 1.0,
        first_input: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> MpcResult:
        """Plan N moves from the measured lift z0 toward z_ref = lift(target).

        z_prev_mm: the previous cycle's toolpath (20 points, mm), for the change bound (if the limits
        have one; None on the first cycle). warm_start: start the solver from the previous plan
        shifted by one move (DAQP: its active set; OSQP: its iterate), else from nothing.
        bound_scale: every move's rows (box, envelope, g2) scaled by this factor in (0, 1]: the
        moves planned are a share of what will run (a forming threshold's deepening, cellrt/threshold.py),
        and what runs must stay inside the limits. The rows are cones through c = 0 (the box and the
        envelope hold 0), so scaling keeps them feasible.
        first_input: (M, o), the first move's model input is M c_0 + o (mm) instead of c_0: the
        first move is planned as the toolpath that runs, through the twin's input map linearised
        around a guess (a local forming threshold, cellrt/twin/dead_zone.py); the later moves stay
        the model's own inputs. Its rows are then those of what runs, unscaled.
        Raises MpcInfeasible (constraints conflict) or MpcError (no convergence); never a fallback.
        """
        t0 = time.perf_counter()
        z0, z_ref = self.check_state(z0, z_ref)
        z_prev = self._z_prev(z_prev_mm)
        if self.quick_check(z_prev):
            self.raise_if_infeasible(z_prev)
        free = self.free_response(z0)
        gamma = None
        if first_input is None:
            q = 2.0 * self.linear_term(free, z_ref)
            p_dense = self._p_dense
        else:
            gamma, free = self._first_move_terms(first_input, free)
            e = free[1:] - z_ref
            qk = np.vstack([np.tile(self.q, (self.n - 1, 1)), self.qn[None, :]])  # (N, d_z)
            q = 2.0 * np.einsum("kdv,kd->v", gamma, qk * e)
            root = gamma * np.sqrt(qk)[:, :, None]
            h = np.tensordot(root, root, axes=([0, 1], [0, 1])) + np.kron(np.eye(self.n), self.r_w)
            p_dense = np.ascontiguousarray(h + h.T)  # 2 H, exactly symmetric
        lo, hi = self.bounds(z_prev)
        if bound_scale != 1.0:
            if not 0.0 < bound_scale <= 1.0:
                raise ValueError(f"bound_scale must be in (0, 1], got {bound_scale}")
            lo, hi = lo * bound_scale, hi * bound_scale
        saved = self._p_dense
        if p_dense is not saved:  # this solve's P only: OSQP, if it takes over, is told both ways
            self._p_dense, self._osqp_p_stale = p_dense, True
        try:
            answer = self._daqp_solve(q, lo, hi, warm_start) if self.solver == "daqp" else ""
            if isinstance(answer, str):  # OSQP alone, or DAQP's answer could not be used (why)
                if answer:
                    log.warning("MPC: %s; solving with OSQP instead", answer)
                w, y, meta = self._osqp_solve(q, lo, hi, z_prev, warm_start)
                meta["fallback"] = answer
            else:
                w, y, meta = answer
        finally:
            if p_dense is not saved:
                self._p_dense, self._osqp_p_stale = saved, True
        self._x_prev = self._shift(w, self.m)
        self._y_prev = self._shift(y, self.m_move)
        coeffs = w.reshape(self.n, self.m) @ self.e.T  # c_k = E w_k: h2 holds to rounding
        if gamma is None:
            z = self.predict(w, free)
        else:
            z = free.copy()
            z[1:] += gamma @ w
        return self.result(coeffs, z, z_ref, t0, **meta)

    def _first_move_terms(self, first_input: tuple[np.ndarray, np.ndarray],
                          free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gamma (N, d_z, N m) with the first move's input M c_0 + o, and the free response with o's part."""
        mat, off = (np.asarray(v, dtype=float) for v in first_input)
        if mat.shape != (self.p, self.p) or off.shape != (self.p,) or not (np.all(np.isfinite(mat))
                                                                           and np.all(np.isfinite(off))):
            raise ValueError(f"first_input must be a finite ({self.p}, {self.p}) matrix and ({self.p},) offset")
        n, m = self.n, self.m
        gamma = np.zeros((n, self.d_z, self.nv))
        for k in range(1, n + 1):
            for j in range(k):  # move j acts through A^(k-1-j) B G
                gamma[k - 1, :, j * m:(j + 1) * m] = self.ms[:, (k - 1 - j) * m:(k - j) * m]
        g0 = (mat / self.u_scale[:, None]) @ self.e  # model input per mm of the first move's free terms
        b0 = self.b @ g0
        o0 = self.b @ (off / self.u_scale)
        free = free.copy()
        for k in range(1, n + 1):
            gamma[k - 1, :, :m] = b0
            free[k] += o0
            b0, o0 = self.a @ b0, self.a @ o0
        return gamma, free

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
