"""Random test systems for the MPC tests, and an independent dense QP of the same problem (quadprog).

Imported by the other tests/test_mpc_*.py; its own test checks the oracle against the limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellrt.planning import MpcLimits, MpcWeights, paper_weights
from cellrt.twin import chebyshev


@dataclass
class System:
    a: np.ndarray
    b: np.ndarray
    u_scale: np.ndarray
    limits: MpcLimits
    weights: MpcWeights
    z0: np.ndarray
    z_ref: np.ndarray
    z_prev: np.ndarray
    horizon: int


def stable(rng: np.random.Generator, d_z: int, radius: float) -> np.ndarray:
    a = rng.standard_normal((d_z, d_z)) / np.sqrt(d_z)
    return a * (radius / np.max(np.abs(np.linalg.eigvals(a))))


def random_system(seed: int, d_z: int = 16, horizon: int = 6, p: int = 5) -> System:
    """A stable random system whose target is out of reach inside the limits, so constraints bind.

    The target is the equilibrium of a toolpath three times too deep for the envelope; the previous
    toolpath is a feasible one, so the change bound is satisfiable."""
    rng = np.random.default_rng(seed)
    a = stable(rng, d_z, rng.uniform(0.6, 0.97))
    b = 0.05 * rng.standard_normal((d_z, p))
    u_scale = rng.uniform(1.0, 10.0, p)
    z_min = -rng.uniform(10.0, 40.0)
    z_max = rng.uniform(1.0, 10.0)
    margin = rng.uniform(0.1, 1.0)
    box = rng.uniform(15.0, 40.0)
    limits = MpcLimits(
        z_min_mm=z_min + rng.uniform(-2.0, 2.0, chebyshev.N_POINTS) * (np.arange(chebyshev.N_POINTS) > 0),
        z_max_mm=z_max,
        coeff_min_mm=-box,
        coeff_max_mm=box,
        end_margin_mm=margin,
        max_change_mm=rng.uniform(3.0, 10.0),
    )
    depth = rng.uniform(margin, 5.0)
    c_prev = np.zeros(p)
    c_prev[:2] = -depth  # z(s) = -depth (1 + s): starts at 0, ends at -2 depth
    z_prev = chebyshev.evaluate(c_prev)
    c_far = 3.0 * z_min * rng.uniform(0.3, 1.0) * rng.standard_normal(p) / np.sqrt(p)
    c_far[0] = -c_far[1:] @ chebyshev.start_row(p)[1:]  # far, but on h2
    z_ref = np.linalg.solve(np.eye(d_z) - a, b @ (c_far / u_scale)) + 0.1 * rng.standard_normal(d_z)
    z0 = rng.standard_normal(d_z)
    return System(a, b, u_scale, limits, paper_weights(d_z, p), z0, z_ref, z_prev, horizon)


def dense_qp(s: System, use_prev: bool = True) -> np.ndarray:
    """The same MPC as a dense QP in u~ (N p variables) solved by quadprog (Goldfarb-Idnani).

    Written the textbook way on purpose: dense powers of A, the full block-Toeplitz Gamma, h2 as an
    equality, the envelope at all 20 points (start included) and g2 as its own row. Returns the
    coefficients (N, p) in mm."""
    import quadprog

    a, b, n = s.a, s.b, s.horizon
    d_z, p = b.shape
    powers = [np.linalg.matrix_power(a, k) for k in range(n + 1)]
    gamma = np.zeros((n * d_z, n * p))
    for k in range(1, n + 1):
        for j in range(k):
            gamma[(k - 1) * d_z:k * d_z, j * p:(j + 1) * p] = powers[k - 1 - j] @ b
    free = np.concatenate([powers[k] @ s.z0 for k in range(1, n + 1)])
    qbar = np.concatenate([np.tile(s.weights.q, n - 1), s.weights.qn])
    zr = np.tile(s.z_ref, n)
    hess = gamma.T @ (qbar[:, None] * gamma) + np.diag(np.tile(s.weights.r, n))
    lin = gamma.T @ (qbar * (free - zr))

    scale = np.diag(s.u_scale)  # c = S u~
    basis = chebyshev.basis(chebyshev.N_POINTS, p)
    lim = s.limits
    eq_rows, ge_rows, ge_b = [], [], []

    def per_move(k: int, row: np.ndarray) -> np.ndarray:
        full = np.zeros(n * p)
        full[k * p:(k + 1) * p] = row @ scale
        return full

    zmin = np.broadcast_to(lim.z_min_mm, (chebyshev.N_POINTS,))
    zmax = np.broadcast_to(lim.z_max_mm, (chebyshev.N_POINTS,))
    for k in range(n):
        eq_rows.append(per_move(k, chebyshev.start_row(p)))
        for i in range(chebyshev.N_POINTS):
            ge_rows += [per_move(k, basis[i]), -per_move(k, basis[i])]
            ge_b += [zmin[i], -zmax[i]]
            if k == 0 and use_prev and lim.max_change_mm is not None:
                ge_rows += [per_move(k, basis[i]), -per_move(k, basis[i])]
                ge_b += [s.z_prev[i] - lim.max_change_mm, -(s.z_prev[i] + lim.max_change_mm)]
        ge_rows.append(-per_move(k, chebyshev.end_row(p)))
        ge_b.append(lim.end_margin_mm)
        for i in range(p):
            e = np.zeros(p)
            e[i] = 1.0
            ge_rows += [per_move(k, e), -per_move(k, e)]
            ge_b += [lim.coeff_min_mm, -lim.coeff_max_mm]
    c_mat = np.vstack(eq_rows + ge_rows).T
    b_vec = np.concatenate([np.zeros(len(eq_rows)), np.asarray(ge_b, dtype=float)])
    u = quadprog.solve_qp(hess, -lin, c_mat, b_vec, meq=len(eq_rows))[0]
    return u.reshape(n, p) * s.u_scale


def test_dense_oracle_respects_the_limits() -> None:
    s = random_system(3, d_z=10, horizon=3)
    coeffs = dense_qp(s)
    z = chebyshev.evaluate(coeffs)
    lim = s.limits
    assert np.all(z >= np.asarray(lim.z_min_mm) - 1e-7) and np.all(z <= lim.z_max_mm + 1e-7)
    assert np.all(np.abs(z[:, 0]) < 1e-7) and np.all(z[:, -1] <= -lim.end_margin_mm + 1e-7)
    assert np.all(np.abs(z[0] - s.z_prev) <= lim.max_change_mm + 1e-7)
