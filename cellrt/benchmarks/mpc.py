"""MPC benchmark: the condensed QP (production) against the paper's sparse form, in one run.

Paper size: d_z = 260, p = 5, N = 6. A is random with spectral radius 0.95, B random; the target is
the equilibrium of a toolpath far deeper than the envelope, so the envelope, g2 and the change
bound bind. The "plant" is the model with a weaker B (0.8 B, as the paper found the real input weaker
than identified) plus process noise, run as jobs of 6 cycles; each solve is the receding-horizon
re-plan after a measured cycle, warm-started from the previous plan shifted by one move.

Figures (production: the condensed QP on its default solver, DAQP; baseline in the same run: the
same closed loops, same noise, on OSQP):
  condensed_solve_ms          median wall time of CondensedMpc.solve (free response, q, bounds,
                              the solver, KKT check, predictions), 200 warm-started solves
  condensed_solver_ms         median of the solver's own run time in those solves
  condensed_iterations        median active-set iterations in those solves
  condensed_cold_solve_ms     median over 20 solves started from nothing (how the runtime solves)
  condensed_fallbacks         solves where DAQP's answer was not a verified optimum (OSQP took over)
  recondense_ms               median of set_b (RLS changed B: A^j B, H)
  update_recondense_solve_ms  median of an RLS update of B + set_b + solve
  osqp_condensed_solve_ms, osqp_condensed_iterations, osqp_condensed_cold_solve_ms,
  osqp_update_recondense_solve_ms     the same on OSQP (ADMM stages + polish)
  solver_speedup_x            osqp_condensed_solve_ms / condensed_solve_ms
  sparse_solve_ms             median of SparseMpc.solve (1590 variables, OSQP, polish) on 3 states
  speedup_x                   sparse_solve_ms / condensed_solve_ms
  paper_speedup_x             806.7 ms (the paper's sparse solve, AMD 3975WX) / condensed_solve_ms
  max_abs_du                  max |u~_condensed - u~_sparse| over the horizon (model units)
  max_abs_du_osqp             the same for the condensed form on OSQP
  max_abs_dcoeff_mm           max |coeffs_condensed - coeffs_sparse| in mm
  blas_threads                OpenBLAS threads during the run (0 = could not be limited)

OpenBLAS is limited to one thread inside this benchmark only: on a shared 2-core machine its
threaded mat-vecs (the free response) jitter by more than they gain. threadpoolctl is used if it is
installed, else the thread count is set through ctypes on the OpenBLAS libraries that are loaded.
"""

from __future__ import annotations

import contextlib
import ctypes
import time
from collections.abc import Callable, Iterator

import numpy as np

from cellrt.planning import DEFAULT_SOLVER, SOLVERS, CondensedMpc, MpcLimits
from cellrt.planning.sparse import SparseMpc
from cellrt.twin import chebyshev

SEED = 20251113
D_Z, P, HORIZON = 260, 5, 6
PAPER_SPARSE_MS = 806.7
N_SOLVES = 200
N_COLD = 20
N_UPDATES = 50
N_SPARSE = 3
RLS_LAMBDA = 0.9
RLS_P0 = 1e-3


