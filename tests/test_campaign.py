"""Campaigns: the DOE through the runtime on the fake cell, part after part, then a twin from its logs.

One 12-part campaign (module fixture) is checked from its folder: manifest, one log per part with
the campaign's metadata, the plan's toolpaths applied through the cycle machine, a fresh coupon per
part, `cellrt audit FOLDER`; then `cellrt train FOLDER` and an adaptive job with that twin
(`--twin`) that must reach its target. Other tests: a coupon that is not flat is refused before any
motion (the operator path, as on the cell), and a campaign killed mid-part resumes at that part.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import procs
import psutil
import pytest

from cellrt import machine
from cellrt.logs.logread import LogState, iter_log
from cellrt.plan import load as load_plan

ROOT = Path(__file__).resolve().parent.parent
DOE = ROOT / "plans" / "doe.toml"
PARTS = 12


def cellrt(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cellrt.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


def by_type(path: Path) -> tuple[dict[str, list], LogState]:
    st = LogState(path=path)
    out: dict[str, list] = {}
    for msg in iter_log(path, st):
        out.setdefault(msg.type_name, []).append((msg.topic, json.loads(msg.data)))
    return out, st


def manifest(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    folder = tmp_path_factory.mktemp("campaign") / "doe12"
    r = cellrt("dry-run", str(DOE), "--parts", str(PARTS), "--out", str(folder), "--campaign-id", "doe12")
    assert r.returncode == 0, r.stderr[-3000:]
    return folder, r


@pytest.mark.timeout(400)
def test_every_part_is_its_own_job_and_log(campaign):
    folder, r = campaign
    man = manifest(folder)
    plan = load_plan(DOE)
    assert man["campaign_id"] == "doe12" and man["parts"] == PARTS and (folder / "plan.toml").read_text() == DOE.read_text()
    assert [e["part"] for e in man["entries"]] == list(range(PARTS))
    initial = []
    for e in man["entries"]:
        k = e["part"]
        assert e["outcome"] == "done" and e["cycles"] == 6 and e["coupon"] == k and e["logs"] == [f"doe12-part{k:03d}.mcap"]
        msgs, st = by_type(folder / e["logs"][0])
        assert st.complete and not st.truncated
        (_, job), = msgs["JobMetadata"]
        assert job["job_id"] == f"doe12-part{k:03d}" and job["adapt"] is False
        assert (job["options"]["campaign_id"], job["options"]["part"], job["options"]["coupon"]) == ("doe12", k, k)
        meta = dict(st.metadata)["job"]
        assert json.loads(meta["options"])["part"] == k
        # The same machine as an MPC job: every cycle plan -> home -> ... -> update, ending done.
        states = ["idle"] + [t["dest"] for _, t in msgs["StateTransition"]]
        assert machine.check_sequence(states) == (True, "") and states[-1] == "done"
        assert states.count("stream") == 6 and "paused" not in states
        # Open loop: the plan's toolpaths, as written, in order; nothing planned, nothing adapted.
        applied = [np.array(tp["z_mm"]) for topic, tp in msgs["Toolpath"] if topic.endswith("/arm/toolpath")]
        np.testing.assert_allclose(applied, plan.sequence[k].toolpaths_mm, atol=0)
        assert "PlanResult" not in msgs and "RlsUpdate" not in msgs
        recs = sorted((c for _, c in msgs["CycleRecord"]), key=lambda c: c["cycle"])
        assert [c["cycle"] for c in recs] == list(range(7))
        # The fresh coupon came from the world, through the runtime's commands, before any motion.
        cmds = [c for topic, c in msgs["Command"] if topic.endswith("/runtime/command")]
        assert cmds[0]["action"] == "new_coupon" and cmds[0]["args"] == {"coupon": k}
        initial.append(recs[0]["measured_mm"])
        assert max(abs(v) for v in recs[0]["measured_mm"]) < plan.campaign.flat_limit_mm
    # Every part its own coupon: no two initial shapes alike (each coupon's bow and noise are its own).
    assert len({tuple(x) for x in initial}) == PARTS
    assert "part 12/12" in r.stderr and "cycle 6/6" in r.stderr and "ETA" in r.stderr
    assert f"{PARTS} of {PARTS} parts done" in r.stdout


@pytest.mark.timeout(120)
def test_audit_summarises_the_campaign(campaign):
    folder, _ = campaign
    r = cellrt("audit", str(folder), "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["parts_done"] == list(range(PARTS)) and s["parts_missing"] == [] and s["integrity_ok"]
    assert all(x["logs"][0]["integrity_ok"] and x["logs"][0]["outcome"] == "done" for x in s["parts"])
    text = cellrt("audit", str(folder))
    assert text.returncode == 0 and f"{PARTS} of {PARTS} done" in text.stdout and "verdict   OK" in text.stdout


@pytest.mark.timeout(120)
def test_audit_of_a_tampered_campaign_fails(campaign, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(campaign[0], folder)
    (folder / "doe12-part003.mcap").unlink()
    man = manifest(folder)
    man["entries"] = man["entries"][:10]  # parts 10 and 11 never started
    (folder / "manifest.json").write_text(json.dumps(man))
    r = cellrt("audit", str(folder), "--json")
    s = json.loads(r.stdout)
    assert r.returncode == 1 and s["parts_missing"] == [10, 11]
    assert any("part 3: log doe12-part003.mcap is missing" in p for p in s["problems"])
    man["entries"][0]["logs"] = ["../../etc/passwd.mcap"]
    (folder / "manifest.json").write_text(json.dumps(man))
    r = cellrt("audit", str(folder))
    assert r.returncode == 2 and "is not a plain file name" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.timeout(400)
def test_a_twin_trained_from_the_campaign_forms_a_part(campaign, tmp_path):
    """Campaign -> `cellrt train FOLDER` -> an adaptive job with `--twin` reaches its target."""
    folder, _ = campaign
    from cellrt import campaign as cp

    data = cp.dataset(folder)
    assert data.X.shape == (PARTS, 7, 8) and data.U.shape == (PARTS, 6, 20)
    msgs, _ = by_type(folder / "doe12-part005.mcap")
    recs = sorted((c for _, c in msgs["CycleRecord"]), key=lambda c: c["cycle"])
    np.testing.assert_array_equal(data.X[5], [c["measured_mm"] for c in recs])
    cfg = tmp_path / "train.toml"
    cfg.write_text("idle_parts = 1.0\nseed = 0\nepochs = 4\nval_parts = 3\n")  # few epochs: CI time
    twin = tmp_path / "campaign.twin.npz"
    r = cellrt("train", str(folder), "--out", str(twin), "--config", str(cfg), "--quiet")
    assert r.returncode == 0, r.stderr
    show = json.loads(cellrt("twin", "show", str(twin), "--json").stdout)
    assert show["data"]["parts"] == PARTS and show["data_hash"] == data.source_hash
    log = tmp_path / "moderate.mcap"
    r = cellrt("dry-run", "plans/moderate-deformation.toml", "--twin", str(twin), "--log", str(log), "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    final = float(r.stdout.split("final max error: ")[1].split(" mm")[0])
    assert final < 1.5, r.stdout
    msgs, _ = by_type(log)
    (_, job), = msgs["JobMetadata"]
    assert job["twin_path"] == str(twin.resolve()) and job["twin_hash"] == show["hash"]


@pytest.mark.timeout(60)
def test_a_bad_twin_on_the_command_line_is_bad_input(tmp_path):
    bad = tmp_path / "bad.twin.npz"
    bad.write_bytes(b"not a twin")
    r = cellrt("dry-run", "plans/moderate-deformation.toml", "--twin", str(bad), "--quiet")
    assert r.returncode == 2 and str(bad) in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = cellrt("dry-run", str(DOE), "--twin", str(bad))
    assert r.returncode == 2 and "open loop" in r.stderr
    r = cellrt("dry-run", str(DOE), "--parts", "81")
    assert r.returncode == 2 and "--parts" in r.stderr


@pytest.mark.timeout(120)
def test_a_coupon_that_is_not_flat_is_refused_before_any_motion(tmp_path, monkeypatch):
    """The operator path (as on the cell): each coupon is confirmed with `cellrt ctl confirm`. Nobody
    swaps the coupon here, so part 2 finds part 1's formed strip: refused, nothing moves."""
    from cellrt.bus import authority
    from cellrt.bus.session import Bus, BusConfig

    folder = tmp_path / "op"
    ep = procs.endpoint()
    # A runtime directory of this test's own (the children inherit it): `cellrt ctl` finds this
    # campaign there and no other job.
    xdg = tmp_path / "xdg"
    xdg.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(xdg))
    p = procs.cellrt("dry-run", str(DOE), "--parts", "2", "--out", str(folder), "--campaign-id", "op",
                     "--operator-coupons", "--bus", ep)
    confirmed = 0
    deadline = time.monotonic() + 90
    lines = []
    while time.monotonic() < deadline and confirmed < 2:
        line = p.stderr.readline().decode()
        lines.append(line)
        if "and confirm (`cellrt ctl confirm`" in line:
            # The launched bus admits only its own identities: watch as its launcher does.
            launcher = authority.find_config("launcher", "cell1", ep)
            assert launcher is not None
            with Bus(BusConfig.from_file(launcher), "cell1", "launcher") as bus:
                assert not bus.wait_for({"runtime"}, 10)
            # The first coupon by the bus's address, the second as an operator would: no flags, the
            # running campaign found in the runtime directory, the confirm sent to its current part.
            flags = ("--bus", ep) if confirmed == 0 else ()
            c = cellrt("ctl", "confirm", *flags)
            assert c.returncode == 0, c.stderr
            assert confirmed == 0 or "op-part001" in c.stderr, c.stderr
            confirmed += 1
        if not line and p.poll() is not None:
            break
    out, err = p.communicate(timeout=60)
    text = "".join(lines) + err.decode()
    assert p.returncode == 0, text
    assert confirmed == 2 and "coupon 1 confirmed by the operator" in text
    man = manifest(folder)
    assert [e["outcome"] for e in man["entries"]] == ["done", "refused"], man["entries"]
    assert "is not flat" in man["entries"][1]["detail"]
    msgs, _ = by_type(folder / "op-part001.mcap")
    # Who confirmed the coupon, and how, is in the part's log.
    events = [e for _, e in msgs["OperatorEvent"]]
    assert [(e["action"], e["outcome"], e["via"]) for e in events] == [("confirm", "accepted", "ctl")], events
    actions = [c["action"] for topic, c in msgs["Command"] if topic.endswith("/runtime/command")]
    assert "home" not in actions and "run_toolpath" not in actions and "grip" not in actions, actions
    states = [t["dest"] for _, t in msgs["StateTransition"]]
    assert states == ["preflight", "capture", "plan", "fault"], states
    s = json.loads(cellrt("audit", str(folder), "--json").stdout)
    assert s["parts_done"] == [0] and s["parts_refused"] == [1]


