r"""The paper's design of experiments (docs/method.md, the design of experiments), as data and as a plan.

Base toolpaths
--------------
z(y) = A sin(2 pi f y + phi) + T y, y in [0, 1] the normalised toolpath position
(y_mm = 120 y at the 20 points of `chebyshev.y_grid()`), A in [10, 30] mm,
f in (0, 1), phi in [0, 2 pi), T in [-1, 1] mm. Every base path is shifted to start
at z = 0 (the MPC's h2 makes every planned path start there too):
    z~(y) = z(y) - z(0) = A (sin(2 pi f y + phi) - sin phi) + T y.

20 base paths: 16 downward (indices 0..15), 4 upward (16..19). Downward means:
  * the path never rises above its start (max z~ <= 0.5 mm: the small T y term may
    lift it a hair where the sine is flat),
  * it ends below its start (z~(1) <= -1 mm, the MPC's g2 with a margin),
  * single mode, no oscillation: z~ has at most one interior extremum,
  * a real depth: -min z~ in [A/2, 1.25 A] (so depths of about 5..38 mm).
Upward is the mirror image (z~ >= -0.5, z~(1) >= 1, max z~ in [A/2, 1.25 A]).
For a downward path the sine must be falling at the start and the arc must not
climb back over its start: phi in (pi/2, 3 pi/2) and 2 pi f <= 3 pi - 2 phi; an
upward path uses phi + pi. Parameters are drawn per group with A and T stratified
(one draw in each of n equal bins, bins shuffled: a Latin hypercube in (A, T)),
and (phi, f) drawn uniformly in the admissible region, redrawn until the
conditions above hold. Everything comes from `numpy.random.default_rng([seed, ...])`.

Sequences (Latin hypercube over the base paths)
-----------------------------------------------
80 parts x 6 cycle slots. For each slot independently, the column of base-path
indices is a random permutation of [0..19] repeated 4 times: every base path is
used exactly 4 times in every slot (for a part count not a multiple of 20, the
counts in a slot differ by at most one). The slots' columns are independent,
so each part gets its own combination.

Plan TOML (`cellrt doe`), read with tomllib
-------------------------------------------
    [job]
    name = "doe"
    kind = "sequence"          # apply the listed toolpaths in order; no MPC
    max_cycles = 6
    [campaign]
    flat_limit_mm = 2.0        # a coupon bent more than this before cycle 1 is refused (cellrt/sequence.py)
    [doe]
    seed = 0
    parts = 80
    cycles = 6
    y_mm = [0.0, ..., 120.0]   # 20 points
    [[doe.base_params]]        # 20 tables, in base-path index order
    index = 0
    direction = "down"         # or "up"
    A = ...  f = ...  phi = ...  T = ...  z0_mm = ...   # z0_mm = A sin(phi), the shift
    [[sequence]]               # 80 tables
    part = 0
    base = [i0, ..., i5]       # base-path index per cycle
    toolpaths_mm = [[20 z values], ... 6 rows]   # rounded to 1e-4 mm

Simulated training set (`cellrt doe --simulate --out FILE.npz`)
----------------------------------------------------------------
np.load(FILE, allow_pickle=False) gives:
    X          (parts, 7, 8) float64  measured midline deflection (mm): the initial shape,
                                      then after each of the 6 cycles; through the
                                      plant's markers and cellrt.geometry, as the cell measures
    X_true     (parts, 7, 8) float64  the plant's true deflection (no Vicon noise)
    U          (parts, 6, 20) float64 applied toolpaths z (mm) at y_mm
    base_index (parts, 6) int64       which base path each cycle used
    base_params (20, 4) float64       A, f, phi, T per base path
    base_direction (20,) int64        -1 downward, +1 upward
    y_mm (20,), tracker_y_mm (8,)     grids
    yield_factor (parts,) float64     each coupon's yield scatter (for analysis only)
    seed () int64                     the design's seed
    plant_seed () int64               the plant's seed (PlantParams.seed; `cellrt doe` sets it to --seed)
    frames () int64                   Vicon frames averaged per snapshot
    params_json () str                PlantParams as JSON
    schema () str                     "cellrt.doe.simulate/1"
Part j is coupon j of the plant (seed ``plant_seed``): its own yield/hardening scatter.
The measurement noise comes from default_rng([seed, j, 7]).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from cellrt.errors import BadInput
from cellrt.twin import chebyshev
from cellrt.twin.chebyshev import y_grid

if TYPE_CHECKING:  # the fake plant is imported only by simulate()
    from fakes.plant import PlantParams

N_BASE = 20
N_DOWN = 16
N_PARTS = 80
N_CYCLES = 6
A_RANGE = (10.0, 30.0)
F_RANGE = (0.0, 1.0)
PHI_RANGE = (0.0, 2.0 * math.pi)
T_RANGE = (-1.0, 1.0)
DEPTH_RANGE = (0.5, 1.25)  # depth / A
_FINE = np.linspace(0.0, 1.0, 241)
SCHEMA = "cellrt.doe.simulate/1"


@dataclass(frozen=True)
class BasePath:
    """One base toolpath z~(y) = A (sin(2 pi f y + phi) - sin phi) + T y."""

    A: float
    f: float
    phi: float
    T: float
    direction: Literal["down", "up"]

    def z(self, y_unit: np.ndarray) -> np.ndarray:
        y = np.asarray(y_unit, dtype=float)
        return self.A * (np.sin(2.0 * math.pi * self.f * y + self.phi) - math.sin(self.phi)) + self.T * y

    def toolpath_mm(self) -> np.ndarray:
        """z (mm) at the 20 points of the toolpath grid."""
        return self.z(y_grid() / y_grid()[-1])


def _admissible(p: BasePath) -> bool:
    z = p.z(_FINE)
    s = 1.0 if p.direction == "down" else -1.0  # flip an upward path onto the downward rules
    zs = s * z
    if zs.max() > 0.5 or zs[-1] > -1.0:
        return False
    depth = -zs.min()
    if not (DEPTH_RANGE[0] * p.A <= depth <= DEPTH_RANGE[1] * p.A):
        return False
    dz = np.diff(zs)
    dz = dz[np.abs(dz) > 1e-9]
    return int(np.count_nonzero(np.diff(np.sign(dz)))) <= 1


def _stratified(rng: np.random.Generator, n: int, lo: float, hi: float) -> np.ndarray:
    """One uniform draw in each of n equal bins of [lo, hi], in shuffled order."""
    return lo + (hi - lo) * (rng.permutation(n) + rng.random(n)) / n


def base_paths(seed: int = 0, n_down: int = N_DOWN, n_up: int = N_BASE - N_DOWN) -> list[BasePath]:
    """The base toolpaths: n_down downward then n_up upward (see the module doc)."""
    out: list[BasePath] = []
    for group, (n, direction) in enumerate(((n_down, "down"), (n_up, "up"))):
        rng = np.random.default_rng([seed, 0xD0E, group])
        amps = _stratified(rng, n, *A_RANGE)
        trends = _stratified(rng, n, *T_RANGE)
        for a, t in zip(amps, trends, strict=True):
            for _ in range(10_000):
                phi = rng.uniform(0.5 * math.pi, 1.5 * math.pi)
                f_max = min(1.0, (3.0 * math.pi - 2.0 * phi) / (2.0 * math.pi))
                f = rng.uniform(0.05, 1.0) * f_max
                if direction == "up":
                    phi = (phi + math.pi) % (2.0 * math.pi)
                p = BasePath(float(a), float(f), float(phi), float(t), direction)  # type: ignore[arg-type]
                if _admissible(p):
                    out.append(p)
                    break
            else:  # pragma: no cover - the admissible region is wide
                raise RuntimeError(f"no admissible {direction} path for A={a:.2f}, T={t:.2f}")
    return out


def lhs_sequences(
    seed: int = 0, n_parts: int = N_PARTS, n_cycles: int = N_CYCLES, n_base: int = N_BASE
) -> np.ndarray:
    """(n_parts, n_cycles) base-path indices: each slot uses every base path equally often."""
    if n_parts < 1 or n_cycles < 1:
        raise BadInput("doe", f"parts and cycles must be >= 1, got {n_parts}, {n_cycles}")
    rng = np.random.default_rng([seed, 0x1A5])
    cols = [rng.permutation(np.resize(rng.permutation(n_base), n_parts)) for _ in range(n_cycles)]
    return np.stack(cols, axis=1).astype(np.int64)


@dataclass(frozen=True)
class Design:
    seed: int
    base: tuple[BasePath, ...]
    index: np.ndarray  # (parts, cycles) int (-1: no base path, a coverage design)
    toolpaths_mm: np.ndarray  # (parts, cycles, 20)
    kind: Literal["paper", "coverage"] = "paper"

    @property
    def parts(self) -> int:
        return int(self.index.shape[0])

    @property
    def cycles(self) -> int:
        return int(self.index.shape[1])


def design(seed: int = 0, n_parts: int = N_PARTS, n_cycles: int = N_CYCLES) -> Design:
    """The whole DOE, deterministic in the seed."""
    if seed < 0:
        raise BadInput("--seed", f"must be >= 0, got {seed}")
    base = tuple(base_paths(seed))
    idx = lhs_sequences(seed, n_parts, n_cycles, len(base))
    paths = np.stack([b.toolpath_mm() for b in base])
    return Design(seed, base, idx, paths[idx])


# --- the coverage design: where the planner goes ---------------------------------------------

# The shipped forming plans' planner limits (plans/*-deformation.toml, [mpc] and [envelope]): the
# coefficient box on T0..T4, the envelope, and g2's end margin.
COVERAGE_COEFF_MIN_MM = (-30.0, -30.0, -8.0, -1.0, -0.5)
COVERAGE_COEFF_MAX_MM = (30.0, 30.0, 8.0, 1.0, 0.5)
COVERAGE_Z_MM = (-45.0, 0.5)
COVERAGE_END_MARGIN_MM = 0.5
COVERAGE_DEPTH_MM = (5.0, 45.0)
COVERAGE_PARTS = 160


def coverage_toolpath(rng: np.random.Generator, max_depth_mm: float, tries: int = 100_000) -> np.ndarray:
    """One toolpath (20 points) the planner could plan: T1..T4 uniform in the box, T0 so that it
    starts at z = 0 (h2), ending at least the margin below its start (g2), inside the envelope,
    no deeper than `max_depth_mm`."""
    lo, hi = np.asarray(COVERAGE_COEFF_MIN_MM), np.asarray(COVERAGE_COEFF_MAX_MM)
    start = chebyshev.start_row()
    for _ in range(tries):
        c = rng.uniform(lo, hi)
        c[0] = -float(start[1:] @ c[1:])
        if not lo[0] <= c[0] <= hi[0]:
            continue
        z = chebyshev.evaluate(c)
        if z[-1] > -COVERAGE_END_MARGIN_MM or z.min() < COVERAGE_Z_MM[0] or z.max() > COVERAGE_Z_MM[1]:
            continue
        if -z.min() <= max_depth_mm:
            return z
    raise RuntimeError(f"no admissible toolpath no deeper than {max_depth_mm:.1f} mm after {tries} draws")


def coverage_design(seed: int = 0, n_parts: int = COVERAGE_PARTS, n_cycles: int = N_CYCLES) -> Design:
    """A DOE of the toolpaths the forming planner makes, not the paper's single-mode curves: every
    Chebyshev term varied on its own across the planner's whole box (the paper's DOE keeps |T3|, |T4|
    < 0.5 mm and moves the terms together, so a twin trained on it extrapolates along exactly the
    directions an MPC leans on). Every cycle's depth is capped at a draw in 5..45 mm; on every other
    part the cap shrinks by 0.6 per cycle (a job's passes get shallower as it nears its target)."""
    if seed < 0:
        raise BadInput("--seed", f"must be >= 0, got {seed}")
    if n_parts < 1 or n_cycles < 1:
        raise BadInput("doe", f"parts and cycles must be >= 1, got {n_parts}, {n_cycles}")
    rng = np.random.default_rng([seed, 0xC0F])
    paths = np.empty((n_parts, n_cycles, len(y_grid())))
    for j in range(n_parts):
        shrink = j % 2 == 1
        for k in range(n_cycles):
            cap = rng.uniform(*COVERAGE_DEPTH_MM) * (0.6**k if shrink else 1.0)
            paths[j, k] = coverage_toolpath(rng, max(cap, 3.0))
    return Design(seed, (), np.full((n_parts, n_cycles), -1, dtype=np.int64), paths, "coverage")


# --- the plan -------------------------------------------------------------------------------


def _num(v: float) -> str:
    r = round(float(v), 4)
    return repr(0.0 if r == 0 else r)


def _arr(vs: Sequence[float]) -> str:
    return "[" + ", ".join(_num(v) for v in vs) + "]"


def to_toml(d: Design) -> str:
    """The design as a plan (schema in the module doc)."""
    if d.kind == "coverage":
        head = [
            "# A coverage design of experiments, written by `cellrt doe --design coverage` (cellrt/doe.py):",
            f"# {d.parts} sequences of {d.cycles} toolpaths the forming planner could plan (every Chebyshev term",
            "# varied across the shipped plans' box, downward, inside their envelope).",
        ]
    else:
        head = [
            "# The paper's design of experiments, written by `cellrt doe` (cellrt/doe.py documents the schema).",
            f"# {len(d.base)} base toolpaths z(y) = A sin(2 pi f y + phi) + T y - A sin(phi), y in [0, 1] -> 0..120 mm;",
            f"# {d.parts} sequences of {d.cycles}, Latin hypercube over the base paths per cycle slot.",
        ]
    lines = [
        *head,
        "",
        "[job]",
        f'name = "{"doe-coverage" if d.kind == "coverage" else "doe"}"',
        'kind = "sequence"',
        f"max_cycles = {d.cycles}",
        "",
        "# The envelope every DOE toolpath lies in (with 5 mm to spare), checked when the plan loads.",
        "[envelope]",
        f"z_min_mm = {math.floor(float(np.min(d.toolpaths_mm))) - 5.0}",
        f"z_max_mm = {math.ceil(float(np.max(d.toolpaths_mm))) + 5.0}",
        "",
        "# Run through the runtime part after part (`cellrt dry-run`, `cellrt run`): a coupon whose initial",
        "# capture is bent more than this anywhere is refused before any motion.",
        "[campaign]",
        "flat_limit_mm = 2.0",
        "",
        "[doe]",
        *([f'design = "{d.kind}"'] if d.kind != "paper" else []),
        f"seed = {d.seed}",
        f"parts = {d.parts}",
        f"cycles = {d.cycles}",
        f"y_mm = {_arr(y_grid())}",
    ]
    for i, b in enumerate(d.base):
        lines += [
            "",
            "[[doe.base_params]]",
            f"index = {i}",
            f'direction = "{b.direction}"',
            f"A = {b.A!r}",
            f"f = {b.f!r}",
            f"phi = {b.phi!r}",
            f"T = {b.T!r}",
            f"z0_mm = {b.A * math.sin(b.phi)!r}",
        ]
    for j in range(d.parts):
        rows = ",\n  ".join(_arr(r) for r in d.toolpaths_mm[j])
        lines += [
            "",
            "[[sequence]]",
            f"part = {j}",
            *([f"base = [{', '.join(str(int(i)) for i in d.index[j])}]"] if d.base else []),
            f"toolpaths_mm = [\n  {rows},\n]",
        ]
    return "\n".join(lines) + "\n"


def _atomic_write(path: Path, write: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_plan(d: Design, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    text = to_toml(d)
    _atomic_write(p, lambda t: t.write_text(text, encoding="utf-8"))
    return p


# --- simulation on the surrogate plant ------------------------------------------------------


def simulate(d: Design, params: PlantParams | None = None, frames: int = 10) -> dict[str, np.ndarray]:
    """Run every part of the design on its own coupon of the fake plant; the arrays of the NPZ."""
    from cellrt import geometry
    from fakes.plant import Plant, PlantParams

    params = params or PlantParams()
    if frames < 1:
        raise BadInput("--frames", f"must be >= 1, got {frames}")
    n, c = d.parts, d.cycles
    x = np.empty((n, c + 1, geometry.N_TRACKERS))
    x_true = np.empty_like(x)
    yf = np.empty(n)
    for j in range(n):
        plant = Plant(params, coupon=j)
        rng = np.random.default_rng([d.seed, j, 7])
        yf[j] = plant.material.yield_factor
        for k in range(c + 1):
            if k:
                plant.run_cycle(d.toolpaths_mm[j, k - 1])
            x_true[j, k] = plant.deflection_mm()
            x[j, k] = measure(plant, rng, frames)
    return {
        "X": x,
        "X_true": x_true,
        "U": d.toolpaths_mm.copy(),
        "base_index": d.index.copy(),
        "base_params": np.array([[b.A, b.f, b.phi, b.T] for b in d.base], dtype=float).reshape(len(d.base), 4),
        "base_direction": np.array([-1 if b.direction == "down" else 1 for b in d.base], dtype=np.int64),
        "y_mm": y_grid().copy(),
        "tracker_y_mm": np.asarray(geometry.TRACKER_Y_MM),
        "yield_factor": yf,
        "seed": np.array(d.seed, dtype=np.int64),
        "plant_seed": np.array(params.seed, dtype=np.int64),
        "frames": np.array(frames, dtype=np.int64),
        "params_json": np.array(json.dumps(params.to_dict(), sort_keys=True)),
        "schema": np.array(SCHEMA),
    }


def measure(plant: Any, rng: np.random.Generator, frames: int = 10, max_tries: int = 20) -> np.ndarray:
    """Deflection (8,) the way the cell measures it: averaged Vicon frames -> markers -> geometry.

    A marker occluded in every one of the `frames` frames is filled from further
    batches of frames (at most `max_tries`); then geometry decides (BadInput if a
    reference marker or a whole tracker pair is still missing).
    """
    from cellrt import geometry

    labels, xyz, occ = plant.marker_array(rng, frames)
    for _ in range(max_tries):
        if not occ.any():
            break
        _, more, occ_more = plant.marker_array(rng, frames)
        fill = occ & ~occ_more
        xyz[fill] = more[fill]
        occ = occ & occ_more
    seen = {k: xyz[i] for i, k in enumerate(labels) if not occ[i]}
    return geometry.deflection_from_markers(seen, plant.layout)[0]


def save_npz(arrays: dict[str, np.ndarray], path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    if p.suffix != ".npz":
        raise BadInput(str(p), "the simulated training set is written as .npz")
    _atomic_write(p, lambda t: _savez(t, arrays))
    return p


def _savez(tmp: Path, arrays: dict[str, np.ndarray]) -> None:
    with open(tmp, "wb") as fh:  # a file object: np.savez would append ".npz" to a path
        np.savez_compressed(fh, **arrays)