@contextlib.contextmanager
def blas_threads(n: int) -> Iterator[int]:
    """Limit OpenBLAS to n threads inside the block; yields the count set (0 if it could not be)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=n, user_api="blas"):
            yield n
        return
    setters: list[tuple[Callable[[int], None], int]] = []
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line}
    except OSError:
        paths = set()
    for path in sorted(paths):
        lib = ctypes.CDLL(path)
        for prefix in ("scipy_openblas", "openblas"):
            for suffix in ("64_", "_64_", ""):
                set_fn = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                get_fn = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                if set_fn is not None and get_fn is not None:
                    setters.append((set_fn, int(get_fn())))
                    break
            else:
                continue
            break
    for set_fn, _ in setters:
        set_fn(n)
    try:
        yield n if setters else 0
    finally:
        for set_fn, before in setters:
            set_fn(before)


def _system(rng: np.random.Generator) -> dict:
    a = rng.standard_normal((D_Z, D_Z)) / np.sqrt(D_Z)
    a *= 0.95 / np.max(np.abs(np.linalg.eigvals(a)))
    b = 0.05 * rng.standard_normal((D_Z, P))
    u_scale = np.array([10.0, 10.0, 5.0, 5.0, 2.0])
    c_far = np.array([0.0, -45.0, 8.0, 3.0, -2.0])
    c_far[0] = -c_far[1:] @ chebyshev.start_row()[1:]  # on h2; ends at -84 mm, the envelope stops at -30
    z_ref = np.linalg.solve(np.eye(D_Z) - a, b @ (c_far / u_scale))
    limits = MpcLimits(z_min_mm=-30.0, z_max_mm=5.0, coeff_min_mm=-40.0, coeff_max_mm=40.0,
                       end_margin_mm=0.5, max_change_mm=8.0)
    return {"a": a, "b": b, "u_scale": u_scale, "z_ref": z_ref, "limits": limits}


def _rls(b: np.ndarray, p_cov: np.ndarray, u: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's RLS step on B (docs/method.md): regressor u~ (5), residual e = z* - A z."""
    pu = p_cov @ u
    denom = RLS_LAMBDA + u @ pu
    k = pu / denom
    p_new = (p_cov - np.outer(pu, pu) / denom) / RLS_LAMBDA
    return b + np.outer(e - b @ u, k), p_new


def run(report: Callable[[str], None]) -> dict[str, float]:
    with blas_threads(1) as threads:
        figures = _run(report)
    figures["blas_threads"] = threads
    return figures


