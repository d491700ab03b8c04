"""Marker frames -> coupon frame -> midline deflection (the cell's metrology, docs/method.md, the cell and what is measured).

Frames and sign convention
--------------------------
* world: the Vicon frame (mm). x and y in the table plane, z up.
* coupon (x'', y'', z''): origin on the strip's midline at the gripper's clamp
  line; y'' along the strip from the gripper toward the free end; z'' out of the
  strip's plane, on the side the robot (marker G3) is; x'' = y'' x z'' across
  the width. A flat strip lies in z'' = 0. Right-handed: looking from the
  gripper toward the free end with z'' up, +x'' is to the right.
* deflection delta_i = z'' of the midline at tracker i (mm), relative to the flat
  strip. A downward toolpath (z < 0) bends the strip downward: delta < 0.

Marker naming
-------------
``T{i}L`` / ``T{i}R`` for i = 1..8: the tracker pair at location i, on the left
(-x'') and right (+x'') edge, ``EDGE_INSET_MM`` (10.16 mm) in from the edge.
``G1``, ``G2``, ``G3``: the three markers on the gripper and UR robot (G1 left
jaw, G2 right jaw, G3 the robot's flange behind and above the clamp).

Tracker locations along the 304.8 mm strip (``TRACKER_Y_MM``, distance from the
gripper end): 1 at 25.4 (behind the wheel, in the clamped, never-worked part);
2 at 50.8 = the reference y, the first wheel contact (the toolpath's y = 0);
3..8 every 40 mm toward the free end: 90.8, 130.8, 170.8 (= 50.8 + 120, the
last wheel contact), 210.8, 250.8, 290.8 (8, 14 mm from the tip).

Coupon frame
------------
The coupon frame is the rigid transform that best maps the reference markers'
nominal coupon coordinates (T1L, T1R, G1, G2, G3: ``Layout.nominal``) onto their
measured world positions (Kabsch / orthogonal Procrustes):
    R, o = argmin sum_j |R p_j + o - w_j|^2,   R in SO(3),
so world = R @ coupon + o and coupon = R.T @ (world - o). A plane through tracker
1 and the jaws alone would be noisy: its 25 mm baseline turns 0.2 mm of Vicon
noise into ~2 mm at the tip; the fit over all five markers (G3 150 mm behind the
clamp) keeps it to ~0.4 mm rms for one frame (averaging frames reduces it further).

Midline: the mean of the two edges' coupon coordinates per tracker (one edge if
the other is occluded, flagged in the diagnostics); deflection = its z''.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cellrt.errors import BadInput

N_TRACKERS = 8
STRIP_LENGTH_MM = 304.8
STRIP_WIDTH_MM = 76.2
EDGE_INSET_MM = 10.16
REFERENCE_TRACKER = 2  # location 2: the reference y, the first wheel contact
TRACKER_Y_MM: tuple[float, ...] = (25.4, 50.8, 90.8, 130.8, 170.8, 210.8, 250.8, 290.8)
REFERENCE_Y_MM = TRACKER_Y_MM[REFERENCE_TRACKER - 1]
TOOLPATH_LENGTH_MM = 120.0  # the toolpath's y range; the wheel works s in [50.8, 170.8]

# Gripper/robot markers in the coupon frame (mm): jaw markers outside the strip's edges,
# 20 mm behind the clamp line and 15 mm up; G3 on the flange, 150 mm behind and 60 mm up.
GRIPPER_MARKERS_MM: dict[str, tuple[float, float, float]] = {
    "G1": (-60.0, -20.0, 15.0),
    "G2": (60.0, -20.0, 15.0),
    "G3": (0.0, -150.0, 60.0),
}
FRAME_MARKERS: tuple[str, ...] = ("T1L", "T1R", "G1", "G2", "G3")
# A reference marker farther than this from where the layout puts it means a wrong label or a moved part.
FRAME_TOLERANCE_MM = 5.0


def tracker_labels(n: int = N_TRACKERS) -> tuple[str, ...]:
    return tuple(f"T{i}{side}" for i in range(1, n + 1) for side in ("L", "R"))


MARKER_LABELS: tuple[str, ...] = tracker_labels() + tuple(GRIPPER_MARKERS_MM)


@dataclass(frozen=True)
class Layout:
    """Where every marker sits on a flat coupon, in the coupon frame (mm)."""

    width_mm: float = STRIP_WIDTH_MM
    edge_inset_mm: float = EDGE_INSET_MM
    tracker_y_mm: tuple[float, ...] = TRACKER_Y_MM
    gripper_mm: tuple[tuple[str, tuple[float, float, float]], ...] = tuple(GRIPPER_MARKERS_MM.items())

    @property
    def edge_x_mm(self) -> float:
        """|x''| of the tracker markers: half the width less the inset."""
        return self.width_mm / 2.0 - self.edge_inset_mm

    @property
    def labels(self) -> tuple[str, ...]:
        return tracker_labels(len(self.tracker_y_mm)) + tuple(k for k, _ in self.gripper_mm)

    def nominal(self, label: str) -> np.ndarray:
        """The marker's coupon coordinates on the flat strip."""
        for k, xyz in self.gripper_mm:
            if k == label:
                return np.array(xyz, dtype=float)
        if len(label) >= 3 and label[0] == "T" and label[-1] in "LR" and label[1:-1].isdigit():
            i = int(label[1:-1])
            if 1 <= i <= len(self.tracker_y_mm):
                x = self.edge_x_mm if label[-1] == "R" else -self.edge_x_mm
                return np.array([x, self.tracker_y_mm[i - 1], 0.0])
        raise BadInput(label, "not a marker of this layout")


