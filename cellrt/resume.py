"""Rebuild an interrupted job from its log, so `cellrt resume LOG` can continue it.

The log says everything the runtime needs (nothing else is trusted): the plan and
the twin file (and its hash), whether B was adapted, every completed cycle's
measurement and toolpath, B and the RLS covariance after every update, the
toolpath of the interrupted cycle and how far it got (from the state
transitions), and the last command sequence number (drivers refuse stale ones).

A cycle counts as completed when its CycleRecord is in the log; the recorder
flushes that record to disk before the next motion, so a crash loses at most
the cycle in progress.

Only a log that passes `cellrt audit`'s checks is resumed (CRCs, one job told by its
own runtime, an end that agrees with the log, ...): a damaged or forged log could make
a finished job look interrupted, or carry another plan's envelope, and the arm would
move on it. `accept_integrity_problems` overrides this (the operator has looked).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellrt import messages as m
from cellrt.errors import BadInput
from cellrt.logs.logread import LogState, iter_log
from cellrt.machine import State

# The states of a cycle after which the toolpath has run completely.
_AFTER_RETURN = (State.RELEASE, State.CAPTURE, State.UPDATE)
_MOTION = (State.STREAM, State.RETURN)


@dataclass
class ResumePoint:
    log: Path
    job: m.JobMetadata
    cycles: list[m.CycleRecord]  # completed, in order, cycle 0 first
    b: np.ndarray | None = None  # B after the last update of a completed cycle (None: the twin's own)
    b_after: dict[int, np.ndarray] = field(default_factory=dict)  # cycle -> B after that cycle's update
    p: np.ndarray | None = None
    rls_updates: int = 0
    interrupted_cycle: int = 0
    interrupted_toolpath: m.Toolpath | None = None
    interrupted_prediction: m.TwinPrediction | None = None
    executed: str = "none"  # none | partial | full: how much of the interrupted toolpath ran
    last_state: str = ""
    last_seq: int = 0
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def cycle(self) -> int:
        """The last completed cycle."""
        return self.cycles[-1].cycle


def check_integrity(path: str | Path) -> None:
    """BadInput (exit 2) naming the first problem when the log fails the audit's checks."""
    from cellrt.logs import audit

    summary, _ = audit.audit(path)
    problems = [p for p in summary["problems"] if p != audit.NO_JOB_END]
    if problems:
        more = f" (and {len(problems) - 1} more: `cellrt audit {path}`)" if len(problems) > 1 else ""
        raise BadInput(str(path), f"the log fails its integrity checks, not resuming: {problems[0]}{more}; "
                       "--accept-integrity-problems resumes anyway")


def read(path: str | Path, accept_integrity_problems: bool = False) -> ResumePoint:
    if not accept_integrity_problems:
        check_integrity(path)
    st = LogState(path=Path(path))
    job: m.JobMetadata | None = None
    cycles: dict[int, m.CycleRecord] = {}
    rls: list[m.RlsUpdate] = []
    toolpaths: dict[int, m.Toolpath] = {}
    predictions: dict[int, m.TwinPrediction] = {}
    entered: dict[int, list[str]] = {}
    last_state, last_seq, ended = "", 0, None
    for msg in iter_log(path, st):
        t = msg.type_name
        if t not in ("JobMetadata", "CycleRecord", "RlsUpdate", "Toolpath", "TwinPrediction", "StateTransition",
                     "Command", "JobEnd"):
            continue  # high-rate state streams are not needed and not decoded
        where = f"{path}: {msg.topic}"
        if t == "JobMetadata" and job is None:
            job = m.decode(msg.data, m.JobMetadata, where)
        elif t == "CycleRecord":
            rec = m.decode(msg.data, m.CycleRecord, where)
            cycles[rec.cycle] = rec
        elif t == "RlsUpdate":
            rls.append(m.decode(msg.data, m.RlsUpdate, where))
        elif t == "Toolpath" and msg.topic.endswith("/arm/toolpath"):
            tp = m.decode(msg.data, m.Toolpath, where)
            toolpaths[tp.cycle] = tp
        elif t == "TwinPrediction":
            pr = m.decode(msg.data, m.TwinPrediction, where)
            predictions[pr.cycle] = pr
        elif t == "StateTransition":
            tr = m.decode(msg.data, m.StateTransition, where)
            entered.setdefault(tr.cycle, []).append(tr.dest)
            last_state = tr.dest
        elif t == "Command" and msg.topic.endswith("/runtime/command"):
            last_seq = max(last_seq, json.loads(msg.data).get("seq", 0))
        elif t == "JobEnd":
            ended = m.decode(msg.data, m.JobEnd, where)
    if job is None:
        raise BadInput(str(path), "no job metadata in the log: nothing to resume")
    if ended is not None and ended.outcome == "done":
        raise BadInput(str(path), f"job {job.job_id} finished ({ended.cycles} cycles): nothing to resume")
    if 0 not in cycles:
        raise BadInput(str(path), "the log has no completed initial capture: start the job again instead")
    done = [cycles[k] for k in sorted(cycles)]
    if [c.cycle for c in done] != list(range(len(done))):
        raise BadInput(str(path), f"completed cycles are not contiguous: {[c.cycle for c in done]}")
    k = done[-1].cycle
    point = ResumePoint(log=Path(path), job=job, cycles=done, last_state=last_state, last_seq=last_seq,
                        interrupted_cycle=k + 1, options=dict(job.options))
    kept = [u for u in rls if u.cycle <= k]
    if kept and kept[-1].b_after:
        point.b = np.asarray(kept[-1].b_after, dtype=float)
        point.p = np.asarray(kept[-1].p_after, dtype=float) if kept[-1].p_after else None
    point.rls_updates = len(kept)
    point.b_after = {u.cycle: np.asarray(u.b_after, dtype=float) for u in kept if u.b_after}
    point.interrupted_toolpath = toolpaths.get(k + 1)
    point.interrupted_prediction = predictions.get(k + 1)
    states = entered.get(k + 1, [])
    if any(s in _AFTER_RETURN for s in states) and point.interrupted_toolpath is not None:
        point.executed = "full"
    elif any(s in _MOTION for s in states):
        point.executed = "partial"
    return point
