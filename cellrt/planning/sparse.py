"""The paper's sparse MPC (states as variables): the test oracle and the benchmark's baseline.

Variables x = [z_1; ...; z_N; u~_0; ...; u~_{N-1}], N (d_z + p) of them (1590 at paper size), as the
paper solves it with OSQP. Same cost, limits and units as the condensed form (cellrt/planning/__init__.py), written
without any of the condensed form's tricks, so that agreement between the two tests them both:

    dynamics  z_1 - B u~_0 = A z_0,   z_{k+1} - A z_k - B u~_k = 0            (equality rows)
    h2        c1' diag(u_scale) u~_k = 0                                      (an equality row, so
              it holds to the solver's tolerance only; the condensed form makes it exact)
    limits    lo <= G diag(u_scale) u~_k <= hi   (box, envelope points 1..19, g2 on the end point,
              change bound on move 0: the same rows as the condensed form, on c = u_scale * u~)
    cost      1/2 x' P x + q' x with P = 2 blockdiag(Q, ..., Q, Q_N, R, ..., R), q = -2 [Q z_r; ...]

Warm starting is off: each solve is a fresh, independent measurement (it barely helps here anyway).
A new B re-runs OSQP's setup: the baseline is not the production path.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from cellrt.planning.osqp_tools import _solved, osqp_info
from cellrt.planning.problem import MpcResult, _matrix, _Problem

# OSQP's defaults (adaptive rho), as the paper ran it, at the loosest tolerance whose polished answer
# agrees with the condensed one to 1e-6 at paper size (cellrt.benchmarks.mpc reports max_abs_du).
# The R = 1e-5 I leaves the inputs almost without curvature, and on small random systems adaptive rho
# sometimes cycles without converging; the tests run this oracle at a fixed rho = 0.1 and eps 1e-7.
SPARSE_OSQP: dict[str, Any] = {
    "eps_abs": 1e-5,
    "eps_rel": 1e-5,
    "max_iter": 100000,
    "polishing": True,
    "polish_refine_iter": 5,
    "warm_starting": False,
    "verbose": False,
}


class SparseMpc(_Problem):
    """The paper's formulation; same constructor arguments and `solve` as `CondensedMpc`."""

    def __init__(self, a: np.ndarray, b: np.ndarray, **kwargs: Any) -> None:
        kwargs["osqp_settings"] = {**SPARSE_OSQP, **dict(kwargs.get("osqp_settings") or {})}
        super().__init__(a, b, **kwargs)
        self.nz = self.n * self.d_z
        self.nu = self.n * self.p
        self._setup()

    def _setup(self) -> None:
        n, d_z = self.n, self.d_z
        s = sp.diags(self.u_scale)
        # Dynamics: [I - kron(subdiag, A)] Z - kron(I, B) U = [A z0; 0; ...].
        dyn_z = sp.eye(self.nz, format="csc") - sp.kron(sp.eye(n, k=-1), sp.csc_matrix(self.a))
        dyn_u = -sp.kron(sp.eye(n), sp.csc_matrix(self.b))
        self.m_lim = self.row_g.shape[0]
        h2 = sp.kron(sp.eye(n), sp.csc_matrix(self.c1[None, :]) @ s)
        lim = sp.kron(sp.eye(n), sp.csc_matrix(self.row_g) @ s)
        zeros_h2 = sp.csc_matrix((n, self.nz))
        zeros_lim = sp.csc_matrix((n * self.m_lim, self.nz))
        a_qp = sp.vstack(
            [sp.hstack([dyn_z, dyn_u]), sp.hstack([zeros_h2, h2]), sp.hstack([zeros_lim, lim])],
            format="csc",
        )
        w = np.concatenate([np.tile(self.q, n - 1), self.qn, np.tile(self.r, n)])
        p_mat = sp.diags(2.0 * w, format="csc")
        l_, u_ = self._bounds(np.zeros(d_z), None)
        self._solver = osqp.OSQP()
        self._solver.setup(p_mat, np.zeros(self.nz + self.nu), a_qp, l_, u_, **self.settings)

    def _bounds(self, z0: np.ndarray, z_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        eq = np.zeros(self.nz + self.n)
        eq[: self.d_z] = self.a @ z0
        lo, hi = self.bounds(z_prev)
        return np.concatenate([eq, lo]), np.concatenate([eq, hi])

    def set_b(self, b: np.ndarray) -> None:
        self.b = _matrix(b, (self.d_z, self.p), "mpc.B")
        self._setup()

    def solve(
        self,
        z0: np.ndarray,
        z_ref: np.ndarray,
        *,
        z_prev_mm: np.ndarray | None = None,
        warm_start: bool = False,
    ) -> MpcResult:
        """As `CondensedMpc.solve`; the sparse form always starts cold (warm_start is ignored)."""
        del warm_start
        t0 = time.perf_counter()
        z0, z_ref = self.check_state(z0, z_ref)
        z_prev = self._z_prev(z_prev_mm)
        if self.quick_check(z_prev):
            self.raise_if_infeasible(z_prev)
        lin = np.concatenate([-2.0 * np.tile(self.q * z_ref, self.n - 1), -2.0 * self.qn * z_ref,
                              np.zeros(self.nu)])
        l_, u_ = self._bounds(z0, z_prev)
        self._solver.update(q=lin, l=l_, u=u_)
        res = self._solver.solve(raise_error=False)
        if not _solved(res.info):
            self.fail(res.info.status, res.info.iter, z_prev)
        x = np.array(res.x, dtype=float)
        z_pred = np.vstack([z0, x[: self.nz].reshape(self.n, self.d_z)])
        coeffs = x[self.nz:].reshape(self.n, self.p) * self.u_scale
        return self.result(coeffs, z_pred, z_ref, t0, **osqp_info(res.info))


__all__ = ["SparseMpc"]
