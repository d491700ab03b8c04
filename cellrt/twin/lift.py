"""The twin at run time: numpy only (no torch import, so the runtime starts fast and stays small).

`Twin` is what the runtime, the MPC and the RLS update use; `cellrt.twin.twinfile`
reads and writes it. The network arithmetic here mirrors `cellrt.twin.koopman`
(the torch training model) operation for operation; a test holds them equal to 1e-5.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from cellrt.twin import chebyshev


def _elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


def _silu(x: np.ndarray) -> np.ndarray:
    return x / (1.0 + np.exp(-x))


ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, 0.0),
    "elu": _elu,
    "silu": _silu,
}


def mlp_names(prefix: str, n_hidden: int) -> list[str]:
    """Array names of one residual MLP: w0,b0 .. w{L},b{L} and the linear input->output skip."""
    names = []
    for i in range(n_hidden + 1):
        names += [f"{prefix}_w{i}", f"{prefix}_b{i}"]
    return names + [f"{prefix}_skip"]


def residual_mlp(
    x: np.ndarray, weights: Mapping[str, np.ndarray], prefix: str, n_hidden: int, activation: str
) -> np.ndarray:
    """The residual MLP of the paper's encoder/decoder (same arithmetic as koopman.ResidualMlp).

    h = act(W0 x + b0); each further hidden layer adds its output to h when the widths agree
    (the residual connection); out = W_L h + b_L + S x, where the linear skip S lets the
    network start from (and stay close to) a linear map, which keeps small-data training stable.
    Weights are stored (out, in) as torch does; x is (..., in).
    """
    act = ACTIVATIONS[activation]
    h = act(x @ weights[f"{prefix}_w0"].T + weights[f"{prefix}_b0"])
    for i in range(1, n_hidden):
        a = act(h @ weights[f"{prefix}_w{i}"].T + weights[f"{prefix}_b{i}"])
        h = h + a if a.shape[-1] == h.shape[-1] else a
    out = h @ weights[f"{prefix}_w{n_hidden}"].T + weights[f"{prefix}_b{n_hidden}"]
    return out + x @ weights[f"{prefix}_skip"].T


@dataclass(frozen=True)
class Twin:
    """The digital twin: PCA + Chebyshev reduction, deep Koopman lifting, linear lifted dynamics.

    Units and scaling (what the runtime and the MPC rely on)
    --------------------------------------------------------
    * States: `x_mm` is the midline deflection at the 8 trackers (mm).
      `x_tilde = pca_modes.T @ (x_mm - pca_mean)` are the r = 4 PCA coefficients, in mm.
    * Inputs: `u` IS the vector of Chebyshev coefficients T0..T4 of the toolpath, in mm
      (`chebyshev.fit(z_mm)`; the toolpath is `chebyshev.evaluate(u)`). There is no input
      scaling at run time: the scaler used during training is folded into `B`. `u_scale` is
      all ones and is kept only so that code written as `u = coeffs_mm / twin.u_scale` is right.
      So the paper's constraints apply to `u` as written: h2 `start_row() @ u = 0`,
      g2 `end_row() @ u < 0`, and the RLS prior P0 = 0.001 I_5 is in mm^-2 as in the paper.
    * Lifted state: `z = lift(x_mm)` (d_z = n_obs + r = 256 + 4) is `[psi(x_tilde / x_scale); x_tilde]`:
      the first n_obs entries are the learned observables (dimensionless), the LAST r entries
      are the PCA coefficients in mm (the training scaler is folded into A and B by a diagonal
      similarity, which leaves the eigenvalues of A unchanged). The MPC's Q weights those last r.
    * Dynamics: `z_next = A @ z + B @ u`   (A: d_z x d_z, B: d_z x p; no affine term).
    * Readout: `decode(z)` -> x_mm (8,) through the decoder network on z[:n_obs] (the paper's
      psi^-1, which the one-step and multi-step losses trained); `reduced(z)` = z[-r:] is the
      linear readout of the PCA coefficients (mm) and `reconstruct(x_tilde)` maps those to mm.
    * `predict(x_mm, u)` = decode(A lift(x) + B u); `rollout(x0_mm, U)` steps in z and decodes.
    * Toolpaths: `toolpath(u)` -> z (20,) mm on `cheb_y_mm` (= `cheb_basis @ u`);
      `coeffs(z_mm)` -> u (least squares, `chebyshev.fit`).

    For the MPC: A, B, `lift(target_mm)` for z_r, Q on z (its last r entries are x_tilde in
    mm), u in mm with h2 `chebyshev.start_row() @ u == 0` and g2 `chebyshev.end_row() @ u < 0`.
    For the RLS (`cellrt.twin.rls`): e = lift(x_meas) - A lift(x_prev), regressor u (mm),
    then `twin.with_B(rls.B)`. `spectral_radius` is numpy's, of A (< 1 for a trained twin).
    `header` holds the file's JSON header (config, metrics, data hash, content_sha256).

    Dimensions: n_x = 8, r = 4, p = 5, n_obs = 256, d_z = 260 for the paper's configuration
    (read them from the properties). Everything is float64 numpy; a Twin is immutable —
    `with_B` / `with_A` return copies.
    """

    pca_mean: np.ndarray  # (n_x,) mm
    pca_modes: np.ndarray  # (n_x, r)
    x_scale: np.ndarray  # (r,) training scaler of x_tilde (folded into A, B; used inside lift/decode)
    A: np.ndarray  # (d_z, d_z)
    B: np.ndarray  # (d_z, p), acting on Chebyshev coefficients in mm
    weights: Mapping[str, np.ndarray]  # enc_* and dec_* arrays (out, in)
    hidden_enc: tuple[int, ...]
    hidden_dec: tuple[int, ...]
    activation: str
    cheb_y_mm: np.ndarray = field(default_factory=lambda: chebyshev.y_grid())  # (n_u,)
    cheb_basis: np.ndarray = field(default_factory=lambda: np.array(chebyshev.basis()))  # (n_u, p)
    header: Mapping[str, Any] = field(default_factory=dict)  # config, metrics, data hash, ... (twinfile)

    # --- dimensions ---------------------------------------------------------
    @property
    def n_x(self) -> int:
        return int(self.pca_mean.shape[0])

    @property
    def r(self) -> int:
        return int(self.pca_modes.shape[1])

    @property
    def p(self) -> int:
        return int(self.B.shape[1])

    @property
    def d_z(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_obs(self) -> int:
        return self.d_z - self.r

    @property
    def u_scale(self) -> np.ndarray:
        """Ones: u is the Chebyshev coefficients in mm (the training scaler is folded into B)."""
        return np.ones(self.p)

    @cached_property
    def spectral_radius(self) -> float:
        return float(np.max(np.abs(np.linalg.eigvals(self.A))))

    # --- maps ---------------------------------------------------------------
    def project(self, x_mm: np.ndarray) -> np.ndarray:
        """(..., n_x) mm -> PCA coefficients (..., r) mm."""
        return (np.asarray(x_mm, dtype=float) - self.pca_mean) @ self.pca_modes

    def reconstruct(self, x_tilde: np.ndarray) -> np.ndarray:
        return self.pca_mean + np.asarray(x_tilde, dtype=float) @ self.pca_modes.T

    def lift(self, x_mm: np.ndarray) -> np.ndarray:
        """(..., 8) mm -> z (..., d_z) = [psi(x_tilde / x_scale); x_tilde]."""
        xt = self.project(x_mm)
        psi = residual_mlp(xt / self.x_scale, self.weights, "enc", len(self.hidden_enc), self.activation)
        return np.concatenate([psi, xt], axis=-1)

    def lift_reduced(self, x_tilde: np.ndarray) -> np.ndarray:
        """Lift from PCA coefficients (mm) instead of tracker deflections."""
        xt = np.asarray(x_tilde, dtype=float)
        psi = residual_mlp(xt / self.x_scale, self.weights, "enc", len(self.hidden_enc), self.activation)
        return np.concatenate([psi, xt], axis=-1)

    def decode_reduced(self, z: np.ndarray) -> np.ndarray:
        """z (..., d_z) -> PCA coefficients (..., r) mm, through the decoder (psi^-1)."""
        z = np.asarray(z, dtype=float)
        xs = residual_mlp(z[..., : self.n_obs], self.weights, "dec", len(self.hidden_dec), self.activation)
        return xs * self.x_scale

    def decode(self, z: np.ndarray) -> np.ndarray:
        """z (..., d_z) -> x (..., 8) mm."""
        return self.reconstruct(self.decode_reduced(z))

    def reduced(self, z: np.ndarray) -> np.ndarray:
        """The linear readout: the last r entries of z, PCA coefficients in mm."""
        return np.asarray(z, dtype=float)[..., self.n_obs :]

    def step(self, z: np.ndarray, u: np.ndarray) -> np.ndarray:
        """z_next = A z + B u (works on a batch (..., d_z), (..., p))."""
        return np.asarray(z) @ self.A.T + np.asarray(u) @ self.B.T

    def predict(self, x_mm: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The next shape (mm) after a toolpath with Chebyshev coefficients u (mm)."""
        return self.decode(self.step(self.lift(x_mm), u))

    def rollout(self, x0_mm: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Shapes (..., n, 8) after each of n toolpaths us (..., n, p), stepping in z from lift(x0)."""
        us = np.asarray(us, dtype=float)
        z = self.lift(x0_mm)
        out = []
        for k in range(us.shape[-2]):
            z = self.step(z, us[..., k, :])
            out.append(self.decode(z))
        return np.stack(out, axis=-2)

    def coeffs(self, z_mm: np.ndarray) -> np.ndarray:
        """Chebyshev coefficients (mm) of toolpath(s) z (..., 20) mm."""
        return chebyshev.fit(z_mm, self.p)

    def toolpath(self, u: np.ndarray) -> np.ndarray:
        """z (mm) at the 20 toolpath points for coefficients u (mm)."""
        return np.asarray(u, dtype=float) @ self.cheb_basis.T

    def with_B(self, B: np.ndarray) -> Twin:
        """A copy with another B (after an RLS update); everything else shared."""
        B = np.array(B, dtype=float)
        if B.shape != self.B.shape:
            raise ValueError(f"B must be {self.B.shape}, got {B.shape}")
        return self._replace(A=self.A, B=B)

    def with_A(self, A: np.ndarray) -> Twin:
        A = np.array(A, dtype=float)
        if A.shape != self.A.shape:
            raise ValueError(f"A must be {self.A.shape}, got {A.shape}")
        return self._replace(A=A, B=self.B)

    def _replace(self, A: np.ndarray, B: np.ndarray) -> Twin:
        return Twin(
            pca_mean=self.pca_mean,
            pca_modes=self.pca_modes,
            x_scale=self.x_scale,
            A=A,
            B=B,
            weights=self.weights,
            hidden_enc=self.hidden_enc,
            hidden_dec=self.hidden_dec,
            activation=self.activation,
            cheb_y_mm=self.cheb_y_mm,
            cheb_basis=self.cheb_basis,
            header=self.header,
        )
