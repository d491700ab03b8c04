"""OSQP as the planner uses it: its settings for the condensed form, and reading its status."""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

# OSQP settings of the condensed form (its eps comes from DEFAULT_EPS_STAGES; the sparse form has
# its own, cellrt.planning.sparse.SPARSE_OSQP).
DEFAULT_OSQP: dict[str, Any] = {
    "eps_abs": 1e-6,
    "eps_rel": 1e-6,
    "max_iter": 20000,
    "polishing": True,
    "polish_refine_iter": 5,
    "warm_starting": True,
    "verbose": False,
}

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
