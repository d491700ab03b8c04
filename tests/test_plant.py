"""The surrogate plant: threshold, hardening, springback, scatter, markers, params."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellrt import geometry
from cellrt.errors import BadInput
from cellrt.twin.chebyshev import y_grid
from fakes.plant import Plant, PlantParams

Y = y_grid() / y_grid()[-1]


def bowl(depth: float) -> np.ndarray:
    """A downward single-mode path from 0 to -depth at the middle, ending at -depth/2."""
    return -depth * np.sin(0.75 * math.pi * Y) / np.sin(0.75 * math.pi * 2 / 3)


def ramp(depth: float) -> np.ndarray:
    return -depth * (1.0 - np.cos(0.5 * math.pi * Y))


def quiet(**kw) -> PlantParams:
    """No scatter at all: for exact comparisons."""
    base = dict(cycle_jitter=0.0, yield_spread=0.0, hardening_spread=0.0, initial_bow_mm=0.0, twist_deg=0.0)
    base.update(kw)
    return PlantParams(**base)


def tip_after(plant: Plant, z: np.ndarray, cycles: int = 1) -> float:
    for _ in range(cycles):
        plant.run_cycle(z)
    return float(plant.deflection_mm()[-1])


# --- forming ----------------------------------------------------------------------------------


def test_downward_toolpath_bends_down_and_reference_stays_put() -> None:
    p = Plant(quiet())
    p.run_cycle(ramp(25.0))
    d = p.deflection_mm()
    assert d[-1] < -4.0
    assert abs(d[0]) < 1e-9 and abs(d[1]) < 1e-3  # tracker 1 clamped, tracker 2 = first contact
    assert np.all(np.diff(d[1:]) <= 1e-12) and d[-2] > d[-1]  # monotone toward the free end
    up = Plant(quiet())
    up.run_cycle(-ramp(25.0))
    assert up.deflection_mm()[-1] == pytest.approx(-d[-1])


def test_bigger_amplitude_bends_more() -> None:
    tips = [tip_after(Plant(PlantParams(), seed=3, coupon=1), ramp(a)) for a in (8, 12, 16, 20, 25, 30, 40)]
    assert all(b < a for a, b in zip(tips, tips[1:], strict=False))


@settings(max_examples=25, deadline=None)
@given(a=st.floats(7.0, 45.0), b=st.floats(7.0, 45.0), coupon=st.integers(0, 50))
def test_monotone_in_amplitude_property(a: float, b: float, coupon: int) -> None:
    lo, hi = sorted((a, b))
    tip_lo = tip_after(Plant(seed=1, coupon=coupon), bowl(lo), 2)
    tip_hi = tip_after(Plant(seed=1, coupon=coupon), bowl(hi), 2)
    assert tip_hi <= tip_lo + 1e-9


def test_hardening_makes_repeated_toolpaths_bend_less() -> None:
    p = Plant(quiet())
    tips = [0.0] + [tip_after(p, bowl(20.0)) for _ in range(6)]
    inc = -np.diff(tips)
    assert np.all(inc > 0)
    assert np.all(np.diff(inc) < 0)  # every cycle less than the one before
    assert inc[5] < 0.6 * inc[0]
    flat = Plant(quiet(hardening=0.0))
    kp = []
    for _ in range(3):
        flat.run_cycle(bowl(20.0))
        kp.append(flat.curvature()[1])
    assert np.abs(kp[0]).max() > 0
    assert np.allclose(kp[1] - kp[0], kp[0]) and np.allclose(kp[2] - kp[1], kp[0])  # no hardening: no decay


def test_history_dependence_hardened_coupon_forms_less() -> None:
    fresh = Plant(quiet())
    worked = Plant(quiet())
    for _ in range(4):
        worked.run_cycle(ramp(25.0))
    before = worked.deflection_mm()[-1]
    assert tip_after(worked, bowl(15.0)) - before > tip_after(
        fresh, bowl(15.0)
    )  # smaller (less negative) increment


def test_small_toolpath_is_elastic_and_springs_back() -> None:
    params = quiet()
    p = Plant(params)
    small = bowl(0.8 * params.threshold_stroke_mm)
    p.run_cycle(small)
    assert np.allclose(p.deflection_mm(), 0.0, atol=1e-12)  # no permanent deformation
    loaded = p.loaded_deflection_mm()
    assert loaded[-1] < -1.0  # but it was bent while under load
    big = Plant(params)
    big.run_cycle(bowl(25.0))
    released, loaded = big.deflection_mm(), big.loaded_deflection_mm()
    assert released[-1] < -1.0
    assert loaded[-1] < released[-1] - 1.0  # springback: the released shape is less bent


def test_determinism_and_coupon_variation() -> None:
    z = bowl(22.0)
    a, b = Plant(seed=11, coupon=2), Plant(seed=11, coupon=2)
    for _ in range(3):
        a.run_cycle(z)
        b.run_cycle(z)
    assert np.array_equal(a.deflection_mm(), b.deflection_mm())
    la, xa, oa = a.marker_array(np.random.default_rng(5))
    lb, xb, ob = b.marker_array(np.random.default_rng(5))
    assert la == lb and np.array_equal(xa, xb) and np.array_equal(oa, ob)
    c = Plant(seed=11, coupon=3)
    for _ in range(3):
        c.run_cycle(z)
    assert not np.allclose(a.deflection_mm(), c.deflection_mm())
    a.reset()
    a.run_cycle(z)
    fresh = Plant(seed=11, coupon=2)
    fresh.run_cycle(z)
    assert np.array_equal(a.deflection_mm(), fresh.deflection_mm())


def test_yield_scatter_is_about_ten_percent() -> None:
    f = np.array([Plant(seed=4, coupon=j).material.yield_factor for j in range(200)])
    assert f.min() >= 0.9 and f.max() <= 1.1
    assert f.min() < 0.93 and f.max() > 1.07


def test_cycle_jitter_gives_free_end_scatter_of_about_1_5_mm() -> None:
    z = ramp(25.0)
    tips = []
    for seed in range(40):
        p = Plant(PlantParams(yield_spread=0.0, hardening_spread=0.0, initial_bow_mm=0.0), seed=seed)
        p.run_cycle(z)
        tips.append(p.deflection_mm()[-1])
    spread = np.ptp(tips) / 2
    assert 0.3 < spread < 2.5


def test_state_round_trip_resumes_exactly() -> None:
    a = Plant(seed=2, coupon=7)
    a.run_cycle(bowl(20.0))
    a.run_cycle(ramp(18.0))
    state = {k: v.copy() for k, v in a.state().items()}
    b = Plant(seed=2, coupon=7)
    b.load_state(state)
    assert b.cycle == 2
    a.run_cycle(bowl(25.0))
    b.run_cycle(bowl(25.0))
    assert np.array_equal(a.deflection_mm(), b.deflection_mm())
    with pytest.raises(BadInput, match="coupon"):
        Plant(seed=2, coupon=8).load_state(state)
    bad = dict(state, alpha=np.zeros(3))
    with pytest.raises(BadInput, match="alpha"):
        Plant(seed=2, coupon=7).load_state(bad)


def test_run_cycle_refuses_bad_toolpaths() -> None:
    p = Plant()
    with pytest.raises(BadInput, match="20"):
        p.run_cycle(np.zeros(19))
    z = np.zeros(20)
    z[3] = np.nan
    with pytest.raises(BadInput, match="finite"):
        p.run_cycle(z)


# --- markers ----------------------------------------------------------------------------------


def test_marker_geometry_edges_and_inset() -> None:
    params = PlantParams(vicon_noise_mm=0.0, twist_deg=0.0)
    p = Plant(params)
    labels, xyz, occ = p.marker_array(np.random.default_rng(0))
    assert labels == geometry.MARKER_LABELS and not occ.any()
    coupon = geometry.to_coupon(p.coupon_pose, xyz)
    assert np.allclose(coupon, p.marker_coupon_mm(), atol=1e-9)
    tr = coupon[:16]
    assert np.allclose(tr[0::2, 0], -(params.width_mm / 2 - geometry.EDGE_INSET_MM))
    assert np.allclose(tr[1::2, 0], params.width_mm / 2 - geometry.EDGE_INSET_MM)
    assert np.allclose(params.width_mm / 2 - np.abs(tr[:, 0]), 10.16)
    assert np.allclose(tr[0::2, 1], geometry.TRACKER_Y_MM, atol=1.0)  # flat (initial bow only)
    for _ in range(2):
        p.run_cycle(ramp(25.0))
    tr = geometry.to_coupon(p.coupon_pose, p.marker_array(np.random.default_rng(0))[1])[:16]
    width = np.linalg.norm(tr[1::2] - tr[0::2], axis=1)
    assert np.allclose(width, params.width_mm - 2 * 10.16)  # the strip bends, it does not stretch across
    mid = 0.5 * (tr[0::2] + tr[1::2])
    assert np.allclose(mid[:, 2], p.deflection_mm())


def test_vicon_noise_level() -> None:
    p = Plant(PlantParams(vicon_noise_mm=0.2))
    true = geometry.to_world(p.coupon_pose, p.marker_coupon_mm())
    rng = np.random.default_rng(1)
    err = np.stack([p.marker_array(rng)[1] - true for _ in range(300)])
    assert np.std(err) == pytest.approx(0.2, rel=0.05)
    avg = np.stack([p.marker_array(rng, frames=16)[1] - true for _ in range(300)])
    assert np.std(avg) == pytest.approx(0.05, rel=0.1)


def test_occlusions_honour_the_rate_and_are_flagged() -> None:
    p = Plant(PlantParams(occlusion_rate=0.3))
    rng = np.random.default_rng(2)
    flags = []
    for _ in range(400):
        frame = p.markers(rng)
        for label, xyz, occluded in frame:
            assert isinstance(label, str)
            if occluded:
                assert np.array_equal(xyz, np.zeros(3))
        flags.extend(o for _, _, o in frame)
    assert np.mean(flags) == pytest.approx(0.3, abs=0.02)
    _, _, occ = p.marker_array(rng, frames=8)
    assert np.mean(occ) < 0.01 + 0.3**8 * 10  # averaged: occluded only if occluded in every frame
    none = Plant(PlantParams(occlusion_rate=0.0))
    assert not any(o for _, _, o in none.markers(rng))


# --- params -----------------------------------------------------------------------------------


def test_params_from_dict_round_trip_and_ints_for_floats() -> None:
    p = PlantParams.from_dict({"hardening": 0.1, "material_scale": 1, "seed": 5, "pose_rpy_deg": [1, 2, 3]})
    assert p.hardening == 0.1 and p.material_scale == 1.0 and isinstance(p.material_scale, float)
    assert p.pose_rpy_deg == (1.0, 2.0, 3.0)
    assert PlantParams.from_dict(p.to_dict()) == p
    assert Plant(p).seed == 5


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"hardnening": 0.1}, "hardnening"),
        ({"hardening": "high"}, "hardening"),
        ({"seed": 1.5}, "seed"),
        ({"n_nodes": True}, "n_nodes"),
        ({"occlusion_rate": 1.5}, "occlusion_rate"),
        ({"vicon_noise_mm": -0.1}, "vicon_noise_mm"),
        ({"pose_xyz_mm": [1, 2]}, "pose_xyz_mm"),
        ({"n_nodes": 8}, "n_nodes"),
        ({"length_mm": 200.0}, "length_mm"),
        ({"material_scale": float("nan")}, "material_scale"),
    ],
)
def test_bad_params_name_the_key(table: dict, key: str) -> None:
    with pytest.raises(BadInput) as e:
        PlantParams.from_dict(table, "plan.toml [fake]")
    assert e.value.where.startswith(f"plan.toml [fake].{key}")


def test_material_scale_raises_the_threshold() -> None:
    soft = tip_after(Plant(quiet()), bowl(15.0))
    hard = tip_after(Plant(quiet(material_scale=1.3)), bowl(15.0))
    assert hard > soft  # less bending
    assert PlantParams().threshold_stroke_mm == pytest.approx(6.0, abs=0.1)