def _kill_mid_part(folder: Path, after: str, delay_s: float) -> None:
    p = procs.cellrt("dry-run", str(DOE), "--parts", "3", "--out", str(folder), "--campaign-id", "doe12",
                     "--speed", "40")
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        line = p.stderr.readline().decode()
        if after in line or (not line and p.poll() is not None):
            break
    assert p.poll() is None, "the campaign ended before it could be interrupted"
    time.sleep(delay_s)
    kids = psutil.Process(p.pid).children(recursive=True)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)
    for k in kids:  # the cell outlives its campaign process; the recorder closes the log on SIGTERM
        try:
            k.send_signal(signal.SIGTERM)
        except psutil.NoSuchProcess:
            pass
    _, alive = psutil.wait_procs(kids, timeout=30)
    for a in alive:
        a.kill()


@pytest.mark.timeout(300)
def test_a_campaign_killed_mid_part_resumes_at_that_part(campaign, tmp_path):
    folder = tmp_path / "cut"
    _kill_mid_part(folder, "part 2/3 (coupon 1), cycle 2/6", 0.4)
    man = manifest(folder)
    assert [(e["part"], e["outcome"]) for e in man["entries"]] == [(0, "done"), (1, "running")]
    first = (folder / "doe12-part000.mcap").read_bytes()
    fresh = tmp_path / "fresh"
    shutil.copytree(folder, fresh)

    r = cellrt("resume", str(folder))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming after cycle 2" in r.stderr and "part 1/3" not in r.stderr  # part 1 is never repeated
    man = manifest(folder)
    assert [e["outcome"] for e in man["entries"]] == ["done"] * 3
    assert man["entries"][1]["logs"] == ["doe12-part001.mcap", "doe12-part001.r1.mcap"]
    assert (folder / "doe12-part000.mcap").read_bytes() == first
    from cellrt import campaign as cp

    # The interrupted part ends as if never interrupted: the same measurements as the uninterrupted
    # campaign's (the same plan, seed and coupons; the fake world's noise is keyed by coupon and cycle).
    resumed = cp.dataset(folder)
    whole = cp.dataset(campaign[0])
    np.testing.assert_array_equal(resumed.U, whole.U[:3])
    np.testing.assert_allclose(resumed.X, whole.X[:3], atol=1e-9)

    # The operator's other choice: the interrupted part starts again on a fresh coupon.
    r = cellrt("resume", str(fresh), "--fresh-coupon")
    assert r.returncode == 0, r.stderr[-3000:]
    man = manifest(fresh)
    e1 = man["entries"][1]
    assert e1["outcome"] == "done" and e1["coupon"] == 3 and e1["abandoned"] == ["doe12-part001.mcap"]
    assert e1["logs"] == ["doe12-part001.r1.mcap"]
    again = cp.dataset(fresh)
    assert again.n_parts == 3 and not np.allclose(again.X[1], whole.X[1])  # another coupon
    r = cellrt("resume", str(fresh))
    assert r.returncode == 2 and "no part left" in r.stderr


