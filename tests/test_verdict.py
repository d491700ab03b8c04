"""A job's verdict against its tolerance: in the progress output, the summary, JobEnd, the exit code,
`audit --json` and the report; old logs without it still audit and replay."""

from __future__ import annotations

import json
import subprocess
import sys

import msgspec
import pytest
from test_audit_support import ROOT, dry_run_log, rewrite, run_cli

from cellrt import verdict as v
from cellrt.logs import audit, replay
from cellrt.logs.logread import LogState, iter_log


def test_judge_and_exit_codes() -> None:
    assert v.judge("done", 0.4, 1.5) == "met"
    assert v.judge("done", 1.5, 1.5) == "not_met"  # the runtime stops on error < tolerance: equal is not met
    assert v.judge("done", 4.6, 1.5) == "not_met"
    assert v.judge("faulted", 0.1, 1.5) == "faulted" and v.judge("aborted", None, 1.5) == "aborted"
    assert v.judge("done", 0.4, None) is None  # nothing to judge by (an open-loop sequence)
    assert [v.exit_code(x) for x in ("met", "not_met", "faulted", "aborted")] == [0, 3, 1, 1]
    assert v.exit_code(None, "done") == 0 and v.exit_code(None, "faulted") == 1
    assert v.describe("not_met", 4.6, 1.5) == "tolerance NOT met: max error 4.60 mm >= tolerance 1.5 mm"
    assert v.describe("faulted", 18.4, 1.5) == "FAULTED (last max error 18.40 mm; tolerance 1.5 mm)"
    assert v.tolerance_met(0.2, 1.5) is True and v.tolerance_met(None, 1.5) is None


def _job_end(log) -> dict:
    return [json.loads(m.data) for m in iter_log(log, LogState(path=log)) if m.type_name == "JobEnd"][0]


TOLERANCE = 0.05  # mm: tighter than any job reaches in 6 cycles, so the job runs out of cycles


def _tight_job(d, stop_rule: bool):
    text = (ROOT / "plans" / "large-deformation.toml").read_text()
    text = text.replace("tolerance_mm = 1.5", f"tolerance_mm = {TOLERANCE}").replace(
        'twin = "twins/default.twin.npz"', f'twin = "{ROOT / "plans" / "twins" / "default.twin.npz"}"')
    if not stop_rule:
        text = text.replace("stop_without_gain_mm = 0.5", "")
    plan = d / "tight.toml"
    plan.write_text(text)
    log = d / "tight.mcap"
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--log", str(log)],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    return log, r


@pytest.fixture(scope="module")
def not_met(tmp_path_factory):
    """A job that ends short of its tolerance: the shipped plan, with a tolerance it cannot meet and
    without the rule that stops when no pass can gain (so it runs out of cycles)."""
    return _tight_job(tmp_path_factory.mktemp("nm"), stop_rule=False)


def test_a_job_the_stopping_rule_ends_short_of_its_tolerance_is_not_met(tmp_path) -> None:
    """The shipped plan's stopping rule: once no pass is predicted to gain the cycle scatter, the job
    ends before its last cycle, done and not met, and says why."""
    log, r = _tight_job(tmp_path, stop_rule=True)
    assert r.returncode == 3, r.stderr[-2000:]
    end = _job_end(log)
    assert end["outcome"] == "done" and end["verdict"] == "not_met" and end["cycles"] < 6
    assert "stopping" in r.stderr and ("past its target" in r.stderr or "predicted to improve" in r.stderr)


def test_a_job_that_misses_its_tolerance_says_so_and_exits_3(not_met) -> None:
    log, r = not_met
    assert r.returncode == 3, r.stderr[-2000:]
    end = _job_end(log)
    assert end["outcome"] == "done" and end["verdict"] == "not_met" and end["tolerance_mm"] == TOLERANCE
    assert end["final_max_error_mm"] >= TOLERANCE and end["cycles"] == 6
    line = f"tolerance NOT met: max error {end['final_max_error_mm']:.2f} mm >= tolerance {TOLERANCE:g} mm"
    assert f"verdict: {line}" in r.stdout  # the summary
    assert f": done; {line}" in r.stderr  # the last progress line


def test_audit_json_has_the_verdict(not_met, capsys) -> None:
    log, _ = not_met
    code, out, _ = run_cli(["audit", log, "--json"], capsys)
    s = json.loads(out)
    # Integrity and verdict are separate: a whole, honest log of a part that missed its tolerance.
    assert code == 0 and s["integrity_ok"]
    assert s["verdict"] == "not_met" and s["tolerance_met"] is False and s["tolerance_mm"] == TOLERANCE
    assert s["verdict_source"] == "job end"
    code, out, _ = run_cli(["audit", log], capsys)
    assert "verdict   tolerance NOT met" in out and "log check COMPLETE; integrity OK" in out


def test_a_met_job_exits_0_with_its_verdict(capsys) -> None:
    log = dry_run_log("--seed", "2")
    end = _job_end(log)
    assert end["verdict"] == "met" and end["final_max_error_mm"] < end["tolerance_mm"]
    s, _ = audit.audit(log)
    assert s["verdict"] == "met" and s["tolerance_met"] is True


def _strip_new_fields(msg):
    """The log as an older cellrt wrote it: JobEnd without verdict and tolerance, no plan path."""
    if msg.type_name not in ("JobEnd", "JobMetadata"):
        return msg.data
    d = msgspec.json.decode(msg.data)
    for k in ("verdict", "tolerance_mm", "plan_path"):
        d.pop(k, None)
    return msgspec.json.encode(d)


def test_an_old_log_without_a_verdict_still_audits_and_replays(not_met, tmp_path, capsys) -> None:
    log, _ = not_met
    old = rewrite(log, tmp_path / "old.mcap", _strip_new_fields)
    assert "verdict" not in _job_end(old)
    s, _ = audit.audit(old)
    assert s["integrity_ok"], s["problems"]
    # Derived from the stored plan's tolerance, and said to be derived.
    assert s["verdict"] == "not_met" and s["verdict_source"] == "derived from the plan" and s["tolerance_met"] is False
    assert s["job"]["plan_path"] == ""
    r = replay.replay(old)
    assert r["identical"], r
    code, out, _ = run_cli(["audit", old, "--report", tmp_path / "rep"], capsys)
    assert code == 0 and "tolerance NOT met" in (tmp_path / "rep" / "index.html").read_text()
