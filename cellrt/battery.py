"""The forming battery: does the closed loop reach targets it can reach, and how much does adapting help?

A target is *reachable by construction* when the surrogate plant itself made it: a few admissible
toolpaths (what the planner could plan: downward single-mode paths of the DOE's family, reduced to
the twin's Chebyshev terms with the path starting at z = 0, inside the job's envelope and coefficient
box, ending below their start) run on a coupon of the job's lot, and the shape it took is the target.
The job then forms a *different* coupon of the same lot (another seed), so coupon scatter, cycle
scatter and the Vicon's noise are all in play; only the lot is shared.

Battery = `per_lot` such targets on each lot (nominal coupons and the shipped jobs' stiff lot, from
the plans' `[fake]` tables) plus the two shipped targets on their own lot x `shipped_seeds` seeds.
Every job runs twice, adaptive (RLS of B) and static, as a whole `cellrt dry-run` (router, recorder,
fake world and drivers as processes, the real bus: `cellrt.dryrun.run_job`). With `methods`, the same
jobs run once per planning method of the plan (`[mpc] method`), so the paper's method and the
default are reported from one run.

Two seed sets: set 0 is the one reported; set 1 is for tuning (the figures of record never come from
the targets and coupons a setting was tuned on).

Figures (adaptive runs of the first method unless the name says otherwise):
  success_frac                 final max |x - r| < tolerance within max_cycles
  static_success_frac          the same jobs without adaptation
  final_error_p50_mm / _p90_mm final max |x - r|
  cycles_to_tolerance_p50      first cycle with max |x - r| < tolerance, over the successful runs
  overshoot_frac               runs that went past the target at some tracker by more than the tolerance
                               (past: beyond it in the direction the tracker had to move from the start)
  first_move_bound_active_frac runs whose first toolpath has a coefficient on the box's bound
  rise_after_near_count        runs whose error rose by more than the tolerance after it was within
                               twice the tolerance
"""

from __future__ import annotations

import math
import tempfile
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellrt import plan as planlib
from cellrt.twin import chebyshev

ROOT = Path(__file__).resolve().parent.parent
JOB_PLAN = ROOT / "plans" / "large-deformation.toml"
SHIPPED = {"large": ROOT / "plans" / "large-deformation.toml", "moderate": ROOT / "plans" / "moderate-deformation.toml"}
BOX_ACTIVE_MM = 1e-6  # a coefficient this close to its bound is on it (the QP's answers are exact to ~1e-9)
MIN_TARGET_MM = 5.0  # a target shallower than this at every tracker is no forming task
SEED_BASE = (1, 501, 1001)  # job seeds of set 0 (reported), set 1 (tuning) and set 2 (checking a choice made on set 1)


@dataclass(frozen=True)
class Lot:
    """Coupons of one lot: the plant's `[fake]` parameters (without the seed)."""

    name: str
    fake: dict[str, Any]


def lots(plan_path: Path = JOB_PLAN) -> list[Lot]:
    """Nominal coupons (the plant's defaults, what the DOE formed) and the job plan's own lot."""
    fake = {k: v for k, v in planlib.load(plan_path).fake.items() if k != "seed"}
    return [Lot("nominal", {}), Lot("stiff", fake)]


@dataclass(frozen=True)
class Target:
    """One job of the battery: form `deflection_mm` on coupon 0 of plant seed `seed` of `lot`."""

    name: str
    lot: Lot
    seed: int
    deflection_mm: tuple[float, ...]
    kind: str  # "reachable" (made by the plant) or "shipped"
    plan: Path = JOB_PLAN
    toolpaths_mm: tuple[tuple[float, ...], ...] = ()  # what made it (reachable targets)


def admissible_coeffs(coeffs: np.ndarray, plan: planlib.Plan) -> bool:
    """What the planner may plan: starts at 0 (h2), ends below by the margin (g2), box, envelope."""
    c = np.asarray(coeffs, dtype=float)
    z = chebyshev.evaluate(c)
    return bool(
        abs(float(chebyshev.start_row() @ c)) < 1e-9
        and float(chebyshev.end_row() @ c) <= -plan.mpc.end_margin_mm
        and np.all(c >= np.asarray(plan.mpc.coeff_min_mm)) and np.all(c <= np.asarray(plan.mpc.coeff_max_mm))
        and z.min() >= plan.envelope.z_min_mm and z.max() <= plan.envelope.z_max_mm
    )