@pytest.mark.timeout(150)
def test_a_campaign_on_the_cell_waits_for_the_operator(tmp_path):
    """`cellrt run plans/doe.toml --cell FILE`: the real drivers (against the protocol-level fakes);
    nothing moves until the operator confirms the coupon (`cellrt ctl confirm`)."""
    pytest.importorskip("rtde_control", reason="the [cell] extra (ur-rtde) is what this test is about")
    from cellrt.launch import ProcessGroup
    from fakes.cell import start_router
    from fakes.protocol_cell import ProtocolCellConfig, start_fakes

    ep = procs.endpoint()
    folder = tmp_path / "cell"
    with ProcessGroup(tmp_path) as group:
        start_router(group, ep)
        cell = start_fakes(group, ProtocolCellConfig(ep, "cell1", {}, seed=0, work_dir=tmp_path, z_limits_mm=(-60.0, 35.0)))
        p = procs.cellrt("run", str(DOE), "--cell", str(cell.cell_file), "--bus", ep, "--parts", "1",
                         "--out", str(folder), "--campaign-id", "cell")
        lines, asked_at = [], None
        deadline = time.monotonic() + 100
        while time.monotonic() < deadline:
            line = p.stderr.readline().decode()
            lines.append(line)
            if "and confirm (`cellrt ctl confirm`" in line:
                asked_at = time.monotonic()
                time.sleep(1.0)  # the operator walks to the cell: nothing may move meanwhile
                c = cellrt("ctl", "confirm", "--bus", ep)
                assert c.returncode == 0, c.stderr
                break
            if not line and p.poll() is not None:
                break
        out, err = p.communicate(timeout=100)
    text = "".join(lines) + err.decode()
    assert asked_at is not None and p.returncode == 0, text[-3000:]
    assert "preflight: connecting to the arm" in text and "coupon 0 confirmed by the operator" in text
    man = manifest(folder)
    assert man["devices"] == "cell" and [e["outcome"] for e in man["entries"]] == ["done"]
    msgs, _ = by_type(folder / "cell-part000.mcap")
    cmds = [(c["action"], c["stamp_ns"]) for topic, c in msgs["Command"]
            if topic.endswith("/runtime/command")]
    (_, job), = msgs["JobMetadata"]
    assert cmds and cmds[0][0] == "arm" and "new_coupon" not in [a for a, _ in cmds]
    # The first command to a device went out only after the confirmation (the operator's wait).
    assert (cmds[0][1] - job["stamp_ns"]) / 1e9 > 0.9


