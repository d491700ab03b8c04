"""The condensed MPC against the paper's sparse form and an independent dense QP (quadprog)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_mpc_systems import dense_qp, random_system, stable

from cellrt.errors import BadInput
from cellrt.planning import (
    SOLVERS,
    CondensedMpc,
    MpcError,
    MpcInfeasible,
    MpcLimits,
    MpcWeights,
    paper_weights,
    reduction_matrix,
)
from cellrt.planning.sparse import SparseMpc
from cellrt.twin import chebyshev

# The sparse oracle at settings that converged and polished on every random system tried (see
# cellrt.planning.sparse.SPARSE_OSQP): its answer should be exact, so any difference is the condensed form's.
ORACLE = {"eps_abs": 1e-7, "eps_rel": 1e-7, "rho": 0.1, "adaptive_rho": False}


def build(s, cls=CondensedMpc, **kw):
    if cls is SparseMpc:
        kw.setdefault("osqp_settings", ORACLE)
    return cls(s.a, s.b, horizon=s.horizon, limits=s.limits, weights=s.weights, u_scale=s.u_scale, **kw)


def assert_within_limits(res, s, use_prev: bool = True, tol: float = 1e-7) -> None:
    """Every limit, checked on the toolpath the coefficients make (basis() @ coeffs), at all 20 points."""
    lim = s.limits
    z = chebyshev.evaluate(res.coeffs_mm)
    np.testing.assert_allclose(res.toolpaths_mm, z, atol=1e-12)
    assert np.all(z >= np.asarray(lim.z_min_mm) - tol), "below the envelope"
    assert np.all(z <= np.asarray(lim.z_max_mm) + tol), "above the envelope"
    assert np.all(z[:, -1] <= -lim.end_margin_mm + tol), "g2"
    assert np.all(res.coeffs_mm >= lim.coeff_min_mm - tol) and np.all(res.coeffs_mm <= lim.coeff_max_mm + tol)
    if use_prev:
        assert np.all(np.abs(z[0] - s.z_prev) <= lim.max_change_mm + tol), "change bound"


def test_reduction_matrix_makes_h2_exact() -> None:
    for p in (2, 3, 5, 7):
        e = reduction_matrix(p)
        assert np.all(chebyshev.start_row(p) @ e == 0.0)
        assert set(np.unique(e)) <= {-1.0, 0.0, 1.0}


def test_paper_weights() -> None:
    w = paper_weights(260)
    assert w.q.shape == (260,) and np.all(w.q[:256] == 1.0)
    np.testing.assert_array_equal(w.q[-4:], [20.0, 10.0, 10.0, 1.0])
    np.testing.assert_allclose(w.qn, 0.1 * w.q)
    np.testing.assert_array_equal(w.r, np.full(5, 1e-5))


# derandomize: the same examples on every run, so CI is reproducible (OSQP on the sparse form is an
# iterative method with its own failure modes; a new example must not fail a build at random).
@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), d_z=st.integers(12, 40), horizon=st.integers(1, 6),
       use_prev=st.booleans(), solver=st.sampled_from(SOLVERS))
def test_condensed_equals_sparse_equals_quadprog(seed: int, d_z: int, horizon: int, use_prev: bool,
                                                  solver: str) -> None:
    s = random_system(seed, d_z, horizon)
    prev = s.z_prev if use_prev else None
    rc = build(s, solver=solver).solve(s.z0, s.z_ref, z_prev_mm=prev)
    assert rc.solver == solver and not rc.fallback
    rs = build(s, SparseMpc).solve(s.z0, s.z_ref, z_prev_mm=prev)
    coeffs_qp = dense_qp(s, use_prev)
    assert rc.status == "solved" and rs.status == "solved" and rs.polished
    assert rc.kkt_residual < 1e-9  # the condensed answer is a verified exact optimum
    np.testing.assert_allclose(rc.coeffs_mm, coeffs_qp, atol=1e-6, rtol=0)
    np.testing.assert_allclose(rc.coeffs_mm, rs.coeffs_mm, atol=1e-6, rtol=0)
    np.testing.assert_allclose(rc.u_model, rs.u_model, atol=1e-6, rtol=0)
    np.testing.assert_allclose(rc.z_pred, rs.z_pred, atol=1e-6, rtol=0)
    assert rc.objective == pytest.approx(rs.objective, rel=1e-8)
    assert_within_limits(rc, s, use_prev)
    # h2 exactly: every planned path starts at z = 0 to rounding, whatever the solver's tolerance.
    assert np.max(np.abs(rc.coeffs_mm @ chebyshev.start_row())) <= 1e-12 * (1 + np.abs(rc.coeffs_mm).max())
    assert np.max(np.abs(rc.toolpaths_mm[:, 0])) <= 1e-12 * (1 + np.abs(rc.coeffs_mm).max())
    # Some limit other than h2 binds, or the test would not test the constraints.
    z = rc.toolpaths_mm
    lim = s.limits
    binding = (np.isclose(z, np.asarray(lim.z_min_mm), atol=1e-6).any()
               or np.isclose(z, lim.z_max_mm, atol=1e-6).any()
               or np.isclose(z[:, -1], -lim.end_margin_mm, atol=1e-6).any()
               or np.isclose(np.abs(rc.coeffs_mm), lim.coeff_max_mm, atol=1e-6).any()
               or (use_prev and np.isclose(np.abs(z[0] - s.z_prev), lim.max_change_mm, atol=1e-6).any()))
    assert binding


def test_an_optimum_with_no_active_row_is_exact_too() -> None:
    """OSQP skips polish when nothing is active; the controller then solves P x = -q itself."""
    s = random_system(9, 14, 3)
    wide = MpcLimits(z_min_mm=-1e4, z_max_mm=1e4, end_margin_mm=None)
    ctl = CondensedMpc(s.a, s.b, horizon=3, limits=wide, u_scale=s.u_scale, solver="osqp")
    res = ctl.solve(s.z0, 0.01 * s.z_ref)
    assert res.kkt_residual < 1e-12 and res.stages == 1
    sparse = SparseMpc(s.a, s.b, horizon=3, limits=wide, u_scale=s.u_scale, osqp_settings=ORACLE)
    np.testing.assert_allclose(res.coeffs_mm, sparse.solve(s.z0, 0.01 * s.z_ref).coeffs_mm, atol=1e-6)


def test_h2_exact_even_at_a_loose_tolerance() -> None:
    s = random_system(11, 20, 6)
    res = build(s, solver="osqp", eps_stages=(1e-1,)).solve(s.z0, s.z_ref)
    assert np.all(np.abs(res.toolpaths_mm[:, 0]) <= 1e-13 * np.abs(res.coeffs_mm).max())


@pytest.mark.parametrize("solver", SOLVERS)
def test_predictions_are_the_model_rollout_and_c_out_maps_them(solver: str) -> None:
    s = random_system(5, 12, 4)
    rng = np.random.default_rng(0)
    c_out, c0 = rng.standard_normal((8, 12)), rng.standard_normal(8)
    res = build(s, c_out=c_out, c0_out=c0, solver=solver).solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    assert res.z_pred.shape == (5, 12) and res.coeffs_mm.shape == (4, 5) and res.toolpaths_mm.shape == (4, 20)
    np.testing.assert_array_equal(res.z_pred[0], s.z0)
    for k in range(4):
        np.testing.assert_allclose(res.z_pred[k + 1], s.a @ res.z_pred[k] + s.b @ res.u_model[k], atol=1e-10)
    np.testing.assert_allclose(res.u_model, res.coeffs_mm / s.u_scale)
    np.testing.assert_allclose(res.y_pred, res.z_pred @ c_out.T + c0, atol=1e-12)
    e = res.z_pred - s.z_ref
    j = sum(e[k] @ (s.weights.q * e[k]) + res.u_model[k] @ (s.weights.r * res.u_model[k]) for k in range(4))
    j += e[4] @ (s.weights.qn * e[4])
    assert res.objective == pytest.approx(j, rel=1e-12)
    assert res.solve_ms > res.solver_ms > 0 and res.iterations > 0 and res.solver == solver
    assert res.polished == (solver == "osqp")  # DAQP's active-set answer needs no polish


def test_u_scale_is_a_change_of_units_only() -> None:
    """(B S, u_scale S, R S^2) on coefficients in mm is the same problem as (B, 1, R)."""
    s = random_system(8, 14, 5)
    plain = CondensedMpc(s.a, s.b, horizon=5, limits=s.limits, weights=s.weights)
    sc = np.array([2.0, 0.5, 4.0, 1.5, 8.0])
    w = MpcWeights(q=s.weights.q, qn=s.weights.qn, r=s.weights.r * sc**2)
    scaled = CondensedMpc(s.a, s.b * sc, horizon=5, limits=s.limits, weights=w, u_scale=sc)
    r1 = plain.solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    r2 = scaled.solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    np.testing.assert_allclose(r1.coeffs_mm, r2.coeffs_mm, atol=1e-7)
    np.testing.assert_allclose(r2.u_model * sc, r2.coeffs_mm)


@pytest.mark.parametrize("solver", SOLVERS)
def test_set_b_recondenses_like_a_fresh_controller(solver: str) -> None:
    s = random_system(21, 18, 6)
    ctl = build(s, solver=solver)
    ctl.solve(s.z0, s.z_ref)
    u = np.array([1.0, -0.5, 0.2, 0.3, -0.1])
    b2 = s.b + np.outer(np.random.default_rng(1).standard_normal(18) * 0.02, u)  # a rank-1 RLS-like change
    ctl.set_b(b2)
    s.b = b2
    r_updated = ctl.solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    r_fresh = build(s).solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    r_sparse = build(s, SparseMpc).solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    np.testing.assert_allclose(r_updated.coeffs_mm, r_fresh.coeffs_mm, atol=1e-9)
    np.testing.assert_allclose(r_updated.coeffs_mm, r_sparse.coeffs_mm, atol=1e-6)


@pytest.mark.parametrize("solver", SOLVERS)
def test_warm_and_cold_starts_agree(solver: str) -> None:
    s = random_system(2, 16, 6)
    ctl = build(s, solver=solver)
    z = s.z0
    for _ in range(4):
        warm = ctl.solve(z, s.z_ref, z_prev_mm=s.z_prev)
        cold = build(s, solver=solver).solve(z, s.z_ref, z_prev_mm=s.z_prev, warm_start=False)
        np.testing.assert_allclose(warm.coeffs_mm, cold.coeffs_mm, atol=1e-9)
        z = s.a @ z + s.b @ warm.u_model[0]


def test_receding_horizon_drives_a_known_system_to_a_reachable_target() -> None:
    """Closed loop on the model itself: apply only the first move, measure, re-plan."""
    rng = np.random.default_rng(7)
    d_z, p = 12, 5
    a = stable(rng, d_z, 0.8)
    b = 0.2 * rng.standard_normal((d_z, p))
    limits = MpcLimits(z_min_mm=-30.0, z_max_mm=5.0, coeff_min_mm=-40, coeff_max_mm=40,
                       end_margin_mm=0.5, max_change_mm=6.0)
    c_target = np.array([-6.0, -5.0, 1.0, 0.0, 0.0])  # starts at 0, ends at -10 mm, inside the envelope
    assert abs(c_target @ chebyshev.start_row()) < 1e-15
    z_ref = np.linalg.solve(np.eye(d_z) - a, b @ c_target)  # the equilibrium of repeating c_target
    ctl = CondensedMpc(a, b, limits=limits)
    z, z_prev = np.zeros(d_z), np.zeros(20)
    errors = []
    for _cycle in range(25):
        res = ctl.solve(z, z_ref, z_prev_mm=z_prev)
        first = res.first_coeffs_mm
        np.testing.assert_allclose(res.z_pred[1], a @ z + b @ first, atol=1e-10)  # what is applied is row 0
        z = a @ z + b @ first
        z_prev = res.first_toolpath_mm
        errors.append(np.max(np.abs(z - z_ref)))
    assert errors[-1] < 1e-3 * np.max(np.abs(z_ref))
    assert errors[-1] < errors[0]
    np.testing.assert_allclose(first, c_target, atol=1e-2)


def test_one_solve_at_paper_size() -> None:
    """d_z = 260, p = 5, N = 6: condensed == sparse (1590 variables) to 1e-6."""
    rng = np.random.default_rng(260)
    d_z = 260
    a = stable(rng, d_z, 0.95)
    b = 0.05 * rng.standard_normal((d_z, 5))
    limits = MpcLimits(z_min_mm=-30.0, z_max_mm=5.0, coeff_min_mm=-25, coeff_max_mm=25,
                       end_margin_mm=0.5, max_change_mm=8.0)
    z0, z_ref = 0.5 * rng.standard_normal(d_z), 2.0 * rng.standard_normal(d_z)
    u_scale = np.array([10.0, 10.0, 5.0, 5.0, 2.0])
    prev = chebyshev.evaluate(np.array([-2.0, -2.0, 0, 0, 0]))
    rc = CondensedMpc(a, b, limits=limits, u_scale=u_scale).solve(z0, z_ref, z_prev_mm=prev)
    rs = SparseMpc(a, b, limits=limits, u_scale=u_scale).solve(z0, z_ref, z_prev_mm=prev)
    assert rc.coeffs_mm.shape == (6, 5) and rc.z_pred.shape == (7, 260)
    np.testing.assert_allclose(rc.u_model, rs.u_model, atol=1e-6, rtol=0)
    np.testing.assert_allclose(rc.coeffs_mm, rs.coeffs_mm, atol=1e-6, rtol=0)


def test_no_convergence_is_an_error_not_a_plan() -> None:
    s = random_system(4, 16, 6)
    ctl = build(s, solver="osqp", eps_stages=(1e-9,), osqp_settings={"max_iter": 3, "polishing": False})
    with pytest.raises(MpcError, match="did not converge") as err:
        ctl.solve(s.z0, s.z_ref)
    assert err.value.exit_code == 1 and err.value.status == "maximum iterations reached"


@pytest.mark.parametrize(
    ("kwargs", "where"),
    [
        ({"a": np.ones((3, 4))}, "mpc.A"),
        ({"b": np.ones((5, 5))}, "mpc.B"),
        ({"horizon": 0}, "mpc.horizon"),
        ({"solver": "cvxpy"}, "mpc.solver"),
        ({"u_scale": np.array([1.0, -1, 1, 1, 1])}, "mpc.u_scale"),
        ({"c_out": np.ones((8, 7))}, "mpc.C_out"),
        ({"limits": MpcLimits(z_min_mm=np.zeros(19))}, "mpc.limits.z_min_mm"),
        ({"weights": MpcWeights(q=np.ones(6), qn=np.ones(6), r=np.zeros(5))}, "mpc.weights.r"),
    ],
)
def test_bad_input(kwargs: dict, where: str) -> None:
    rng = np.random.default_rng(0)
    args = {"a": 0.5 * np.eye(6), "b": rng.standard_normal((6, 5)), **kwargs}
    a, b = args.pop("a"), args.pop("b")
    with pytest.raises(BadInput, match=where) as err:
        CondensedMpc(a, b, **args)
    assert err.value.exit_code == 2


def test_bad_state_vector() -> None:
    ctl = CondensedMpc(0.5 * np.eye(6), np.ones((6, 5)), limits=MpcLimits(z_min_mm=-10, z_max_mm=10))
    with pytest.raises(BadInput, match="mpc.z0"):
        ctl.solve(np.ones(5), np.zeros(6))
    with pytest.raises(BadInput, match="mpc.z_ref"):
        ctl.solve(np.ones(6), np.full(6, np.nan))


def test_a_daqp_failure_falls_back_to_osqp_with_the_reason() -> None:
    """DAQP stopped by its iteration limit: OSQP gives the plan, and the result says why."""
    s = random_system(6, 20, 6)
    res = build(s, daqp_settings={"iter_limit": 1}).solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    assert res.solver == "osqp" and "iteration limit" in res.fallback
    assert res.status == "solved" and res.kkt_residual < 1e-9
    exact = build(s, solver="osqp").solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    np.testing.assert_allclose(res.coeffs_mm, exact.coeffs_mm, atol=1e-9)


def test_the_fallback_sees_the_b_that_set_b_gave() -> None:
    """With DAQP in front, set_b tells OSQP of the new P only when OSQP is needed: it must be told."""
    s = random_system(22, 16, 5)
    ctl = build(s, daqp_settings={"iter_limit": 1})
    ctl.solve(s.z0, s.z_ref)
    s.b = s.b * 1.3
    ctl.set_b(s.b)
    res = ctl.solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    assert res.solver == "osqp" and res.fallback
    fresh = build(s, solver="osqp").solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    np.testing.assert_allclose(res.coeffs_mm, fresh.coeffs_mm, atol=1e-9)


def test_an_infeasible_change_bound_is_diagnosed_with_daqp_in_front() -> None:
    s = random_system(3, 12, 4)
    ctl = build(s)  # DAQP
    far = chebyshev.evaluate(np.array([-40.0, -40.0, 0, 0, 0]))  # ends at -80 mm: out of the change bound's reach
    with pytest.raises(MpcInfeasible) as err:
        ctl.solve(s.z0, s.z_ref, z_prev_mm=far)
    assert err.value.exit_code == 2 and err.value.conflicts
