"""`cellrt replay`: re-run the twin, the RLS update and the MPC on a log's measurements.

The replay feeds what the log holds to a fresh `FormingController` (cellrt/cycle/controller.py),
the object the runtime makes every decision with: the plan (the TOML stored in the JobMetadata),
the twin (its file, whose hash must be the one the job recorded) and the measured shapes
(runtime/measured), in the order the runtime saw them. The controller solves cold as the runtime
does (or warm-started from the previous plan, for logs of runtimes that did: tried when the cold
replay differs). Identical decisions are expected: the toolpaths, the predictions, the RLS
triggers and B are compared cycle by cycle, and the first difference is reported with its cycle
and its likely cause.

Adaptation on/off: `JobMetadata.adapt` when the log records it; in older logs it is
inferred (adaptation was on exactly when the log holds an RLS update; if none was
made, on and off make the same decisions).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cellrt.errors import BadInput
from cellrt.logs.joblog import JobLog, read_log
from cellrt.twin.twinfile import TWIN_ATTACHMENT

# --- inputs -------------------------------------------------------------------------------


def _load_checked(path: Path) -> tuple[Any, str]:
    """(twin, its content hash); BadInput if the file is not a valid twin."""
    from cellrt.twin import twinfile

    twin = twinfile.load(path)
    return twin, str(twin.header["content_sha256"])


def find_twin(log: JobLog, explicit: str | None) -> tuple[Any, str]:
    """The job's twin, verified against the hash in its metadata: (twin, where it came from)."""
    from cellrt.logs.logread import read_attachment

    assert log.job is not None
    want = log.job.twin_hash
    if not want:
        raise BadInput(str(log.path), "the log records no twin hash: the twin the job ran with cannot be checked")
    tried: list[str] = []
    candidates = [Path(explicit)] if explicit else [Path(log.job.twin_path)] if log.job.twin_path else []
    for path in candidates:
        if not path.is_file():
            if explicit:
                raise BadInput(str(path), "no such twin file")
            tried.append(f"{path} (not found)")
            continue
        twin, got = _load_checked(path)
        if got == want:
            return twin, str(path)
        if explicit:
            raise BadInput(str(path), f"twin hash {got[:16]}... is not the job's {want[:16]}...: not the twin this job ran with")
        tried.append(f"{path} (hash {got[:16]}..., not the job's {want[:16]}...)")
    data = None if explicit else read_attachment(log.path, TWIN_ATTACHMENT)
    if data is not None:
        with tempfile.TemporaryDirectory(prefix="cellrt-replay-") as d:
            p = Path(d) / "attached.twin.npz"
            p.write_bytes(data)
            twin, got = _load_checked(p)
        if got == want:
            return twin, f"{log.path} (attachment {TWIN_ATTACHMENT})"
        tried.append(f"the attached {TWIN_ATTACHMENT} (hash {got[:16]}...)")
    raise BadInput(str(log.path), f"no twin with the job's hash {want[:16]}...: tried {', '.join(tried) or 'nothing'}; "
                                  "pass the twin file with --twin")


def adaptation(log: JobLog) -> tuple[bool, str]:
    """(adaptation on?, how that is known)."""
    assert log.job is not None
    if "adapt" in log.job_keys:
        return bool(log.job.adapt), "JobMetadata.adapt"
    updated = bool(log.rls) or any(r.rls_updated for r in log.cycles.values())
    return updated, "inferred: the log " + ("holds RLS updates" if updated else "holds no RLS update")


# --- the replay ---------------------------------------------------------------------------


@dataclass
class _Cycle:
    index: int
    diffs: dict[str, float] = field(default_factory=dict)
    logged: dict[str, Any] = field(default_factory=dict)
    replayed: dict[str, Any] = field(default_factory=dict)
    causes: list[str] = field(default_factory=list)
    note: str = ""

    def row(self, tol: float) -> dict[str, Any]:
        return {"index": self.index, **{f"{k}_max_diff_mm" if k != "b" else "b_max_diff": v for k, v in self.diffs.items()},
                "logged": self.logged, "replayed": self.replayed, "identical": not self.causes,
                "cause": "; ".join(self.causes) or None, "note": self.note or None}


def _maxdiff(a: Any, b: Any) -> float:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        return float("inf")
    return float(np.max(np.abs(a - b))) if a.size else 0.0


