"""The local input model (cellrt/twin/dead_zone.py), the planner through it (cellrt/cycle/controller.py,
cellrt/planning/condensed.py) and the finishing move (cellrt/finish.py)."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
from forming_runs import formed_history
from forming_runs import toolpath as _path

from cellrt import finish, gain
from cellrt import plan as planlib
from cellrt.cycle.controller import FormingController, Restored, make_mpc
from cellrt.twin import chebyshev, dead_zone, twinfile
from fakes.plant import Plant, PlantParams

ROOT = Path(__file__).resolve().parent.parent


def test_each_point_forms_beyond_its_own_threshold_and_hardens_where_it_formed():
    z = np.linspace(0.0, -20.0, 20)
    t = np.full(20, 6.0)
    e = dead_zone.excess(z, t)
    np.testing.assert_allclose(e, np.where(z < -6.0, z + 6.0, 0.0))
    # Twice the same toolpath: the points that formed have a higher threshold the second time, by
    # hardening x what they formed; the others keep the fresh strip's.
    after = dead_zone.thresholds(np.stack([z, z]), 6.0, 0.1)
    first = np.maximum(-z - 6.0, 0.0)
    second = np.maximum(-z - (6.0 + 0.1 * first), 0.0)
    np.testing.assert_allclose(after, 6.0 + 0.1 * (first + second))
    assert np.all(after[-z <= 6.0] == 6.0)
    inputs = dead_zone.part_inputs(np.stack([z, z]), 6.0, 0.1)
    np.testing.assert_allclose(inputs[0], chebyshev.fit(-first))
    np.testing.assert_allclose(inputs[1], chebyshev.fit(-second))
    assert np.abs(inputs[1]).sum() < np.abs(inputs[0]).sum()  # a repeated toolpath forms less
    # Candidate fresh-strip thresholds at once, and parts in a batch: the same as one by one.
    many = dead_zone.part_inputs(np.stack([z, z]), np.array([5.0, 6.0, 7.0]), 0.1)
    np.testing.assert_allclose(many[1], inputs)
    batch = dead_zone.part_inputs(np.stack([np.stack([z, z]), np.stack([0.5 * z, z])]), 6.0, 0.1)
    np.testing.assert_allclose(batch[0], inputs)
    np.testing.assert_allclose(batch[1, 0], dead_zone.part_inputs((0.5 * z)[None], 6.0, 0.1)[0])


def test_the_linearisation_is_exact_on_its_piece_of_the_map():
    rng = np.random.default_rng(3)
    c = _path(-18.0, 4.0, 0.8, -0.3)
    t = 6.0 + rng.uniform(0.0, 3.0, 20)
    m, o = dead_zone.linearize(c, t)
    on = dead_zone.active(c, t)
    assert 0 < on.sum() < 20
    for _ in range(5):
        c2 = c + 1e-3 * rng.standard_normal(5)
        assert np.array_equal(dead_zone.active(c2, t), on)
        np.testing.assert_allclose(dead_zone.effective(c2, t), m @ c2 + o, atol=1e-12)
    # Off the piece it is not: a much shallower move is inside the dead zone everywhere.
    np.testing.assert_array_equal(dead_zone.effective(0.1 * c, t), np.zeros(5))


def test_the_input_model_is_read_from_the_twins_training_config():
    assert dead_zone.InputModel.of({}) == dead_zone.InputModel("raw")
    assert dead_zone.InputModel.of({"config": {"input_threshold_mm": 6.0}}) == dead_zone.InputModel("scaled", 6.0)
    local = {"config": {"input_threshold_mm": 6.0, "input_model": "local", "input_hardening": 0.1}}
    assert dead_zone.InputModel.of(local) == dead_zone.InputModel("local", 6.0, 0.1)
    assert dead_zone.InputModel.of({"config": {"input_threshold_mm": True}}).kind == "raw"  # not a number


@pytest.fixture(scope="module")
def setup():
    plan = planlib.load(ROOT / "plans" / "large-deformation.toml")
    twin = twinfile.load(plan.twin_path)
    assert dead_zone.InputModel.of(twin.header).kind == "local"  # the shipped twin is one
    return plan, twin


def test_the_mpc_plans_its_first_move_through_an_input_map(setup):
    plan, twin = setup
    mpc = make_mpc(plan, twin)
    z0, zr = twin.lift(np.zeros(8)), twin.lift(np.asarray(plan.target.deflection_mm))
    plain = mpc.solve(z0, zr, warm_start=False)
    same = mpc.solve(z0, zr, warm_start=False, first_input=(np.eye(5), np.zeros(5)))
    np.testing.assert_allclose(same.first_coeffs_mm, plain.first_coeffs_mm, atol=1e-8)
    np.testing.assert_allclose(same.z_pred, plain.z_pred, atol=1e-8)
    rng = np.random.default_rng(0)
    m, o = np.eye(5) + 0.1 * rng.standard_normal((5, 5)), rng.standard_normal(5)
    res = mpc.solve(z0, zr, warm_start=False, first_input=(m, o))
    np.testing.assert_allclose(res.z_pred[1], twin.step(z0, m @ res.first_coeffs_mm + o), atol=1e-9)
    # The plain solve afterwards is the plain solve again (the map was this solve's only).
    np.testing.assert_allclose(mpc.solve(z0, zr, warm_start=False).first_coeffs_mm, plain.first_coeffs_mm, atol=1e-12)
    with pytest.raises(ValueError, match="first_input"):
        mpc.solve(z0, zr, first_input=(np.eye(4), np.zeros(5)))


def _stiff_plant(plan, seed: int) -> Plant:
    return Plant(PlantParams.from_dict({k: v for k, v in plan.fake.items() if k != "seed"}, "fake"), seed=seed, coupon=0)


def test_the_move_that_runs_is_planned_inside_the_limits_and_predicted_through_the_map(setup):
    plan, twin = setup
    ctl = FormingController(plan, twin, True)
    ctl.observe(np.zeros(8))
    move = ctl.plan_next()
    t = ctl.point_thresholds()
    np.testing.assert_array_equal(t, np.full(20, plan.mpc.threshold_mm))  # a fresh strip
    assert np.all(move.coeffs_mm >= np.asarray(plan.mpc.coeff_min_mm) - 1e-6)
    assert np.all(move.coeffs_mm <= np.asarray(plan.mpc.coeff_max_mm) + 1e-6)
    assert move.toolpath_mm.min() >= plan.envelope.z_min_mm - 1e-6 and move.problem == ""
    np.testing.assert_allclose(ctl.u_effective, dead_zone.effective(move.coeffs_mm, t), atol=1e-12)
    np.testing.assert_allclose(move.predicted_mm, twin.predict(np.zeros(8), ctl.u_effective), atol=1e-9)
    assert dead_zone.active(move.coeffs_mm, t).any()  # it forms
    ctl.begin_cycle()
    assert len(ctl.toolpaths_run) == 1
    # After the pass, the points it formed have a higher threshold.
    t1 = ctl.point_thresholds()
    formed = dead_zone.active(move.coeffs_mm, t)
    assert np.all(t1[formed] > t[formed]) and np.all(t1[~formed] == t[~formed])


def test_the_local_gain_estimate_finds_the_stiff_lots_threshold(setup):
    """The stiff lot's fresh strip yields at about 1.4 x 6 = 8.4 mm (fakes/plant.py); the prior says 6."""
    plan, twin = setup
    p = copy.deepcopy(plan)
    p.mpc.threshold_mm = 6.0  # a prior 2.4 mm off
    ctl = FormingController(p, twin, True)
    plant = _stiff_plant(plan, 7)
    ctl.observe(plant.deflection_mm())
    for _ in range(4):  # the first, deep moves cannot tell a gain from a threshold; the later ones can
        move = ctl.plan_next()
        ctl.begin_cycle()
        plant.run_cycle(move.toolpath_mm)
        ctl.observe(plant.deflection_mm())
        ctl.update()
    assert round(plant.material.yield_factor * 1.4 * 6.0, 1) == 8.6  # this coupon's true threshold
    assert isinstance(ctl.gain, gain.LocalGainEstimate)
    assert ctl.threshold.mm == pytest.approx(8.6, abs=0.5)
    assert ctl.gain.gain == pytest.approx(1.0, abs=0.2)


