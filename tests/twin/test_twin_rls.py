from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellrt.twin import rls


def _run(seed: int, n: int, lam: float, d_z: int = 12, p: int = 5):
    rng = np.random.default_rng(seed)
    B0 = rng.normal(size=(d_z, p))
    us = rng.normal(scale=10.0, size=(n, p))  # Chebyshev coefficients are tens of mm
    es = us @ rng.normal(size=(d_z, p)).T + rng.normal(scale=0.5, size=(n, d_z))
    r = rls.Rls(B0, rls.RlsConfig(forgetting=lam, p_trace_cap=math.inf))
    for e, u in zip(es, us, strict=True):
        r.update(e, u)
    return r, B0, es, us


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 25), lam=st.sampled_from([0.9, 0.95, 1.0]))
def test_rls_equals_weighted_batch_least_squares(seed: int, n: int, lam: float) -> None:
    r, B0, es, us = _run(seed, n, lam)
    P0 = 1e-3 * np.eye(5)
    expected = rls.batch_solution(B0, P0, es, us, lam)
    np.testing.assert_allclose(r.B, expected, rtol=1e-7, atol=1e-7 * np.abs(expected).max())
    # P is the inverse of the weighted Gram matrix with the forgotten prior
    w = lam ** (n - 1 - np.arange(n))
    gram = lam**n * np.linalg.inv(P0) + (us * w[:, None]).T @ us
    np.testing.assert_allclose(r.P, np.linalg.inv(gram), rtol=1e-6, atol=1e-12)


def test_paper_defaults() -> None:
    r = rls.Rls(np.zeros((260, 5)))
    assert r.config.forgetting == 0.9
    np.testing.assert_array_equal(r.P, 1e-3 * np.eye(5))


def test_one_step_matches_the_paper_formulas() -> None:
    rng = np.random.default_rng(3)
    B, u, e = rng.normal(size=(6, 5)), rng.normal(size=5) * 10, rng.normal(size=6)
    P = 1e-3 * np.eye(5)
    k = P @ u / (0.9 + u @ P @ u)
    P1 = (P - np.outer(P @ u, u @ P) / (0.9 + u @ P @ u)) / 0.9
    B1 = B + np.outer(e - B @ u, k)
    r = rls.Rls(B)
    delta = r.update(e, u)
    np.testing.assert_allclose(r.B, B1)
    np.testing.assert_allclose(r.P, P1)
    np.testing.assert_allclose(delta, B1 - B)


def test_trace_cap_stops_covariance_windup() -> None:
    """Updates along one direction only: with forgetting the other directions grow as 0.9^-n."""
    u = np.array([10.0, 0, 0, 0, 0])
    free = rls.Rls(np.zeros((3, 5)), rls.RlsConfig(p_trace_cap=math.inf))
    capped = rls.Rls(np.zeros((3, 5)))
    for _ in range(80):
        free.update(np.ones(3), u)
        capped.update(np.ones(3), u)
    assert np.trace(free.P) > 30 * capped.trace_cap  # 0.001 * 0.9^-80 = 4.6 per idle direction
    assert np.trace(capped.P) <= capped.trace_cap * (1 + 1e-12)
    assert capped.capped > 0
    np.testing.assert_allclose(capped.P, capped.P.T)
    assert np.all(np.linalg.eigvalsh(capped.P) > 0)
    np.testing.assert_allclose(
        capped.B[:, 0], 0.1, rtol=1e-2
    )  # the excited column still converges (e = 0.1 u)


def test_triggers() -> None:
    meas = np.zeros(8)
    d = rls.decide(meas, meas + 3.5, meas - 10)
    assert d.trigger == "prediction_error" and d.update and d.max_error_mm == pytest.approx(3.5)
    assert rls.decide(meas, meas + 3.0, meas - 10).trigger is None  # "greater than 3 mm": strict
    d = rls.decide(meas, meas + 1.0, meas - 2.9)
    assert d.trigger == "stagnation" and d.max_change_mm == pytest.approx(2.9)
    assert rls.decide(meas, meas + 1.0, meas - 3.0).trigger is None
    assert rls.decide(meas, meas + 1.0, None).trigger is None  # first cycle: no stagnation test
    assert rls.decide(meas, meas + 5.0, meas).trigger == "prediction_error"  # both hold: the error is named
    # thresholds are configurable
    assert rls.decide(meas, meas + 1.0, meas - 10, error_threshold_mm=0.5).trigger == "prediction_error"
    assert rls.decide(meas, meas + 0.1, meas - 4.0, stagnation_threshold_mm=5.0).trigger == "stagnation"