def _logged_toolpath(log: JobLog, k: int) -> list[float] | None:
    if k in log.toolpaths:
        return list(log.toolpaths[k].z_mm)
    rec = log.cycles.get(k)
    if rec is not None and rec.toolpath_mm is not None:
        return list(rec.toolpath_mm)
    plan = log.plans.get(k)
    return list(plan.toolpaths_mm[0]) if plan and plan.toolpaths_mm else None


def _measured(log: JobLog, k: int) -> np.ndarray | None:
    if k in log.measured:
        return np.asarray(log.measured[k], dtype=float)
    rec = log.cycles.get(k)
    return None if rec is None else np.asarray(rec.measured_mm, dtype=float)


class _Replayer:
    """The runtime's decisions, fed from the log instead of the cell."""

    def __init__(self, log: JobLog, plan: Any, twin: Any, adapt: bool, tol: float, warm_start: bool) -> None:
        from cellrt.cycle.controller import FormingController, check_twin_fits

        self.log, self.plan, self.adapt, self.tol = log, plan, adapt, tol
        self.warm_start = warm_start
        check_twin_fits(plan, twin, "replay twin")
        self.ctl = FormingController(plan, twin, adapt, warm_start=warm_start)
        self.cycles: list[_Cycle] = []
        self.notes: list[str] = []
        self.stop: dict[str, Any] = {}
        self.b_logged = np.asarray(twin.B)  # B as the log says the runtime had it
        self.b_diverged_at: int | None = None

    def run(self) -> None:
        x = _measured(self.log, 0)
        if x is None:
            self.notes.append("the log holds no initial measurement: nothing to replay")
            return
        ctl = self.ctl
        ctl.observe(x)
        while True:
            k = ctl.cycle
            stop = ctl.should_stop()
            logged_next = any((k + 1) in d for d in (self.log.plans, self.log.toolpaths, self.log.cycles))
            if stop.stop:
                self._stopped(k, stop.max_error_mm, logged_next, stop.reason)
                return
            if not logged_next:
                self._log_ends(k, stop.max_error_mm)
                return
            c = _Cycle(k + 1)
            self.cycles.append(c)
            if not self._plan(c):
                return
            k = ctl.begin_cycle()
            x_next = _measured(self.log, k)
            if x_next is None:
                c.note = "planned, but its measurement is not in the log (the log ends here)"
                return
            ctl.observe(x_next)
            if not self._update(c):
                return

    def _stopped(self, k: int, err: float, logged_next: bool, reason: str = "") -> None:
        why = {"overshot": "every tracker out of tolerance is past its target",
               "no_gain": "no pass is predicted to improve the error by the cycle scatter and the twin's error on it"}.get(reason) or (
            "tolerance reached" if err < self.plan.job.tolerance_mm else "max cycles reached")
        self.stop = {"after_cycle": k, "reason": why, "max_error_mm": err}
        if logged_next:
            c = _Cycle(k + 1)
            c.causes.append(f"stop decision: the replay stops after cycle {k} ({why}, max |x - r| {err:.4g} mm) "
                            f"but the log goes on to cycle {k + 1}")
            self.cycles.append(c)

    def _log_ends(self, k: int, err: float) -> None:
        end = self.log.job_end
        self.stop = {"after_cycle": k, "reason": "the log ends", "max_error_mm": err}
        if end is not None and end.outcome == "done":
            c = _Cycle(k + 1)
            c.causes.append(f"stop decision: the job ended 'done' after cycle {k}, but the replay would plan "
                            f"cycle {k + 1} (max |x - r| {err:.4g} mm, tolerance {self.plan.job.tolerance_mm} mm)")
            self.cycles.append(c)
        else:
            self.notes.append(f"the log ends after cycle {k}" + (f" (job {end.outcome})" if end else " (cut off)"))

    def _plan(self, c: _Cycle) -> bool:
        from cellrt.planning import MpcError

        try:
            move = self.ctl.plan_next()
        except MpcError as e:
            c.causes.append(f"the replay's MPC failed: {e}")
            return False
        res, z_path, pred = move.result, move.toolpath_mm, move.predicted_mm
        k = c.index
        c.replayed.update(status=res.status, iterations=int(res.iterations))
        logged_tp = _logged_toolpath(self.log, k)
        if logged_tp is not None:
            c.diffs["toolpath"] = _maxdiff(z_path, logged_tp)
        lp = self.log.plans.get(k)
        if lp is not None:
            c.logged.update(status=lp.status, iterations=lp.iterations)
            c.diffs["plan_coeffs"] = _maxdiff(res.coeffs_mm, lp.coeffs)
            if lp.predicted_mm:
                c.diffs["horizon_prediction"] = _maxdiff(move.horizon_mm, lp.predicted_mm)
        lpred = self.log.predictions.get(k)
        if lpred is not None:
            c.diffs["prediction"] = _maxdiff(pred, lpred.predicted_mm)
        if logged_tp is None and lp is None:
            c.note = "the log holds no plan for this cycle"
        self._explain_plan(c)
        return True

    def _explain_plan(self, c: _Cycle) -> None:
        tol = self.tol
        bad = {k: v for k, v in c.diffs.items() if v > tol}
        if not bad:
            return
        what = ", ".join(f"{k} by {v:.3g} mm" for k, v in bad.items())
        if "toolpath" in bad and c.diffs.get("plan_coeffs", 0.0) <= tol and set(bad) <= {"toolpath"}:
            cause = ("the replay agrees with the logged plan, but the logged toolpath is not that plan's first "
                     "move: what was sent to the arm (or the log) was altered")
        elif self.b_diverged_at is not None:
            cause = f"B has differed since the RLS update of cycle {self.b_diverged_at}"
        elif c.logged.get("iterations") not in (None, c.replayed.get("iterations")) or \
                c.logged.get("status") not in (None, c.replayed.get("status")):
            cause = (f"the MPC solve differs with the same inputs (status {c.logged.get('status')} / "
                     f"{c.replayed.get('status')}, iterations {c.logged.get('iterations')} / {c.replayed.get('iterations')}):"
                     " another solver, settings or warm start")
        elif set(bad) == {"prediction"} or set(bad) == {"prediction", "horizon_prediction"}:
            cause = "the twin's prediction differs with the same toolpath: the twin's arithmetic (lift/decode) differs"
        else:
            cause = "the MPC's answer differs with the same inputs and iterations (numerics of another build?)"
        c.causes.append(f"plan differs ({what}): {cause}")

    def _update(self, c: _Cycle) -> bool:
        a = self.plan.adaptation
        up = self.ctl.update()
        d, k = up.decision, c.index
        if up.model_fault:
            limit = self.plan.motion.max_model_error_mm
            faulted = any("update" in f.state or "model" in f.cause for f in self.log.faults)
            c.note = f"the replay faults here: prediction {d.max_error_mm:.2f} mm off (limit {limit} mm)"
            if not faulted:
                c.causes.append(c.note + ", but the log shows no such fault")
            return False
        updated = up.updated
        rec = self.log.cycles.get(k)
        lrls = self.log.rls.get(k)
        logged_updated = lrls is not None or bool(rec and rec.rls_updated)
        c.logged.update(rls_updated=logged_updated, trigger=lrls.trigger if lrls else None)
        c.replayed.update(rls_updated=updated, trigger=d.trigger if updated else None,
                          prediction_error_mm=d.max_error_mm, change_mm=None if np.isinf(d.max_change_mm) else d.max_change_mm)
        if rec is None:
            c.note = "measured, but its cycle record is not in the log"
        elif updated != logged_updated or (updated and lrls is not None and lrls.trigger != d.trigger):
            hint = ""
            if updated and not logged_updated and not self.log.rls:
                hint = " (was the job run without adaptation by a runtime that does not record JobMetadata.adapt?)"
            c.causes.append(
                f"RLS decision differs: the log {'updated B (' + str(c.logged['trigger']) + ')' if logged_updated else 'kept B'}, "
                f"the replay {'updated B (' + str(d.trigger) + ')' if updated else 'kept B'}; the replay's prediction is "
                f"{d.max_error_mm:.4g} mm off (trigger above {a.error_trigger_mm} mm), the change "
                f"{d.max_change_mm:.4g} mm (stagnation below {a.stagnation_mm} mm){hint}")
        if lrls is not None and lrls.b_after:
            self.b_logged = np.asarray(lrls.b_after, dtype=float)
        if updated or lrls is not None:
            c.diffs["b"] = _maxdiff(self.ctl.rls.B, self.b_logged)
            if c.diffs["b"] > self.tol:
                if self.b_diverged_at is None:
                    self.b_diverged_at = k
                if updated == logged_updated:
                    c.causes.append(f"B after the RLS update differs by {c.diffs['b']:.3g}: the update's arithmetic "
                                    "(or its inputs u, x) differs")
        return True