def test_a_cycles_weight_falls_with_what_it_formed_when_the_twin_errs_relatively():
    dm = np.array([[0.0] * 7 + [-36.0], [0.0] * 7 + [-10.0], np.zeros(8)])
    np.testing.assert_allclose(gain.cycle_weights(dm, 0.5, 0.0), [0.25, 0.5, 1.0])  # recency alone
    w = gain.cycle_weights(dm, 1.0, 0.2)
    # 36 mm formed, a 20 % model error: 7.2 mm of expected misfit against the 0.5 mm scatter.
    np.testing.assert_allclose(w, [1.0 / (1.0 + (0.2 * 36.0 / gain.SCATTER_MM) ** 2),
                                   1.0 / (1.0 + (0.2 * 10.0 / gain.SCATTER_MM) ** 2), 1.0])


def test_one_pass_that_formed_less_than_predicted_moves_the_threshold_less_with_the_twins_error(setup):
    """Two full-depth passes formed as the twin predicts at T_0 = 8 mm, then a shallower third
    formed 15 % less (the twin's own error, as on a stiff coupon). Weighed by the scatter alone the
    fit reads a threshold millimetres higher; weighed with a 20 % model error it stays near 8."""
    _, twin = setup
    deep, shallow = _path(-20.5, 8.0, -1.0, 0.5), _path(-9.9, 8.0, -1.0, -0.2)  # 44 and 28 mm deep
    history = [chebyshev.evaluate(c) for c in (deep, deep, shallow)]
    x = np.zeros(8)
    shapes, formed = [x], [1.0, 1.0, 0.85]
    for k in range(3):
        e = dead_zone.part_inputs(np.asarray(history[:k + 1]), np.array([8.0]), 0.1)[0, -1]
        z = twin.lift(x)
        free = twin.decode(twin.step(z, np.zeros(5)))
        x = free + formed[k] * (twin.decode(twin.step(z, e)) - free)
        shapes.append(x)

    def estimate(model_error: float) -> list[float]:
        est = gain.LocalGainEstimate(twin, 0.1, threshold_prior_mm=8.0, gain_sigma=0.2, threshold_sigma_mm=3.0,
                                     forgetting=1.0, model_error=model_error)
        out = []
        for k in range(3):
            assert est.add(shapes[k], history[:k + 1], shapes[k + 1])
            out.append(est.threshold_mm)
        return out

    scatter_only, with_error = estimate(0.0), estimate(0.2)
    assert scatter_only[:2] == pytest.approx([8.0, 8.0], abs=0.3)  # the passes the twin predicts
    assert scatter_only[2] > 9.5  # one pass's 15 % read as a threshold 1.5 mm and more too high
    assert abs(with_error[2] - 8.0) < 0.5 * abs(scatter_only[2] - 8.0)


