"""Toolpaths as Chebyshev polynomials of the first kind, T0..T4 (docs/method.md, reduction).

A toolpath is z (mm) at 20 points y in 0..120 mm. y maps linearly onto s in [-1, 1]
(s = -1 at the start of the path, where the strip first meets the wheel). The
toolpath a coefficient vector makes is *always* `basis() @ coeffs`: planner,
drivers and plots all call `evaluate`, so the path that was planned is the path
that runs.

T_n(-1) = (-1)^n, so the path starts at z = c0 - c1 + c2 - c3 + c4 (the MPC's h2
makes that 0) and ends at z = sum(c) (g2 makes that negative).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

N_POINTS = 20
N_TERMS = 5
Y_LENGTH_MM = 120.0


def y_grid(n_points: int = N_POINTS, length_mm: float = Y_LENGTH_MM) -> np.ndarray:
    """The y (mm) of the toolpath points, evenly spaced, both ends included."""
    return np.linspace(0.0, length_mm, n_points)


def to_unit(y_mm: np.ndarray, length_mm: float = Y_LENGTH_MM) -> np.ndarray:
    return 2.0 * np.asarray(y_mm, dtype=float) / length_mm - 1.0


def basis_at(s: np.ndarray, n_terms: int = N_TERMS) -> np.ndarray:
    """T_0..T_{n-1} at points s in [-1, 1], by the three-term recurrence (exact for polynomials)."""
    s = np.asarray(s, dtype=float)
    t = np.empty((s.size, n_terms))
    t[:, 0] = 1.0
    if n_terms > 1:
        t[:, 1] = s
    for n in range(2, n_terms):
        t[:, n] = 2.0 * s * t[:, n - 1] - t[:, n - 2]
    return t


@lru_cache(maxsize=8)
def _basis(n_points: int, n_terms: int) -> np.ndarray:
    b = basis_at(to_unit(y_grid(n_points)), n_terms)
    b.setflags(write=False)
    return b


def basis(n_points: int = N_POINTS, n_terms: int = N_TERMS) -> np.ndarray:
    """The (n_points x n_terms) matrix that turns coefficients into z (mm) at the toolpath grid."""
    return _basis(n_points, n_terms)


def evaluate(coeffs: np.ndarray) -> np.ndarray:
    """z (mm) at the 20 grid points for coefficients (..., 5); works on a batch."""
    c = np.asarray(coeffs, dtype=float)
    return c @ basis(N_POINTS, c.shape[-1]).T


def fit(z_mm: np.ndarray, n_terms: int = N_TERMS) -> np.ndarray:
    """Least-squares coefficients of toolpath(s) z (..., 20) in mm."""
    z = np.asarray(z_mm, dtype=float)
    b = basis(z.shape[-1], n_terms)
    flat = z.reshape(-1, z.shape[-1]).T
    coef, *_ = np.linalg.lstsq(b, flat, rcond=None)
    return coef.T.reshape(*z.shape[:-1], n_terms)


def start_row(n_terms: int = N_TERMS) -> np.ndarray:
    """c1 of the paper: T_n(-1); c1 @ coeffs is z at the start of the path."""
    return basis_at(np.array([-1.0]), n_terms)[0]


def end_row(n_terms: int = N_TERMS) -> np.ndarray:
    """T_n(1) = 1: the row whose product with the coefficients is z at the end of the path."""
    return basis_at(np.array([1.0]), n_terms)[0]
