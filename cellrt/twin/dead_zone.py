"""The twin's "local" input: the toolpath's part beyond a forming threshold that rises where the strip was formed.

Under the wheel a point of the strip yields only where the toolpath goes deeper there than that
point's threshold, and a point that yielded hardens: its threshold rises with what it formed. So
one threshold for the whole toolpath (the "scaled" input, cellrt/threshold.py) is wrong after the
first big passes: a late correction whose deepest point lies where the strip was formed less forms
several times what a threshold fitted to the earlier passes predicts. The local input is, point by
point of the 20-point toolpath z(y),

    e_k(y) = sign(z_k(y)) max(|z_k(y)| - T_k(y), 0),   T_k(y) = T_0 + eta H_k(y),
    H_k(y) = sum_{j<k} |e_j(y)|                          (the part's hardening memory, mm)

and the twin's input is the Chebyshev fit of e_k (5 coefficients, mm). T_0 is the threshold of a
fresh strip (the lot's yield), eta how much a point's threshold rises per mm it was formed. On the
surrogate (fakes/plant.py) the return mapping gives eta = h (1/(1+h) + 1/(1+h)^2) ~ 0.11 for two
passes a cycle; measured as a predictor on held-out DOEs, eta = 0.1 gives the least error.

Everything is a function of the part's applied toolpaths, so training (per part, in cycle order),
the controller, replay and resume compute the same inputs. The map from coefficients to input is
piecewise linear: on the set of points beyond their threshold it is M c + o (`linearize`), which
is how the planner plans the toolpath that runs (cellrt/cycle/controller.py).

No imports from outside the twin package: training uses this module, and so does the controller.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from cellrt.twin import chebyshev


@dataclass(frozen=True)
class InputModel:
    """What a twin's input is, from its training config (the twin file's header)."""

    kind: str  # "raw": the toolpath; "scaled": one threshold (cellrt/threshold.py); "local": this module
    threshold_mm: float = 0.0  # the fresh strip's threshold the inputs were computed beyond
    hardening: float = 0.0  # eta of "local"

    @classmethod
    def of(cls, header: Any) -> InputModel:
        config = header.get("config") if isinstance(header, dict) else None
        config = config if isinstance(config, dict) else {}

        def number(key: str) -> float:
            v = config.get(key, 0.0)
            return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else 0.0

        t = number("input_threshold_mm")
        if t <= 0.0:
            return cls("raw")
        kind = "local" if config.get("input_model") == "local" else "scaled"
        return cls(kind, t, number("input_hardening") if kind == "local" else 0.0)


@lru_cache(maxsize=4)
def _projection(n_points: int, n_terms: int) -> np.ndarray:
    """The least-squares fit as a matrix: coefficients = P z (n_terms x n_points)."""
    p = np.linalg.pinv(chebyshev.basis(n_points, n_terms))
    p.setflags(write=False)
    return p


def excess(z_mm: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """The signed part of each toolpath point beyond its threshold (0 inside the dead zone)."""
    z = np.asarray(z_mm, dtype=float)
    return np.sign(z) * np.maximum(np.abs(z) - thresholds_mm, 0.0)


def thresholds(toolpaths_mm: np.ndarray, base_mm: float | np.ndarray, hardening: float) -> np.ndarray:
    """T(y) after the given toolpaths ran on a fresh strip, in order: (..., n, 20) -> (..., 20).

    `base_mm` may be an array (...,) of fresh-strip thresholds: one history, many candidates."""
    u = np.asarray(toolpaths_mm, dtype=float)
    base = np.asarray(base_mm, dtype=float)[..., None]
    t = np.broadcast_to(base, (*np.broadcast_shapes(base.shape[:-1], u.shape[:-2]), u.shape[-1])).copy()
    for k in range(u.shape[-2]):
        t += hardening * np.maximum(np.abs(u[..., k, :]) - t, 0.0)
    return t


def part_inputs(toolpaths_mm: np.ndarray, base_mm: float | np.ndarray, hardening: float,
                n_terms: int = chebyshev.N_TERMS) -> np.ndarray:
    """The twin's inputs of one part's toolpaths in cycle order: (..., n, 20) -> (..., n, n_terms).

    Works on a batch of parts (each with its own fresh strip) and on an array of candidate
    `base_mm` (...,) for one part."""
    u = np.asarray(toolpaths_mm, dtype=float)
    base = np.asarray(base_mm, dtype=float)[..., None]
    t = np.broadcast_to(base, (*np.broadcast_shapes(base.shape[:-1], u.shape[:-2]), u.shape[-1])).copy()
    proj = _projection(u.shape[-1], n_terms)
    out = np.empty((*t.shape[:-1], u.shape[-2], n_terms))
    for k in range(u.shape[-2]):
        e = excess(u[..., k, :], t)
        out[..., k, :] = e @ proj.T
        t += hardening * np.abs(e)
    return out


def effective(coeffs_mm: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """The twin's input for the toolpath of Chebyshev coefficients `coeffs_mm`, given T(y)."""
    c = np.asarray(coeffs_mm, dtype=float)
    z = chebyshev.evaluate(c)
    return excess(z, thresholds_mm) @ _projection(z.shape[-1], c.shape[-1]).T


def active(coeffs_mm: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """Which toolpath points go beyond their threshold (20,) bool."""
    return np.abs(chebyshev.evaluate(np.asarray(coeffs_mm, dtype=float))) > thresholds_mm


def linearize(coeffs_mm: np.ndarray, thresholds_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, o) with effective(c') = M c' + o for every c' whose points beyond their threshold, and
    the signs there, are those of `coeffs_mm` (exact on that piece of the piecewise-linear map)."""
    c = np.asarray(coeffs_mm, dtype=float)
    phi = chebyshev.basis(chebyshev.N_POINTS, c.shape[-1])
    proj = _projection(chebyshev.N_POINTS, c.shape[-1])
    z = phi @ c
    on = (np.abs(z) > thresholds_mm).astype(float)
    m = proj @ (on[:, None] * phi)
    o = -proj @ (on * np.sign(z) * thresholds_mm)
    return m, o


__all__ = ["InputModel", "active", "effective", "excess", "linearize", "part_inputs", "thresholds"]