def test_a_restored_local_controller_has_the_same_memory_estimate_and_next_move(setup):
    plan, twin = setup
    plant = _stiff_plant(plan, 3)
    ctl = FormingController(plan, twin, True)
    measured, toolpaths, b_after = formed_history(ctl, plant, 2)
    back = FormingController(plan, twin, True)
    back.restore(Restored(cycle=2, measured_mm=measured, last_toolpath_mm=toolpaths[-1], last_predicted_mm=ctl.pred,
                          b_after=b_after, b=ctl.twin.B.copy(), toolpaths_mm=toolpaths))
    np.testing.assert_array_equal(back.point_thresholds(), ctl.point_thresholds())
    assert back.threshold.mm == ctl.threshold.mm and back.gain.gain == pytest.approx(ctl.gain.gain, rel=1e-12)
    np.testing.assert_allclose(back.plan_next().coeffs_mm, ctl.plan_next().coeffs_mm, atol=1e-9)


def test_the_finishing_move_lowers_the_predicted_largest_error_inside_the_limits(setup):
    plan, twin = setup
    ctl = FormingController(plan, twin, True)
    x = 0.97 * np.asarray(plan.target.deflection_mm)  # nearly there: 3 % short everywhere
    ctl.observe(x)
    z0 = twin.lift(x)
    t = np.full(20, 9.0)
    start = _path(-12.0, 3.0, 0.0, 0.0)
    lo, hi = ctl.mpc.bounds(None)
    m = ctl.mpc.m_move
    c, pred, err = finish.finishing_move(twin, z0, ctl.target, t, start, ctl.mpc.e, ctl.mpc.row_g, lo[:m], hi[:m])
    before = float(np.max(np.abs(finish.predict(twin, z0, start, t) - ctl.target)))
    assert err < before and err < float(np.max(np.abs(x - ctl.target)))
    np.testing.assert_allclose(pred, finish.predict(twin, z0, c, t))
    assert err == pytest.approx(float(np.max(np.abs(pred - ctl.target))))
    rows = ctl.mpc.row_g @ c
    assert np.all(rows >= lo[:m] - 1e-6) and np.all(rows <= hi[:m] + 1e-6)
    assert abs(float(chebyshev.start_row() @ c)) < 1e-9  # it starts at z = 0
    # Inside the dead zone everywhere there is nothing to linearise: no finishing move.
    assert finish.finishing_move(twin, z0, ctl.target, np.full(20, 99.0), start, ctl.mpc.e, ctl.mpc.row_g,
                                 lo[:m], hi[:m]) is None


