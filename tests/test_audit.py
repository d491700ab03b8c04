"""`cellrt audit` on a real dry-run log: the --json contract, cut-off logs, a tampered log, bad input,
the Foxglove extras, a third-party MCAP check, and the `cellrt live` bridge."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import msgspec
import pytest
from test_audit_support import ROOT, advertised, dry_run_log, edit_json, rewrite, run_cli

from cellrt import messages as m
from cellrt.logs import audit
from cellrt.logs.logread import LogState, iter_log


@pytest.fixture(scope="module")
def log():
    return dry_run_log()


def _job_end(path) -> m.JobEnd:
    ends = [m.decode(x.data, m.JobEnd) for x in iter_log(path) if x.type_name == "JobEnd"]
    assert len(ends) == 1
    return ends[0]


def test_json_contract(log, capsys) -> None:
    code, out, _ = run_cli(["audit", log, "--json"], capsys)
    s = json.loads(out)
    assert code == 0, s["problems"]
    for key in ("job", "complete", "truncated", "faults", "state_sequence_valid", "final_max_error_mm", "cycles"):
        assert key in s
    end = _job_end(log)
    assert s["complete"] and not s["truncated"] and s["state_sequence_valid"] and s["integrity_ok"]
    assert s["faults"] == [] and s["outcome"] == end.outcome == "done"
    assert len(s["cycles"]) == end.cycles >= 1
    assert s["final_max_error_mm"] == pytest.approx(end.final_max_error_mm)
    assert s["job"]["twin_hash"] and s["job"]["software_version"] and s["job"]["adapt"] is True
    assert s["recorder"]["dropped"] == 0
    for i, c in enumerate(s["cycles"], start=1):
        assert c["index"] == i
        assert len(c["toolpath_mm"]) == 20 and len(c["measured_mm"]) == 8 and len(c["predicted_mm"]) == 8
        assert c["max_error_mm"] >= 0 and c["solve_ms"] > 0 and isinstance(c["rls_updated"], bool)
    assert {u["cycle"] for u in s["rls_updates"]} == {c["index"] for c in s["cycles"] if c["rls_updated"]}
    assert set(s["state_times_s"]) >= {"plan", "home", "grip", "stream", "return", "release", "capture", "update"}
    code, out, _ = run_cli(["audit", log], capsys)
    assert code == 0 and "log check COMPLETE; integrity OK" in out


def test_cut_off_logs(log, tmp_path, capsys) -> None:
    """Cut at many byte offsets: never crashes, always truncated, only whole cycles, in order."""
    data = log.read_bytes()
    full, _ = audit.audit(log)
    by_index = {c["index"]: c for c in full["cycles"]}
    seen = []
    for frac in (0.0, 0.02, 0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 0.95, 0.999):
        cut = tmp_path / "cut.mcap.part"
        cut.write_bytes(data[: max(5, int(len(data) * frac))])
        s, _ = audit.audit(cut)
        assert s["truncated"] and not s["complete"], frac
        t = s["truncation"]
        whole = [c["index"] for c in s["cycles"]]
        assert whole == t["whole_cycles"] == list(range(1, len(whole) + 1))
        for c in s["cycles"]:  # a whole cycle is whole: the same as in the full log
            assert c["measured_mm"] == by_index[c["index"]]["measured_mm"]
            assert c["toolpath_mm"] == by_index[c["index"]]["toolpath_mm"]
        assert s["state_sequence_valid"], s["state_problems"]
        assert t["lost"]
        if s["job"] is not None and len(whole) < len(full["cycles"]):
            assert f"cycle {len(whole) + 1}" in t["lost"] or "initial capture" in t["lost"]
        seen.append(len(whole))
    assert seen == sorted(seen) and seen[0] == 0 and seen[-1] == len(full["cycles"])
    code, out, err = run_cli(["audit", cut, "--json"], capsys)  # exit 0 on a cut-off log
    assert code == 0 and json.loads(out)["truncated"] is True and err == ""
    code, out, _ = run_cli(["audit", cut], capsys)
    assert code == 0 and "TRUNCATED" in out


def test_missing_state_fails_integrity(log, tmp_path, capsys) -> None:
    def drop(msg):
        if msg.type_name == "StateTransition":
            t = msgspec.json.decode(msg.data)
            if t["dest"] == "stream" and t["cycle"] == 2:
                return None
        return msg.data

    bad = rewrite(log, tmp_path / "tampered.mcap", drop)
    code, out, _ = run_cli(["audit", bad, "--json"], capsys)
    s = json.loads(out)
    assert code == 1 and not s["integrity_ok"] and not s["state_sequence_valid"]
    assert any("cycle 2 did not pass every state" in p and "stream" in p for p in s["state_problems"])
    assert any("transition" in g for g in s["sequence_gaps"])
    assert s["complete"]  # the file itself is whole: it is the job that is not
    # The same copy without the drop passes: the rewriter changes nothing else.
    same = rewrite(log, tmp_path / "same.mcap", lambda msg: msg.data)
    assert audit.audit(same)[0]["integrity_ok"]


def test_toolpath_outside_envelope_fails(log, tmp_path) -> None:
    def deepen(msg):
        if msg.type_name == "Toolpath":
            z = msgspec.json.decode(msg.data)["z_mm"]
            return edit_json(msg, z_mm=[v - 100.0 if i > 0 else v for i, v in enumerate(z)])
        return msg.data

    s, _ = audit.audit(rewrite(log, tmp_path / "deep.mcap", deepen))
    assert not s["envelope_ok"] and not s["integrity_ok"]
    assert any("leaves the envelope" in p for p in s["envelope_problems"])


@pytest.mark.parametrize("content", [b"hello, not a log\n", b"", b"PK\x03\x04 a zip file"])
def test_not_mcap_is_one_line_exit_2(tmp_path, capsys, content) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    code, out, err = run_cli(["audit", p], capsys)
    assert code == 2 and out == ""
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err and str(p) in err
    code, _, err = run_cli(["audit", tmp_path / "missing.mcap"], capsys)
    assert code == 2 and "not found" in err


def test_foxglove_extras_in_log(log) -> None:
    import jsonschema
    st = LogState(path=log)
    msgs = list(iter_log(log, st))
    schemas = {ch.topic: st.schemas[ch.schema_id] for ch in st.channels.values()}
    log_topic, strip_topic = "cell/cell1/foxglove/log", "cell/cell1/foxglove/strip"
    assert schemas[log_topic].name == "foxglove.Log" and schemas[strip_topic].name == "foxglove.SceneUpdate"
    assert all(s.encoding == "jsonschema" for s in schemas.values())
    validators = {t: jsonschema.Draft202012Validator(json.loads(schemas[t].data)) for t in (log_topic, strip_topic)}
    logs = [json.loads(x.data) for x in msgs if x.topic == log_topic]
    scenes = [json.loads(x.data) for x in msgs if x.topic == strip_topic]
    transitions = [x for x in msgs if x.type_name == "StateTransition"]
    for x in [*logs, *scenes]:
        validators[log_topic if "level" in x else strip_topic].validate(x)
    assert sum(" -> " in x["message"] for x in logs) == len(transitions)
    measured = sum(x.topic.endswith("/runtime/measured") for x in msgs)
    cycle_entities = {e["id"] for s in scenes for e in s["entities"] if e["id"].startswith("cycle-")}
    assert len(cycle_entities) == measured
    mid = scenes[-1]["entities"][0]["lines"][0]["points"]
    assert len(mid) == 8 and scenes[-1]["entities"][0]["frame_id"] == "coupon"
    attached = dict((n, size) for n, _, size in st.attachments)
    assert attached["twin.npz"] == (ROOT / "plans/twins/default.twin.npz").stat().st_size
    assert "plan.toml" in attached


def test_third_party_mcap_checker(log) -> None:
    exe = shutil.which("pymcap-cli") or pytest.fail("pymcap-cli is not installed (the [dev] extra)")
    doctor = subprocess.Popen([exe, "doctor", "--format", "jsonl", str(log)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    info = subprocess.Popen([exe, "info", str(log)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
    out, err = doctor.communicate(timeout=60)
    assert doctor.returncode == 0, out + err
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    summary = [x for x in lines if x.get("type") == "summary"][0]
    assert summary["errors"] == 0 and summary["warnings"] == 0 and summary["complete"]
    out, err = info.communicate(timeout=60)
    assert info.returncode == 0 and "cell/cell1/foxglove/strip" in out, err


# --- cellrt live ------------------------------------------------------------------------------


def test_live_channel_mapping_matches_the_log(log) -> None:
    from cellrt.logs.foxglove import FoxgloveMapper, channel_spec

    st = LogState(path=log)
    msgs = list(iter_log(log, st))
    for ch in st.channels.values():
        spec = channel_spec(ch.topic, ch.metadata["cellrt_type"])
        sc = st.schemas[ch.schema_id]
        assert (spec.topic, spec.schema_name, spec.schema, spec.message_encoding) == (
            ch.topic, sc.name, sc.data, ch.message_encoding), ch.topic
    mapper = FoxgloveMapper()
    t = next(x for x in msgs if x.type_name == "StateTransition")
    (out,) = mapper.map(t.topic, t.type_name, t.data, t.log_time_ns)
    assert out.topic == "cell/cell1/foxglove/log" and json.loads(out.data)["level"] == 2
    assert mapper.map("cell/cell1/arm/state", "RobotState", b"{}", 0) == []


def test_live_refuses_without_the_extra(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "foxglove", None)  # `import foxglove` now raises ImportError
    code, out, err = run_cli(["live", "--port", "0"], capsys)
    assert code == 1 and out == ""
    assert len(err.strip().splitlines()) == 1 and "foxglove-sdk" in err and "cellrt[live]" in err


def test_live_bridge_serves_the_log_channels(log) -> None:
    """A real Foxglove WebSocket server fed through the bridge advertises the log's channels and schemas."""
    import foxglove

    from cellrt.bus.session import Received
    from cellrt.live import LiveBridge
    from cellrt.logs.foxglove import channel_spec

    ctx = foxglove.Context()
    server = foxglove.start_server(port=0, context=ctx)
    try:
        bridge = LiveBridge(foxglove, context=ctx)
        msgs = list(iter_log(log))
        for x in msgs:
            if not x.topic.split("/")[2] == "foxglove":
                bridge.on_sample(Received(x.topic, x.type_name, x.data, x.log_time_ns))
        chans = advertised("127.0.0.1", server.port)
    finally:
        server.stop()
    by_topic = {c["topic"]: c for c in chans}
    for topic in ("cell/cell1/runtime/transition", "cell/cell1/foxglove/log", "cell/cell1/foxglove/strip"):
        assert topic in by_topic
    t = by_topic["cell/cell1/runtime/transition"]
    spec = channel_spec(t["topic"], "StateTransition")
    assert t["schemaName"] == spec.schema_name and json.loads(t["schema"]) == json.loads(spec.schema)
    assert t["encoding"] == "json" and by_topic["cell/cell1/foxglove/strip"]["schemaName"] == "foxglove.SceneUpdate"