def _planner_path(z_mm: np.ndarray) -> np.ndarray:
    """The Chebyshev coefficients of a path, with c0 set so that it starts exactly at 0 (h2)."""
    c = chebyshev.fit(z_mm)
    c1 = chebyshev.start_row()
    c[0] = -float(c1[1:] @ c[1:])
    return c


def draw_toolpaths(rng: np.random.Generator, n: int, plan: planlib.Plan, tries: int = 10_000) -> np.ndarray:
    """n admissible toolpaths' coefficients (n, 5): the DOE's downward family, scaled to any depth
    the envelope allows, reduced to what the planner can make."""
    from cellrt import doe

    base = [b for b in doe.base_paths(int(rng.integers(1 << 30))) if b.direction == "down"]
    out: list[np.ndarray] = []
    for _ in range(tries):
        b = base[int(rng.integers(len(base)))]
        z = b.toolpath_mm() * rng.uniform(0.5, 1.8)
        c = _planner_path(z)
        if admissible_coeffs(c, plan):
            out.append(c)
            if len(out) == n:
                return np.stack(out)
    raise RuntimeError(f"no admissible toolpaths after {tries} draws: the plan's limits are too tight")


def reachable_targets(lot: Lot, n: int, seed_set: int = 0, plan_path: Path = JOB_PLAN,
                      lot_index: int = 0) -> list[Target]:
    """n targets the plant made on coupons of `lot` (1..5 admissible toolpaths each, drawn from a
    seed); each is formed by the job on coupon 0 of another seed of the same lot."""
    from fakes.plant import Plant, PlantParams

    plan = planlib.load(plan_path)
    params = PlantParams.from_dict(lot.fake, f"battery lot {lot.name}")
    out: list[Target] = []
    i = 0
    while len(out) < n:
        rng = np.random.default_rng([0xF0E, seed_set, lot_index, i])
        job_seed = SEED_BASE[seed_set] + 100 * lot_index + i
        i += 1
        cycles = int(rng.integers(1, 6))
        coeffs = draw_toolpaths(rng, cycles, plan)
        # A coupon of the lot that no job forms: coupon 1 of a seed the jobs do not use.
        plant = Plant(params, seed=100_000 + job_seed, coupon=1)
        for c in coeffs:
            plant.run_cycle(chebyshev.evaluate(c))
        target = plant.deflection_mm()
        if np.max(np.abs(target)) < MIN_TARGET_MM:
            continue
        paths = tuple(tuple(float(v) for v in chebyshev.evaluate(c)) for c in coeffs)
        out.append(Target(f"{lot.name}-{len(out):02d}", lot, job_seed, tuple(float(v) for v in target),
                          "reachable", plan_path, paths))
    return out


def shipped_targets(seeds: Iterable[int]) -> list[Target]:
    """The shipped plans' targets on their own lot, one job per seed."""
    out = []
    for name, path in SHIPPED.items():
        plan = planlib.load(path)
        lot = Lot("stiff", {k: v for k, v in plan.fake.items() if k != "seed"})
        for s in seeds:
            out.append(Target(f"{name}-s{s}", lot, int(s), tuple(plan.target.deflection_mm or ()), "shipped", path))
    return out


def battery(per_lot: int = 20, shipped_seeds: int = 10, seed_set: int = 0) -> list[Target]:
    targets: list[Target] = []
    for j, lot in enumerate(lots()):
        targets += reachable_targets(lot, per_lot, seed_set, lot_index=j)
    first = 1 + 10 * seed_set  # the paper table's seeds are 1..N; tuning and checking use others
    targets += shipped_targets(range(first, first + shipped_seeds))
    return targets


# --- plans ------------------------------------------------------------------------------------


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {type(v).__name__}")


