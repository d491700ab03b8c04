"""Job plans: TOML -> validated, typed config. Every error names the file, the key and what was expected.

A plan says what to make (target shape), with what (twin file, MPC weights,
envelope), how far to go (max cycles, tolerance), how long each state may take,
and, for dry runs, how the fake cell behaves (`[fake]`). Two kinds:

- `mpc`: the closed loop of the paper (measure, update twin, plan, form).
- `sequence`: open loop, a given list of toolpaths per part (the DOE).

Paths in a plan (the twin file) are relative to the plan file.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import msgspec
from msgspec import Meta, Struct

from cellrt.contracts import MAX_FORCE_LIMIT_N, MAX_FRAMES
from cellrt.errors import BadInput
from cellrt.machine import DEFAULT_TIMEOUTS_S
from cellrt.messages import N_TOOLPATH, N_TRACKERS

MAX_MM = 200.0  # beyond reach of a 304.8 mm strip in the wheel
MAX_TIMEOUT_S = 3600.0  # no state of a forming cycle lasts an hour

PosFloat = Annotated[float, Meta(gt=0)]
# Every number of a plan has a physical range, checked at load (exit 2 naming the key), so that no later
# arithmetic (a timer, a solver, the envelope) meets a value it cannot handle: 1e308 is not a distance.
Mm = Annotated[float, Meta(ge=-MAX_MM, le=MAX_MM)]  # a position or size on the 304.8 mm strip
PosMm = Annotated[float, Meta(gt=0, le=MAX_MM)]
Weight = Annotated[float, Meta(ge=0, le=1e6)]
Name = Annotated[str, Meta(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]


class _S(Struct, forbid_unknown_fields=True, kw_only=True):
    pass


class JobSection(_S, kw_only=True):
    name: Name
    cell_id: Name = "cell1"
    kind: Literal["mpc", "sequence"] = "mpc"
    max_cycles: Annotated[int, Meta(ge=1, le=100)] = 6
    tolerance_mm: PosMm = 1.5
    twin: str = ""
    description: str = ""
    # With a value (the cycle scatter, mm): stop short of the tolerance when no pass can help, i.e.
    # every tracker still out of tolerance is past its target (a bent strip cannot be bent back), or
    # the next planned pass is predicted to improve max |x - r| by less than this or than the twin's
    # error on it (its last relative error times the pass's predicted change).
    stop_without_gain_mm: PosMm | None = None


class TargetSection(_S, kw_only=True):
    deflection_mm: Annotated[list[float], Meta(min_length=N_TRACKERS, max_length=N_TRACKERS)] | None = None
    curve: str | None = None
    scale_mm: Mm = 1.0


class AdaptationSection(_S, kw_only=True):
    enabled: bool = True
    forgetting: Annotated[float, Meta(gt=0, le=1)] = 0.9
    p0: Annotated[float, Meta(gt=0, le=1e3)] = 0.001
    error_trigger_mm: PosMm = 3.0
    stagnation_mm: PosMm = 3.0
    max_p_trace: Annotated[float, Meta(gt=0, le=1e6)] = 1.0
    # Keep P orthogonal to the h2 direction c1 (no toolpath excites it): forgetting then cannot wind
    # it up, and max_p_trace bounds only what data can correct (cellrt/twin/rls.py).
    exclude_h2: bool = False
    # "rls": the paper's RLS of the whole B; "gain": one scalar g on the twin's B, the least-squares
    # ratio of the measured to the predicted change over the job's forming moves (cellrt/gain.py).
    mode: Literal["rls", "gain"] = "rls"
    gain_min: Annotated[float, Meta(gt=0, le=100)] = 0.3
    gain_max: Annotated[float, Meta(gt=0, le=100)] = 3.0
    # How far the gain may be from the twin's (1) before the data must say so (None: no prior). A
    # coupon of another lot differs mostly in its yield, which moves the forming threshold, not the
    # gain beyond it: one cycle cannot tell the two apart, and a low gain read from a shallow move
    # that barely formed makes the next, deeper move overshoot.
    gain_sigma: Annotated[float, Meta(gt=0, le=100)] | None = None
    threshold_sigma_mm: Annotated[float, Meta(gt=0, le=100)] = 2.0  # the threshold prior's spread (mode "gain")
    # Recency weight per cycle of the gain-and-threshold fit: the threshold rises as the strip hardens.
    gain_forgetting: Annotated[float, Meta(gt=0, le=1)] = 0.7
    # The twin's relative error on one cycle's change (0: none). A cycle's residual in the fit is
    # scatter plus the twin's own error, which grows with how much the cycle formed, so each cycle
    # weighs 1 / (s^2 + (gain_model_error x its largest measured change)^2): one pass that formed
    # 15 % less than predicted then moves the threshold half as far (cellrt/gain.py).
    gain_model_error: Annotated[float, Meta(ge=0, le=1)] = 0.0


class MpcSection(_S, kw_only=True):
    horizon: Annotated[int, Meta(ge=1, le=30)] = 6
    q_lifted: Weight = 1.0
    q_reduced: Annotated[list[Weight], Meta(min_length=1, max_length=1000)] = msgspec.field(default_factory=lambda: [20.0, 10.0, 10.0, 1.0])
    terminal_scale: Annotated[float, Meta(ge=0, le=1e3)] = 0.1
    r: Annotated[float, Meta(ge=1e-12, le=1e6)] = 1e-5  # > 0: with R = 0 the QP has no unique solution
    coeff_min_mm: Annotated[list[Mm], Meta(min_length=5, max_length=5)] = msgspec.field(default_factory=lambda: [-60.0] * 5)
    coeff_max_mm: Annotated[list[Mm], Meta(min_length=5, max_length=5)] = msgspec.field(default_factory=lambda: [60.0] * 5)
    end_margin_mm: Annotated[float, Meta(ge=0, le=MAX_MM)] = 0.5
    max_change_mm: PosMm | None = None
    # The condensed QP's solver: DAQP (active set, exact, the default) or OSQP (the paper's ADMM).
    solver: Literal["daqp", "osqp"] = "daqp"
    # A twin whose A has spectral radius >= 1 predicts shapes that grow without bound: refused unless
    # the plan says so here (a deliberate experiment with such a twin).
    allow_unstable_twin: bool = False
    # "paper": aim at the target; "safe": aim a share of the way there that the twin's measured
    # prediction error says cannot overshoot (cellrt/approach.py).
    method: Literal["paper", "safe"] = "paper"
    approach_prior: Annotated[float, Meta(ge=0, le=100)] = 1.0  # rho before the first measured cycle
    approach_min: Annotated[float, Meta(ge=0, le=100)] = 0.1
    approach_max: Annotated[float, Meta(ge=0, le=100)] = 3.0
    # With a value (method "safe"): a move whose pessimistic prediction (its predicted change times
    # 1 + rho) passes the target at some tracker by more than this is re-planned with a larger rho.
    overshoot_margin_mm: PosMm | None = None
    # The strip forms only where the toolpath goes deeper than a threshold (cellrt/threshold.py):
    # the prior of that depth (mm; None: the twin's input is the toolpath itself, the paper's).
    threshold_mm: PosMm | None = None
    # With a value: a move whose tracker predicted to move most changed less than this formed
    # nothing, and the threshold is raised to its depth (None: the prior stays).
    threshold_formed_mm: PosMm | None = None
    # With a value and a twin of the local input (cellrt/twin/dead_zone.py): the toolpath that
    # minimises the predicted largest tracker error (cellrt/finish.py) runs instead of the MPC's
    # first move when it predicts every tracker within this of its target and better than the MPC's.
    finish_within_mm: PosMm | None = None


class EnvelopeSection(_S, kw_only=True):
    z_min_mm: Mm = -40.0
    z_max_mm: Mm = 10.0


class MotionSection(_S, kw_only=True):
    # The arm's and the Vicon's command contracts bound these: a plan outside them is refused here, at load.
    force_limit_n: Annotated[float, Meta(gt=0, le=MAX_FORCE_LIMIT_N)] = 400.0
    capture_frames: Annotated[int, Meta(ge=1, le=MAX_FRAMES)] = 10
    max_model_error_mm: PosMm | None = None
    resync_limit_mm: PosMm = 3.0  # a resumed job continues only if the strip is where the log says


class CampaignSection(_S, kw_only=True):
    """A sequence plan run part after part (cellrt/campaign.py)."""

    # A coupon whose initial capture is bent more than this anywhere (max |x|) is refused before any motion.
    flat_limit_mm: PosMm = 2.0


class SequencePart(_S, kw_only=True):
    part: Annotated[int, Meta(ge=0)]
    base: list[int] = []
    toolpaths_mm: list[Annotated[list[float], Meta(min_length=N_TOOLPATH, max_length=N_TOOLPATH)]]


class Plan(_S, kw_only=True):
    job: JobSection
    target: TargetSection = msgspec.field(default_factory=TargetSection)
    adaptation: AdaptationSection = msgspec.field(default_factory=AdaptationSection)
    mpc: MpcSection = msgspec.field(default_factory=MpcSection)
    envelope: EnvelopeSection = msgspec.field(default_factory=EnvelopeSection)
    motion: MotionSection = msgspec.field(default_factory=MotionSection)
    timeouts: dict[str, Any] = {}
    fake: dict[str, Any] = {}
    doe: dict[str, Any] = {}
    campaign: CampaignSection = msgspec.field(default_factory=CampaignSection)
    sequence: list[SequencePart] = []

    # Filled by load(): where the plan came from and its exact text (stored in the log).
    path: str = ""
    text: str = ""

    @property
    def twin_path(self) -> Path:
        p = Path(self.job.twin)
        return p if p.is_absolute() else Path(self.path).parent / p

    def state_timeouts(self) -> dict[str, float]:
        t = dict(DEFAULT_TIMEOUTS_S)
        t.update(self.timeouts)
        return t


def named_curve(name: str, scale_mm: float, where: str) -> list[float]:
    """Named targets: smooth bends that grow toward the free end (tracker 8), in mm."""
    from cellrt.targets import named_target

    try:
        return [float(v) for v in named_target(name, scale_mm)]
    except KeyError:
        raise BadInput(where, f"unknown curve {name!r}") from None


def _finite(obj: Any, path: str, where: str) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise BadInput(f"{where}: {path}", f"{obj} is not a finite number")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _finite(v, f"{path}.{k}" if path else str(k), where)
    if isinstance(obj, list):
        for i, v in enumerate(obj):
            _finite(v, f"{path}[{i}]", where)


def _key_path(msg: str) -> tuple[str, str]:
    """msgspec says '... - at `$.job.max_cycles`': split that into (problem, key)."""
    problem, key = msg, ""
    if " - at `$" in msg:
        problem, _, rest = msg.partition(" - at `$")
        key = rest.rstrip("`").lstrip(".")
    if problem.startswith("Object contains unknown field `"):
        name = problem.split("`")[1]
        key = f"{key}.{name}" if key else name
        problem = "unknown key"
    return problem, key


T = TypeVar("T")


def convert(raw: Any, cls: type[T], where: str) -> T:
    """msgspec's typed conversion of a parsed file; a mismatch is one BadInput naming the key."""
    try:
        return msgspec.convert(raw, cls)
    except msgspec.ValidationError as e:
        problem, key = _key_path(str(e))
        if problem == "unknown key" and key:
            problem += _did_you_mean(cls, key)
        raise BadInput(f"{where}: {key}" if key else where, problem) from None


