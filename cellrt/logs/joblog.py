"""One job's log as the log code reads it: `read_log` makes one streaming pass and keeps a `JobLog`
(the runtime's decisions, counts and the problems met on the way); `stored_plan` is the job's plan.

`cellrt audit` (cellrt/logs/audit.py) checks and summarises a JobLog, `cellrt replay` re-decides from it
and the training-set export (cellrt/logs/training_set.py) takes its cycles. What is decoded: the runtime's
low-rate channels into their typed messages; the high-rate streams are only counted and their
sequence numbers checked, so a log of any size is read in bounded memory. Nothing from a log is
executed: the stored plan is parsed with tomllib (`cellrt.plan.loads`).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec

from cellrt import messages as m
from cellrt.errors import BadInput
from cellrt.logs.logread import MCAP_MAGIC, LogState, iter_log, open_regular
from cellrt.machine import TERMINAL

# Decoded by type name; a Snapshot or Toolpath only on the runtime's own topic (the driver's
# copies and the high-rate streams are never decoded).
_DECODED: dict[str, type[m.Message]] = {
    cls.__name__: cls
    for cls in (
        m.JobMetadata, m.StateTransition, m.CycleRecord, m.TwinPrediction, m.PlanResult,
        m.RlsUpdate, m.Fault, m.JobEnd, m.RecorderStats, m.Snapshot, m.Toolpath, m.OperatorEvent,
    )
}
_TOPIC_SUFFIX = {"Snapshot": "/runtime/measured", "Toolpath": "/arm/toolpath"}


class _CommandSeq(msgspec.Struct):
    """Only what the sequence check needs from a Command (its toolpath is not decoded)."""

    seq: int
    job_id: str = ""


class _JobOf(msgspec.Struct):
    """Only the job id of a message on the runtime's topics (nothing else is decoded)."""

    job_id: str = ""


_command_seq = msgspec.json.Decoder(_CommandSeq)
_job_of = msgspec.json.Decoder(_JobOf)


@dataclass
class JobLog:
    """What one streaming pass over a log keeps: the runtime's decisions, counts, and checks."""

    path: Path
    state: LogState
    size_bytes: int = 0
    job: m.JobMetadata | None = None
    job_keys: frozenset[str] = frozenset()  # the keys present in the JobMetadata JSON
    transitions: list[m.StateTransition] = field(default_factory=list)
    cycles: dict[int, m.CycleRecord] = field(default_factory=dict)
    measured: dict[int, list[float]] = field(default_factory=dict)
    predictions: dict[int, m.TwinPrediction] = field(default_factory=dict)
    plans: dict[int, m.PlanResult] = field(default_factory=dict)
    rls: dict[int, m.RlsUpdate] = field(default_factory=dict)
    toolpaths: dict[int, m.Toolpath] = field(default_factory=dict)
    faults: list[m.Fault] = field(default_factory=list)
    operator_sent: list[m.Operator] = field(default_factory=list)  # the requests as sent (ctl, the live view)
    operator_events: list[m.OperatorEvent] = field(default_factory=list)  # what the runtime did with them
    job_end: m.JobEnd | None = None
    job_ends: list[m.JobEnd] = field(default_factory=list)
    job_metadata_count: int = 0
    # The job ids that messages on the runtime's own topics carry, with a count each.
    runtime_job_ids: Counter[str] = field(default_factory=Counter)
    # Operator requests as (log time, action, job id): the JobEnd must agree with them.
    operator_requests: list[tuple[int, str, str]] = field(default_factory=list)
    # The log time the machine entered each terminal state (the last such entry).
    terminal_ns: dict[str, int] = field(default_factory=dict)
    stats: m.RecorderStats | None = None
    channel_counts: Counter[str] = field(default_factory=Counter)
    seq_problems: list[str] = field(default_factory=list)
    decode_problems: list[str] = field(default_factory=list)
    first_ns: int | None = None
    last_ns: int | None = None
    empty: bool = False  # a file cut off inside the magic bytes: nothing readable at all
    # Cycles known only from their `cycle-<k>` metadata record: the recorder writes that record while the
    # chunk holding the cycle's last messages is still open, so a cut can keep the record but lose them.
    record_only_cycles: list[int] = field(default_factory=list)

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return {name: data for name, data in self.state.metadata}

    @property
    def whole_cycles(self) -> list[int]:
        """Forming cycles (1..) whose record reached the log."""
        return sorted(k for k in self.cycles if k > 0)


def _is_magic_prefix(path: Path) -> bool:
    """A file cut off before its magic bytes were all written (a recorder killed at start-up)."""
    try:
        with open_regular(path) as f:
            head = f.read(len(MCAP_MAGIC))
    except (OSError, BadInput):
        return False
    return len(head) < len(MCAP_MAGIC) and MCAP_MAGIC.startswith(head) and (bool(head) or path.name.endswith(".part"))