DEFAULT_LAYOUT = Layout()

MarkerLike = Any  # cellrt.messages.Marker, or (label, xyz, occluded) / (label, xyz)
Markers = Mapping[str, Sequence[float] | np.ndarray] | Iterable[MarkerLike]


def visible_markers(markers: Markers) -> dict[str, np.ndarray]:
    """label -> world position (mm) of every marker that is not occluded.

    Accepts a mapping label -> xyz (all visible), a list of `cellrt.messages.Marker`,
    or a list of (label, xyz[, occluded]) tuples. A visible marker with a non-finite
    or wrongly shaped position is BadInput naming its label.
    """
    out: dict[str, np.ndarray] = {}
    items: Iterable[tuple[str, Any, bool]]
    if isinstance(markers, Mapping):
        items = ((k, v, False) for k, v in markers.items())
    else:
        items = (_unpack(m) for m in markers)
    for label, pos, occluded in items:
        if occluded:
            continue
        p = np.asarray(pos, dtype=float)
        if p.shape != (3,):
            raise BadInput(label, f"marker position must be 3 numbers, got shape {p.shape}")
        if not np.all(np.isfinite(p)):
            raise BadInput(label, f"marker position {p.tolist()} is not finite")
        out[label] = p
    return out


def _unpack(m: MarkerLike) -> tuple[str, Any, bool]:
    if hasattr(m, "label") and hasattr(m, "position_mm"):
        return m.label, m.position_mm, bool(getattr(m, "occluded", False))
    if isinstance(m, tuple | list) and len(m) in (2, 3):
        return str(m[0]), m[1], bool(m[2]) if len(m) == 3 else False
    raise BadInput("markers", f"not a marker: {m!r}")


def average_markers(frames: Iterable[Markers]) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Mean world position of each label over the frames it is visible in, and its spread.

    The spread is the largest per-axis standard deviation (mm) over the frames
    (0 for a label seen once). Labels never visible are simply absent.
    """
    sums: dict[str, list[np.ndarray]] = {}
    for frame in frames:
        for label, p in visible_markers(frame).items():
            sums.setdefault(label, []).append(p)
    mean = {k: np.mean(v, axis=0) for k, v in sums.items()}
    spread = {k: float(np.max(np.std(v, axis=0))) for k, v in sums.items()}
    return mean, spread


def _require(seen: Mapping[str, np.ndarray], labels: Sequence[str]) -> None:
    missing = [k for k in labels if k not in seen]
    if missing:
        raise BadInput(missing[0], f"marker missing or occluded (missing: {', '.join(missing)})")


def coupon_frame(markers: Markers, layout: Layout = DEFAULT_LAYOUT) -> np.ndarray:
    """The 4x4 world-from-coupon transform, fitted to T1L, T1R, G1, G2, G3 (see the module doc)."""
    seen = visible_markers(markers)
    t, _ = _fit_frame(seen, layout)
    return t


def _fit_frame(seen: Mapping[str, np.ndarray], layout: Layout) -> tuple[np.ndarray, float]:
    _require(seen, FRAME_MARKERS)
    p = np.stack([layout.nominal(k) for k in FRAME_MARKERS])
    w = np.stack([seen[k] for k in FRAME_MARKERS])
    pc, wc = p.mean(axis=0), w.mean(axis=0)
    wd = w - wc
    sv = np.linalg.svd(wd, compute_uv=False)
    if sv[1] < 1.0:  # all five on (nearly) one line: no orientation to be had
        raise BadInput(",".join(FRAME_MARKERS), f"reference markers are degenerate (spread {sv.tolist()} mm)")
    h = (p - pc).T @ wd  # 3x3 cross-covariance
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    origin = wc - rot @ pc
    resid = np.linalg.norm(w - (p @ rot.T + origin), axis=1)
    worst = int(np.argmax(resid))
    if resid[worst] > FRAME_TOLERANCE_MM:
        raise BadInput(
            FRAME_MARKERS[worst],
            f"reference marker is {resid[worst]:.1f} mm from the layout (> {FRAME_TOLERANCE_MM} mm): "
            "wrong label, swapped edges, or the coupon moved in the gripper",
        )
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = origin
    return t, float(math.sqrt(np.mean(resid**2)))


def to_coupon(world_from_coupon: np.ndarray, xyz_world: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> coupon coordinates (..., 3)."""
    r, o = world_from_coupon[:3, :3], world_from_coupon[:3, 3]
    return (np.asarray(xyz_world, dtype=float) - o) @ r