def _did_you_mean(cls: type, key: str) -> str:
    """'; did you mean `tolerance_mm`?' for `job.tolerence_mm`: the closest key the table has."""
    import difflib

    from msgspec import inspect

    info: Any = inspect.type_info(cls)
    *parents, name = key.split(".")
    for part in parents:
        if "[" in part:  # a list element ("sequence[0]"): its items' type
            part = part.split("[")[0]
        info = _field_type(info, part)
        while isinstance(info, inspect.ListType):
            info = info.item_type
        if not isinstance(info, inspect.StructType):
            return ""
    if not isinstance(info, inspect.StructType):
        return ""
    names = [f.encode_name for f in info.fields]
    close = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    return f"; did you mean `{close[0]}`?" if close else f" (known: {', '.join(names)})"


def _field_type(info: Any, name: str) -> Any:
    from msgspec import inspect

    if not isinstance(info, inspect.StructType):
        return None
    for f in info.fields:
        if f.encode_name == name:
            t = f.type
            if isinstance(t, inspect.UnionType):  # `X | None`: the struct among the options
                t = next((o for o in t.types if isinstance(o, inspect.StructType | inspect.ListType)), None)
            return t
    return None


def loads(text: str, where: str = "plan") -> Plan:
    try:
        raw = tomllib.loads(text)
        _finite(raw, "", where)
    except tomllib.TOMLDecodeError as e:
        raise BadInput(where, f"not valid TOML: {e}") from None
    except RecursionError:  # arrays nested thousands deep are bad input, not a crash
        raise BadInput(where, "not valid TOML: nested too deeply") from None
    plan = convert(raw, Plan, where)
    _check(plan, where)
    return plan


