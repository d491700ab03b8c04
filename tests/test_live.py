"""`cellrt live --operator` against a running dry run, through a Foxglove WebSocket client (the
foxglove.websocket.v1 subprotocol over `websockets`): channels advertised, services called, their
effect seen on the bus and in the job; and the shipped layout checked against the topics it names."""

from __future__ import annotations

import json
import re
import struct
import sys
import time
from pathlib import Path

import procs
import pytest
from test_dry_run import _wait_line, plan_file
from websockets.sync.client import connect

from cellrt.live import operator_request
from cellrt.logs import audit
from cellrt.logs.logread import LogState, iter_log

ROOT = Path(__file__).resolve().parent.parent
LAYOUT = ROOT / "docs" / "foxglove-layout.json"
# What the Foxglove app offers; foxglove-sdk 0.30 answers with the first, the same messages as v1.
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class FoxgloveClient:
    """The parts of the protocol the Foxglove app uses here: serverInfo, advertise, advertiseServices,
    service calls (binary opcode 2) and their responses (opcode 3) or failures."""

    def __init__(self, ws) -> None:
        self.ws = ws
        assert self.ws.subprotocol in SUBPROTOCOLS
        self.info: dict = {}
        self.channels: dict[str, dict] = {}
        self.services: dict[str, dict] = {}
        self._call = 0

    def _handle(self, msg: str | bytes) -> tuple | None:
        if isinstance(msg, bytes):
            if msg[0] == 3:  # service call response
                sid, cid, n = struct.unpack_from("<III", msg, 1)
                return ("response", cid, msg[13:13 + n].decode(), msg[13 + n:])
            return None
        d = json.loads(msg)
        op = d.get("op")
        if op == "serverInfo":
            self.info = d
        elif op == "advertise":
            self.channels.update({c["topic"]: c for c in d["channels"]})
        elif op == "advertiseServices":
            self.services.update({s["name"]: s for s in d["services"]})
        elif op == "serviceCallFailure":
            return ("failure", d["callId"], d["message"])
        return None

    def pump(self, until, timeout_s: float = 20.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not until():
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"timed out; channels {sorted(self.channels)}, services {sorted(self.services)}")
            try:
                self._handle(self.ws.recv(timeout=min(left, 1.0)))
            except TimeoutError:
                continue

    def call(self, name: str, request: dict | bytes, timeout_s: float = 20.0) -> tuple:
        self._call += 1
        cid = self._call
        sid = self.services[name]["id"]
        payload = request if isinstance(request, bytes) else json.dumps(request).encode()
        self.ws.send(struct.pack("<BIII", 2, sid, cid, 4) + b"json" + payload)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                got = self._handle(self.ws.recv(timeout=1.0))
            except TimeoutError:
                continue
            if got is not None and got[1] == cid:
                return got
        raise AssertionError(f"no answer to {name}")



def _layout_paths() -> list[tuple[str, str]]:
    """(topic, field path) for every topic the layout names."""
    cfg = json.loads(LAYOUT.read_text())["configById"]
    out: list[tuple[str, str]] = []
    for panel in cfg.values():
        for t in panel.get("topics", {}):
            out.append((t, ""))
        if "topicToRender" in panel:
            out.append((panel["topicToRender"], ""))
        for p in [*panel.get("paths", []), *([panel["xAxisPath"]] if "xAxisPath" in panel else [])]:
            topic, _, field = p["value"].partition(".")
            out.append((topic, field))
    return out


def _field_in_schema(schema: dict, field: str) -> bool:
    """Does `measured_mm[3]` / `toolpaths_mm[0][:]` / `dest` name a field of this JSON Schema?"""
    node = schema
    for name in field.split("."):
        base = re.sub(r"\[[^\]]*\]", "", name)
        props = node.get("properties", {})
        if base not in props:
            return False
        node = props[base]
        for _ in re.findall(r"\[[^\]]*\]", name):
            node = node.get("items") or next((o.get("items") for o in node.get("anyOf", []) if "items" in o), None)
            if node is None:
                return False
    return True


def test_operator_requests_from_a_service_call() -> None:
    msg = operator_request("pause", b'{"reason": "look", "who": "ana"}', "foxglove client 3")
    assert (msg.action, msg.reason, msg.who, msg.via) == ("pause", "look", "ana", "foxglove")
    assert operator_request("abort", b"", "foxglove client 3").who == "foxglove client 3"
    assert operator_request("confirm", b'{"answer": true}', "c").answer is True
    for action, payload, why in (("confirm", b"{}", "needs an answer"), ("pause", b'{"answer": true}', "takes no answer"),
                                 ("pause", b'{"cmd": "rm -rf /"}', "invalid request"), ("pause", b"[", "invalid"),
                                 ("pause", b" " * 5000, "at most"), ("shutdown", b"{}", "unknown operator service")):
        with pytest.raises(Exception, match=why):
            operator_request(action, payload, "c")