def plan_text(base_text: str, plan_dir: Path, tables: dict[str, dict[str, Any]]) -> str:
    """The base plan with some tables merged or replaced (value None: key removed; a table given as
    {"__replace__": True, ...} replaces the whole table) and the twin path made absolute."""
    raw = tomllib.loads(base_text)
    for name, values in tables.items():
        replace = bool(values.get("__replace__"))
        table = {} if replace else dict(raw.get(name, {}))
        for k, v in values.items():
            if k == "__replace__":
                continue
            if v is None:
                table.pop(k, None)
            else:
                table[k] = v
        raw[name] = table
    twin = Path(raw["job"]["twin"])
    raw["job"]["twin"] = str(twin if twin.is_absolute() else (plan_dir / twin).resolve())
    lines: list[str] = []
    for name, table in raw.items():
        if not isinstance(table, dict):
            raise TypeError(f"battery plans have tables only, got {name!r}")
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items()]
        lines.append("")
    return "\n".join(lines)


# The planning methods a battery compares: the plan as shipped, and the paper's method (the twin
# trained on the paper's DOE, aim at the target, RLS of the whole B on the paper's triggers with
# P0 = p0 I, the toolpath as the twin's input, no change bound, no stop short of the tolerance) on
# the same plan otherwise. "scaled" is the planner shipped before the local input (one threshold
# for the whole toolpath, its coverage twin, no finishing move), for comparison (not in the bench).
METHODS: dict[str, dict[str, dict[str, Any]]] = {
    "plan": {},
    "scaled": {"job": {"twin": "twins/coverage-scaled.twin.npz"}, "mpc": {"finish_within_mm": None},
               "adaptation": {"gain_forgetting": 0.5, "gain_model_error": 0.0}},
    "paper": {
        "job": {"stop_without_gain_mm": None, "twin": "twins/paper-doe.twin.npz"},
        "mpc": {"method": "paper", "max_change_mm": None, "threshold_mm": None, "r": 1e-5},
        "adaptation": {"error_trigger_mm": 3.0, "stagnation_mm": 3.0, "forgetting": 0.9, "exclude_h2": None,
                       "mode": None},
    },
}


def job_plan(t: Target, method: str | None = None) -> str:
    """The plan of target t's job: the target's plan with its target shape, its lot's [fake] table,
    and the method's settings (None or "plan": the plan's own)."""
    tables: dict[str, dict[str, Any]] = {
        "job": {"name": f"battery-{t.name}", "description": None},
        "target": {"__replace__": True, "deflection_mm": list(t.deflection_mm)},
        "fake": {"__replace__": True, **t.lot.fake},
    }
    for name, values in METHODS[method or "plan"].items():
        tables[name] = {**tables.get(name, {}), **values}
    return plan_text(t.plan.read_text(), t.plan.parent, tables)


# --- running and judging ----------------------------------------------------------------------


@dataclass
class Run:
    """One job's measured course: max |x - r| per cycle (cycle 0 = the initial shape)."""

    target: Target
    adapt: bool
    method: str
    exit_code: int
    errors_mm: list[float] = field(default_factory=list)
    measured_mm: list[list[float]] = field(default_factory=list)
    first_coeffs_mm: list[float] | None = None
    tolerance_mm: float = 1.5
    max_cycles: int = 6
    box: tuple[tuple[float, ...], tuple[float, ...]] = ((), ())
    rls_updates: int = 0
    wall_s: float = 0.0

    @property
    def final_mm(self) -> float:
        return self.errors_mm[-1] if self.errors_mm else math.inf

    @property
    def cycles(self) -> int:
        return max(0, len(self.errors_mm) - 1)

    @property
    def success(self) -> bool:
        return self.exit_code == 0 and self.final_mm < self.tolerance_mm and self.cycles <= self.max_cycles

    @property
    def cycles_to_tolerance(self) -> int | None:
        for k, e in enumerate(self.errors_mm):
            if e < self.tolerance_mm:
                return k
        return None

    @property
    def overshoot_mm(self) -> float:
        """How far past the target the strip went (0 if never): per tracker, in the direction it had
        to move from the initial shape (trackers with less than the tolerance to go are not judged)."""
        if not self.measured_mm:
            return 0.0
        r = np.asarray(self.target.deflection_mm)
        x = np.asarray(self.measured_mm)
        togo = r - x[0]
        judged = np.abs(togo) > self.tolerance_mm
        if not judged.any():
            return 0.0
        past = (x[:, judged] - r[judged]) * np.sign(togo[judged])
        return float(max(past.max(), 0.0))

    @property
    def overshoot(self) -> bool:
        return self.overshoot_mm > self.tolerance_mm

    @property
    def rise_after_near(self) -> bool:
        """The error rose by more than the tolerance after it had come within twice the tolerance."""
        best = math.inf
        for e in self.errors_mm:
            if best <= 2.0 * self.tolerance_mm and e - best > self.tolerance_mm:
                return True
            best = min(best, e)
        return False

    @property
    def first_move_bound_active(self) -> bool:
        if self.first_coeffs_mm is None:
            return False
        c = np.asarray(self.first_coeffs_mm)
        lo, hi = np.asarray(self.box[0]), np.asarray(self.box[1])
        return bool(np.any(np.abs(c - lo) < BOX_ACTIVE_MM) or np.any(np.abs(c - hi) < BOX_ACTIVE_MM))