def test_the_recorder_gives_each_job_its_own_log_and_takes_no_path_from_the_bus(tmp_path):
    """Split mode on the in-process bus: a new job id opens `<job id>.mcap` in the recorder's own
    folder; a job id that is no plain name opens nothing; a job id seen before gets `.r1`."""
    from cellrt import messages as m
    from cellrt import topics
    from cellrt.bus.loopback import LoopbackBus, LoopbackHub, wait_until
    from cellrt.logs.recorder import Recorder

    hub = LoopbackHub()
    folder = tmp_path / "campaign"
    folder.mkdir()
    rec = Recorder(LoopbackBus(hub, "cell1", "recorder").open(), folder / "setup.mcap", split_dir=folder).start()
    pub = LoopbackBus(hub, "cell1", "runtime").open()
    jobs = ("job-a", "../escape", "job-b", "job-a")
    for i, job in enumerate(jobs):
        pub.publish(topics.RUNTIME_JOB, m.JobMetadata(job_id=job, name="x", cell_id="cell1", software_version="0"))
        pub.publish(topics.RUNTIME_JOB_END, m.JobEnd(job_id=job, outcome="done", cycles=i))
        assert wait_until(lambda n=2 * (i + 1): rec.counts.written >= n, 5.0)
    rec.stop()
    pub.close()
    assert sorted(p.name for p in folder.iterdir()) == ["job-a.mcap", "job-a.r1.mcap", "job-b.mcap", "setup.mcap"]
    assert not (tmp_path / "escape.mcap").exists()

    def ends(name: str) -> list[int]:
        return [json.loads(x.data)["cycles"] for x in iter_log(folder / name) if x.type_name == "JobEnd"]

    # The refused job id's records stay in the log that was open (job-a's), nothing is lost.
    assert ends("job-a.mcap") == [0, 1] and ends("job-b.mcap") == [2] and ends("job-a.r1.mcap") == [3]
    assert ends("setup.mcap") == []