def replay(path: str | Path, twin: str | None = None, tol_mm: float = 1e-9) -> dict[str, Any]:
    """The replay as one JSON-ready dict; BadInput when the log cannot be replayed."""
    from cellrt import plan as planlib

    if not tol_mm >= 0:
        raise BadInput("--tol", f"must be >= 0, got {tol_mm}")
    log = read_log(path)
    if log.job is None:
        raise BadInput(str(log.path), "no job metadata in the log: nothing to replay")
    if not log.job.plan_toml:
        raise BadInput(str(log.path), "the job metadata holds no plan")
    if log.job.resumed_from:
        raise BadInput(str(log.path), f"a resumed job (continued from {log.job.resumed_from}): its decisions start from "
                                      "state restored from that log, which the replay does not rebuild; replay the original log")
    plan = planlib.loads(log.job.plan_toml, where=f"{log.path}: stored plan")
    if plan.job.kind != "mpc":
        raise BadInput(str(log.path), f"a {plan.job.kind} job has no decisions to replay")
    the_twin, twin_source = find_twin(log, twin)
    adapt, adapt_source = adaptation(log)
    # The runtime solves cold (warm_start=False: a plan depends on the state and B, not on the solver's
    # last answer); logs of runtimes that warm-started from the previous plan replay warm.
    r = _Replayer(log, plan, the_twin, adapt, tol_mm, warm_start=False)
    r.run()
    if any(c.causes for c in r.cycles):
        warm = _Replayer(log, plan, the_twin, adapt, tol_mm, warm_start=True)
        warm.run()
        if not any(c.causes for c in warm.cycles):
            r = warm
    rows = [c.row(tol_mm) for c in r.cycles]
    diffs = [{"cycle": c.index, "cause": "; ".join(c.causes)} for c in r.cycles if c.causes]
    tp = [c.diffs["toolpath"] for c in r.cycles if "toolpath" in c.diffs]
    return {
        "file": str(log.path),
        "job_id": log.job.job_id,
        "twin": {"source": twin_source, "hash": log.job.twin_hash},
        "adapt": adapt,
        "adapt_source": adapt_source,
        "mpc_start": "warm" if r.warm_start else "cold",
        "tol_mm": tol_mm,
        "truncated": log.state.truncated,
        "identical": not diffs,
        "cycles": rows,
        "differences": diffs,
        "first_difference": diffs[0] if diffs else None,
        "max_toolpath_diff_mm": max(tp) if tp else None,
        "stop": r.stop,
        "notes": r.notes,
    }


