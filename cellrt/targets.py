"""Named target shapes: what a strip bent by the wheel can become.

The wheel works the strip only between the first and last contact (s = 50.8 to
170.8 mm, trackers 2 to 5); beyond, the free end stays straight and only
rotates. A reachable target is therefore a curvature field over the worked zone,
integrated from the clamp. `scale_mm` is the deflection wanted at the tip
(tracker 8); negative is downward, like the paper's convex parts.
"""

from __future__ import annotations

import numpy as np

from cellrt import geometry

WORK_START_MM = geometry.REFERENCE_Y_MM
WORK_END_MM = geometry.REFERENCE_Y_MM + geometry.TOOLPATH_LENGTH_MM


def _deflection(kappa_of_s, n: int = 2001) -> np.ndarray:
    s = np.linspace(0.0, geometry.TRACKER_Y_MM[-1], n)
    k = kappa_of_s(s)
    ds = s[1] - s[0]
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * ds)])
    sin = np.sin(theta)
    z = np.concatenate([[0.0], np.cumsum(0.5 * (sin[1:] + sin[:-1]) * ds)])
    return np.interp(geometry.TRACKER_Y_MM, s, z)


def _shape(profile) -> np.ndarray:
    """Deflection at the trackers for a unit curvature profile over the worked zone (1/mm)."""

    def kappa(s: np.ndarray) -> np.ndarray:
        t = (s - WORK_START_MM) / (WORK_END_MM - WORK_START_MM)
        return np.where((t >= 0) & (t <= 1), profile(np.clip(t, 0, 1)), 0.0) * 1e-4

    return _deflection(kappa)


PROFILES = {
    "arc": lambda t: np.ones_like(t),  # constant curvature over the worked zone
    "ramp": lambda t: 2.0 * t,  # curvature growing toward the last contact
    "hump": lambda t: np.sin(np.pi * t) * np.pi / 2,  # curvature peaked mid-zone
}


def named_target(name: str, scale_mm: float) -> np.ndarray:
    """8 deflections (mm) of the named shape, scaled so tracker 8 sits at `scale_mm`.

    The scale is found by bisection on the curvature amplitude, so large bends keep
    their exact kinematics (no small-angle shortcut). Raises KeyError for an unknown name.
    """
    profile = PROFILES[name]
    if scale_mm == 0:
        return np.zeros(len(geometry.TRACKER_Y_MM))
    sign = -1.0 if scale_mm < 0 else 1.0
    lo, hi = 0.0, 200.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        tip = _shape(lambda t, a=mid: a * profile(t))[-1]
        if abs(tip) < abs(scale_mm):
            lo = mid
        else:
            hi = mid
    return sign * _shape(lambda t: 0.5 * (lo + hi) * profile(t))