def test_update_from_measurement_moves_prediction_towards_measurement(twin_path) -> None:
    from cellrt.twin import twinfile

    twin = twinfile.load(twin_path)
    x0 = np.linspace(0, 10, 8)
    u = np.array([-10.0, -12.0, -3.0, 1.0, 0.2])
    measured = twin.predict(x0, u) + 4.0  # the real strip moved 4 mm more than predicted
    r = rls.Rls(twin.B)
    z_star = twin.lift(measured)
    before = np.abs(twin.step(twin.lift(x0), u) - z_star).max()
    r.update_from_measurement(twin, x0, u, measured)
    after = np.abs(twin.with_B(r.B).step(twin.lift(x0), u) - z_star).max()
    assert after < before


def _h2_inputs(seed: int, n: int) -> np.ndarray:
    """Inputs as the MPC plans them: every one starts at z = 0 (c1' u = 0, h2)."""
    from cellrt.planning import reduction_matrix

    rng = np.random.default_rng(seed)
    return rng.normal(scale=10.0, size=(n, 4)) @ reduction_matrix(5).T


def test_the_h2_direction_stays_out_of_p() -> None:
    from cellrt.twin import chebyshev

    c1 = chebyshev.start_row()
    rng = np.random.default_rng(3)
    B0 = rng.normal(size=(12, 5))
    us = _h2_inputs(3, 30)
    es = us @ rng.normal(size=(12, 5)).T
    plain = rls.Rls(B0, rls.RlsConfig(forgetting=0.9, p0=0.03, p_trace_cap=math.inf))
    kept = rls.Rls(B0, rls.RlsConfig(forgetting=0.9, p0=0.03, p_trace_cap=math.inf, null_directions=(tuple(c1),)))
    for e, u in zip(es, us, strict=True):
        plain.update(e, u)
        kept.update(e, u)
    unit = c1 / np.linalg.norm(c1)
    # Without the guard P along c1 only grows (no input reduces it): 0.03 / 0.9^30 after 30 updates.
    assert unit @ plain.P @ unit == pytest.approx(0.03 / 0.9**30, rel=1e-6)
    assert unit @ plain.P @ unit > 0.9 * np.trace(plain.P)
    # With it, P has no component along c1, and B along c1 is where it started.
    np.testing.assert_allclose(kept.P @ unit, 0.0, atol=1e-12)
    np.testing.assert_allclose(kept.B @ c1, B0 @ c1, atol=1e-9)
    default_cap = rls.Rls(B0, rls.RlsConfig(p0=0.03, null_directions=(tuple(c1),)))
    assert kept.rank == 4 and default_cap.trace_cap == pytest.approx(100 * 0.03 * 4)  # 100 tr(P0), P0 rank 4
    # What the inputs can excite is learned exactly as without the guard.
    for u in us[-3:]:
        np.testing.assert_allclose(kept.B @ u, plain.B @ u, rtol=1e-6, atol=1e-6)


def test_the_trace_cap_counts_only_the_learnable_directions() -> None:
    from cellrt.twin import chebyshev

    c1 = tuple(chebyshev.start_row())
    us = _h2_inputs(5, 200)
    capped = rls.Rls(np.zeros((4, 5)), rls.RlsConfig(forgetting=0.9, p0=0.03, p_trace_cap=0.2, null_directions=(c1,)))
    for u in us:
        capped.update(np.zeros(4), u * 1e-3)  # tiny inputs: forgetting grows P, the cap holds it
    assert np.trace(capped.P) <= 0.2 * (1 + 1e-12) and capped.capped > 0
    np.testing.assert_allclose(capped.P @ np.asarray(c1), 0.0, atol=1e-12)