@pytest.mark.timeout(420)
def test_live_operator_view_commands_a_running_job(tmp_path) -> None:
    ep = procs.endpoint()
    port = procs.free_port()
    log = tmp_path / "live.mcap"
    job = procs.spawn([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan_file(tmp_path)), "--log", str(log),
                       "--speed", "5", "--bus", ep], env={"XDG_RUNTIME_DIR": str(tmp_path)})
    live = None
    try:
        _wait_line(job, "preflight ok", 150)
        # The same user's runtime directory as the job's: there the bridge finds the operator's credentials.
        live = procs.spawn([sys.executable, "-m", "cellrt.cli", "live", "--operator", "--bus", ep, "--port", str(port)],
                           env={"XDG_RUNTIME_DIR": str(tmp_path)})
        _wait_line(live, "with the operator services", 30)
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10, max_size=None) as ws:
            channels = _drive(FoxgloveClient(ws), job)
    finally:
        for p in (live, job):
            if p is not None:
                procs.stop(p)
    _check_log(log, channels)


def _drive(client: FoxgloveClient, job) -> dict[str, dict]:
    """The operator's session in the live view; returns the channels it was offered."""
    client.pump(lambda: client.info and {f"cellrt/{a}" for a in ("pause", "resume", "abort", "confirm")}
                <= set(client.services))
    assert "services" in client.info["capabilities"] and "json" in client.info.get("supportedEncodings", [])
    svc = client.services["cellrt/pause"]
    assert svc["request"]["encoding"] == "json" and "reason" in json.loads(svc["request"]["schema"])["properties"]
    # Pause first, while the job surely runs (a loaded machine is slow to bring the bridge up).
    got = client.call("cellrt/pause", {"reason": "from foxglove", "who": "ana"})
    assert got[0] == "response", got
    _, _, enc, body = got
    assert enc == "json" and json.loads(body)["sent"] == "pause"
    line = _wait_line(job, "pause -> paused", 60)
    assert "by ana via foxglove" in line and "from foxglove" in line
    got = client.call("cellrt/confirm", {"answer": True})  # nothing asked: the runtime says it ignored it
    assert got[0] == "response"
    _wait_line(job, "confirm -> ignored", 30)
    bad = client.call("cellrt/resume", b'{"path": "/etc/passwd"}')
    assert bad[0] == "failure" and "invalid request" in bad[2]
    assert client.call("cellrt/resume", {"reason": "go on"})[0] == "response"
    _wait_line(job, "resume -> resumed", 30)
    # Live channels: the runtime's and the devices' with the log's schemas, and the Foxglove extras.
    want = {"cell1/runtime/transition", "cell1/arm/state", "cell1/foxglove/strip", "cell1/foxglove/log",
            "cell1/runtime/cycle", "cell1/arm/toolpath", "cell1/runtime/operator", "cell1/runtime/plan"}
    client.pump(lambda: {f"cell/{t}" for t in want} <= set(client.channels), timeout_s=90)
    assert client.channels["cell/cell1/runtime/cycle"]["schemaName"] == "cellrt.CycleRecord"
    assert client.call("cellrt/abort", {"reason": "enough"})[0] == "response"
    assert job.wait(timeout=60) == 1
    # With the job gone, a call is refused with the reason, not sent into the void.
    deadline = time.monotonic() + 20
    while True:
        late = client.call("cellrt/pause", {})
        if late[0] == "failure" or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert late[0] == "failure" and "no job is running on cell cell1" in late[2]
    return client.channels


def _check_log(log: Path, channels: dict[str, dict]) -> None:
    s, _ = audit.audit(log)
    assert s["verdict"] == "aborted"
    vias = {(e["action"], e["outcome"], e["via"]) for e in s["operator_events"]}
    assert {("pause", "paused", "foxglove"), ("resume", "resumed", "foxglove"), ("abort", "aborting", "foxglove"),
            ("confirm", "ignored", "foxglove")} <= vias
    # The layout works on this log as it worked live: every topic is a channel, every field in its schema.
    st = LogState(path=log)
    list(iter_log(log, st))
    schemas = {ch.topic: json.loads(st.schemas[ch.schema_id].data) for ch in st.channels.values()}
    for topic, field in _layout_paths():
        assert topic in schemas, f"the layout names {topic}, which is not in the log"
        assert topic in channels, f"the layout names {topic}, which the live bridge did not advertise"
        if field:
            assert _field_in_schema(schemas[topic], field), f"{topic}: no field {field}"


def test_layout_names_only_known_panels_and_paths() -> None:
    d = json.loads(LAYOUT.read_text())
    panels = set(d["configById"])
    assert {p.split("!")[0] for p in panels} == {"3D", "Plot", "StateTransitions", "RosOut"}

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(d["layout"])) == sorted(panels)  # every configured panel is placed, once
    topics_named = {t for t, _ in _layout_paths()}
    assert {"cell/cell1/foxglove/strip", "cell/cell1/runtime/cycle", "cell/cell1/runtime/transition",
            "cell/cell1/arm/toolpath", "cell/cell1/arm/state"} <= topics_named