def test_a_scaled_twin_keeps_the_scaled_planner(setup):
    """A twin trained on the one-threshold input (the header says so) plans as before: deepen the plan."""
    plan, twin = setup
    config = {**twin.header["config"], "input_model": "scaled"}
    scaled = dataclasses.replace(twin, header={**twin.header, "config": config})
    ctl = FormingController(plan, scaled, True)
    assert not ctl.local and isinstance(ctl.gain, gain.GainEstimate)
    ctl.observe(np.zeros(8))
    ctl.plan_next()
    assert ctl.toolpaths_run == []


def test_the_controller_runs_the_finishing_move_only_when_it_predicts_the_target_within_its_bound(setup):
    plan, twin = setup
    target = np.asarray(plan.target.deflection_mm)
    x = target + np.array([0, 0, 0, 0.3, 0.9, 1.6, 2.2, 2.8])  # short of the target, more at the tip
    for within, expect_finish in ((0.5, True), (1e-3, False)):
        p = copy.deepcopy(plan)
        p.mpc.finish_within_mm = within
        ctl = FormingController(p, twin, True)
        ctl.observe(x - 5.0)
        ctl.observe(x)  # one move measured
        z0 = twin.lift(x)
        t = ctl.point_thresholds()
        poor = _path(-12.0, 3.0, 0.0, 0.0)  # a move the MPC might have made: well past the tip's target
        poor_eff = dead_zone.effective(poor, t)
        u, u_eff = ctl.finish(z0, poor, poor_eff, None)
        err = float(np.max(np.abs(twin.decode(twin.step(z0, u_eff)) - target)))
        if expect_finish:
            assert not np.allclose(u, poor) and err < within
            np.testing.assert_allclose(u_eff, dead_zone.effective(u, t), atol=1e-12)
        else:
            np.testing.assert_array_equal(u, poor)


def test_no_pass_whose_predicted_gain_is_inside_the_twins_error_on_it(setup):
    """A predicted gain above the scatter but below what the twin would get wrong on this pass (its
    last relative error times the pass's predicted change) is no gain."""
    plan, twin = setup
    p = copy.deepcopy(plan)
    p.job.tolerance_mm = 0.05  # out of reach: no pass is predicted to end within it
    ctl = FormingController(p, twin, True)
    x0 = np.zeros(8)
    ctl.observe(x0)
    ctl.observe(0.97 * np.asarray(p.target.deflection_mm))
    ctl.cycle = 1
    kept = (ctl.pred, ctl.u_applied, ctl.toolpath_applied, ctl.u_effective)
    nxt = ctl.plan_next()
    ctl.pred, ctl.u_applied, ctl.toolpath_applied, ctl.u_effective = kept
    gain_predicted = ctl.max_error_mm() - float(np.max(np.abs(nxt.predicted_mm - ctl.target)))
    change = float(np.max(np.abs(nxt.predicted_mm - ctl.x)))
    assert gain_predicted > p.job.stop_without_gain_mm  # the scatter alone would let it run
    ctl.last_rel_error = None  # nothing known of the twin's error: the scatter decides
    assert ctl.no_gain(p.job.stop_without_gain_mm) == ""
    ctl.last_rel_error = 0.9 * gain_predicted / change
    assert ctl.no_gain(p.job.stop_without_gain_mm) == ""
    ctl.last_rel_error = 1.1 * gain_predicted / change
    assert ctl.no_gain(p.job.stop_without_gain_mm) == "no_gain"
