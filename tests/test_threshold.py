"""The forming threshold (cellrt/threshold.py) and the scalar gain (cellrt/gain.py) in the controller."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from cellrt import gain
from cellrt import plan as planlib
from cellrt import threshold as thr
from cellrt.cycle.controller import FormingController
from cellrt.twin import chebyshev, twinfile

ROOT = Path(__file__).resolve().parent.parent


def _path(*c: float) -> np.ndarray:
    u = np.array([0.0, *c])
    u[0] = -float(chebyshev.start_row()[1:] @ u[1:])  # starts at 0 (h2)
    return u


def test_a_toolpath_shallower_than_the_threshold_forms_nothing():
    u = _path(-2.0, 0.5, 0.1, 0.0)
    assert 0.0 < thr.depth_mm(u) < 6.0
    np.testing.assert_array_equal(thr.effective(u, 6.0), np.zeros(5))
    deep = 3.0 * u
    eff = thr.effective(deep, thr.depth_mm(u))
    # Beyond the threshold the effective move keeps the shape and holds the excess depth.
    np.testing.assert_allclose(eff, 2.0 * u)
    assert thr.depth_mm(eff) == pytest.approx(thr.depth_mm(deep) - thr.depth_mm(u))


def test_the_inverse_deepens_the_planned_move_by_the_threshold():
    u = _path(-8.0, 2.0, 0.3, 0.1)
    applied = thr.inverse(u, 7.0)
    assert thr.depth_mm(applied) == pytest.approx(thr.depth_mm(u) + 7.0)
    np.testing.assert_allclose(thr.effective(applied, 7.0), u, atol=1e-12)
    assert abs(float(chebyshev.start_row() @ applied)) < 1e-12  # still starts at 0
    np.testing.assert_array_equal(thr.inverse(np.zeros(5), 7.0), np.zeros(5))  # no pass stays no pass


def test_max_scale_is_where_the_first_row_reaches_its_bound():
    rows = np.eye(2)
    assert thr.max_scale(rows, np.array([-3.0, -3.0]), np.array([3.0, 3.0]), np.array([1.0, -2.0])) == pytest.approx(1.5)
    assert thr.max_scale(rows, np.array([-3.0, -3.0]), np.array([3.0, 3.0]), np.zeros(2)) == np.inf


def test_learning_raises_the_threshold_only_after_a_move_that_formed_nothing():
    u = _path(-6.0, 1.0, 0.0, 0.0)
    d = thr.depth_mm(u)
    x0 = np.zeros(8)
    pred = np.array([0, 0, 0, -1, -2, -3, -4, -5.0])
    t = thr.Threshold(5.0, 0.5)
    assert not t.learn(u, x0, pred, pred)  # it formed as predicted
    assert t.mm == 5.0
    assert t.learn(u, x0, pred, x0 + 0.1)  # nothing at the tracker predicted to move most
    assert t.mm == pytest.approx(d + 0.5) and t.raised == 1
    assert not thr.Threshold(5.0, None).learn(u, x0, pred, x0)  # no learning without formed_mm


@pytest.fixture(scope="module")
def setup():
    plan = planlib.load(ROOT / "plans" / "large-deformation.toml")
    return plan, twinfile.load(plan.twin_path)


def _controller(plan, twin, share: float = 1.0, **mpc) -> FormingController:
    p = copy.deepcopy(plan)
    p.target.deflection_mm = [share * v for v in plan.target.deflection_mm]
    for k, v in mpc.items():
        setattr(p.mpc, k, v)
    return FormingController(p, twin, True)


def test_the_controller_runs_the_dead_zone_inverse_inside_the_plans_limits(setup):
    plan, twin = setup
    x = np.zeros(8)
    # A tenth of the large bend: the planned first move is not held by the box or the envelope.
    base = _controller(plan, twin, 0.1, threshold_mm=None, method="paper")
    base.observe(x)
    planned = base.plan_next()
    assert np.all(np.abs(planned.coeffs_mm) < 0.9 * np.asarray(plan.mpc.coeff_max_mm))
    ctl = _controller(plan, twin, 0.1, threshold_mm=7.0, method="paper")
    ctl.observe(x)
    move = ctl.plan_next()
    # The MPC's plan is the same (the twin's input is the effective move); what runs goes deeper,
    # never past the box or the envelope, and the prediction is of what the applied move forms.
    np.testing.assert_allclose(move.result.first_coeffs_mm, planned.coeffs_mm, atol=1e-9)
    assert thr.depth_mm(move.coeffs_mm) > thr.depth_mm(planned.coeffs_mm)
    assert np.all(move.coeffs_mm >= np.asarray(plan.mpc.coeff_min_mm) - 1e-9)
    assert np.all(move.coeffs_mm <= np.asarray(plan.mpc.coeff_max_mm) + 1e-9)
    assert move.toolpath_mm.min() >= plan.envelope.z_min_mm - 1e-9 and move.problem == ""
    np.testing.assert_allclose(move.predicted_mm, twin.predict(x, thr.effective(move.coeffs_mm, 7.0)), atol=1e-9)
    assert thr.depth_mm(move.coeffs_mm) == pytest.approx(thr.depth_mm(planned.coeffs_mm) + 7.0)


def test_a_planned_move_on_the_limits_is_pulled_back_onto_them(setup):
    plan, twin = setup
    ctl = _controller(plan, twin, threshold_mm=7.0, method="paper")
    ctl.observe(np.zeros(8))
    move = ctl.plan_next()
    # The whole large bend: the plan's first move is on the envelope's floor already, so the
    # deepened one is scaled back onto it, and the twin is told what that move forms beyond 7 mm.
    assert thr.depth_mm(move.result.first_coeffs_mm) == pytest.approx(-plan.envelope.z_min_mm)
    assert move.toolpath_mm.min() >= plan.envelope.z_min_mm - 1e-9
    assert np.all(move.coeffs_mm <= np.asarray(plan.mpc.coeff_max_mm) + 1e-9)
    np.testing.assert_allclose(move.predicted_mm, twin.predict(np.zeros(8), thr.effective(move.coeffs_mm, 7.0)),
                               atol=1e-9)


def test_the_gain_is_the_least_squares_ratio_of_measured_to_predicted_change(setup):
    plan, twin = setup
    x0 = np.zeros(8)
    u = _path(-10.0, 2.0, 0.3, 0.1)
    free = twin.predict(x0, np.zeros(5))
    dp = twin.predict(x0, u) - free
    g = gain.GainEstimate(twin, 0.3, 3.0, 1.5)
    assert g.gain == 1.0  # no data: the twin as trained
    assert g.add(x0, u, free + 0.6 * dp)
    assert g.gain == pytest.approx(0.6)
    assert not g.add(x0, 0.01 * u, free)  # predicted below the tolerance: scatter, not used
    assert g.gain == pytest.approx(0.6)
    g2 = gain.GainEstimate(twin, 0.3, 3.0, 1.5)
    g2.add(x0, u, free + 10.0 * dp)
    assert g2.gain == 3.0  # bounded


def test_mode_gain_scales_b_and_nothing_else(setup):
    plan, twin = setup
    p = copy.deepcopy(plan)
    p.adaptation.mode = "gain"
    p.mpc.threshold_mm = None
    ctl = FormingController(p, twin, True)
    ctl.observe(np.zeros(8))
    move = ctl.plan_next()
    ctl.begin_cycle()
    # The strip formed half of what the twin predicted beyond the free response.
    free = twin.predict(np.zeros(8), np.zeros(5))
    ctl.observe(free + 0.5 * (move.predicted_mm - free))
    up = ctl.update()
    assert up.updated
    np.testing.assert_allclose(ctl.twin.B, 0.5 * twin.B, rtol=1e-9)
    np.testing.assert_allclose(ctl.twin.A, twin.A)
    static = FormingController(p, twin, False)
    static.observe(np.zeros(8))
    static.plan_next()
    static.begin_cycle()
    static.observe(np.zeros(8))
    assert not static.update().updated and np.array_equal(static.twin.B, twin.B)