def read_log(path: str | Path, validate_crcs: bool = True) -> JobLog:
    """One streaming pass; BadInput (exit 2) when the file is missing or not MCAP."""
    p = Path(path)
    st = LogState(path=p)
    log = JobLog(path=p, state=st)
    if p.is_file() and _is_magic_prefix(p):
        st.truncated, st.truncation_reason, log.empty = True, "the file ends inside the MCAP magic bytes", True
        log.size_bytes = p.stat().st_size
        return log
    next_seq: dict[tuple[str, str], int] = {}
    last_cmd: int | None = None
    for msg in iter_log(p, st, validate_crcs=validate_crcs):
        chan = (msg.topic, msg.type_name)
        log.channel_counts[msg.topic] += 1
        want = next_seq.get(chan, 0)
        if msg.sequence != want and len(log.seq_problems) < 50:
            log.seq_problems.append(
                f"{msg.topic}: sequence number {msg.sequence} where {want} was expected "
                f"({'a gap of ' + str(msg.sequence - want) if msg.sequence > want else 'out of order'})"
            )
        next_seq[chan] = msg.sequence + 1
        if log.first_ns is None or msg.log_time_ns < log.first_ns:
            log.first_ns = msg.log_time_ns
        if log.last_ns is None or msg.log_time_ns > log.last_ns:
            log.last_ns = msg.log_time_ns
        if _RUNTIME_TOPIC in msg.topic:
            _note_job_id(log, msg)
        if msg.type_name == "Command":
            last_cmd = _check_command(log, msg.data, last_cmd)
            continue
        if msg.type_name == "Operator":
            _note_operator(log, msg)
            continue
        cls = _DECODED.get(msg.type_name)
        if cls is None:
            continue
        suffix = _TOPIC_SUFFIX.get(msg.type_name)
        if suffix is not None and not msg.topic.endswith(suffix):
            continue
        try:
            obj = m.decode(msg.data, cls, where=msg.topic)
        except BadInput as e:
            log.decode_problems.append(f"{msg.topic} #{msg.sequence}: {e.problem}")
            continue
        _keep(log, obj, msg.data)
        if isinstance(obj, m.StateTransition) and obj.dest in TERMINAL:
            log.terminal_ns[obj.dest] = msg.log_time_ns
    log.size_bytes = p.stat().st_size
    _fallback_cycle_records(log)
    return log


_RUNTIME_TOPIC = "/runtime/"


def _note_job_id(log: JobLog, msg: Any) -> None:
    try:
        log.runtime_job_ids[_job_of.decode(msg.data).job_id] += 1
    except (msgspec.DecodeError, msgspec.ValidationError):
        log.decode_problems.append(f"{msg.topic} #{msg.sequence}: not a JSON message with a job id")


def _note_operator(log: JobLog, msg: Any) -> None:
    try:
        req = m.decode(msg.data, m.Operator, where=msg.topic)
    except BadInput as e:
        log.decode_problems.append(f"{msg.topic} #{msg.sequence}: {e.problem}")
        return
    log.operator_requests.append((msg.log_time_ns, req.action, req.job_id))
    log.operator_sent.append(req)


def _check_command(log: JobLog, data: bytes, last: int | None) -> int | None:
    try:
        seq = _command_seq.decode(data).seq
    except (msgspec.DecodeError, msgspec.ValidationError):
        log.decode_problems.append("a Command without a readable sequence number")
        return last
    if last is not None and seq != last + 1 and len(log.seq_problems) < 50:
        log.seq_problems.append(f"runtime commands: seq {seq} follows {last} (expected {last + 1})")
    return seq


def _keep(log: JobLog, obj: m.Message, raw: bytes) -> None:
    if isinstance(obj, m.StateTransition):
        log.transitions.append(obj)
    elif isinstance(obj, m.CycleRecord):
        if obj.cycle in log.cycles:
            log.decode_problems.append(f"cycle {obj.cycle} has more than one CycleRecord")
        log.cycles[obj.cycle] = obj
    elif isinstance(obj, m.Snapshot):
        log.measured[obj.cycle] = list(obj.deflection_mm)
    elif isinstance(obj, m.TwinPrediction):
        log.predictions[obj.cycle] = obj
    elif isinstance(obj, m.PlanResult):
        log.plans[obj.cycle] = obj
    elif isinstance(obj, m.RlsUpdate):
        log.rls[obj.cycle] = obj
    elif isinstance(obj, m.Toolpath):
        log.toolpaths[obj.cycle] = obj
    elif isinstance(obj, m.Fault):
        log.faults.append(obj)
    elif isinstance(obj, m.OperatorEvent):
        log.operator_events.append(obj)
    elif isinstance(obj, m.JobEnd):
        log.job_ends.append(obj)
        log.job_end = obj if log.job_end is None else log.job_end  # a second one is a problem, not the answer
    elif isinstance(obj, m.RecorderStats):
        log.stats = obj
    elif isinstance(obj, m.JobMetadata):
        log.job_metadata_count += 1
        if log.job is None:
            log.job = obj
            log.job_keys = frozenset(msgspec.json.decode(raw))
        elif obj.job_id != log.job.job_id:
            log.decode_problems.append(f"a second job {obj.job_id!r} in the log of {log.job.job_id!r}")


def _fallback_cycle_records(log: JobLog) -> None:
    """The `cycle-<k>` metadata records hold the same CycleRecord: use one whose message was lost."""
    for name, data in log.state.metadata:
        if not name.startswith("cycle-") or "record" not in data:
            continue
        try:
            rec = m.decode(data["record"].encode(), m.CycleRecord, where=f"metadata {name}")
        except BadInput as e:
            log.decode_problems.append(f"metadata {name}: {e.problem}")
            continue
        if rec.cycle not in log.cycles:
            log.cycles[rec.cycle] = rec
            log.record_only_cycles.append(rec.cycle)


# --- the plan stored in the log ------------------------------------------------------


def stored_plan(log: JobLog) -> tuple[Any, str]:
    """(the job's plan, '') or (None, why not); parsed with tomllib only."""
    from cellrt import plan as planlib

    if log.job is None:
        return None, "no JobMetadata in the log"
    if not log.job.plan_toml:
        return None, "the job metadata holds no plan"
    try:
        return planlib.loads(log.job.plan_toml, where=f"{log.path}: stored plan"), ""
    except BadInput as e:
        return None, str(e)
