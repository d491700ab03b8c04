"""Every message on the bus and in the log, as typed msgspec Structs.

One place for message types: the bus encodes them as JSON (so the recorder can
write the bytes it received straight into an MCAP channel with `jsonschema`
encoding, and Foxglove reads them), and decodes them *with their type*, so an
ill-formed message (wrong type, wrong length, NaN, unknown field) is refused
at the edge with one clear line instead of travelling further.

Conventions: lengths in mm, times as integer nanoseconds since the Unix epoch
(`stamp_ns`) or float milliseconds for durations (`*_ms`), cycle indices from 0
(cycle 0 is the initial capture, before any toolpath).
"""

from __future__ import annotations

import math
import time
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta, Struct

from cellrt.errors import BadInput

# The cell's fixed dimensions (docs/method.md: n_x = 8 trackers, n_u = 20 toolpath points, p = 5 Chebyshev terms).
N_TRACKERS = 8
N_TOOLPATH = 20
N_CHEB = 5

Finite = Annotated[float, Meta(description="a finite number")]
Vec3 = Annotated[list[float], Meta(min_length=3, max_length=3)]
Pose6 = Annotated[list[float], Meta(min_length=6, max_length=6, description="x, y, z (m), rx, ry, rz (rad)")]
Joints6 = Annotated[list[float], Meta(min_length=6, max_length=6, description="joint angles (rad)")]
Wrench6 = Annotated[list[float], Meta(min_length=6, max_length=6, description="Fx, Fy, Fz (N), Tx, Ty, Tz (Nm)")]
Deflection8 = Annotated[list[float], Meta(min_length=N_TRACKERS, max_length=N_TRACKERS, description="mm")]
Path20 = Annotated[list[float], Meta(min_length=N_TOOLPATH, max_length=N_TOOLPATH, description="mm")]
Coeffs5 = Annotated[list[float], Meta(min_length=N_CHEB, max_length=N_CHEB, description="Chebyshev T0..T4, mm")]
NodeName = Annotated[str, Meta(pattern=r"^[a-z][a-z0-9_-]{0,31}$")]
Seq = Annotated[int, Meta(ge=0)]


def now_ns() -> int:
    return time.time_ns()


class Message(Struct, kw_only=True, forbid_unknown_fields=True):
    """Base: every message carries the wall-clock time it was made."""

    stamp_ns: int = msgspec.field(default_factory=now_ns)


# --- motion ---------------------------------------------------------------


class Toolpath(Message, kw_only=True):
    """One cycle's toolpath: z (mm) at the 20 points y (mm) and the Chebyshev coefficients that made it."""

    job_id: str = ""
    cycle: Annotated[int, Meta(ge=0)] = 0
    y_mm: Path20
    z_mm: Path20
    coeffs: Coeffs5 | None = None


class RobotState(Message, kw_only=True):
    tcp_pose: Pose6
    joints: Joints6
    tcp_force: Wrench6
    robot_mode: int
    safety_mode: int
    program_running: bool = False
    speed_scaling: float = 1.0


class GripperState(Message, kw_only=True):
    """The compliant gripper holds the strip at two ends; one end is released before each capture."""

    reference_closed: bool
    free_closed: bool
    ok: bool = True
    detail: str = ""


# --- measurement ----------------------------------------------------------


class Marker(Struct, kw_only=True, forbid_unknown_fields=True):
    label: Annotated[str, Meta(min_length=1, max_length=64)]
    position_mm: Vec3
    occluded: bool = False


class MarkerFrame(Message, kw_only=True):
    """One Vicon frame: labelled markers in the world frame (mm)."""

    frame_number: Annotated[int, Meta(ge=0)]
    subject: str = "coupon"
    markers: list[Marker]


class Snapshot(Message, kw_only=True):
    """The strip's shape after a cycle: midline deflection at the 8 trackers (coupon frame, mm)."""

    job_id: str = ""
    cycle: Annotated[int, Meta(ge=0)] = 0
    deflection_mm: Deflection8
    frames: Annotated[int, Meta(ge=1)] = 1
    spread_mm: dict[str, float] = {}
    markers: list[Marker] = []


# --- commands -------------------------------------------------------------


class Command(Message, kw_only=True):
    """A command to a driver. Drivers refuse stale, duplicate or out-of-deadline commands."""

    job_id: Annotated[str, Meta(min_length=1, max_length=128)]
    seq: Seq
    deadline_ns: int
    action: Annotated[str, Meta(pattern=r"^[a-z][a-z_]{0,31}$")]
    toolpath: Toolpath | None = None
    args: dict[str, float | int | str | bool] = {}


class Reply(Message, kw_only=True):
    job_id: str
    seq: Seq
    status: Literal["done", "refused", "failed"]
    reason: str = ""
    result: dict[str, Any] = {}

    @property
    def ok(self) -> bool:
        return self.status == "done"


class Heartbeat(Message, kw_only=True):
    node: NodeName
    seq: Seq
    state: str = "ok"


