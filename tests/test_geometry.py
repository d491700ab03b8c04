"""Marker frames -> coupon frame -> midline deflection, round-tripped through the plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellrt import geometry
from cellrt.errors import BadInput
from cellrt.messages import Marker
from cellrt.twin.chebyshev import y_grid
from fakes.plant import Plant, PlantParams

Y = y_grid() / y_grid()[-1]
TILTED = dict(pose_xyz_mm=(-310.0, 845.0, 1210.0), pose_rpy_deg=(25.0, -35.0, 120.0))


def formed(noise: float = 0.0, **kw) -> Plant:
    p = Plant(PlantParams(vicon_noise_mm=noise, **TILTED, **kw), seed=9, coupon=4)
    for depth in (22.0, 28.0, 15.0):
        p.run_cycle(-depth * np.sin(0.8 * math.pi * Y))
    return p


def frame_dict(p: Plant, rng: np.random.Generator, frames: int = 1) -> dict[str, np.ndarray]:
    labels, xyz, occ = p.marker_array(rng, frames)
    return {k: xyz[i] for i, k in enumerate(labels) if not occ[i]}


def test_round_trip_exact_without_noise() -> None:
    p = formed()
    m = frame_dict(p, np.random.default_rng(0))
    assert np.allclose(geometry.coupon_frame(m, p.layout), p.coupon_pose, atol=1e-9)
    d, diag = geometry.deflection_from_markers(m, p.layout)
    truth = p.deflection_mm()
    assert truth[-1] < -20.0  # a real bend, under a far-from-identity pose
    assert np.allclose(d, truth, atol=1e-9)
    assert diag["frame_rms_mm"] < 1e-9 and diag["x_offset_max_mm"] < 1e-9
    assert diag["edge_diff_max_mm"] > 0.0  # the coupon's twist shows between the edges, not in the midline
    assert diag["y_shift_max_mm"] > 0.5  # a bent strip's trackers move toward the gripper


def test_round_trip_within_noise() -> None:
    p = formed(noise=0.2)
    rng = np.random.default_rng(1)
    errs = np.stack(
        [
            geometry.deflection_from_markers(frame_dict(p, rng), p.layout)[0] - p.deflection_mm()
            for _ in range(200)
        ]
    )
    rms = np.sqrt(np.mean(errs**2, axis=0))
    assert rms[1] < 0.2  # near the reference: about the edge-averaged marker noise
    assert rms[-1] < 0.8  # at the tip: plus the frame's angular noise times the lever
    assert np.all(np.abs(errs.mean(axis=0)) < 0.1)  # unbiased
    avg = geometry.deflection_from_markers(frame_dict(p, rng, frames=25), p.layout)[0]
    assert np.allclose(avg, p.deflection_mm(), atol=0.4)


def test_accepts_marker_messages_and_tuples() -> None:
    p = formed()
    labels, xyz, occ = p.marker_array(np.random.default_rng(0))
    msgs = [Marker(label=k, position_mm=xyz[i].tolist(), occluded=bool(occ[i])) for i, k in enumerate(labels)]
    tuples = p.markers(np.random.default_rng(0))
    a = geometry.deflection_from_markers(msgs, p.layout)[0]
    b = geometry.deflection_from_markers(tuples, p.layout)[0]
    assert np.allclose(a, b) and np.allclose(a, p.deflection_mm())
    mid = geometry.midline(msgs, p.layout)
    assert mid.points_mm.shape == (8, 3) and not mid.single_edge.any()


def test_single_edge_is_used_and_flagged() -> None:
    p = formed()
    m = frame_dict(p, np.random.default_rng(0))
    del m["T6R"]
    d, diag = geometry.deflection_from_markers(m, p.layout)
    assert diag["single_edge"] == 1.0
    assert abs(d[5] - p.deflection_mm()[5]) < 0.5  # one edge: off by the twist only


@pytest.mark.parametrize("label", ["G3", "T1L", "G1"])
def test_missing_reference_marker_is_named(label: str) -> None:
    m = frame_dict(formed(), np.random.default_rng(0))
    del m[label]
    with pytest.raises(BadInput) as e:
        geometry.coupon_frame(m)
    assert e.value.where == label


def test_occluded_reference_marker_is_named() -> None:
    p = formed()
    frame = [(k, x, k == "G2") for k, x, _ in p.markers(np.random.default_rng(0))]
    with pytest.raises(BadInput, match="G2"):
        geometry.deflection_from_markers(frame, p.layout)


def test_whole_tracker_pair_missing_is_named() -> None:
    m = frame_dict(formed(), np.random.default_rng(0))
    del m["T5L"], m["T5R"]
    with pytest.raises(BadInput) as e:
        geometry.deflection_from_markers(m)
    assert e.value.where == "T5L/T5R"


def test_nan_position_is_named() -> None:
    m = frame_dict(formed(), np.random.default_rng(0))
    m["T7L"] = np.array([1.0, np.nan, 2.0])
    with pytest.raises(BadInput) as e:
        geometry.deflection_from_markers(m)
    assert e.value.where == "T7L"
    m["T7L"] = np.array([1.0, 2.0])
    with pytest.raises(BadInput, match="T7L"):
        geometry.deflection_from_markers(m)


def test_degenerate_and_mislabelled_frames_are_refused() -> None:
    m = frame_dict(formed(), np.random.default_rng(0))
    line = dict(m)
    for i, k in enumerate(geometry.FRAME_MARKERS):
        line[k] = np.array([float(i), 0.0, 0.0])  # all five on one line
    with pytest.raises(BadInput, match="degenerate"):
        geometry.coupon_frame(line)
    swapped = dict(m, T1L=m["T1R"], T1R=m["T1L"])
    with pytest.raises(BadInput, match="swapped"):
        geometry.coupon_frame(swapped)


def test_average_markers() -> None:
    frames = [
        {"A": np.array([0.0, 0.0, 0.0])},
        {"A": np.array([2.0, 0.0, 0.0]), "B": np.ones(3)},
        [("A", [1.0, 0.0, 0.0], False), ("B", [9.0, 9.0, 9.0], True)],
    ]
    mean, spread = geometry.average_markers(frames)
    assert np.allclose(mean["A"], [1.0, 0.0, 0.0]) and np.allclose(mean["B"], 1.0)
    assert spread["A"] == pytest.approx(np.std([0.0, 2.0, 1.0])) and spread["B"] == 0.0


def test_layout_and_pose_helpers() -> None:
    assert len(geometry.MARKER_LABELS) == 19 and geometry.MARKER_LABELS[:2] == ("T1L", "T1R")
    assert geometry.TRACKER_Y_MM[geometry.REFERENCE_TRACKER - 1] == geometry.REFERENCE_Y_MM
    assert geometry.DEFAULT_LAYOUT.edge_x_mm == pytest.approx(76.2 / 2 - 10.16)
    with pytest.raises(BadInput):
        geometry.DEFAULT_LAYOUT.nominal("T9L")
    t = geometry.pose_matrix((1, 2, 3), (10, 20, 30))
    assert np.allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3)) and np.linalg.det(t[:3, :3]) == pytest.approx(1.0)
    pts = np.random.default_rng(0).normal(size=(5, 3))
    assert np.allclose(geometry.to_coupon(t, geometry.to_world(t, pts)), pts)


def test_unlabelled_markers_of_a_strip_bent_since_the_last_capture_get_their_labels():
    """The free end moved 40 mm since the expected positions were taken: pair by pair from the clamp."""
    from cellrt.geometry import DEFAULT_LAYOUT, assign_along_strip, assign_unlabelled, tracker_labels

    flat = {k: DEFAULT_LAYOUT.nominal(k) for k in tracker_labels()}
    ys = np.array(DEFAULT_LAYOUT.tracker_y_mm)
    bend = -40.0 * ((ys - ys[0]) / (ys[-1] - ys[0])) ** 2  # z'' of each tracker, 0 at the clamp, -40 at the tip
    bent = {k: p + np.array([0.0, 0.0, bend[int(k[1:-1]) - 1]]) for k, p in flat.items()}
    rng = np.random.default_rng(0)
    order = rng.permutation(len(bent))
    points = np.stack(list(bent.values()))[order]
    named = assign_along_strip(points, flat, gate_mm=15.0)
    assert set(named) == set(bent) and all(np.allclose(named[k], bent[k]) for k in bent)
    # Nearest-to-where-it-was alone cannot follow the free end that far.
    assert len(assign_unlabelled(points, flat, gate_mm=15.0)) < len(bent)
