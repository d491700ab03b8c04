"""The operator's side of a job: `cellrt ctl` finding the job without flags, operator events in the
progress output, the log, the audit and the report, and the live status during passes."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import procs
import pytest
from test_audit_support import ROOT, run_cli
from test_dry_run import _wait_line, plan_file

from cellrt import jobfile
from cellrt.logs import audit
from cellrt.progress import Display, pass_percent


def _env(tmp_path: Path) -> dict[str, str]:
    """A runtime dir of this test's own: other jobs on the machine must not be found."""
    d = tmp_path / "xdg"
    d.mkdir(mode=0o700, exist_ok=True)
    return {"XDG_RUNTIME_DIR": str(d)}


def ctl(env: dict[str, str], *args: str, stdin=subprocess.DEVNULL) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cellrt.cli", "ctl", *args], capture_output=True, text=True,
                          timeout=30, cwd=ROOT, env=dict(os.environ, **env), stdin=stdin)


@pytest.mark.timeout(400)
def test_ctl_finds_the_job_and_every_request_is_an_event(tmp_path, capsys) -> None:
    env = _env(tmp_path)
    log = tmp_path / "ops.mcap"
    p = procs.spawn([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan_file(tmp_path)), "--log", str(log),
                     "--speed", "10"], env=env)
    _wait_line(p, "preflight ok", 150)
    files = list((tmp_path / "xdg" / "cellrt").glob("*.json"))
    assert len(files) == 1
    entry = json.loads(files[0].read_text())
    assert entry["pid"] == p.pid and entry["endpoint"].startswith("tcp/127.0.0.1:") and entry["job_id"]
    assert {"cell_id", "job", "credentials_dir", "bus_config", "log"} <= set(entry)
    assert (tmp_path / "xdg" / "cellrt").stat().st_mode & 0o777 == 0o700

    r = ctl(env, "pause", "--reason", "look at the strip")  # no --bus: found through the runtime file
    assert r.returncode == 0 and entry["endpoint"] in r.stderr, r.stderr
    paused = _wait_line(p, "pause -> paused", 30)
    assert "look at the strip" in paused and " via ctl" in paused and "@" in paused
    r = ctl(env, "resume")
    assert r.returncode == 0, r.stderr
    _wait_line(p, "resume -> resumed", 30)
    # The live status during a pass: plain milestone lines when not on a terminal.
    forward = _wait_line(p, "forward pass:", 60)
    assert " %, force " in forward and "limit 400 N" in forward
    r = ctl(env, "abort", "--reason", "wrong coupon")
    assert r.returncode == 0, r.stderr
    rest = p.stderr.read().decode()
    assert p.wait(timeout=60) == 1
    assert "abort -> aborting" in rest and "wrong coupon" in rest
    assert "INFO" not in rest and "cellrt.runtime" not in rest  # events, not logger lines
    assert not files[0].exists()  # removed when the launcher exits

    s, _ = audit.audit(log)
    assert s["integrity_ok"], s["problems"]
    assert s["outcome"] == "aborted" and s["verdict"] == "aborted" and s["tolerance_met"] is False
    events = [(e["action"], e["outcome"]) for e in s["operator_events"]]
    assert events[:4] == [("pause", "requested"), ("pause", "paused"), ("resume", "requested"), ("resume", "resumed")]
    assert ("abort", "aborting") in events
    ab = next(e for e in s["operator_events"] if e["action"] == "abort")
    assert ab["reason"] == "wrong coupon" and ab["via"] == "ctl" and "@" in ab["who"]
    assert [r["action"] for r in s["operator_requests"]] == ["pause", "resume", "abort"]
    code, out, _ = run_cli(["audit", log], capsys)
    assert code == 0 and f"operator  {len(events)} events" in out and "abort -> aborting" in out
    code, _, _ = run_cli(["audit", log, "--report", tmp_path / "rep"], capsys)
    page = (tmp_path / "rep" / "index.html").read_text()
    assert "v-aborted" in page and "wrong coupon" in page and "<h2>Operator events</h2>" in page


def jobfile_entries(tmp_path: Path) -> list[dict]:
    out = []
    for f in (tmp_path / "xdg" / "cellrt").glob("*.json"):
        try:
            out.append(json.loads(f.read_text()))
        except (OSError, ValueError):
            pass
    return out


def _fake_entry(d: Path, pid: int, job_id: str, started: int) -> Path:
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    f = d / f"{pid}.json"
    f.write_text(json.dumps({"version": 1, "endpoint": f"tcp/127.0.0.1:{1 + pid % 60000}", "cell_id": "cell1",
                             "job": "j", "job_id": job_id, "pid": pid, "started_ns": started}))
    return f


def test_ctl_without_a_job_or_with_several(tmp_path) -> None:
    env = _env(tmp_path)
    r = ctl(env, "pause")
    assert r.returncode == 2 and "no running job found" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    d = tmp_path / "xdg" / "cellrt"
    # Two live processes (this test and its parent) stand for two launchers; a dead pid is stale.
    a = _fake_entry(d, os.getpid(), "job-a", 1)
    b = _fake_entry(d, os.getppid(), "job-b", 2)
    dead = subprocess.Popen(["true"])
    dead.wait()
    stale = _fake_entry(d, dead.pid, "job-stale", 0)
    r = ctl(env, "pause")  # not a terminal: list them, exit 2, send nothing
    assert r.returncode == 2 and "2 jobs are running" in r.stderr
    assert "job-a" in r.stderr and "job-b" in r.stderr and "job-stale" not in r.stderr
    assert not stale.exists() and a.exists() and b.exists()
    # --job picks one: then ctl goes to its bus (where nothing answers: exit 1, naming the job).
    r = ctl(env, "pause", "--job", "job-b")
    assert r.returncode == 1 and "cannot open the bus" in r.stderr and "job-b" in r.stderr, r.stderr