# --- decisions (published by the runtime so that the recorder logs them) ---


class StateTransition(Message, kw_only=True):
    job_id: str
    cycle: Annotated[int, Meta(ge=0)]
    source: str
    dest: str
    trigger: str
    elapsed_ms: float = 0.0


class TwinPrediction(Message, kw_only=True):
    """The twin's prediction of the next cycle's shape, given the toolpath about to run."""

    job_id: str
    cycle: Annotated[int, Meta(ge=0)]
    predicted_mm: Deflection8
    reduced: list[float] = []
    coeffs: Coeffs5 | None = None


class RlsUpdate(Message, kw_only=True):
    """An RLS correction of B (the Koopman control matrix) after a measured cycle."""

    job_id: str
    cycle: Annotated[int, Meta(ge=0)]
    trigger: Literal["prediction_error", "stagnation"]
    max_error_mm: float
    max_change_mm: float
    delta_b: list[list[float]]
    b_after: list[list[float]] = []
    p_after: list[list[float]] = []
    p_trace: float = 0.0


class PlanResult(Message, kw_only=True):
    """The MPC's answer: the whole horizon, of which only the first toolpath is applied."""

    job_id: str
    cycle: Annotated[int, Meta(ge=0)]
    status: str
    coeffs: list[Coeffs5]
    toolpaths_mm: list[Path20]
    predicted_mm: list[Deflection8] = []
    objective: float = 0.0
    iterations: int = 0
    solve_ms: float = 0.0


class Fault(Message, kw_only=True):
    job_id: str = ""
    node: str
    state: str = ""
    cause: str
    detail: str = ""
    severity: Literal["warning", "fault"] = "fault"


class JobMetadata(Message, kw_only=True):
    """What a job ran with; the recorder also stores it as an MCAP metadata record."""

    job_id: str
    name: str
    cell_id: str
    software_version: str
    plan_toml: str = ""
    plan_path: str = ""  # where the plan was read from (its hash is that of plan_toml)
    cell_file: str = ""
    twin_hash: str = ""
    twin_path: str = ""
    resumed_from: str = ""
    adapt: bool = True  # RLS adaptation of B on (the plan's setting or --no-adapt)
    options: dict[str, str | int | float | bool] = {}  # how it was started (seed, speed, devices, ...)


class CycleRecord(Message, kw_only=True):
    """One record per completed cycle, so a cut-off log still says which cycles finished."""

    job_id: str
    cycle: Annotated[int, Meta(ge=0)]
    toolpath_mm: Path20 | None = None
    measured_mm: Deflection8
    predicted_mm: Deflection8 | None = None
    max_error_mm: float
    rls_updated: bool = False
    solve_ms: float = 0.0


Verdict = Literal["met", "not_met", "faulted", "aborted"]


class JobEnd(Message, kw_only=True):
    """How a job ended. `verdict` judges the part against its tolerance (cellrt/verdict.py); logs
    written before it existed lack it (and `tolerance_mm`), and the audit derives it from the plan."""

    job_id: str
    outcome: Literal["done", "faulted", "aborted"]
    cycles: int
    final_max_error_mm: float | None = None
    detail: str = ""
    verdict: Verdict | None = None
    tolerance_mm: float | None = None


class RecorderStats(Message, kw_only=True):
    """The recorder reports what it wrote and, loudly, anything it had to drop."""

    received: int
    written: int
    dropped: int
    queue_depth: int = 0
    # False once the writer has failed (disk full, I/O error, memory): nothing reaches the log any more.
    writing: bool = True
    # The newest runtime StateTransition (its stamp_ns) written and flushed to the file: the runtime
    # moves nothing until the record up to its previous state is in the log.
    written_through_ns: int = 0
    oversize: int = 0  # samples refused at the edge for exceeding their topic's size limit
    detail: str = ""


class Operator(Message, kw_only=True):
    """An operator's request to a running job (pause, resume, abort), or an answer (confirm: also a
    campaign's coupon is loaded).

    `who` is the requesting person (user@host as the sender knows it) and `via` the tool that sent
    it (ctl, foxglove); both are for the record only and decide nothing."""

    action: Literal["pause", "resume", "abort", "confirm"]
    job_id: str = ""
    reason: str = ""
    who: Annotated[str, Meta(max_length=128)] = ""
    via: Annotated[str, Meta(max_length=32)] = ""
    answer: bool | None = None  # confirm: the answer to the question the runtime asked


class OperatorEvent(Message, kw_only=True):
    """What the runtime did with an operator's request or question, as the log and the report show it.

    action: a request (pause, resume, abort), or `confirm` (the runtime asked the operator a
    question, e.g. whether to continue a resumed job whose strip is not where the log says).
    outcome: requested (received), paused / resumed / aborting (took effect), ignored (not for
    this job or not applicable now), asked (a question waits for an answer on the bus), accepted /
    refused (the answer to a question)."""

    job_id: str
    cycle: Annotated[int, Meta(ge=0)] = 0
    state: str = ""
    action: Literal["pause", "resume", "abort", "confirm"]
    outcome: Literal["requested", "paused", "resumed", "aborting", "ignored", "asked", "accepted", "refused"]
    reason: str = ""
    who: str = ""
    via: str = ""
    question: str = ""


