"""The forming threshold (cellrt/threshold.py) and the scalar gain (cellrt/gain.py) in the controller."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from forming_runs import formed_history
from forming_runs import toolpath as _path

from cellrt import gain
from cellrt import plan as planlib
from cellrt import threshold as thr
from cellrt.cycle.controller import FormingController
from cellrt.twin import chebyshev, twinfile

ROOT = Path(__file__).resolve().parent.parent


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
    """The shipped plan with the coverage twin of the one-threshold (scaled) input: this module is
    about that planner (the local one, the default twin's: tests/test_local_input.py)."""
    plan = planlib.load(ROOT / "plans" / "large-deformation.toml")
    return plan, twinfile.load(ROOT / "plans" / "twins" / "coverage-scaled.twin.npz")


def _controller(plan, twin, share: float = 1.0, **mpc) -> FormingController:
    p = copy.deepcopy(plan)
    p.target.deflection_mm = [share * v for v in plan.target.deflection_mm]
    for k, v in mpc.items():
        setattr(p.mpc, k, v)
    return FormingController(p, twin, True)


def test_the_controller_runs_the_dead_zone_inverse_inside_the_plans_limits(setup):
    plan, twin = setup
    x = np.zeros(8)
    # A tenth of the large bend in a wide box: the planned first move is not held by the box or the envelope.
    wide = {"coeff_min_mm": [-30.0, -30.0, -20.0, -20.0, -20.0], "coeff_max_mm": [30.0, 30.0, 20.0, 20.0, 20.0]}
    base = _controller(plan, twin, 0.1, threshold_mm=None, method="paper", **wide)
    base.observe(x)
    planned = base.plan_next().result  # (a plan naming no threshold plans with the twin's, 6 mm)
    assert np.all(np.abs(planned.first_coeffs_mm) < 0.9 * np.asarray(wide["coeff_max_mm"]))
    plan = copy.deepcopy(plan)
    plan.mpc.coeff_min_mm, plan.mpc.coeff_max_mm = wide["coeff_min_mm"], wide["coeff_max_mm"]
    ctl = _controller(plan, twin, 0.1, threshold_mm=7.0, method="paper")
    ctl.observe(x)
    move = ctl.plan_next()
    # The MPC's plan is the same (the twin's input is the effective move); what runs goes deeper,
    # never past the box or the envelope, and the prediction is of what the applied move forms.
    # (to the solver's accuracy: the plan is solved again with its rows scaled, none of them active)
    np.testing.assert_allclose(move.result.first_coeffs_mm, planned.first_coeffs_mm, atol=1e-5)
    assert thr.depth_mm(move.coeffs_mm) > thr.depth_mm(planned.first_coeffs_mm)
    assert np.all(move.coeffs_mm >= np.asarray(plan.mpc.coeff_min_mm) - 1e-9)
    assert np.all(move.coeffs_mm <= np.asarray(plan.mpc.coeff_max_mm) + 1e-9)
    assert move.toolpath_mm.min() >= plan.envelope.z_min_mm - 1e-9 and move.problem == ""
    np.testing.assert_allclose(move.predicted_mm, twin.predict(x, thr.effective(move.coeffs_mm, 7.0)), atol=1e-9)
    assert thr.depth_mm(move.coeffs_mm) == pytest.approx(thr.depth_mm(planned.first_coeffs_mm) + 7.0)


def test_a_plan_on_its_limits_is_made_so_that_the_deepened_move_runs_whole(setup):
    plan, twin = setup
    ctl = _controller(plan, twin, threshold_mm=7.0, method="paper")
    ctl.observe(np.zeros(8))
    move = ctl.plan_next()
    # The whole large bend: the plan leans on the envelope's floor. Its rows are scaled by
    # D / (D + T), so the planned effective move ends 7 mm above the floor and the move that runs is
    # its whole inverse (not one pulled back onto the limits, which would form less than planned).
    planned = move.result.first_coeffs_mm
    # (to the fixed point's tolerance, 0.01 in the scale)
    assert thr.depth_mm(planned) == pytest.approx(-plan.envelope.z_min_mm - 7.0, abs=0.5)
    # (within the fixed point's tolerance: at most a percent is pulled back)
    np.testing.assert_allclose(move.coeffs_mm, thr.inverse(planned, 7.0), rtol=0.01)
    assert move.toolpath_mm.min() >= plan.envelope.z_min_mm - 1e-6
    assert np.all(move.coeffs_mm >= np.asarray(plan.mpc.coeff_min_mm) - 1e-6)
    assert np.all(move.coeffs_mm <= np.asarray(plan.mpc.coeff_max_mm) + 1e-6)
    np.testing.assert_allclose(move.predicted_mm, twin.predict(np.zeros(8), thr.effective(move.coeffs_mm, 7.0)),
                               atol=1e-9)


def test_with_a_change_bound_the_plan_is_not_scaled_and_the_deepening_pulls_back(setup):
    plan, twin = setup
    ctl = _controller(plan, twin, threshold_mm=7.0, method="paper", max_change_mm=60.0)
    ctl.observe(np.zeros(8))
    move = ctl.plan_next()
    # The change bound's rows are not cones through 0: no scaling, the plan stays on the floor and
    # what runs is pulled back onto it.
    assert thr.depth_mm(move.result.first_coeffs_mm) == pytest.approx(-plan.envelope.z_min_mm, abs=1e-6)
    assert move.toolpath_mm.min() >= plan.envelope.z_min_mm - 1e-9


def test_the_gain_and_threshold_fit_what_the_strip_did(setup):
    plan, twin = setup
    x0 = np.zeros(8)
    u = _path(-14.0, 2.0, 0.3, 0.1)
    d = thr.depth_mm(u)
    free = twin.predict(x0, np.zeros(5))
    dp = twin.predict(x0, u) - free
    g = gain.GainEstimate(twin, 0.3, 3.0, threshold_prior_mm=5.0)
    assert (g.gain, g.threshold_mm) == (1.0, 5.0)  # no data: the twin and the prior
    # A strip that forms 1.6 x what the twin says beyond 5 mm: one cycle is fitted at the prior.
    assert g.add(x0, u, free + 1.6 * (1 - 5.0 / d) * dp)
    assert g.threshold_mm == 5.0 and g.gain == pytest.approx(1.6, rel=1e-6)
    # A shallower move of the same shape that formed nothing: the threshold is at least its depth,
    # and the gain rises to explain the first move with it.
    assert g.add(x0, 0.4 * u, free)
    assert g.threshold_mm == pytest.approx(0.4 * d, abs=0.5) and g.gain > 1.6
    # Two moves that formed as a 2 x gain beyond 8 mm would: both numbers found.
    g2 = gain.GainEstimate(twin, 0.3, 3.0, threshold_prior_mm=6.0)
    for s in (1.0, 1.5):
        g2.add(x0, s * u, free + 2.0 * max(0.0, 1 - 8.0 / (s * d)) * s * dp)
    assert g2.threshold_mm == pytest.approx(8.0, abs=0.5) and g2.gain == pytest.approx(2.0, rel=0.1)
    g3 = gain.GainEstimate(twin, 0.3, 3.0, threshold_prior_mm=0.0)
    g3.add(x0, u, free + 50.0 * dp)
    assert g3.gain == 3.0  # bounded


def test_a_gain_prior_reads_a_shallow_move_that_barely_formed_as_a_higher_threshold(setup):
    plan, twin = setup
    x0 = np.zeros(8)
    u = _path(-4.0, 3.0, -0.5, -0.3)  # about 10.7 mm deep
    d = thr.depth_mm(u)
    free = twin.predict(x0, np.zeros(5))
    dp = twin.predict(x0, u) - free
    # A coupon of a stiffer lot: the twin's gain, but a threshold of 9.5 mm instead of the prior 7.
    measured = free + (1 - 9.5 / d) * dp
    free_fit = gain.GainEstimate(twin, 0.3, 3.0, threshold_prior_mm=7.0)
    free_fit.add(x0, u, measured)
    # One cycle cannot tell a low gain from a high threshold: without a gain prior the fit stays at
    # the threshold prior and reads a gain on its lower bound, which makes the next, deeper move overshoot;
    assert free_fit.threshold_mm == 7.0 and free_fit.gain < 0.4
    # with the prior that a lot differs in its yield, not its gain, it reads the threshold.
    held = gain.GainEstimate(twin, 0.3, 3.0, threshold_prior_mm=7.0, gain_sigma=0.2, threshold_sigma_mm=3.0)
    held.add(x0, u, measured)
    assert held.threshold_mm == pytest.approx(9.5, abs=0.25) and held.gain == pytest.approx(1.0, abs=0.05)
    # Data that insist still move the gain: two cycles of a strip that forms 1.8 x beyond 7 mm.
    held2 = gain.GainEstimate(twin, 0.3, 3.0, threshold_prior_mm=7.0, gain_sigma=0.2, threshold_sigma_mm=3.0)
    for s in (2.0, 3.0):
        held2.add(x0, s * u, free + 1.8 * max(0.0, 1 - 7.0 / (s * d)) * s * dp)
    assert held2.gain > 1.5


def test_mode_gain_scales_b_and_nothing_else(setup):
    plan, twin = setup
    p = copy.deepcopy(plan)
    p.adaptation.mode = "gain"
    p.adaptation.gain_sigma = None  # the plain fit (a gain prior would pull it toward 1)
    p.mpc.threshold_mm = None
    ctl = FormingController(p, twin, True)
    ctl.observe(np.zeros(8))
    move = ctl.plan_next()
    ctl.begin_cycle()
    # The strip formed half of what the twin predicted beyond the free response.
    free = twin.predict(np.zeros(8), np.zeros(5))
    ctl.observe(free + 0.5 * (move.predicted_mm - free))
    up = ctl.update()
    assert up.updated and ctl.gain.gain == pytest.approx(0.5, rel=1e-6)
    np.testing.assert_allclose(ctl.twin.B, ctl.gain.gain * twin.B, rtol=1e-12)
    np.testing.assert_allclose(ctl.twin.A, twin.A)
    static = FormingController(p, twin, False)
    static.observe(np.zeros(8))
    static.plan_next()
    static.begin_cycle()
    static.observe(np.zeros(8))
    assert not static.update().updated and np.array_equal(static.twin.B, twin.B)


def test_deepening_keeps_a_box_bound_plan_on_the_box_and_adds_the_ramp():
    from cellrt.planning import MpcLimits
    from cellrt.planning.condensed import CondensedMpc

    plan = planlib.load(ROOT / "plans" / "large-deformation.toml")
    twin = twinfile.load(plan.twin_path)
    mp = plan.mpc
    mpc = CondensedMpc(twin.A, twin.B, horizon=2, limits=MpcLimits(
        z_min_mm=plan.envelope.z_min_mm, z_max_mm=plan.envelope.z_max_mm, coeff_min_mm=np.asarray(mp.coeff_min_mm),
        coeff_max_mm=np.asarray(mp.coeff_max_mm), end_margin_mm=mp.end_margin_mm), u_scale=twin.u_scale)
    lo, hi = mpc.bounds(None)
    m = mpc.m_move
    planned = _path(-6.0, 8.0, 1.0, 0.5)  # T2..T4 on the box: scaling it up would leave the box
    assert thr.max_scale(mpc.row_g, lo[:m], hi[:m], thr.inverse(planned, 7.0)) < 1.0
    run = thr.deepen(planned, 7.0, mpc.row_g, lo[:m], hi[:m])
    np.testing.assert_allclose(run[2:], planned[2:])  # the shape's terms stay where the plan put them
    # The end of the path goes the threshold deeper (the ramp is -1 mm there), and so does the path.
    assert chebyshev.evaluate(run)[-1] == pytest.approx(chebyshev.evaluate(planned)[-1] - 7.0)
    assert thr.depth_mm(run) > thr.depth_mm(planned) + 3.0
    assert np.all(mpc.row_g @ run >= lo[:m] - 1e-9) and np.all(mpc.row_g @ run <= hi[:m] + 1e-9)
    free = _path(-6.0, 2.0, 0.2, 0.1)  # room in the box: the shape-keeping inverse
    np.testing.assert_allclose(thr.deepen(free, 7.0, mpc.row_g, lo[:m], hi[:m]), thr.inverse(free, 7.0))


def test_the_pessimistic_pass_is_how_far_past_the_target_a_bigger_move_ends():
    from cellrt import approach

    x = np.zeros(8)
    r = np.array([0, 0, 0, -1.0, -4, -8, -12, -16])
    pred = 0.6 * r
    # 0.9 of the way at every judged tracker: short by 0.4 mm where the least was to go (4 mm)
    assert approach.pessimistic_pass_mm(x, pred, r, 0.5, 1.5) == pytest.approx(-0.1 * 4)
    assert approach.pessimistic_pass_mm(x, pred, r, 1.0, 1.5) == pytest.approx(0.2 * 16)  # 1.2: past by 3.2
    assert approach.pessimistic_pass_mm(r, r, r, 1.0, 1.5) == -np.inf  # nothing left to go


def test_the_overshoot_guard_replans_until_the_pessimistic_outcome_stays_short(setup):
    from cellrt import approach

    plan, twin = setup
    x = np.zeros(8)
    settings = {"approach_min": 0.1, "approach_prior": 0.1}
    loose = _controller(plan, twin, 0.3, **settings)
    loose.observe(x)
    m0 = loose.plan_next()
    guarded = _controller(plan, twin, 0.3, **settings, overshoot_margin_mm=0.005)
    guarded.observe(x)
    m1 = guarded.plan_next()
    target = guarded.target
    # Aimed 1/1.1 of the way, 1.1 x the twin's shape of that move passes some tracker's target:
    assert m0.rho == 0.1 and approach.pessimistic_pass_mm(x, m0.predicted_mm, target, 0.1, 1.5) > 0.005
    # so the guarded controller planned again, more cautiously, until it does not.
    assert m1.rho > 0.1
    assert approach.pessimistic_pass_mm(x, m1.predicted_mm, target, m1.rho, 1.5) <= 0.005 or m1.rho == plan.mpc.approach_max
    assert np.max(np.abs(m1.predicted_mm - x)) < np.max(np.abs(m0.predicted_mm - x))


def test_a_restored_controller_has_the_same_gain_threshold_and_next_move(setup):
    """A resumed job (cellrt/resume.py) rebuilds the estimate from the log's cycle records."""
    from cellrt.cycle.controller import Restored
    from fakes.plant import Plant, PlantParams

    plan, twin = setup
    plant = Plant(PlantParams.from_dict({k: v for k, v in plan.fake.items() if k != "seed"}, "fake"), seed=3, coupon=0)
    ctl = FormingController(plan, twin, True)
    measured, toolpaths, b_after = formed_history(ctl, plant, 3)
    assert len(b_after) >= 2 and ctl.gain.gain != 1.0
    back = FormingController(plan, twin, True)
    back.restore(Restored(cycle=3, measured_mm=measured, last_toolpath_mm=toolpaths[-1], last_predicted_mm=ctl.pred,
                          b_after=b_after, b=ctl.twin.B.copy(), toolpaths_mm=toolpaths))
    assert back.gain.gain == pytest.approx(ctl.gain.gain, rel=1e-9)
    assert back.threshold.mm == ctl.threshold.mm
    np.testing.assert_allclose(back.plan_next().coeffs_mm, ctl.plan_next().coeffs_mm, atol=1e-9)


def _stopper(plan, twin, scatter):
    p = copy.deepcopy(plan)
    p.job.stop_without_gain_mm = scatter
    return FormingController(p, twin, True)


def test_no_pass_when_every_tracker_off_is_past_its_target(setup):
    plan, twin = setup
    ctl = _stopper(plan, twin, 0.5)
    r = ctl.target
    ctl.observe(np.zeros(8))
    ctl.plan_next()
    ctl.begin_cycle()
    past = r.copy()
    past[5:] -= 3.0  # trackers 5..7 bent 3 mm too far, the rest on target
    ctl.observe(past)
    stop = ctl.should_stop()
    assert stop.stop and stop.reason == "overshot"
    short = r.copy()
    short[5:] -= 3.0
    short[3] += 3.0  # one tracker still short of its target: a pass may help it
    ctl.observe(short)
    assert ctl.should_stop().reason != "overshot"


def test_no_pass_whose_predicted_gain_is_below_the_scatter(setup):
    plan, twin = setup
    x = np.asarray(plan.target.deflection_mm) / 2.0
    ref = _stopper(plan, twin, None)
    ref.observe(np.zeros(8))
    ref.plan_next()
    ref.begin_cycle()
    ref.observe(x)
    expected = ref.plan_next()
    # Half way there, the next pass is predicted to gain mm, not a hundred of them:
    never = _stopper(plan, twin, 100.0)
    never.observe(np.zeros(8))
    never.plan_next()
    never.begin_cycle()
    never.observe(x)
    stop = never.should_stop()
    assert stop.stop and stop.reason == "no_gain"
    # and with a gain to make the job goes on, with the same next move as without the rule.
    goes = _stopper(plan, twin, 0.5)
    goes.observe(np.zeros(8))
    first = goes.plan_next()
    goes.begin_cycle()
    goes.observe(x)
    assert not goes.should_stop().stop
    assert np.array_equal(goes.toolpath_applied, first.toolpath_mm)  # the check left the applied move alone
    np.testing.assert_allclose(goes.plan_next().coeffs_mm, expected.coeffs_mm, atol=1e-12)


def test_a_pass_predicted_to_end_within_the_tolerance_runs_however_small_its_gain(setup):
    plan, twin = setup
    r = np.asarray(plan.target.deflection_mm)
    ctl = _stopper(plan, twin, 100.0)  # no pass gains 100 mm
    ctl.observe(np.zeros(8))
    ctl.plan_next()
    ctl.begin_cycle()
    near = r.copy()
    near[-1] += 1.7  # 1.7 mm short at the tip, on target elsewhere
    ctl.observe(near)
    kept = (ctl.pred, ctl.u_applied, ctl.toolpath_applied, ctl.u_effective)
    nxt = ctl.plan_next()
    ctl.pred, ctl.u_applied, ctl.toolpath_applied, ctl.u_effective = kept
    predicted = float(np.max(np.abs(nxt.predicted_mm - r)))
    # The next pass gains well under 100 mm but is predicted to end within the tolerance: it runs.
    assert predicted < plan.job.tolerance_mm and 1.7 - predicted < 100.0
    assert not ctl.should_stop().stop
    far = _stopper(plan, twin, 100.0)
    far.observe(np.zeros(8))
    far.plan_next()
    far.begin_cycle()
    far.observe(r / 2.0)  # half way: no pass ends within the tolerance, nor gains 100 mm
    assert far.should_stop().reason == "no_gain"