@pytest.mark.timeout(120)
def test_the_arms_wider_limits_do_not_widen_a_jobs_envelope(tmp_path):
    """The cell file's arm admits the DOE's upward paths (+29 mm); a forming job's envelope is far
    tighter, and a planned toolpath above it, though the arm could reach it, never runs: the job
    faults in `plan`, before any pass."""
    from cellrt import topics
    from cellrt.dryrun import DryRunOptions, prepare
    from cellrt.runtime import Runtime
    from cellrt.twin import chebyshev
    from drivers import cellfile
    from fakes.inprocess import InProcessCell

    arm = cellfile.load(ROOT / "plans" / "cell.toml").arm
    doe_top = max(max(z) for part in load_plan(DOE).sequence for z in part.toolpaths_mm)
    prep = prepare(DryRunOptions(plan=str(ROOT / "plans" / "moderate-deformation.toml")))
    env = prep.plan.envelope
    assert env.z_max_mm < doe_top <= arm.z_max_mm
    # An upward path, inside the arm's limits, outside the job's envelope; a parabola from z = 0,
    # which the Chebyshev basis represents exactly.
    y = np.linspace(0.0, 1.0, 20)
    up = chebyshev.fit(0.5 * (env.z_max_mm + arm.z_max_mm) * (2 * y - y * y))
    assert env.z_max_mm < chebyshev.evaluate(up).max() < arm.z_max_mm

    with InProcessCell(prep.plan.job.cell_id, prep.plant, prep.seed, (arm.z_min_mm, arm.z_max_mm),
                       tmp_path / "job.mcap") as cell:
        rt = Runtime(prep.plan, prep.twin, cell.bus(topics.RUNTIME), twin_hash=prep.twin_hash)
        # Whatever the planner solved, the move to run is the upward path.
        rt.ctl.applied_move = lambda planned, prev: (up, up)
        result = rt.run()
    assert result.outcome == "faulted" and "leaves the envelope" in result.fault, result.fault
    assert not [h for h in cell.nodes[topics.ARM].stats.history if h[0] == "run_toolpath"]


def test_the_default_twin_is_the_coverage_campaigns_and_fits_the_shipped_plans():
    """plans/twins/default.twin.npz: trained from the 160-part coverage campaign's logs through the
    runtime (plans/twins/README.md has the command that reproduces it), reproducibly, beyond the
    forming threshold, and usable by every shipped job plan."""
    from cellrt.cycle.controller import check_twin_fits, input_threshold_mm
    from cellrt.twin import dead_zone, twinfile

    path = ROOT / "plans" / "twins" / "default.twin.npz"
    twin = twinfile.load(path)
    head = twin.header
    assert head["reproducible"] is True and "created_utc" not in head
    names = head["data"]["train_parts"] + head["data"]["val_parts"]
    assert head["data"]["parts"] == 160 and head["data"]["cycles"] == 6
    assert sorted(names) == sorted(f"doe-coverage#part{k}" for k in range(160))
    assert head["metrics"]["replicates"]["count"] == 15
    assert input_threshold_mm(twin) == 6.0
    assert dead_zone.InputModel.of(head) == dead_zone.InputModel("local", 6.0, 0.1)
    readme = (ROOT / "plans" / "twins" / "README.md").read_text()
    import hashlib

    # The README's reproduction command names the file it makes by its bytes' sha256.
    assert hashlib.sha256(path.read_bytes()).hexdigest()[:16] in readme and "--campaign-id doe-coverage" in readme
    # The twin of the one-threshold planner (the battery's method "scaled") is the same campaign's.
    scaled = twinfile.load(ROOT / "plans" / "twins" / "coverage-scaled.twin.npz")
    assert dead_zone.InputModel.of(scaled.header) == dead_zone.InputModel("scaled", 6.0)
    assert scaled.header["data"] == head["data"]  # the same parts, the same split
    assert hashlib.sha256((ROOT / "plans" / "twins" / "coverage-scaled.twin.npz").read_bytes()).hexdigest()[:16] in readme
    for plan in ("moderate-deformation", "large-deformation"):
        check_twin_fits(load_plan(ROOT / "plans" / f"{plan}.toml"), twin, str(path))