def _receding(ctl: CondensedMpc, sysd: dict, rng: np.random.Generator) -> dict:
    """N_SOLVES warm-started receding-horizon solves in jobs of HORIZON cycles, and N_COLD cold ones."""
    a, z_ref = sysd["a"], sysd["z_ref"]
    b_plant = 0.8 * sysd["b"]
    solve_ms, solver_ms, iters, states, fallbacks = [], [], [], [], 0
    z = z_prev = None
    for t in range(N_SOLVES):
        if t % HORIZON == 0:  # a new job: a fresh flat-ish strip, no previous toolpath
            z, z_prev = 0.1 * rng.standard_normal(D_Z), None
        res = ctl.solve(z, z_ref, z_prev_mm=z_prev)
        solve_ms.append(res.solve_ms)
        solver_ms.append(res.solver_ms)
        iters.append(res.iterations)
        fallbacks += bool(res.fallback)
        if len(states) < N_SPARSE and t % HORIZON == 2:
            states.append((z.copy(), None if z_prev is None else z_prev.copy()))
        z = a @ z + b_plant @ res.u_model[0] + 0.02 * rng.standard_normal(D_Z)
        z_prev = res.first_toolpath_mm
    cold_ms = []
    for z0, zp in states * (N_COLD // len(states) + 1):
        cold_ms.append(ctl.solve(z0, z_ref, z_prev_mm=zp, warm_start=False).solve_ms)
        if len(cold_ms) == N_COLD:
            break
    return {"solve_ms": solve_ms, "solver_ms": solver_ms, "iters": iters, "states": states,
            "cold_ms": cold_ms, "fallbacks": fallbacks}


def _updates(ctl: CondensedMpc, sysd: dict, rng: np.random.Generator) -> tuple[list[float], list[float]]:
    """RLS changes B after each cycle: re-condense (only B changes) and solve."""
    a, b, z_ref = sysd["a"], sysd["b"], sysd["z_ref"]
    b_plant = 0.8 * b
    b_model, p_cov = b.copy(), RLS_P0 * np.eye(P)
    z, z_prev = 0.1 * rng.standard_normal(D_Z), None
    res = ctl.solve(z, z_ref)
    update_ms, recondense_ms = [], []
    for t in range(N_UPDATES):
        u = res.u_model[0]
        z_next = a @ z + b_plant @ u + 0.02 * rng.standard_normal(D_Z)
        z_prev = res.first_toolpath_mm
        t0 = time.perf_counter()
        b_model, p_cov = _rls(b_model, p_cov, u, z_next - a @ z)
        t1 = time.perf_counter()
        ctl.set_b(b_model)
        t2 = time.perf_counter()
        res = ctl.solve(z_next, z_ref, z_prev_mm=z_prev)
        update_ms.append((time.perf_counter() - t0) * 1e3)
        recondense_ms.append((t2 - t1) * 1e3)
        z = z_next if (t + 1) % HORIZON else 0.1 * rng.standard_normal(D_Z)
    return update_ms, recondense_ms


def _run(report: Callable[[str], None]) -> dict[str, float]:
    sysd = _system(np.random.default_rng(SEED))
    a, b = sysd["a"], sysd["b"]
    kw = {"horizon": HORIZON, "limits": sysd["limits"], "u_scale": sysd["u_scale"]}
    # The same closed loops (same noise) on the production solver and on OSQP, the baseline.
    loops, updates = {}, {}
    for solver in SOLVERS:
        report(f"bench mpc: {N_SOLVES} warm-started + {N_COLD} cold condensed solves on {solver}")
        loops[solver] = _receding(CondensedMpc(a, b, solver=solver, **kw), sysd, np.random.default_rng(SEED + 1))
        report(f"bench mpc: {N_UPDATES} RLS updates + re-condense + solve on {solver}")
        updates[solver] = _updates(CondensedMpc(a, b, solver=solver, **kw), sysd, np.random.default_rng(SEED + 2))

    # The paper's sparse form on the same states with the same model; the answers must agree.
    report(f"bench mpc: {N_SPARSE} sparse solves (1590 variables)")
    sparse = SparseMpc(a, b, **kw)
    checks = {solver: CondensedMpc(a, b, solver=solver, **kw) for solver in SOLVERS}
    sparse_ms, du, dc = [], dict.fromkeys(SOLVERS, 0.0), 0.0
    for z0, zp in loops[DEFAULT_SOLVER]["states"]:
        rs = sparse.solve(z0, sysd["z_ref"], z_prev_mm=zp)
        sparse_ms.append(rs.solve_ms)
        for solver, check in checks.items():
            rc = check.solve(z0, sysd["z_ref"], z_prev_mm=zp, warm_start=False)
            du[solver] = max(du[solver], float(np.max(np.abs(rc.u_model - rs.u_model))))
            if solver == DEFAULT_SOLVER:
                dc = max(dc, float(np.max(np.abs(rc.coeffs_mm - rs.coeffs_mm))))

    prod, base = loops[DEFAULT_SOLVER], loops["osqp"]
    condensed = float(np.median(prod["solve_ms"]))
    osqp_condensed = float(np.median(base["solve_ms"]))
    sparse_med = float(np.median(sparse_ms))
    return {
        "condensed_solve_ms": condensed,
        "condensed_solver_ms": float(np.median(prod["solver_ms"])),
        "condensed_iterations": float(np.median(prod["iters"])),
        "condensed_cold_solve_ms": float(np.median(prod["cold_ms"])),
        "condensed_fallbacks": prod["fallbacks"],
        "recondense_ms": float(np.median(updates[DEFAULT_SOLVER][1])),
        "update_recondense_solve_ms": float(np.median(updates[DEFAULT_SOLVER][0])),
        "osqp_condensed_solve_ms": osqp_condensed,
        "osqp_condensed_iterations": float(np.median(base["iters"])),
        "osqp_condensed_cold_solve_ms": float(np.median(base["cold_ms"])),
        "osqp_update_recondense_solve_ms": float(np.median(updates["osqp"][0])),
        "solver_speedup_x": osqp_condensed / condensed,
        "sparse_solve_ms": sparse_med,
        "speedup_x": sparse_med / condensed,
        "paper_speedup_x": PAPER_SPARSE_MS / condensed,
        "max_abs_du": du[DEFAULT_SOLVER],
        "max_abs_du_osqp": du["osqp"],
        "max_abs_dcoeff_mm": dc,
    }
