r"""The surrogate sheet: an elastoplastic strip with hardening and springback, formed by a toolpath.

A stand-in for the real 316L coupon in dry runs, tests and DOE simulation. It is a
lumped curvature model, not a finite-element model: what matters is that it has the
paper's qualitative behaviour (a forming threshold, history dependence through
hardening, springback, coupon-to-coupon and cycle-to-cycle scatter) at the
paper's magnitudes (tens of mm at the free end after six DOE cycles).

Geometry (cellrt.geometry)
--------------------------
The strip (length L = 304.8, width 76.2, thickness 0.6 mm) is held at s = 0 by the
gripper; s is the arc length along the midline. The wheel first touches it at
s_2 = 50.8 mm (tracker 2, the reference y) and, as the robot moves along the
toolpath's y in [0, 120] mm, the contact sweeps s_c = s_2 + y up to 170.8 mm.
The free end beyond is carried along and only rotates. Trackers sit at
s_i = ``TRACKER_Y_MM`` = 25.4, 50.8, 90.8, ..., 290.8 mm; their markers
10.16 mm in from each edge.

State
-----
On ``n_nodes`` (default 128) evenly spaced nodes s_j in [0, L]:
  kappa_p(s)  plastic curvature (1/mm), the permanent shape;
  alpha(s)    accumulated plastic curvature sum |d kappa_p| (1/mm): hardening memory;
plus the cycle count. Material constants are per coupon (from seed and coupon).

One cycle (forward + return pass) with toolpath z (20 values, mm, z up)
----------------------------------------------------------------------
1. Imposed stroke field. The toolpath is interpolated onto the nodes the contact
   passes (s_2 <= s <= s_2 + 120; zero elsewhere) and smoothed by the bending
   zone under the wheel, a Gaussian of width ``contact_mm`` (truncated at 3 sigma):
       m(s) = (G * I z)(s)   [mm];   precomputed as one (n_nodes x 20) matrix.
2. Elastic-trial curvature. The gripper's offset z bends the strip at the
   contact like a span of effective length L_b = ``bend_span_mm`` (the compliant
   gripper plus the free length to the wheel):
       kappa_e(s) = xi_k m(s) / L_b^2,
   xi_k = 1 + ``cycle_jitter`` N(0,1) (clipped at 3 sigma) is this cycle's process
   scatter (contact pressure, slip), drawn from (seed, coupon, cycle).
   kappa_e is relative to the current, stress-free shape: every pass under the
   wheel re-forms the strip (the incremental nature of English wheeling).
3. Return mapping, once per pass (``passes_per_cycle`` = 2: forward and return),
   bilinear moment-curvature with linear isotropic hardening:
       kappa_y(s) = kappa_th + h alpha(s)                  (yield threshold)
       d(s)      = max(|kappa_e(s)| - kappa_y(s), 0) / (1 + h)
       kappa_p  += sign(kappa_e) d,      alpha += d
   with the threshold curvature of the wheel-pinched section
       kappa_th = c_y * ``wheel_factor`` * 2 sigma_y / (E t),
   sigma_y = ``yield_mpa`` * ``material_scale``, and h = c_h * ``hardening``.
   (2 sigma_y/(E t) is the free strip's elastic-limit curvature; under the wheel's
   pinch the section is already at membrane yield, so only a fraction
   ``wheel_factor`` of it is needed to bend it plastically.)
   Defaults give kappa_th * L_b^2 = 6.0 mm: a toolpath that stays within +-6 mm
   of its start leaves no permanent deformation.
4. Springback. The end is released; the elastic part kappa_e - d recovers and
   the permanent shape is kappa_p. (The stress state is not carried over; the
   loaded shape, kappa_p + kappa_e of the last pass, is kept for inspection.)

Hardening makes a repeated toolpath bend less every cycle: for a node with
excess r = |kappa_e| - kappa_y, each pass gives d = r/(1+h) and leaves
r' = r/(1+h), so increments decay geometrically by (1+h)^-2 per cycle
(h = 0.06: cycle 6 gives ~56 % of cycle 1) and a toolpath near the risen
threshold stops forming. To keep forming at the same rate, the toolpath must
go deeper each cycle: a nominal model fitted to early cycles over-predicts late ones.

Output
------
Midline by exact planar kinematics from the gripper end (trapezoid integration):
    theta(s) = int_0^s kappa_p,  y''(s) = int_0^s cos theta,  z''(s) = int_0^s sin theta,
``deflection_mm()`` = z'' at the 8 trackers (coupon frame, mm; a downward toolpath
gives negative deflection). Markers: edge points
    P +- e (cos phi b + sin phi n),  b = x'', n = (0, -sin theta, cos theta), e = W/2 - 10.16,
with a per-coupon twist phi(s) that grows linearly from 0 at s_2 to +-``twist_deg``
at the tip (the edge average cancels it), the gripper markers G1..G3 fixed in the
coupon frame, all mapped to the world through ``coupon_pose`` (the base pose
``pose_xyz_mm``/``pose_rpy_deg`` plus a per-coupon re-grip jitter), plus Vicon
noise N(0, ``vicon_noise_mm``^2) per coordinate and occlusions with probability
``occlusion_rate`` per marker (an occluded marker is flagged and reported at
(0, 0, 0), as the Vicon SDK does).

Calibration (defaults, DOE seed 0; docs/plant.md): tip after the 6 DOE cycles median
-31 mm (range -84..+88 mm); 4 PCA modes hold > 99.99 % of the DOE shapes' variance;
``cycle_jitter`` = 0.015 gives a per-cycle free-end scatter of ~0.5 mm std, 99 %
within +-1.5 mm (the paper's repeatability).

Per-coupon variation (deterministic from seed and coupon): yield factor
c_y ~ U(1 +- ``yield_spread``), hardening factor c_h ~ U(1 +- ``hardening_spread``),
an initial bow (constant kappa_p beyond s_2, tip offset ~ N(0, ``initial_bow_mm``^2)),
twist, and pose jitter.

API
---
    params = PlantParams.from_dict(plan["fake"], "plan.toml [fake]")
    plant = Plant(params, seed=7, coupon=3)
    plant.run_cycle(z_mm)             # z at cellrt.twin.chebyshev.y_grid(), 20 values
    plant.deflection_mm()             # (8,) true midline after springback
    plant.markers(rng)                # [(label, xyz_world (3,), occluded), ...]
    plant.marker_array(rng, frames=1) # (labels, xyz (19, 3), occluded (19,)); frames > 1 averages
    plant.state() / plant.load_state(d) / plant.reset()
Not modelled: Bauschinger effect, residual stress between passes, width-wise
(anticlastic) curvature, marker height above the surface, tool force.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from cellrt import geometry
from cellrt.errors import BadInput

N_TOOLPATH = 20
STATE_VERSION = 1


@dataclass(frozen=True)
class PlantParams:
    """Every knob of the surrogate plant; a plan's ``[fake]`` section sets any of them."""

    # strip
    length_mm: float = geometry.STRIP_LENGTH_MM
    width_mm: float = geometry.STRIP_WIDTH_MM
    thickness_mm: float = 0.6
    n_nodes: int = 128
    # material (316L-like) and the wheel
    youngs_mpa: float = 193_000.0
    yield_mpa: float = 290.0
    material_scale: float = 1.0
    wheel_factor: float = 0.053
    bend_span_mm: float = 150.0
    hardening: float = 0.06
    passes_per_cycle: int = 2
    contact_mm: float = 8.0
    # scatter
    yield_spread: float = 0.10
    hardening_spread: float = 0.05
    cycle_jitter: float = 0.015
    initial_bow_mm: float = 0.2
    twist_deg: float = 0.2
    # measurement and pose
    vicon_noise_mm: float = 0.2
    occlusion_rate: float = 0.0
    pose_xyz_mm: tuple[float, float, float] = (250.0, -120.0, 900.0)
    pose_rpy_deg: tuple[float, float, float] = (0.5, -1.5, 2.0)
    pose_jitter_mm: float = 2.0
    pose_jitter_deg: float = 0.5
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate("PlantParams")

    # --- construction and checking -------------------------------------------------------

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "[fake]") -> PlantParams:
        """Typed params from a plan table; unknown keys and wrong types are BadInput naming the key."""
        if not isinstance(d, Mapping):
            raise BadInput(where, f"expected a table, got {type(d).__name__}")
        hints = typing.get_type_hints(cls)
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in hints:
                known = ", ".join(f.name for f in dataclasses.fields(cls))
                raise BadInput(f"{where}.{key}", f"unknown key (known: {known})")
            kwargs[key] = _coerce(value, hints[key], f"{where}.{key}")
        params = cls.__new__(cls)
        for f in dataclasses.fields(cls):
            object.__setattr__(params, f.name, kwargs.get(f.name, f.default))
        params.validate(where)
        return params

    def to_dict(self) -> dict[str, Any]:
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
            for f in dataclasses.fields(self)
        }

    def replace(self, **changes: Any) -> PlantParams:
        return dataclasses.replace(self, **changes)

    def validate(self, where: str) -> None:
        def need(key: str, ok: bool, what: str) -> None:
            if not ok:
                raise BadInput(f"{where}.{key}", f"{what}, got {getattr(self, key)!r}")

        for key in (
            "length_mm",
            "width_mm",
            "thickness_mm",
            "youngs_mpa",
            "yield_mpa",
            "material_scale",
            "wheel_factor",
            "bend_span_mm",
            "contact_mm",
        ):
            need(
                key, math.isfinite(getattr(self, key)) and getattr(self, key) > 0, "must be a positive number"
            )
        for key in (
            "hardening",
            "cycle_jitter",
            "initial_bow_mm",
            "twist_deg",
            "vicon_noise_mm",
            "pose_jitter_mm",
            "pose_jitter_deg",
        ):
            need(key, math.isfinite(getattr(self, key)) and getattr(self, key) >= 0, "must be >= 0")
        for key in ("yield_spread", "hardening_spread"):
            need(key, 0 <= getattr(self, key) < 0.5, "must be in [0, 0.5)")
        need("cycle_jitter", self.cycle_jitter < 0.3, "must be < 0.3")
        need("occlusion_rate", 0 <= self.occlusion_rate < 1, "must be in [0, 1)")
        need("n_nodes", 32 <= self.n_nodes <= 4096, "must be in [32, 4096]")
        need("passes_per_cycle", 1 <= self.passes_per_cycle <= 10, "must be in [1, 10]")
        need("seed", self.seed >= 0, "must be >= 0")
        need(
            "length_mm",
            self.length_mm >= geometry.TRACKER_Y_MM[-1] + 5.0,
            f"must be >= {geometry.TRACKER_Y_MM[-1] + 5.0} mm (tracker 8 sits at {geometry.TRACKER_Y_MM[-1]} mm)",
        )
        need(
            "width_mm",
            self.width_mm > 2 * geometry.EDGE_INSET_MM + 1.0,
            f"must exceed twice the tracker inset ({2 * geometry.EDGE_INSET_MM} mm)",
        )
        for key in ("pose_xyz_mm", "pose_rpy_deg"):
            need(
                key,
                len(getattr(self, key)) == 3 and all(math.isfinite(v) for v in getattr(self, key)),
                "must be 3 finite numbers",
            )

    # --- derived -------------------------------------------------------------------------

    @property
    def threshold_curvature_per_mm(self) -> float:
        """kappa_th of the nominal coupon (c_y = 1), 1/mm."""
        return (
            self.wheel_factor
            * 2.0
            * self.yield_mpa
            * self.material_scale
            / (self.youngs_mpa * self.thickness_mm)
        )

    @property
    def threshold_stroke_mm(self) -> float:
        """The toolpath depth below which a fresh nominal coupon does not form: kappa_th L_b^2."""
        return self.threshold_curvature_per_mm * self.bend_span_mm**2


