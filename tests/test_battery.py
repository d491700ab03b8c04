"""The forming battery's machinery: targets reachable by construction, plans, figures."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cellrt import battery
from cellrt import plan as planlib
from cellrt.twin import chebyshev
from fakes.plant import Plant, PlantParams


@pytest.fixture(scope="module")
def targets():
    lots = battery.lots()
    return [t for j, lot in enumerate(lots) for t in battery.reachable_targets(lot, 3, 0, lot_index=j)]


def test_lots_are_nominal_and_the_jobs_stiff_lot():
    nominal, stiff = battery.lots()
    assert nominal.fake == {}
    assert stiff.fake == {"material_scale": 1.4}


def test_reachable_targets_are_what_the_plant_made_of_admissible_toolpaths(targets):
    plan = planlib.load(battery.JOB_PLAN)
    assert len(targets) == 6 and len({t.seed for t in targets}) == 6
    for t in targets:
        assert 1 <= len(t.toolpaths_mm) <= 5
        plant = Plant(PlantParams.from_dict(t.lot.fake), seed=100_000 + t.seed, coupon=1)
        for z in t.toolpaths_mm:
            c = chebyshev.fit(np.asarray(z))
            assert battery.admissible_coeffs(c, plan), c  # something the planner itself could plan
            plant.run_cycle(np.asarray(z))
        np.testing.assert_allclose(plant.deflection_mm(), t.deflection_mm, atol=1e-12)
        assert np.max(np.abs(t.deflection_mm)) >= battery.MIN_TARGET_MM


def test_targets_depend_on_the_seed_set_only(targets):
    again = battery.reachable_targets(battery.lots()[0], 3, 0)
    assert [t.deflection_mm for t in again] == [t.deflection_mm for t in targets[:3]]
    tuning = battery.reachable_targets(battery.lots()[0], 3, 1)
    assert not {t.seed for t in tuning} & {t.seed for t in targets}
    assert all(a.deflection_mm != b.deflection_mm for a, b in zip(tuning, targets[:3], strict=True))
    checking = battery.reachable_targets(battery.lots()[0], 3, 2)
    assert not {t.seed for t in checking} & ({t.seed for t in tuning} | {t.seed for t in targets})
    shipped = [{t.seed for t in battery.battery(0, 2, s)} for s in (0, 1, 2)]
    assert shipped[0] == {1, 2} and not (shipped[0] & shipped[1] or shipped[1] & shipped[2] or shipped[0] & shipped[2])


def test_admissible_rejects_what_the_planner_cannot_plan():
    plan = planlib.load(battery.JOB_PLAN)
    ok = np.array([-10.0, -10.0, 0.0, 0.0, 0.0])  # a ramp to -20 mm, starting at 0
    assert battery.admissible_coeffs(ok, plan)
    assert not battery.admissible_coeffs(ok + np.array([1.0, 0, 0, 0, 0]), plan)  # starts at 1 mm (h2)
    assert not battery.admissible_coeffs(-ok, plan)  # goes up (envelope, g2)
    assert not battery.admissible_coeffs(np.array([-40.0, -40.0, 0, 0, 0]), plan)  # box


def test_job_plan_carries_target_lot_and_method(tmp_path, targets):
    t = targets[-1]
    path = tmp_path / "p.toml"
    path.write_text(battery.job_plan(t, "paper"))
    plan = planlib.load(path)
    assert plan.target.deflection_mm == list(t.deflection_mm)
    assert plan.fake == t.lot.fake
    assert plan.twin_path.is_absolute() and plan.twin_path.exists()
    assert plan.mpc.coeff_max_mm == planlib.load(battery.JOB_PLAN).mpc.coeff_max_mm


def _run(errors, measured=None, target=(0.0,) * 7 + (-10.0,), adapt=True, first=None, code=0):
    t = battery.Target("t", battery.Lot("nominal", {}), 1, tuple(target), "reachable")
    r = battery.Run(t, adapt, "paper", code, errors_mm=list(errors), tolerance_mm=1.5, max_cycles=6,
                    box=((-30.0,) * 5, (30.0,) * 5), first_coeffs_mm=first)
    r.measured_mm = measured or [[0.0] * 8]
    return r


def test_run_judgement():
    assert _run([10, 5, 1.0]).success and _run([10, 5, 1.0]).cycles_to_tolerance == 2
    assert not _run([10, 5, 2.0]).success and _run([10, 5, 2.0]).cycles_to_tolerance is None
    assert not _run([10, 1.0], code=1).success
    # Within twice the tolerance (2.9 <= 3), then up by more than the tolerance (4.5 - 2.9 > 1.5).
    assert _run([10, 2.9, 4.5]).rise_after_near and not _run([10, 2.9, 4.3]).rise_after_near
    assert not _run([10, 5.0, 7.0]).rise_after_near  # never near
    # Past the target: tip went to -12 (2 mm past -10) at cycle 1; trackers with nothing to do are not judged.
    over = _run([10, 2, 2], measured=[[0.0] * 8, [0.3] + [0.0] * 6 + [-12.0], [0.0] * 7 + [-12.0]])
    assert math.isclose(over.overshoot_mm, 2.0) and over.overshoot
    short = _run([10, 2], measured=[[0.0] * 8, [0.0] * 7 + [-8.0]])
    assert short.overshoot_mm == 0.0 and not short.overshoot
    assert _run([1], first=[-30.0, -1, 0, 0, 0]).first_move_bound_active
    assert not _run([1], first=[-29.0, -1, 0, 0, 0]).first_move_bound_active


def test_figures_count_adaptive_and_static_apart():
    runs = [_run([10, 1.0]), _run([10, 1.2]), _run([10, 5, 3.0]), _run([10, 2.9, 4.5], first=[30.0, 0, 0, 0, 0]),
            _run([10, 1.0], adapt=False), _run([10, 4.0], adapt=False), _run([10, 4.0], adapt=False),
            _run([10, 4.0], adapt=False)]
    f = battery.figures(runs)
    assert f["jobs"] == 4
    assert f["success_frac"] == 0.5 and f["static_success_frac"] == 0.25 and f["adaptive_over_static_x"] == 2.0
    assert f["final_error_p50_mm"] == pytest.approx(np.percentile([1.0, 1.2, 3.0, 4.5], 50))
    assert f["cycles_to_tolerance_p50"] == 1.0
    assert f["rise_after_near_count"] == 1 and f["first_move_bound_active_frac"] == 0.25


def test_one_whole_dry_run_of_a_target(tmp_path, targets):
    """The battery's runner: a real dry run (processes, bus, recorder), its course read back."""
    t = targets[0]
    r = battery.run_dry(t, True, None, Path(tmp_path))
    assert r.exit_code == (0 if r.final_mm < r.tolerance_mm else 3), r  # the verdict's exit code
    assert 1 <= r.cycles <= 6 and len(r.measured_mm) == r.cycles + 1
    np.testing.assert_allclose(r.errors_mm, [np.max(np.abs(np.array(x) - t.deflection_mm)) for x in r.measured_mm])
    assert r.first_coeffs_mm is not None and abs(float(chebyshev.start_row() @ r.first_coeffs_mm)) < 1e-9
    assert not list(Path(tmp_path).iterdir())  # the run's plan, log and strip state are removed