def format_text(r: dict[str, Any]) -> str:
    lines = [
        f"replay    {r['file']}  (job {r['job_id']})",
        f"twin      {r['twin']['source']}  (sha256 {r['twin']['hash'][:16]}... matches the job's)",
        f"adapt     {'on' if r['adapt'] else 'off'} ({r['adapt_source']}); MPC solves {r['mpc_start']}-started",
        "",
        f"{'cycle':>5}  {'toolpath diff mm':>16}  {'prediction diff mm':>18}  {'B diff':>9}  {'RLS log/replay':<16} {'iter log/replay':<15}",
    ]
    for c in r["cycles"]:
        lg, rp = c["logged"], c["replayed"]

        def f(key: str, c: dict[str, Any] = c) -> str:
            v = c.get(key)
            return "-" if v is None else f"{v:.2e}"

        rls = f"{'yes' if lg.get('rls_updated') else 'no'}/{'yes' if rp.get('rls_updated') else 'no'}" if "rls_updated" in rp else "-"
        it = f"{lg.get('iterations', '-')}/{rp.get('iterations', '-')}"
        lines.append(f"{c['index']:>5}  {f('toolpath_max_diff_mm'):>16}  {f('prediction_max_diff_mm'):>18}  "
                     f"{f('b_max_diff'):>9}  {rls:<16} {it:<15}" + (f"  {c['note']}" if c["note"] else ""))
    lines.append("")
    for n in r["notes"]:
        lines.append(f"note      {n}")
    if r["identical"]:
        mx = r["max_toolpath_diff_mm"]
        lines.append(f"verdict   IDENTICAL decisions in {len(r['cycles'])} cycles (toolpaths within "
                     f"{'-' if mx is None else f'{mx:.2e}'} mm, tolerance {r['tol_mm']:g} mm)")
    else:
        lines.append(f"verdict   DIFFERENT: {len(r['differences'])} cycle(s)")
        for d in r["differences"]:
            lines.append(f"  cycle {d['cycle']}: {d['cause']}")
    return "\n".join(lines) + "\n"


__all__ = ["TWIN_ATTACHMENT", "adaptation", "find_twin", "format_text", "replay"]