def _coerce(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise BadInput(where, f"expected a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise BadInput(where, f"expected a finite number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise BadInput(where, f"expected an integer, got {type(value).__name__} {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise BadInput(where, f"expected a list of {len(args)} numbers, got {value!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    raise BadInput(where, f"unsupported type {hint}")  # pragma: no cover - the dataclass has none other


# --- precomputed operators (immutable, shared by every Plant with the same geometry) -----------


@dataclass(frozen=True)
class _Operators:
    s: np.ndarray  # (n,) node arc lengths, mm
    ds: float
    stroke: np.ndarray  # (n, 20): toolpath z -> smoothed stroke field m(s)
    tracker_idx: np.ndarray  # (8,) left node of each tracker
    tracker_w: np.ndarray  # (8,) interpolation weight of the right node
    beyond_ref: np.ndarray  # (n,) bool, s >= s_2
    twist_ramp: np.ndarray  # (8,) 0 at s_2 .. 1 at the tip


@lru_cache(maxsize=16)
def _operators(length_mm: float, n_nodes: int, contact_mm: float) -> _Operators:
    s = np.linspace(0.0, length_mm, n_nodes)
    ds = float(s[1] - s[0])
    s2 = geometry.REFERENCE_Y_MM
    y = np.linspace(0.0, geometry.TOOLPATH_LENGTH_MM, N_TOOLPATH)
    # I: linear interpolation of the 20 toolpath points onto the nodes the contact passes.
    interp = np.zeros((n_nodes, N_TOOLPATH))
    inside = (s >= s2) & (s <= s2 + y[-1])
    for j in np.flatnonzero(inside):
        yy = s[j] - s2
        k = min(int(yy / (y[1] - y[0])), N_TOOLPATH - 2)
        w = (yy - y[k]) / (y[k + 1] - y[k])
        interp[j, k] += 1.0 - w
        interp[j, k + 1] += w
    # G: Gaussian bending zone, truncated at 3 sigma, normalised over the full kernel so the field tapers at the ends.
    d = s[:, None] - s[None, :]
    g = np.exp(-0.5 * (d / contact_mm) ** 2) * (np.abs(d) <= 3.0 * contact_mm)
    half = int(3.0 * contact_mm / ds)
    k = np.arange(-half, half + 1) * ds
    norm = np.exp(-0.5 * (k / contact_mm) ** 2).sum()
    stroke = (g / norm) @ interp
    t = np.asarray(geometry.TRACKER_Y_MM) / ds
    idx = np.minimum(np.floor(t).astype(int), n_nodes - 2)
    ramp = np.clip((np.asarray(geometry.TRACKER_Y_MM) - s2) / (length_mm - s2), 0.0, 1.0)
    ops = _Operators(s, ds, stroke, idx, t - idx, s >= s2, ramp)
    for a in (ops.s, ops.stroke, ops.tracker_idx, ops.tracker_w, ops.beyond_ref, ops.twist_ramp):
        a.setflags(write=False)
    return ops


def _cumtrapz(f: np.ndarray, ds: float) -> np.ndarray:
    out = np.empty_like(f)
    out[0] = 0.0
    np.cumsum((f[1:] + f[:-1]) * (0.5 * ds), out=out[1:])
    return out


@dataclass(frozen=True)
class Coupon:
    """One coupon's material and fixture, drawn from (seed, coupon)."""

    yield_factor: float
    hardening_factor: float
    bow_tip_mm: float
    twist_rad: float
    pose: np.ndarray  # 4x4 world-from-coupon

    @classmethod
    def draw(cls, params: PlantParams, seed: int, coupon: int) -> Coupon:
        rng = np.random.default_rng([seed, coupon, 0])
        u = rng.uniform(-1.0, 1.0, size=3)
        jit = rng.standard_normal(6)
        base = geometry.pose_matrix(params.pose_xyz_mm, params.pose_rpy_deg)
        grip = geometry.pose_matrix(jit[:3] * params.pose_jitter_mm, jit[3:] * params.pose_jitter_deg)
        return cls(
            yield_factor=1.0 + params.yield_spread * float(u[0]),
            hardening_factor=1.0 + params.hardening_spread * float(u[1]),
            bow_tip_mm=params.initial_bow_mm * float(rng.standard_normal()),
            twist_rad=math.radians(params.twist_deg) * float(u[2]),
            pose=base @ grip,
        )


class Plant:
    """The surrogate strip; see the module docstring for the model."""

    def __init__(self, params: PlantParams | None = None, seed: int | None = None, coupon: int = 0) -> None:
        self.params = params or PlantParams()
        self.seed = self.params.seed if seed is None else int(seed)
        if self.seed < 0 or coupon < 0:
            raise BadInput("plant", f"seed and coupon must be >= 0, got {self.seed}, {coupon}")
        self.coupon = int(coupon)
        p = self.params
        self._ops = _operators(float(p.length_mm), int(p.n_nodes), float(p.contact_mm))
        self.material = Coupon.draw(p, self.seed, self.coupon)
        self._kth = p.threshold_curvature_per_mm * self.material.yield_factor
        self._h = p.hardening * self.material.hardening_factor
        self._gain = 1.0 / p.bend_span_mm**2
        self.layout = geometry.Layout(width_mm=p.width_mm)
        self._labels = self.layout.labels
        self._gripper = np.stack([self.layout.nominal(k) for k, _ in self.layout.gripper_mm])
        self.reset()

    # --- state -----------------------------------------------------------------------------

    def reset(self) -> None:
        """Back to the fresh coupon: its initial bow, no hardening, cycle 0."""
        ops = self._ops
        span = self.params.length_mm - geometry.REFERENCE_Y_MM
        self._kp = np.where(ops.beyond_ref, 2.0 * self.material.bow_tip_mm / span**2, 0.0)
        self._alpha = np.zeros_like(self._kp)
        self._loaded = self._kp.copy()
        self._cycle = 0
        self._shape_cache: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @property
    def cycle(self) -> int:
        """Cycles run since the fresh coupon."""
        return self._cycle

    @property
    def coupon_pose(self) -> np.ndarray:
        """4x4 world-from-coupon transform (mm)."""
        return self.material.pose.copy()

    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to resume, as plain arrays (np.savez-able, no pickle)."""
        return {
            "version": np.array(STATE_VERSION),
            "seed": np.array(self.seed),
            "coupon": np.array(self.coupon),
            "cycle": np.array(self._cycle),
            "kappa_p": self._kp.copy(),
            "alpha": self._alpha.copy(),
            "kappa_loaded": self._loaded.copy(),
        }

    def load_state(self, d: Mapping[str, Any]) -> None:
        """Resume from `state()`; the plant must have been built with the same params, seed and coupon."""
        for key in ("seed", "coupon"):
            if key not in d:
                raise BadInput(f"plant state.{key}", "missing")
            if int(np.asarray(d[key])) != getattr(self, key):
                raise BadInput(
                    f"plant state.{key}", f"is {int(np.asarray(d[key]))}, this plant has {getattr(self, key)}"
                )
        arrays = {}
        for key in ("kappa_p", "alpha", "kappa_loaded"):
            if key not in d:
                raise BadInput(f"plant state.{key}", "missing")
            a = np.asarray(d[key], dtype=float)
            if a.shape != self._kp.shape or not np.all(np.isfinite(a)):
                raise BadInput(
                    f"plant state.{key}", f"expected {self._kp.shape[0]} finite values, got shape {a.shape}"
                )
            arrays[key] = a.copy()
        if "cycle" not in d or int(np.asarray(d["cycle"])) < 0:
            raise BadInput("plant state.cycle", "missing or negative")
        self._kp, self._alpha, self._loaded = arrays["kappa_p"], arrays["alpha"], arrays["kappa_loaded"]
        self._cycle = int(np.asarray(d["cycle"]))
        self._shape_cache = None

    # --- forming ---------------------------------------------------------------------------

    def _jitter(self, cycle: int) -> float:
        j = self.params.cycle_jitter
        if j == 0.0:
            return 1.0
        n = float(np.random.default_rng([self.seed, self.coupon, 1, cycle]).standard_normal())
        return 1.0 + j * max(-3.0, min(3.0, n))

    def trial_curvature(self, z_mm: np.ndarray, jitter: float = 1.0) -> np.ndarray:
        """kappa_e (1/mm) that a toolpath imposes on the nodes, relative to the current shape."""
        return (self._ops.stroke @ z_mm) * (jitter * self._gain)

    def run_cycle(self, z_mm: np.ndarray) -> None:
        """One forward + return pass along the toolpath z (mm at y_grid()), then release (springback)."""
        z = np.asarray(z_mm, dtype=float)
        if z.shape != (N_TOOLPATH,):
            raise BadInput("toolpath", f"expected {N_TOOLPATH} z values, got shape {z.shape}")
        if not np.all(np.isfinite(z)):
            raise BadInput("toolpath", "z values must be finite")
        ke = self.trial_curvature(z, self._jitter(self._cycle))
        mag, sgn = np.abs(ke), np.sign(ke)
        h, kth = self._h, self._kth
        kp, alpha = self._kp, self._alpha
        for _ in range(self.params.passes_per_cycle):
            before = kp
            d = np.maximum(mag - (kth + h * alpha), 0.0) * (1.0 / (1.0 + h))
            kp = kp + sgn * d
            alpha = alpha + d
        self._loaded = before + ke
        self._kp, self._alpha = kp, alpha
        self._cycle += 1
        self._shape_cache = None

    # --- shape -----------------------------------------------------------------------------

    def _kinematics(self, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ds = self._ops.ds
        theta = _cumtrapz(kappa, ds)
        return theta, _cumtrapz(np.cos(theta), ds), _cumtrapz(np.sin(theta), ds)

    def _at_trackers(self, f: np.ndarray) -> np.ndarray:
        i, w = self._ops.tracker_idx, self._ops.tracker_w
        return f[i] * (1.0 - w) + f[i + 1] * w

    def _shape(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self._shape_cache is None:
            theta, y, z = self._kinematics(self._kp)
            self._shape_cache = (self._at_trackers(theta), self._at_trackers(y), self._at_trackers(z))
        return self._shape_cache

    def deflection_mm(self) -> np.ndarray:
        """True midline z'' (mm) at the 8 trackers after springback (free end released)."""
        return self._shape()[2].copy()

    def loaded_deflection_mm(self) -> np.ndarray:
        """Midline z'' at the trackers under the last pass's full load (before springback)."""
        return self._at_trackers(self._kinematics(self._loaded)[2])

    def curvature(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, kappa_p, alpha) on the nodes: for plots and diagnostics."""
        return self._ops.s.copy(), self._kp.copy(), self._alpha.copy()

    def midline_mm(self) -> np.ndarray:
        """(n_nodes, 2): y'', z'' of the whole midline in the coupon frame."""
        _, y, z = self._kinematics(self._kp)
        return np.stack([y, z], axis=1)

    # --- measurement -----------------------------------------------------------------------

    def marker_coupon_mm(self) -> np.ndarray:
        """(19, 3) true marker positions in the coupon frame, in `geometry.MARKER_LABELS` order."""
        theta, y, z = self._shape()
        phi = self.material.twist_rad * self._ops.twist_ramp
        e = self.layout.edge_x_mm
        off = e * np.stack([np.cos(phi), -np.sin(theta) * np.sin(phi), np.cos(theta) * np.sin(phi)], axis=1)
        mid = np.stack([np.zeros_like(y), y, z], axis=1)
        edges = np.empty((2 * len(y), 3))
        edges[0::2] = mid - off  # L
        edges[1::2] = mid + off  # R
        return np.concatenate([edges, self._gripper])

    def marker_array(
        self, rng: np.random.Generator, frames: int = 1
    ) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
        """Vicon markers: labels, world positions (19, 3) with noise, occluded flags (19,).

        With ``frames`` > 1, the mean over that many frames of each marker's visible
        observations (occluded only if occluded in all of them), the way a snapshot
        averages frames. Occluded markers are reported at (0, 0, 0)."""
        p = self.params
        if frames < 1:
            raise BadInput("frames", f"must be >= 1, got {frames}")
        true = geometry.to_world(self.material.pose, self.marker_coupon_mm())
        n = len(true)
        shape = (frames, n)
        seen = rng.random(shape) >= p.occlusion_rate if p.occlusion_rate > 0 else np.ones(shape, bool)
        noise = (
            rng.normal(0.0, p.vicon_noise_mm, size=(*shape, 3))
            if p.vicon_noise_mm > 0
            else np.zeros((*shape, 3))
        )
        count = seen.sum(axis=0)
        occluded = count == 0
        xyz = true + (noise * seen[:, :, None]).sum(axis=0) / np.maximum(count, 1)[:, None]
        xyz[occluded] = 0.0
        return self._labels, xyz, occluded

    def markers(self, rng: np.random.Generator) -> list[tuple[str, np.ndarray, bool]]:
        """One Vicon frame as [(label, xyz_world_mm, occluded), ...]."""
        labels, xyz, occ = self.marker_array(rng)
        return [(k, xyz[i], bool(occ[i])) for i, k in enumerate(labels)]


def params_from_plan(plan: Mapping[str, Any], where: str = "plan") -> PlantParams:
    """PlantParams from a whole plan's ``[fake]`` table (defaults where there is none)."""
    fake = plan.get("fake", {})
    return PlantParams.from_dict(fake, f"{where} [fake]")


__all__ = ["Coupon", "Plant", "PlantParams", "params_from_plan"]
