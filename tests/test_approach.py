"""The safe-side approach (cellrt/approach.py) and how the runtime plans with it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cellrt import approach
from cellrt import plan as planlib
from cellrt.cycle.controller import make_mpc, plan_reference
from cellrt.twin import twinfile

ROOT = Path(__file__).resolve().parent.parent


def test_reference_is_the_share_of_the_way_the_uncertainty_allows():
    x = np.array([0.0, 0.0, -1.0, -2.0, -4.0, -6.0, -8.0, -10.0])
    r = np.array([0.0, 0.0, -2.0, -6.0, -12.0, -20.0, -28.0, -36.0])
    np.testing.assert_allclose(approach.reference(x, r, 0.0), r)
    half = approach.reference(x, r, 1.0)
    np.testing.assert_allclose(half, x + 0.5 * (r - x))
    # If the real change is off by at most rho of the planned one, the strip cannot pass the target.
    for rho in (0.1, 0.5, 1.0, 3.0):
        planned = approach.reference(x, r, rho) - x
        worst = x + (1.0 + rho) * planned
        assert np.all(np.abs(worst - x) <= np.abs(r - x) + 1e-12)


def test_relative_error_of_the_last_prediction():
    x_prev = np.zeros(8)
    pred = np.array([0, 0, 0, -1, -2, -4, -6, -8.0])
    meas = np.array([0, 0, 0, -1, -3, -6, -9, -12.0])
    assert approach.relative_error(x_prev, pred, meas, 1.5) == pytest.approx(0.5)  # 4 mm more than 8
    assert approach.relative_error(x_prev, np.full(8, -0.5), meas, 1.5) is None  # predicted nothing to speak of
    assert approach.uncertainty(None, 1.0, 0.1, 3.0) == 1.0
    assert approach.uncertainty(0.01, 1.0, 0.1, 3.0) == 0.1 and approach.uncertainty(9.0, 1.0, 0.1, 3.0) == 3.0


@pytest.fixture(scope="module")
def setup():
    plan = planlib.load(ROOT / "plans" / "large-deformation.toml")
    twin = twinfile.load(plan.twin_path)
    return plan, twin


def _first_move_prediction(plan, twin, method: str, rho_last: float | None):
    plan.mpc.method = method
    x = np.zeros(8)
    # A third of the large bend: close enough that the paper's first move is not held by the box.
    target = np.asarray(plan.target.deflection_mm) / 3.0
    z_ref = plan_reference(plan, twin, x, target, rho_last, twin.lift(target))
    res = make_mpc(plan, twin).solve(twin.lift(x), z_ref, warm_start=False)
    return twin.decode(twin.step(twin.lift(x), res.first_coeffs_mm)), target


def test_the_safe_method_plans_a_first_move_short_of_the_target(setup):
    plan, twin = setup
    pred_paper, target = _first_move_prediction(plan, twin, "paper", None)
    pred_safe, _ = _first_move_prediction(plan, twin, "safe", None)
    tip_gap = -target[-1]
    # The paper's MPC plans a first move the twin thinks gets most of the way; the safe one at most
    # 1/(1 + rho_prior) = half of it, so a strip twice as soft as the twin thinks still ends short.
    assert -pred_paper[-1] > 0.8 * tip_gap
    assert -pred_safe[-1] <= 0.5 * tip_gap + 1.0
    assert -pred_safe[-1] < -pred_paper[-1]
    # Once the twin has predicted well (rho at its floor), the safe plan goes nearly all the way.
    pred_sure, _ = _first_move_prediction(plan, twin, "safe", 0.0)
    assert -pred_sure[-1] > -pred_safe[-1]


def test_the_paper_method_ignores_the_uncertainty(setup):
    plan, twin = setup
    plan.mpc.method = "paper"
    target = np.asarray(plan.target.deflection_mm)
    z_target = twin.lift(target)
    assert plan_reference(plan, twin, np.zeros(8), target, 2.0, z_target) is z_target


def test_the_plan_says_which_method(tmp_path):
    text = (ROOT / "plans" / "large-deformation.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace('method = "safe"', 'method = "bold"'))
    with pytest.raises(planlib.BadInput, match="mpc.method"):
        planlib.load(bad)