# Every type that goes on the bus, by its name (the name travels in the sample's attachment).
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        Toolpath,
        RobotState,
        GripperState,
        MarkerFrame,
        Snapshot,
        Command,
        Reply,
        Heartbeat,
        StateTransition,
        TwinPrediction,
        RlsUpdate,
        PlanResult,
        Fault,
        JobMetadata,
        CycleRecord,
        JobEnd,
        RecorderStats,
        Operator,
        OperatorEvent,
    )
}

def _enc_hook(obj: Any) -> Any:
    # numpy scalars and arrays are what the twin and planner produce; send them as plain numbers.
    tolist = getattr(obj, "tolist", None)
    if tolist is not None:
        return tolist()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_encoder = msgspec.json.Encoder(enc_hook=_enc_hook)
_decoders: dict[type, msgspec.json.Decoder] = {}


def _decoder(cls: type[Message]) -> msgspec.json.Decoder:
    dec = _decoders.get(cls)
    if dec is None:
        dec = _decoders[cls] = msgspec.json.Decoder(cls)
    return dec


def _check_finite(obj: Any, path: str) -> None:
    """NaN and infinities never travel: JSON would turn them into null far from their cause."""
    if isinstance(obj, float) or type(obj).__module__ == "numpy" and getattr(obj, "ndim", 1) == 0:
        if not math.isfinite(float(obj)):
            raise BadInput(path, f"{obj} is not a finite number")
    elif isinstance(obj, list) or type(obj).__module__ == "numpy":
        for i, v in enumerate(obj):
            _check_finite(v, f"{path}[{i}]")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_finite(v, f"{path}.{k}")
    elif isinstance(obj, Struct):
        for f in obj.__struct_fields__:
            _check_finite(getattr(obj, f), f"{path}.{f}")


# Exact types that never hold a number that is not finite (bool and int are exact, never floats).
_FINITE_LEAVES = frozenset({int, str, bool, bytes, type(None)})


def _all_finite(obj: Any) -> bool:
    """What `_check_finite` decides, without building a path per value: every publish runs it, and a
    message is almost always fine, so the path is built only for one that is not."""
    t = type(obj)
    if t is float:
        return math.isfinite(obj)
    if t in _FINITE_LEAVES:
        return True
    if isinstance(obj, Struct):
        for f in obj.__struct_fields__:
            if not _all_finite(getattr(obj, f)):
                return False
        return True
    if t is list:
        for v in obj:
            if not _all_finite(v):
                return False
        return True
    if t is dict:
        for v in obj.values():
            if not _all_finite(v):
                return False
        return True
    try:  # numpy values, subclasses: the full check
        _check_finite(obj, "")
    except BadInput:
        return False
    return True


def encode(msg: Message) -> bytes:
    """JSON bytes of a message; refuses non-finite numbers."""
    if not _all_finite(msg):
        _check_finite(msg, type(msg).__name__)  # raises, naming the field
    return _encoder.encode(msg)


def decode(data: bytes | memoryview, cls: type[Message], where: str = "") -> Message:
    """Decode and validate; a malformed message is one BadInput line naming where it came from."""
    try:
        return _decoder(cls).decode(data)
    except msgspec.ValidationError as e:
        raise BadInput(where or cls.__name__, f"invalid {cls.__name__}: {e}") from None
    except msgspec.DecodeError as e:
        raise BadInput(where or cls.__name__, f"not a JSON {cls.__name__}: {e}") from None
    except RecursionError:  # deeply nested JSON in a free-form field (Reply.result) exhausts the decoder's stack
        raise BadInput(where or cls.__name__, f"not a JSON {cls.__name__}: nested too deeply") from None


def validate(msg: Message) -> Message:
    """Check a locally built message against its own schema (lengths, ranges, finiteness)."""
    return decode(encode(msg), type(msg))


def type_by_name(name: str) -> type[Message]:
    try:
        return MESSAGE_TYPES[name]
    except KeyError:
        raise BadInput("message", f"unknown message type {name!r}") from None


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """A self-contained JSON Schema (definitions inlined under $defs) for one message type."""
    schema = msgspec.json.schema(cls)
    ref = schema.get("$ref", "")
    if ref.startswith("#/$defs/"):
        # Foxglove wants the top-level object itself, not a reference to it.
        name = ref.removeprefix("#/$defs/")
        defs = schema.get("$defs", {})
        top = dict(defs[name])
        others = {k: v for k, v in defs.items() if k != name}
        if others:
            top["$defs"] = others
        top.setdefault("title", name)
        return top
    return schema


def to_builtins(msg: Message) -> dict[str, Any]:
    return msgspec.to_builtins(msg)