def test_runtime_dir_refuses_a_directory_others_can_write(tmp_path, monkeypatch) -> None:
    d = tmp_path / "xdg"
    (d / "cellrt").mkdir(parents=True)
    os.chmod(d / "cellrt", 0o777)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(d))
    with pytest.raises(Exception, match="only you can write"):
        jobfile.runtime_dir(create=True)


@pytest.mark.timeout(120)
def test_quiet_ctrl_c_names_the_cause(tmp_path) -> None:
    env = _env(tmp_path)
    log = tmp_path / "int.mcap"
    p = procs.spawn([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan_file(tmp_path)), "--log", str(log),
                     "--speed", "5", "--quiet"], env=env)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # the runtime has its job id once it is on the bus
        entries = jobfile_entries(tmp_path)
        if entries and entries[0].get("job_id"):
            break
        time.sleep(0.2)
    time.sleep(2.0)  # into the first cycle's motion
    p.send_signal(signal.SIGINT)
    assert p.wait(timeout=60) in (1, 130)
    err = p.stderr.read().decode()
    assert "interrupted by the operator (Ctrl-C)" in err, err[-2000:]
    assert "KeyboardInterrupt: \n" not in err and not err.rstrip().endswith(":")
    s, _ = audit.audit(log)
    assert s["verdict"] == "aborted"
    assert any(f["cause"] == "interrupted by the operator (Ctrl-C)" for f in s["faults"])


def test_pass_percent_is_distance_over_the_pass() -> None:
    start = [0.4, -0.2, 0.3, 0, 3.14, 0]
    assert pass_percent(start, start, 120.0) == 0.0
    assert pass_percent(start, [0.4, -0.14, 0.3, 0, 0, 0], 120.0) == pytest.approx(50.0)
    assert pass_percent(start, [0.4, 0.0, 0.3, 0, 0, 0], 120.0) == 100.0  # clamped


def test_display_plain_and_terminal() -> None:
    plain = io.StringIO()
    d = Display(stream=plain, tty=False)
    d.live("cycle 1 forward pass:  10 %", milestone=False)
    d.live("cycle 1 forward pass:  25 %", milestone=True)
    d.event("operator: pause -> requested")
    text = plain.getvalue()
    assert "10 %" not in text and "25 %" in text and "operator: pause -> requested" in text
    term = io.StringIO()
    d = Display(stream=term, tty=True)
    d.live("cycle 1 forward pass:  10 %")
    d.event("operator: pause -> requested")
    d.close()
    assert "operator: pause -> requested" in term.getvalue()
    quiet = io.StringIO()
    d = Display(quiet=True, stream=quiet, tty=False)
    d.live("x", milestone=True)
    d.event("y")
    assert quiet.getvalue() == ""


# --- a question to the operator, answered over the bus (the live view's confirm), in process ------------


class _NobodyHere:
    """The launcher's confirm when there is no terminal and no --accept-mismatch."""

    interactive = False

    def __call__(self, question: str) -> bool:
        return False


@pytest.mark.timeout(60)
@pytest.mark.parametrize("answer", [True, False, None])
def test_a_question_is_answered_over_the_bus_or_refused(answer, tmp_path) -> None:
    import threading

    from cellrt import messages as m
    from cellrt import topics
    from cellrt.bus.loopback import wait_until
    from cellrt.dryrun import DryRunOptions, prepare
    from cellrt.runtime import Runtime
    from fakes.inprocess import InProcessCell

    prep = prepare(DryRunOptions(plan=str(ROOT / "plans" / "large-deformation.toml")))
    env = prep.plan.envelope
    with InProcessCell(prep.plan.job.cell_id, prep.plant, prep.seed, (env.z_min_mm, env.z_max_mm),
                       tmp_path / "job.mcap") as cell:
        events: list[m.OperatorEvent] = []
        cell.bus("tester").subscribe(topics.RUNTIME_OPERATOR, m.OperatorEvent, lambda e, _k: events.append(e))
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), confirm=_NobodyHere(),
                     confirm_wait_s=2.0 if answer is None else 15.0)
        rt.bus.subscribe(topics.OPERATOR_REQUEST, m.Operator, rt._on_operator)
        got: list[bool] = []
        t = threading.Thread(target=lambda: got.append(rt._confirm("continue anyway?")), daemon=True)
        t.start()
        assert wait_until(lambda: any(e.outcome == "asked" for e in events), 10.0)
        if answer is not None:
            cell.bus("operator").publish(topics.OPERATOR_REQUEST, m.Operator(
                action="confirm", job_id=rt.job_id, answer=answer, who="ana", via="foxglove", reason="checked"))
        t.join(timeout=30.0)
        assert wait_until(lambda: events[-1].outcome in ("accepted", "refused"), 5.0)
    assert got == [bool(answer)]
    last = events[-1]
    assert last.action == "confirm" and last.question == "continue anyway?"
    if answer is None:
        assert last.outcome == "refused" and "no answer within 2 s" in last.reason
    else:
        assert last.outcome == ("accepted" if answer else "refused") and (last.who, last.via) == ("ana", "foxglove")
