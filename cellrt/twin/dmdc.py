"""The linear baseline: DMD with control on the PCA states (least squares x~' = A x~ + B u).

Same reduction as the deep twin (PCA coefficients in mm, Chebyshev coefficients in mm),
no lifting: if the deep twin does not beat this on validation data, its lifting is not
earning its keep.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Dmdc:
    A: np.ndarray  # (r, r)
    B: np.ndarray  # (r, p)

    def step(self, xt: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(xt) @ self.A.T + np.asarray(u) @ self.B.T

    def rollout(self, xt0: np.ndarray, us: np.ndarray) -> np.ndarray:
        """(..., r), (..., n, p) -> (..., n, r)."""
        x = np.asarray(xt0, dtype=float)
        out = []
        for k in range(us.shape[-2]):
            x = self.step(x, us[..., k, :])
            out.append(x)
        return np.stack(out, axis=-2)

    @property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))


def fit(xt: np.ndarray, us: np.ndarray, ridge: float = 1e-8) -> Dmdc:
    """xt (parts, N+1, r) PCA coefficients, us (parts, N, p) -> least-squares A, B.

    A tiny ridge (relative to the data's scale) keeps the solve defined when an input
    coefficient never varies in the training set (e.g. a DOE that fixes T4).
    """
    x0 = xt[:, :-1].reshape(-1, xt.shape[-1])
    x1 = xt[:, 1:].reshape(-1, xt.shape[-1])
    u = us.reshape(-1, us.shape[-1])
    reg = np.hstack([x0, u])  # (m, r + p)
    gram = reg.T @ reg
    gram += ridge * max(float(np.trace(gram)), 1.0) * np.eye(gram.shape[0])
    theta = np.linalg.solve(gram, reg.T @ x1).T  # (r, r + p)
    r = xt.shape[-1]
    return Dmdc(A=theta[:, :r].copy(), B=theta[:, r:].copy())