def load(path: str | Path) -> Plan:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise BadInput(str(p), "plan file not found") from None
    except (IsADirectoryError, UnicodeDecodeError) as e:
        raise BadInput(str(p), f"cannot read the plan: {e}") from None
    plan = loads(text, str(p))
    plan.path = str(p)
    plan.text = text
    return plan


def _check(plan: Plan, where: str) -> None:
    """Cross-field rules msgspec cannot say."""
    t, e, mpc = plan.target, plan.envelope, plan.mpc
    if plan.job.kind == "mpc":
        if (t.deflection_mm is None) == (t.curve is None):
            raise BadInput(f"{where}: target", "give exactly one of deflection_mm (8 values, mm) or curve (a name)")
        if t.curve is not None:
            t.deflection_mm = named_curve(t.curve, t.scale_mm, f"{where}: target.curve")
        if any(abs(v) > 200.0 for v in t.deflection_mm or []):
            raise BadInput(f"{where}: target.deflection_mm", "values beyond +-200 mm are out of reach of a 304.8 mm strip")
        if not plan.job.twin:
            raise BadInput(f"{where}: job.twin", "an mpc job needs a twin file")
    else:
        if not plan.sequence:
            raise BadInput(f"{where}: sequence", "a sequence job needs at least one [[sequence]] part")
        for i, part in enumerate(plan.sequence):
            if not part.toolpaths_mm:
                raise BadInput(f"{where}: sequence[{i}].toolpaths_mm", "expected at least one toolpath")
            for j, tp in enumerate(part.toolpaths_mm):
                lo, hi = min(tp), max(tp)
                if lo < e.z_min_mm or hi > e.z_max_mm:
                    raise BadInput(
                        f"{where}: sequence[{i}].toolpaths_mm[{j}]",
                        f"z from {lo:.2f} to {hi:.2f} mm leaves the envelope [{e.z_min_mm}, {e.z_max_mm}] mm",
                    )
    if not e.z_min_mm < e.z_max_mm:
        raise BadInput(f"{where}: envelope", f"z_min_mm ({e.z_min_mm}) must be below z_max_mm ({e.z_max_mm})")
    if not e.z_min_mm <= 0.0 <= e.z_max_mm:
        raise BadInput(f"{where}: envelope", "every toolpath starts at z = 0, so the envelope must contain 0")
    if plan.adaptation.gain_min > plan.adaptation.gain_max:
        raise BadInput(f"{where}: adaptation.gain_min",
                       f"must not exceed adaptation.gain_max ({plan.adaptation.gain_max})")
    if mpc.approach_min > mpc.approach_max:
        raise BadInput(f"{where}: mpc.approach_min", f"must not exceed mpc.approach_max ({mpc.approach_max})")
    if any(lo >= hi for lo, hi in zip(mpc.coeff_min_mm, mpc.coeff_max_mm, strict=True)):
        raise BadInput(f"{where}: mpc.coeff_min_mm", "each minimum must be below its maximum in mpc.coeff_max_mm")
    for state, value in plan.timeouts.items():
        if state not in DEFAULT_TIMEOUTS_S:
            raise BadInput(f"{where}: timeouts.{state}", f"not a state with a timeout (known: {', '.join(DEFAULT_TIMEOUTS_S)})")
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise BadInput(f"{where}: timeouts.{state}", f"expected a number of seconds > 0, got {value!r}")
        if value > MAX_TIMEOUT_S:
            raise BadInput(f"{where}: timeouts.{state}", f"expected at most {MAX_TIMEOUT_S:.0f} s, got {value!r}")