def to_world(world_from_coupon: np.ndarray, xyz_coupon: np.ndarray) -> np.ndarray:
    """Coupon points (..., 3) -> world coordinates (..., 3)."""
    r, o = world_from_coupon[:3, :3], world_from_coupon[:3, 3]
    return np.asarray(xyz_coupon, dtype=float) @ r.T + o


@dataclass(frozen=True)
class Midline:
    """The midline at each tracker in the coupon frame, and how it was obtained."""

    points_mm: np.ndarray  # (n, 3): x'', y'', z'' of the edge average
    left_mm: np.ndarray  # (n, 3), NaN where occluded
    right_mm: np.ndarray  # (n, 3), NaN where occluded
    world_from_coupon: np.ndarray  # 4x4
    frame_rms_mm: float

    @property
    def deflection_mm(self) -> np.ndarray:
        return self.points_mm[:, 2]

    @property
    def single_edge(self) -> np.ndarray:
        return np.isnan(self.left_mm[:, 0]) | np.isnan(self.right_mm[:, 0])


def midline(markers: Markers, layout: Layout = DEFAULT_LAYOUT) -> Midline:
    """Coupon frame from the reference markers, then the mean of each tracker pair.

    A tracker with one edge occluded uses the other edge alone; with both edges
    occluded it is BadInput naming the pair.
    """
    seen = visible_markers(markers)
    t, rms = _fit_frame(seen, layout)
    n = len(layout.tracker_y_mm)
    nan3 = np.full(3, np.nan)
    left = np.stack([seen.get(f"T{i}L", nan3) for i in range(1, n + 1)])
    right = np.stack([seen.get(f"T{i}R", nan3) for i in range(1, n + 1)])
    left_c, right_c = to_coupon(t, left), to_coupon(t, right)
    both = np.stack([left_c, right_c])
    gone = np.all(np.isnan(both[:, :, 0]), axis=0)
    if np.any(gone):
        i = int(np.argmax(gone)) + 1
        raise BadInput(f"T{i}L/T{i}R", "both markers of the tracker pair are missing or occluded")
    points = np.nanmean(both, axis=0)
    return Midline(points, left_c, right_c, t, rms)


def deflection_from_markers(
    markers: Markers, layout: Layout = DEFAULT_LAYOUT
) -> tuple[np.ndarray, dict[str, float]]:
    """Midline deflection (8,) in mm and diagnostics (mm unless named otherwise).

    Diagnostics: ``frame_rms_mm`` (fit residual of the reference markers),
    ``edge_diff_max_mm`` (largest |z''_L - z''_R|: twist), ``x_offset_max_mm``
    (largest |x''| of the midline: should be ~0), ``y_shift_max_mm`` (largest
    difference of y'' from the flat layout: foreshortening of a bent strip),
    ``single_edge`` (count of trackers seen on one edge only).
    """
    m = midline(markers, layout)
    diff = m.left_mm[:, 2] - m.right_mm[:, 2]
    finite = diff[np.isfinite(diff)]
    diag = {
        "frame_rms_mm": m.frame_rms_mm,
        "edge_diff_max_mm": float(np.max(np.abs(finite))) if finite.size else 0.0,
        "x_offset_max_mm": float(np.max(np.abs(m.points_mm[:, 0]))),
        "y_shift_max_mm": float(np.max(np.abs(m.points_mm[:, 1] - np.asarray(layout.tracker_y_mm)))),
        "single_edge": float(np.count_nonzero(m.single_edge)),
    }
    return m.deflection_mm.copy(), diag


def missing_edges(markers: Markers, layout: Layout = DEFAULT_LAYOUT) -> list[str]:
    """The tracker markers absent from a tracker pair whose other edge is seen: the midline there
    comes from one edge alone. (A pair with both edges gone is no midline: `midline` refuses it.)"""
    seen = visible_markers(markers)
    out = []
    for i in range(1, len(layout.tracker_y_mm) + 1):
        left, right = f"T{i}L", f"T{i}R"
        if (left in seen) != (right in seen):
            out.append(right if left in seen else left)
    return out


