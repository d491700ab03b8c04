"""PCA (proper orthogonal decomposition) of deflection snapshots (docs/method.md, reduction).

A snapshot is the strip's midline deflection at the 8 trackers (mm). The PCA is
fitted by an SVD of the *centred* snapshot matrix; the mean is kept explicitly
and is part of the model, so

    x_tilde = modes.T @ (x - mean)        (project, mm: the modes are orthonormal)
    x       = mean + modes @ x_tilde      (reconstruct)

The coefficients are therefore in mm too.

Centring is a choice (`center`), and the twin's default is NOT to centre (mean = 0,
an "uncentred POD"): the twin's dynamics z' = A z + B u have no affine term, and the
physical fixed point — a flat strip stays flat without a toolpath — is x = 0, u = 0. With
a centred PCA that fixed point moves to x_tilde = -modes.T @ mean, and a linear model
would need a constant input to stay there (DMDc on centred coordinates loses several
tenths of a mm to exactly this). Uncentred, "variance explained" is the fraction of
the snapshots' energy about 0 that the modes carry. The mean is stored either way.

The sign of each mode is fixed
(largest-magnitude entry positive) so that the same data give the same modes on
every LAPACK build; otherwise a re-trained twin could flip the meaning of x_tilde.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cellrt.errors import BadInput


@dataclass(frozen=True)
class Pca:
    mean: np.ndarray  # (n,) mm
    modes: np.ndarray  # (n, r), orthonormal columns
    singular_values: np.ndarray  # (min(m, n),) of the (centred) data, all of them (for the variance figures)

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[1])

    @property
    def variance_explained(self) -> float:
        """Fraction of the (centred) snapshots' variance (energy, if uncentred) that the r modes carry."""
        s2 = self.singular_values**2
        total = float(s2.sum())
        return float(s2[: self.n_modes].sum() / total) if total > 0 else 1.0

    @property
    def variance_ratios(self) -> np.ndarray:
        s2 = self.singular_values**2
        total = float(s2.sum())
        return s2 / total if total > 0 else np.zeros_like(s2)

    def project(self, x_mm: np.ndarray) -> np.ndarray:
        """(..., n) mm -> (..., r) coefficients (mm)."""
        return (np.asarray(x_mm, dtype=float) - self.mean) @ self.modes

    def reconstruct(self, coeffs: np.ndarray) -> np.ndarray:
        """(..., r) coefficients -> (..., n) mm."""
        return self.mean + np.asarray(coeffs, dtype=float) @ self.modes.T


def fit(snapshots_mm: np.ndarray, n_modes: int = 4, center: bool = True) -> Pca:
    """PCA of snapshots (m, n) (or (..., n), flattened over the leading axes); see `center` above."""
    x = np.asarray(snapshots_mm, dtype=float)
    x = x.reshape(-1, x.shape[-1])
    m, n = x.shape
    if not 1 <= n_modes <= n:
        raise BadInput("pca", f"n_modes must be between 1 and {n}, got {n_modes}")
    if m < 2:
        raise BadInput("pca", f"needs at least 2 snapshots, got {m}")
    mean = x.mean(axis=0) if center else np.zeros(n)
    _, s, vt = np.linalg.svd(x - mean, full_matrices=False)
    modes = vt[:n_modes].T.copy()
    if modes.shape[1] < n_modes:  # fewer snapshots than modes: pad with an orthonormal complement
        q, _ = np.linalg.qr(np.hstack([modes, np.eye(n)]))
        modes = q[:, :n_modes]
    # Deterministic sign: the largest-magnitude entry of each mode is positive.
    idx = np.argmax(np.abs(modes), axis=0)
    signs = np.sign(modes[idx, np.arange(n_modes)])
    signs[signs == 0] = 1.0
    modes = modes * signs
    return Pca(mean=mean, modes=modes, singular_values=s)
