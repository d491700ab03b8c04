"""`cellrt audit`: read one job's log in one streaming pass, summarise it and judge its integrity.

What is read: the runtime's low-rate channels (job metadata, state transitions, cycle
records, measurements, predictions, plans, RLS updates, faults, job end, recorder
stats) are JSON-decoded into their typed messages; every other channel (arm state,
Vicon frames, Foxglove extras, ...) is only counted and its sequence numbers checked —
its payload is never decoded, so a log of any size is read in bounded memory.

Integrity (each failure is one line in `problems`):
- the file: closed cleanly (`complete`) or cut off (`truncated`: read up to its last
  complete chunk; the whole cycles are the ones whose CycleRecord reached the log);
- states: the entered states form a path of the machine (`machine.check_sequence`), each
  transition starts where the previous one ended, and every whole cycle passed every state
  of `machine.CYCLE_STATES` in order (a pause before `home` is allowed);
- toolpaths: every applied toolpath passes the runtime's own check against the plan's
  envelope (`cellrt.safety.toolpath_problem`);
- sequence numbers: per channel, the MCAP sequence runs 0, 1, 2, ... without a gap, and the
  runtime's command sequence numbers grow by one;
- the recorder reported no dropped samples, and its own counts add up (received = written +
  dropped);
- CRCs: every chunk, attachment and (in a closed file) the data section match what was written
  (`cellrt.logs.logread`); a damaged chunk's messages are not used and the log is not whole;
- the job: exactly one JobMetadata and at most one JobEnd (exactly one in a closed log); every
  message on the runtime's topics carries the job's id; the JobEnd agrees with the log (its
  outcome with the machine's last state, its cycle count with the cycle records, its final error
  with the last record, an operator's abort with an `aborted` outcome).

Nothing from a log is executed: payloads are decoded into typed messages, the stored plan
is parsed with tomllib (`cellrt.plan.loads`).
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any

from cellrt import messages as m
from cellrt import verdict as verdicts
from cellrt.logs.joblog import JobLog, read_log, stored_plan
from cellrt.machine import CYCLE_STATES, TERMINAL, State, check_sequence

INITIAL_STATES = (State.PREFLIGHT, State.CAPTURE)
# What an interrupted job leaves (its runtime died, the recorder closed the log): a problem for the
# audit, and exactly what `cellrt resume` is for.
NO_JOB_END = "the file was closed but the job's end is not in it (the recorder stopped first)"


# --- checks ------------------------------------------------------------------------------


def state_problems(log: JobLog) -> list[str]:
    """Every way the recorded states break the machine's rules or skip a cycle's state."""
    trs = log.transitions
    if not trs:
        return ["no state transitions in the log"] if log.job is not None and not log.state.truncated else []
    problems: list[str] = []
    if trs[0].source != State.IDLE:
        problems.append(f"the first transition starts in {trs[0].source!r}, not 'idle'")
    for prev, t in zip(trs, trs[1:], strict=False):
        if t.source != prev.dest:
            problems.append(f"cycle {t.cycle}: {t.source} -> {t.dest} follows {prev.source} -> {prev.dest} "
                            f"(the machine was in {prev.dest!r})")
    ok, why = check_sequence([trs[0].source] + [t.dest for t in trs])
    if not ok:
        problems.append(why)
    dests = [t.dest for t in trs]
    prefix, segments = _segments(dests)
    if prefix[: len(INITIAL_STATES)] != list(INITIAL_STATES) and (log.cycles or segments):
        problems.append(f"the initial capture did not run as {' -> '.join(INITIAL_STATES)} (got {' -> '.join(prefix) or 'nothing'})")
    for k in log.whole_cycles:
        seg = segments[k - 1] if k - 1 < len(segments) else []
        got = [s for s in seg if s != State.PAUSED]
        if log.state.truncated and k >= len(segments) and got == list(CYCLE_STATES[: len(got)]):
            continue  # the cycle's last transitions went with the lost end of the file; its record survived
        if got != list(CYCLE_STATES):
            missing = [s for s in CYCLE_STATES if s not in got]
            detail = f"missing {', '.join(missing)}" if missing else f"order {' -> '.join(got)}"
            problems.append(f"cycle {k} did not pass every state in order ({detail})")
    if log.state.complete and log.job_end is not None and dests[-1] not in TERMINAL:
        problems.append(f"the job ended but the machine's last state is {dests[-1]!r}")
    return problems


def _segments(dests: list[str]) -> tuple[list[str], list[list[str]]]:
    """Split the entered states at every entry of `plan`: [initial states], [cycle 1's], [cycle 2's], ..."""
    if State.PLAN not in dests:
        return dests, []
    i = dests.index(State.PLAN)
    segments: list[list[str]] = []
    for s in dests[i:]:
        if s == State.PLAN:
            segments.append([])
        segments[-1].append(s)
    return dests[:i], segments


def envelope_problems(log: JobLog, plan: Any) -> list[str]:
    """Every applied toolpath against the plan's envelope, with the runtime's own check."""
    from cellrt.safety import toolpath_problem
    from cellrt.twin import chebyshev

    paths: dict[int, m.Toolpath] = dict(log.toolpaths)
    for k, rec in log.cycles.items():
        if rec.toolpath_mm is not None and k not in paths:
            paths[k] = m.Toolpath(cycle=k, y_mm=chebyshev.y_grid().tolist(), z_mm=rec.toolpath_mm)
    if not paths:
        return []
    if plan is None:
        return [f"{len(paths)} toolpaths could not be checked: the plan's envelope is unknown"]
    lo, hi = plan.envelope.z_min_mm, plan.envelope.z_max_mm
    problems = []
    for k in sorted(paths):
        why = toolpath_problem(paths[k], lo, hi)
        if why:
            problems.append(f"cycle {k}: {why}")
    for k, rec in log.cycles.items():  # the record and the streamed path must be the same path
        tp = log.toolpaths.get(k)
        if tp is not None and rec.toolpath_mm is not None:
            d = max(abs(a - b) for a, b in zip(tp.z_mm, rec.toolpath_mm, strict=True))
            if d > 1e-9:
                problems.append(f"cycle {k}: the streamed toolpath and the cycle record differ by {d:.3g} mm")
    return problems


def recorder_counts(log: JobLog) -> dict[str, Any] | None:
    end = log.metadata.get("recorder_end")
    if end is not None:
        try:
            return {"received": int(end["received"]), "written": int(end["written"]),
                    "dropped": int(end["dropped"]), "source": "recorder_end"}
        except (KeyError, ValueError):
            pass
    if log.stats is not None:
        s = log.stats
        return {"received": s.received, "written": s.written, "dropped": s.dropped, "source": "last RecorderStats"}
    return None


def crc_problems(log: JobLog) -> list[str]:
    problems = [f.describe() for f in log.state.crc_failures]
    if log.state.unknown_channel_messages:
        problems.append(f"{log.state.unknown_channel_messages} messages on channels defined in a damaged chunk "
                        "could not be read")
    return problems


def job_problems(log: JobLog) -> list[str]:
    """Does the log describe one job, told by its own runtime, with an end that agrees with it?"""
    problems: list[str] = []
    job = log.job
    if log.job_metadata_count > 1:
        problems.append(f"{log.job_metadata_count} JobMetadata records (a job has exactly one)")
    if job is None:
        return problems
    others = {j: n for j, n in log.runtime_job_ids.items() if j != job.job_id}
    if others:
        listed = ", ".join(f"{j!r} ({n})" for j, n in sorted(others.items()))
        problems.append(f"messages on the runtime's topics of another job than {job.job_id!r}: {listed}")
    if len(log.job_ends) > 1:
        outcomes = ", ".join(e.outcome for e in log.job_ends)
        problems.append(f"{len(log.job_ends)} JobEnd records ({outcomes}): a job ends once")
    end = log.job_end
    if end is None:
        return problems
    last = log.transitions[-1].dest if log.transitions else None
    want_state = {"done": State.DONE, "aborted": State.ABORTED, "faulted": State.FAULT}[end.outcome]
    if last is not None and last in TERMINAL and last != want_state:
        problems.append(f"the JobEnd says {end.outcome!r} but the machine ended in {last!r}")
    if log.cycles and not log.state.crc_failures:
        top = max(log.cycles)
        if end.cycles != top:
            problems.append(f"the JobEnd counts {end.cycles} cycles, the cycle records go to cycle {top}")
        rec = log.cycles[top]
        if end.final_max_error_mm is not None and abs(end.final_max_error_mm - rec.max_error_mm) > 1e-9:
            problems.append(f"the JobEnd's final error {end.final_max_error_mm:.4g} mm is not the last cycle's "
                            f"{rec.max_error_mm:.4g} mm")
    aborts = [t for t, action, jid in log.operator_requests if action == "abort" and jid in ("", job.job_id)]
    ended_ns = log.terminal_ns.get(want_state)
    if end.outcome == "done" and aborts and (ended_ns is None or min(aborts) < ended_ns):
        problems.append("the operator asked to abort before the job ended, but the JobEnd says 'done'")
    if end.outcome == "aborted" and end.detail == "aborted by the operator" and not aborts:
        problems.append("the JobEnd says the operator aborted the job, but no abort request is in the log")
    if end.outcome == "faulted" and not any(f.node == "runtime" for f in log.faults):
        problems.append("the JobEnd says 'faulted' but the runtime reported no fault")
    return problems


def recorder_problems(recorder: dict[str, Any] | None) -> list[str]:
    if recorder is None:
        return []
    problems = []
    if recorder["dropped"]:
        problems.append(f"the recorder dropped {recorder['dropped']} of {recorder['received']} samples")
    if recorder["received"] != recorder["written"] + recorder["dropped"]:
        problems.append(f"the recorder's counts do not add up: received {recorder['received']} != written "
                        f"{recorder['written']} + dropped {recorder['dropped']} ({recorder['source']})")
    return problems


# --- the summary -------------------------------------------------------------------------


def _max_abs_diff(a: list[float] | None, b: list[float] | None) -> float | None:
    if a is None or b is None:
        return None
    return max(abs(x - y) for x, y in zip(a, b, strict=True))


def _cycle_row(log: JobLog, rec: m.CycleRecord) -> dict[str, Any]:
    k = rec.cycle
    rls = log.rls.get(k)
    plan = log.plans.get(k)
    return {
        "index": k,
        "toolpath_mm": rec.toolpath_mm,
        "measured_mm": rec.measured_mm,
        "predicted_mm": rec.predicted_mm,
        "max_error_mm": rec.max_error_mm,  # max |measured - target|
        "prediction_error_mm": _max_abs_diff(rec.measured_mm, rec.predicted_mm),
        "rls_updated": rec.rls_updated,
        "rls_trigger": rls.trigger if rls else None,
        "solve_ms": rec.solve_ms,
        "solve_status": plan.status if plan else None,
        "solve_iterations": plan.iterations if plan else None,
    }


def state_times_s(log: JobLog) -> dict[str, float]:
    out: dict[str, float] = {}
    for t in log.transitions:
        out[t.source] = out.get(t.source, 0.0) + t.elapsed_ms / 1e3
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _truncation(log: JobLog) -> dict[str, Any] | None:
    if not log.state.truncated:
        return None
    whole = log.whole_cycles
    last_state = log.transitions[-1].dest if log.transitions else None
    if log.job_end is not None:
        lost = "only the file's end (summary and index) was lost: the job's end is in the log"
    elif log.job is None:
        lost = f"the job: no job metadata is readable ({log.state.messages} messages read)"
    elif last_state in TERMINAL:
        lost = f"the job's end record (the machine had reached {last_state!r})"
    else:
        k = (whole[-1] + 1) if whole else (1 if 0 in log.cycles else 0)
        what = "the initial capture" if k == 0 else f"cycle {k}"
        lost = f"{what}: cut off in state {last_state!r}" if last_state else f"{what}: cut off before any state"
        if k in log.plans:
            lost += " (its toolpath had been planned and is in the log)"
    if log.record_only_cycles:
        lost += (f"; cycle {', '.join(map(str, sorted(log.record_only_cycles)))} finished (its cycle record survives "
                 "as metadata) but its last messages were lost")
    return {
        "reason": log.state.truncation_reason,
        "whole_cycles": whole,
        "initial_capture": 0 in log.cycles,
        "record_only_cycles": sorted(log.record_only_cycles),
        "lost": lost,
        "readable_until_ns": log.last_ns,
        "messages_read": log.state.messages,
    }


def summarise(log: JobLog) -> dict[str, Any]:
    """The audit as one JSON-ready dict: what `cellrt audit --json` prints (its keys are a contract:
    tests/test_audit.py holds them, README.md's "Auditing a job" says what they mean)."""
    plan, plan_problem = stored_plan(log)
    states = state_problems(log)
    envelope = envelope_problems(log, plan)
    recorder = recorder_counts(log)
    crc = crc_problems(log)
    jobp = job_problems(log)
    problems = [*crc, *states, *envelope, *log.seq_problems, *log.decode_problems, *jobp, *recorder_problems(recorder)]
    if plan_problem and log.job is not None:
        problems.append(f"plan: {plan_problem}")
    if log.state.complete and not log.state.truncated and log.job is not None and log.job_end is None:
        problems.append(NO_JOB_END)
    forming = [log.cycles[k] for k in log.whole_cycles]
    initial = log.cycles.get(0)
    final = log.job_end.final_max_error_mm if log.job_end and log.job_end.final_max_error_mm is not None else (
        forming[-1].max_error_mm if forming else (initial.max_error_mm if initial else None))
    job = log.job
    tolerance = plan.job.tolerance_mm if plan is not None else None
    end = log.job_end
    if end is not None and end.tolerance_mm is not None:
        tolerance = end.tolerance_mm  # what the runtime judged by
    judged = end.verdict if end is not None and end.verdict is not None else (
        verdicts.judge(end.outcome, final, tolerance) if end is not None else None)
    return {
        "file": str(log.path),
        "size_bytes": log.size_bytes,
        "job": None if job is None else {
            "job_id": job.job_id, "name": job.name, "cell_id": job.cell_id,
            "software_version": job.software_version, "twin_hash": job.twin_hash, "twin_path": job.twin_path,
            "resumed_from": job.resumed_from,
            "adapt": getattr(job, "adapt", None) if "adapt" in log.job_keys else None,
            "started_ns": job.stamp_ns,
            "plan_path": job.plan_path,
            "plan_sha256": hashlib.sha256(job.plan_toml.encode()).hexdigest() if job.plan_toml else "",
            "seed": job.options.get("seed"),
            "options": dict(job.options),
        },
        "plan": _plan_dict(plan),
        # A damaged chunk is never part of a whole log, whatever else the file says.
        "complete": bool(log.state.complete and not log.state.truncated and log.job_end is not None and not crc),
        "crc_ok": not crc,
        "crc_failures": [{"record": f.record, "offset": f.offset, "start_ns": f.start_ns, "end_ns": f.end_ns,
                          "name": f.name, "detail": f.detail} for f in log.state.crc_failures],
        "job_problems": jobp,
        "truncated": bool(log.state.truncated),
        "truncation": _truncation(log),
        "outcome": log.job_end.outcome if log.job_end else None,
        # met / not_met / faulted / aborted; None when the job's end is not in the log (cut off)
        "verdict": judged,
        "verdict_source": None if end is None else ("job end" if end.verdict is not None else "derived from the plan"),
        "tolerance_mm": tolerance,
        "tolerance_met": verdicts.tolerance_met(final, tolerance),
        "operator_events": [_operator_row(e) for e in log.operator_events],
        "operator_requests": [{"action": r.action, "job_id": r.job_id, "reason": r.reason, "who": r.who, "via": r.via,
                               "stamp_ns": r.stamp_ns} for r in log.operator_sent],
        "faults": [{"node": f.node, "state": f.state, "cause": f.cause, "detail": f.detail,
                    "severity": f.severity, "stamp_ns": f.stamp_ns} for f in log.faults],
        "state_sequence_valid": not states,
        "state_problems": states,
        "envelope_ok": not envelope,
        "envelope_problems": envelope,
        "sequence_gaps": log.seq_problems,
        "integrity_ok": not problems,
        "problems": problems,
        "initial": None if initial is None else {"measured_mm": initial.measured_mm, "max_error_mm": initial.max_error_mm},
        "cycles": [_cycle_row(log, rec) for rec in forming],
        "final_max_error_mm": final,
        "rls_updates": [_rls_row(u) for _, u in sorted(log.rls.items())],
        "state_times_s": state_times_s(log),
        "recorder": recorder,
        "messages": log.state.messages,
        "channels": dict(sorted(log.channel_counts.items())),
        "attachments": [{"name": n, "media_type": t, "bytes": s} for n, t, s in log.state.attachments],
    }


def _operator_row(e: m.OperatorEvent) -> dict[str, Any]:
    return {"action": e.action, "outcome": e.outcome, "cycle": e.cycle, "state": e.state, "reason": e.reason,
            "who": e.who, "via": e.via, "question": e.question, "stamp_ns": e.stamp_ns}


def operator_text(e: dict[str, Any]) -> str:
    """One operator event as a sentence (the text summary and the report)."""
    by = f" by {e['who']}" if e["who"] else ""
    via = f" via {e['via']}" if e["via"] else ""
    why = f": {e['reason']}" if e["reason"] else ""
    if e["action"] == "confirm":
        asked = f" (the question: \"{e['question']}\")" if e["question"] else ""
        return f"cycle {e['cycle']}: confirm -> {e['outcome']}{by}{via}{why}{asked}"
    return f"cycle {e['cycle']} ({e['state'] or '?'}): {e['action']} -> {e['outcome']}{by}{via}{why}"


def _plan_dict(plan: Any) -> dict[str, Any] | None:
    if plan is None:
        return None
    return {
        "name": plan.job.name, "kind": plan.job.kind, "max_cycles": plan.job.max_cycles,
        "tolerance_mm": plan.job.tolerance_mm, "target_mm": plan.target.deflection_mm,
        "envelope_mm": [plan.envelope.z_min_mm, plan.envelope.z_max_mm],
        "adaptation_enabled": plan.adaptation.enabled,
    }


def _rls_row(u: m.RlsUpdate) -> dict[str, Any]:
    flat = [abs(v) for row in u.delta_b for v in row]
    return {
        "cycle": u.cycle, "trigger": u.trigger, "max_error_mm": u.max_error_mm,
        "max_change_mm": u.max_change_mm, "p_trace": u.p_trace,
        "delta_b_max_abs": max(flat) if flat else 0.0,
        "delta_b_norm": math.sqrt(sum(v * v for v in flat)),
    }


def audit(path: str | Path, validate_crcs: bool = True) -> tuple[dict[str, Any], JobLog]:
    log = read_log(path, validate_crcs=validate_crcs)
    return summarise(log), log


# --- the readable summary ------------------------------------------------------------------


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def verdict(s: dict[str, Any]) -> str:
    """One line: is the log whole, and did the job keep the rules."""
    if not s.get("crc_ok", True):
        head = f"DAMAGED ({len(s['crc_failures'])} record{'s' if len(s['crc_failures']) != 1 else ''} fail their CRC)"
    elif s["truncated"]:
        t = s["truncation"] or {}
        whole = t.get("whole_cycles") or []
        head = f"TRUNCATED ({len(whole)} whole cycle{'s' if len(whole) != 1 else ''}; lost: {t.get('lost', '?')})"
    elif s["complete"]:
        head = "COMPLETE"
    else:
        head = "INCOMPLETE (closed, but the job's end is missing)"
    return f"{head}; integrity {'OK' if s['integrity_ok'] else 'FAILED'}"


def format_text(s: dict[str, Any]) -> str:
    lines: list[str] = []
    add = lines.append
    job, plan = s["job"], s["plan"]
    add(f"log       {s['file']}  ({s['size_bytes'] / 1e3:.1f} kB, {s['messages']} messages, {len(s['channels'])} channels)")
    if job:
        add(f"job       {job['job_id']}  (cell {job['cell_id']}, cellrt {job['software_version']})")
        adapt = "" if job["adapt"] is None else f", adaptation {'on' if job['adapt'] else 'off'}"
        add(f"twin      sha256 {job['twin_hash'] or '(not recorded)'}  {job['twin_path']}{adapt}")
    else:
        add("job       (no job metadata in the log)")
    if plan:
        add(f"plan      {plan['name']} ({plan['kind']}): up to {plan['max_cycles']} cycles, tolerance "
            f"{plan['tolerance_mm']} mm, envelope [{plan['envelope_mm'][0]}, {plan['envelope_mm'][1]}] mm")
    out = s["outcome"] or "(no end record)"
    add(f"outcome   {out}; {len(s['cycles'])} cycles; final max |x - r| {_fmt(s['final_max_error_mm'])} mm")
    add(f"verdict   {verdicts.describe(s['verdict'], s['final_max_error_mm'], s['tolerance_mm'])}")
    add("")
    add(f"{'cycle':>5}  {'max|x-r| mm':>11}  {'max|x-pred| mm':>14}  {'RLS update':<17} {'solve ms':>8}")
    if s["initial"]:
        add(f"{0:>5}  {s['initial']['max_error_mm']:>11.2f}  {'-':>14}  {'-':<17} {'-':>8}")
    for c in s["cycles"]:
        rls = (c["rls_trigger"] or "yes") if c["rls_updated"] else ""
        add(f"{c['index']:>5}  {c['max_error_mm']:>11.2f}  {_fmt(c['prediction_error_mm']):>14}  {rls:<17} {c['solve_ms']:>8.2f}")
    add("")
    ups = s["rls_updates"]
    add(f"RLS       {len(ups)} update{'s' if len(ups) != 1 else ''}" + "".join(
        f"\n            cycle {u['cycle']}: {u['trigger']} (prediction off {u['max_error_mm']:.2f} mm), "
        f"|dB| {u['delta_b_norm']:.3g}, max |dB| {u['delta_b_max_abs']:.3g}, tr P {u['p_trace']:.3g}" for u in ups))
    if s["faults"]:
        add(f"faults    {len(s['faults'])}" + "".join(
            f"\n            {f['severity']} from {f['node']} in {f['state'] or '?'}: {f['cause']}"
            + (f" ({f['detail']})" if f["detail"] else "") for f in s["faults"]))
    else:
        add("faults    none")
    ops = s["operator_events"]
    add(f"operator  {len(ops)} event{'s' if len(ops) != 1 else ''}" if ops else "operator  no requests")
    for e in ops:
        add(f"            {operator_text(e)}")
    times = ", ".join(f"{k} {v:.2f} s" for k, v in s["state_times_s"].items() if v >= 0.005)
    add(f"states    {times or '-'}")
    r = s["recorder"]
    add("recorder  " + ("(no counts in the log)" if r is None else
                         f"received {r['received']}, written {r['written']}, dropped {r['dropped']} ({r['source']})"))
    add("")
    add(f"log check {verdict(s)}")
    checks = [
        ("file", "closed cleanly" if s["complete"] else ("cut off: " + (s["truncation"] or {}).get("reason", "")
                                                       if s["truncated"] else "closed, job end missing")),
        ("states", ("; ".join(s["state_problems"]) if not s["state_sequence_valid"] else
                    f"each of the {len(s['cycles'])} whole cycles passed " + " -> ".join(CYCLE_STATES) if s["cycles"]
                    else "the recorded transitions follow the machine (no whole cycle to check)")),
        ("envelope", "; ".join(s["envelope_problems"]) if not s["envelope_ok"] else
         "every applied toolpath inside the envelope" if s["cycles"] else "no toolpath was applied"),
        ("sequence", f"no gaps on {len(s['channels'])} channels" if not s["sequence_gaps"]
         else "; ".join(s["sequence_gaps"][:5])),
        ("crc", "every chunk and attachment matches its CRC" if s["crc_ok"] else
         f"{len(s['crc_failures'])} damaged: their content is not used"),
        ("job", "one job, one end, and the end agrees with the log" if not s["job_problems"]
         else "; ".join(s["job_problems"])),
    ]
    for name, text in checks:
        add(f"  {name:<9} {text}")
    shown = s["state_problems"] + s["envelope_problems"] + s["sequence_gaps"] + s["job_problems"]
    others = [p for p in s["problems"] if p not in shown]
    for p in others:
        add(f"  problem   {p}")
    return "\n".join(lines) + "\n"