def _rigid(p: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform best mapping points p (n, 3) onto w (n, 3), n >= 3 (Kabsch)."""
    pc, wc = p.mean(axis=0), w.mean(axis=0)
    u, _, vt = np.linalg.svd((p - pc).T @ (w - wc))
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = wc - rot @ pc
    return t


def layout_in_world(gripper_markers: Mapping[str, Sequence[float] | np.ndarray],
                    layout: Layout = DEFAULT_LAYOUT) -> dict[str, np.ndarray]:
    """Where a flat strip's tracker markers would be in the world, placed by the gripper's markers
    (G1..G3, all three needed): the first guess for labelling unlabelled markers."""
    names = [k for k, _ in layout.gripper_mm]
    missing = [k for k in names if k not in gripper_markers]
    if missing:
        raise BadInput(missing[0], f"gripper marker missing or occluded (missing: {', '.join(missing)})")
    t = _rigid(np.stack([layout.nominal(k) for k in names]),
               np.stack([np.asarray(gripper_markers[k], dtype=float) for k in names]))
    trackers = tracker_labels(len(layout.tracker_y_mm))
    world = to_world(t, np.stack([layout.nominal(k) for k in trackers]))
    return {k: world[i] for i, k in enumerate(trackers)}


def assign_unlabelled(points: Sequence[Sequence[float]] | np.ndarray, expected: Mapping[str, np.ndarray],
                      gate_mm: float) -> dict[str, np.ndarray]:
    """Labels for unlabelled markers: each expected label takes the nearest point, nearest pairs first,
    one point per label and one label per point; a label with no point within gate_mm stays unassigned
    (occluded), and so does a point near no expected marker (a stray reflection)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    labels = list(expected)
    if not len(pts) or not labels:
        return {}
    exp = np.stack([np.asarray(expected[k], dtype=float) for k in labels])
    dist = np.linalg.norm(exp[:, None, :] - pts[None, :, :], axis=2)
    out: dict[str, np.ndarray] = {}
    used_pts: set[int] = set()
    for flat in np.argsort(dist, axis=None):
        i, j = divmod(int(flat), len(pts))
        if dist[i, j] > gate_mm:
            break
        if labels[i] in out or j in used_pts:
            continue
        out[labels[i]] = pts[j].copy()
        used_pts.add(j)
    return out


def assign_along_strip(points: Sequence[Sequence[float]] | np.ndarray, expected: Mapping[str, np.ndarray],
                       gate_mm: float, layout: Layout = DEFAULT_LAYOUT) -> dict[str, np.ndarray]:
    """Labels for the strip's unlabelled markers, tracker pair by tracker pair from the clamped end.

    A cycle of forming moves the free end by tens of mm from where the last capture saw it, too far
    for a nearest-marker gate; near the clamp it moves little. So each pair is looked for where it
    was plus the displacement the pairs found before it predict (linear in y from the last two), and
    `assign_unlabelled` names it within gate_mm of that prediction."""
    remaining = [np.asarray(p, dtype=float) for p in np.asarray(points, dtype=float).reshape(-1, 3)]
    out: dict[str, np.ndarray] = {}
    found: list[tuple[float, np.ndarray]] = []  # (y of the pair, its displacement from expected)
    for i, y in enumerate(layout.tracker_y_mm, start=1):
        pair = [lb for lb in (f"T{i}L", f"T{i}R") if lb in expected]
        if not pair:
            continue
        if len(found) >= 2:
            (y0, d0), (y1, d1) = found[-2], found[-1]
            shift = d1 + (d1 - d0) * (y - y1) / (y1 - y0)
        else:
            shift = found[-1][1] if found else np.zeros(3)
        got = assign_unlabelled(remaining, {lb: np.asarray(expected[lb], dtype=float) + shift for lb in pair}, gate_mm)
        for lb, p in got.items():
            out[lb] = p
            remaining = [q for q in remaining if q is not p and not np.array_equal(q, p)]
        if got:
            found.append((y, np.mean([got[lb] - np.asarray(expected[lb], dtype=float) for lb in got], axis=0)))
    return out


def pose_matrix(xyz_mm: Sequence[float], rpy_deg: Sequence[float]) -> np.ndarray:
    """4x4 transform from a translation (mm) and roll-pitch-yaw (deg, R = Rz(yaw) Ry(pitch) Rx(roll))."""
    r, p, y = (math.radians(a) for a in rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    t = np.eye(4)
    t[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    t[:3, 3] = xyz_mm
    return t