def run_dry(t: Target, adapt: bool, method: str | None, work: Path) -> Run:
    """One whole dry run (processes, bus, recorder) of target t."""
    import time

    from cellrt.dryrun import DryRunOptions, run_job

    tag = f"{t.name}-{'a' if adapt else 's'}-{method or 'plan'}"
    path = work / f"{tag}.toml"
    path.write_text(job_plan(t, method))
    plan = planlib.load(path)
    t0 = time.monotonic()
    code, res, log_path, _ = run_job(DryRunOptions(plan=str(path), log=str(work / f"{tag}.mcap"), adapt=adapt,
                                                   seed=t.seed, quiet=True))
    run = Run(t, adapt, method or "plan", code, tolerance_mm=plan.job.tolerance_mm,
              max_cycles=plan.job.max_cycles, box=(tuple(plan.mpc.coeff_min_mm), tuple(plan.mpc.coeff_max_mm)),
              wall_s=time.monotonic() - t0)
    if res is not None:
        fill(run, res.cycles)
    for p in (log_path, log_path.with_name(log_path.name.removesuffix(".mcap") + ".strip.npz"), path):
        Path(p).unlink(missing_ok=True)
    return run


def fill(run: Run, cycles: Sequence[Any]) -> None:
    """A run's course from the runtime's cycle records."""
    run.errors_mm = [float(c.max_error_mm) for c in cycles]
    run.measured_mm = [[float(v) for v in c.measured_mm] for c in cycles]
    run.rls_updates = sum(bool(c.rls_updated) for c in cycles)
    if len(cycles) > 1 and cycles[1].toolpath_mm is not None:
        run.first_coeffs_mm = [float(v) for v in chebyshev.fit(np.asarray(cycles[1].toolpath_mm))]


def run_battery(targets: Sequence[Target], methods: Sequence[str | None] = (None,),
                report: Callable[[str], None] = lambda s: None,
                runner: Callable[[Target, bool, str | None, Path], Run] = run_dry) -> list[Run]:
    runs: list[Run] = []
    with tempfile.TemporaryDirectory(prefix="cellrt-battery-") as d:
        for i, t in enumerate(targets):
            for method in methods:
                for adapt in (True, False):
                    r = runner(t, adapt, method, Path(d))
                    runs.append(r)
                    report(f"battery {i + 1}/{len(targets)} {t.name} {r.method} {'adaptive' if adapt else 'static'}: "
                           f"{r.final_mm:.2f} mm in {r.cycles} cycles (exit {r.exit_code}, {r.wall_s:.1f} s)")
    return runs


def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def figures(runs: Sequence[Run], method: str | None = None) -> dict[str, float]:
    """The battery's figures for one method (default: the first method in the runs)."""
    if not runs:
        return {}
    method = method or runs[0].method
    ad = [r for r in runs if r.adapt and r.method == method]
    st = [r for r in runs if not r.adapt and r.method == method]
    ok = [r.cycles_to_tolerance for r in ad if r.success]
    succ = sum(r.success for r in ad) / len(ad) if ad else math.nan
    s_succ = sum(r.success for r in st) / len(st) if st else math.nan
    return {
        "jobs": len(ad),
        "success_frac": succ,
        "static_success_frac": s_succ,
        "adaptive_over_static_x": succ / s_succ if s_succ else math.inf,
        "final_error_p50_mm": _pct([r.final_mm for r in ad], 50),
        "final_error_p90_mm": _pct([r.final_mm for r in ad], 90),
        "static_final_error_p50_mm": _pct([r.final_mm for r in st], 50),
        "cycles_to_tolerance_p50": _pct([float(c) for c in ok if c is not None], 50),
        "overshoot_frac": sum(r.overshoot for r in ad) / len(ad) if ad else math.nan,
        "first_move_bound_active_frac": sum(r.first_move_bound_active for r in ad) / len(ad) if ad else math.nan,
        "rise_after_near_count": sum(r.rise_after_near for r in ad),
        "shipped_within_tol": sum(r.success for r in ad if r.target.kind == "shipped"),
        "shipped_jobs": sum(1 for r in ad if r.target.kind == "shipped"),
        # A run that ended short of its tolerance exits 3 (cellrt/verdict.py): a result, not a failed run.
        "failed_runs": sum(r.exit_code not in (0, 3) for r in ad + st),
    }


def table(runs: Sequence[Run]) -> str:
    """One row per target and method: adaptive and static side by side."""
    rows = ["| target | lot | seed | tip target mm | method | adaptive: final mm, cycles | static: final mm, cycles "
            "| overshoot mm | RLS updates | first move on box |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    pairs: dict[tuple[str, str], dict[bool, Run]] = {}
    for r in runs:
        pairs.setdefault((r.target.name, r.method), {})[r.adapt] = r
    for (name, method), by in pairs.items():
        a, s = by.get(True), by.get(False)
        t = (a or s).target  # type: ignore[union-attr]

        def cell(r: Run | None) -> str:
            return "-" if r is None else f"{r.final_mm:.2f}{'' if r.success else ' x'}, {r.cycles}"

        rows.append(f"| {name} | {t.lot.name} | {t.seed} | {t.deflection_mm[-1]:.1f} | {method} | {cell(a)} | "
                    f"{cell(s)} | {a.overshoot_mm if a else 0:.2f} | {a.rls_updates if a else 0} | "
                    f"{'yes' if a and a.first_move_bound_active else 'no'} |")
    return "\n".join(rows)


def run_in_process(t: Target, adapt: bool, method: str | None, work: Path) -> Run:
    """For tuning only, never the figures of record: the runtime's decision core
    (`FormingController`: update, stop, plan) on the plant in this process, no bus, no drivers, no
    recorder. Markers come from the plant with Vicon noise, through the same geometry as on the cell."""
    import time

    from cellrt import geometry
    from cellrt.cycle.controller import FormingController
    from cellrt.planning import MpcError
    from cellrt.twin import twinfile
    from fakes.plant import Plant, PlantParams

    path = work / f"{t.name}-inproc.toml"
    path.write_text(job_plan(t, method))
    plan = planlib.load(path)
    path.unlink(missing_ok=True)
    twin = twinfile.load(plan.twin_path)
    plant = Plant(PlantParams.from_dict(t.lot.fake, "lot"), seed=t.seed, coupon=0)
    t0 = time.monotonic()

    def measure() -> np.ndarray:
        rng = np.random.default_rng([t.seed, plant.cycle, 0x51C0])
        labels, xyz, occ = plant.marker_array(rng, plan.motion.capture_frames)
        seen = {k: xyz[i] for i, k in enumerate(labels) if not occ[i]}
        return geometry.deflection_from_markers(seen, plant.layout)[0]

    ctl = FormingController(plan, twin, adapt)
    ctl.observe(measure())
    errors, measured, updates, first, code = [ctl.max_error_mm()], [ctl.x.tolist()], 0, None, 0
    try:
        while not ctl.should_stop().stop:
            move = ctl.plan_next()
            first = move.coeffs_mm.tolist() if first is None else first
            ctl.begin_cycle()
            plant.run_cycle(move.toolpath_mm)
            ctl.observe(measure())
            up = ctl.update()
            if up.model_fault:
                code = 1
                break
            updates += up.updated
            errors.append(ctl.max_error_mm())
            measured.append(ctl.x.tolist())
    except MpcError:
        code = 1
    return Run(t, adapt, method or "plan", code, errors, measured, first, plan.job.tolerance_mm, plan.job.max_cycles,
               (tuple(plan.mpc.coeff_min_mm), tuple(plan.mpc.coeff_max_mm)), updates, time.monotonic() - t0)
