"""Security: the default bus exposes nothing; a TLS cell admits only its own nodes, each only to
its own keys; drivers refuse forged commands; twin files, plans and logs are data, never code.

docs/security.md is the prose version. The TLS cell is plans/cell-tls.json5 itself, with its
endpoint moved to a free loopback port and certificates made by scripts/make-certs.sh.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import json5
import msgspec
import numpy as np
import procs
import psutil
import pytest

from cellrt import messages as m
from cellrt import topics
from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import BadInput, BusError
from cellrt.twin import chebyshev, dataset, twinfile
from drivers.node import DriverNode, Refused
from drivers.safety import check_toolpath

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "plans" / "cell-tls.json5"
TWIN = ROOT / "plans" / "twins" / "default.twin.npz"
CELL = "cell1"
TLS = "transport/link/tls/"


def _inet(pid: int) -> list:
    return psutil.Process(pid).net_connections(kind="inet")


def _wait_established(pid: int, port: int, timeout: float = 10.0) -> list:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        conns = _inet(pid)
        if any(c.status == psutil.CONN_ESTABLISHED and c.raddr and c.raddr.port == port for c in conns):
            time.sleep(0.3)  # anything it would open besides its link is open by now
            return _inet(pid)
        time.sleep(0.05)
    raise AssertionError(f"process {pid} never connected to port {port}: {_inet(pid)}")


def _cmd(action: str, seq: int, job: str = "job-1", deadline_s: float = 1.0, **kw) -> m.Command:
    return m.Command(job_id=job, seq=seq, deadline_ns=time.time_ns() + int(deadline_s * 1e9), action=action, **kw)


# --- the default bus: loopback only, no scouting ---------------------------------------------


def test_default_configs_turn_scouting_off_and_clients_listen_nowhere():
    ep = procs.endpoint()
    for cfg in (BusConfig.client(ep), BusConfig.router(ep)):
        z = cfg.to_zenoh()
        assert json.loads(z.get_json("scouting/multicast/enabled")) is False
        assert json.loads(z.get_json("scouting/gossip/enabled")) is False
    assert json.loads(BusConfig.client(ep).to_zenoh().get_json("listen/endpoints")) == []
    assert json.loads(BusConfig.router(ep).to_zenoh().get_json("listen/endpoints")) == [ep]


@pytest.mark.timeout(60)
def test_client_nodes_open_no_listening_and_no_udp_socket(router, tmp_path):
    """The recorder (CLI) and a driver-like peer (queryable, subscriber, liveliness token)."""
    port = int(router.rsplit(":", 1)[1])
    recorder = procs.cellrt("record", "--bus", router, "--out", str(tmp_path / "r.mcap"))
    peer = procs.spawn([sys.executable, "tests/peer.py", "serve", router])
    assert peer.stdout.readline().decode().strip() == "ready"
    for p in (recorder, peer):
        conns = _wait_established(p.pid, port)
        assert [c for c in conns if c.status == psutil.CONN_LISTEN] == [], conns
        assert [c for c in conns if c.type == 2] == [], conns  # SOCK_DGRAM: scouting would show here
        assert all(c.raddr and (c.raddr.ip, c.raddr.port) == ("127.0.0.1", port) for c in conns), conns
    assert procs.stop(recorder) == 0
    procs.stop(peer)


# --- a multi-host cell: TLS + mutual TLS + access control --------------------------------------


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """The example cell file on a free loopback port, with certificates made by make-certs.sh."""
    d = tmp_path_factory.mktemp("tls")
    script = ROOT / "scripts" / "make-certs.sh"
    for where, nodes in ((d / "certs", ["runtime", "arm", "vicon", "intruder"]), (d / "rogue", ["runtime"])):
        r = subprocess.run(["bash", str(script), str(where), *nodes], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    port = procs.free_port()
    ep = f"tls/127.0.0.1:{port}"
    raw = json5.loads(EXAMPLE.read_text())
    raw["router"], raw["listen"] = ep, [ep]
    (d / "cell.json5").write_text(json.dumps(raw, indent=2))
    return SimpleNamespace(dir=d, certs=d / "certs", rogue=d / "rogue", ep=ep, port=port, config=d / "cell.json5")


@pytest.fixture(scope="module")
def tls_router(pki):
    """`cellrt router --bus-config` on the example file: one router for the module's tests."""
    log = open(pki.dir / "router.log", "wb")  # noqa: SIM115 - closed below; a pipe could fill and block it
    p = subprocess.Popen(
        [sys.executable, "-m", "cellrt.cli", "router", "--bus-config", str(pki.config)],
        cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
    )
    try:
        procs.wait_port(pki.ep, timeout=15)
        yield p
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=8)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        log.close()


def node_config(pki, cert: str | None, ca: Path | None = None, cert_dir: Path | None = None) -> BusConfig:
    """The example's client config, presenting `cert` (None: no certificate) from `cert_dir`."""
    cfg = BusConfig.from_file(pki.config)
    extra = {k: v for k, v in cfg.zenoh.items() if not k.startswith(TLS + "connect_")}
    extra[TLS + "root_ca_certificate"] = str(ca or pki.certs / "ca.pem")
    if cert is not None:
        d = cert_dir or pki.certs
        extra[TLS + "connect_certificate"] = str(d / f"{cert}.pem")
        extra[TLS + "connect_private_key"] = str(d / f"{cert}-key.pem")
    return dataclasses.replace(cfg, zenoh=extra, connect_timeout_ms=1000)


def test_the_example_cell_file(pki, tmp_path):
    client = BusConfig.from_file(EXAMPLE)
    router = BusConfig.from_file(EXAMPLE, role="router")
    assert client.connect == ["tls/192.0.2.1:7447"] and router.listen == ["tls/192.0.2.1:7447"]
    # Relative certificate paths are relative to the file; {node} stays until a node opens.
    assert client.zenoh[TLS + "connect_certificate"] == str(ROOT / "plans" / "certs" / "{node}.pem")
    assert client.zenoh[TLS + "enable_mtls"] is True
    # The access rules are the router's alone, and deny by default.
    assert "access_control" not in client.zenoh
    acl = router.zenoh["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert router.zenoh["transport/link/protocols"] == ["tls"]
    # The rules are the role table's (cellrt/bus/authority.py), with certificate CNs as the subjects.
    from cellrt.bus import authority

    assert acl == authority.access_control(CELL, subject_key="cert_common_names")
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())  # only allows, on a deny default
    # Only the runtime's own policy may send commands to the drivers.
    senders = {p["id"] for p in acl["policies"] for r in p["rules"] if "query" in rules[r]["messages"]
               and "ingress" in rules[r]["flows"] and any(k.endswith(("/arm/cmd", "/vicon/cmd", "/gripper/cmd"))
                                                          for k in rules[r]["key_exprs"])}
    assert senders == {"runtime"}
    # Each node's certificate is substituted when it opens; zenoh accepts the whole thing.
    z = BusConfig.from_file(pki.config).to_zenoh("arm")
    assert json.loads(z.get_json(TLS + "connect_certificate")) == str(pki.certs / "arm.pem")
    z = BusConfig.from_file(pki.config, role="router").to_zenoh("router")
    assert json.loads(z.get_json(TLS + "listen_certificate")) == str(pki.certs / "router.pem")
    assert json.loads(z.get_json("access_control/enabled")) is True
    # Without the certificates (a fresh checkout): bad input naming the file and the key.
    bare = tmp_path / "cell.json5"
    bare.write_text(EXAMPLE.read_text())
    with pytest.raises(BadInput, match=rf"{re.escape(str(bare))}: zenoh\.{TLS}root_ca_certificate: no such file"):
        BusConfig.from_file(bare).to_zenoh("arm")


@pytest.mark.timeout(30)
def test_the_tls_router_listens_only_on_its_endpoint(pki, tls_router):
    conns = _inet(tls_router.pid)
    listening = [c for c in conns if c.status == psutil.CONN_LISTEN]
    assert [(c.laddr.ip, c.laddr.port) for c in listening] == [("127.0.0.1", pki.port)], conns
    assert [c for c in conns if c.type == 2] == [], conns


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    "how",
    ["no-tls-settings", "ca-but-no-certificate", "certificate-from-another-ca", "another-ca-entirely", "plain-tcp"],
)
def test_without_a_certificate_from_the_cells_ca_a_node_cannot_connect(pki, tls_router, how):
    configs = {
        "no-tls-settings": lambda: BusConfig.client(pki.ep, connect_timeout_ms=1000),
        "ca-but-no-certificate": lambda: node_config(pki, None),
        # The right CN (runtime), signed by another CA: the router refuses the handshake.
        "certificate-from-another-ca": lambda: node_config(pki, "runtime", cert_dir=pki.rogue),
        "another-ca-entirely": lambda: node_config(pki, "runtime", ca=pki.rogue / "ca.pem", cert_dir=pki.rogue),
        "plain-tcp": lambda: BusConfig.client(pki.ep.replace("tls/", "tcp/"), connect_timeout_ms=1000),
    }
    t0 = time.monotonic()
    with pytest.raises(BusError, match="cannot open the bus"):
        Bus(configs[how](), CELL, "runtime").open()
    assert time.monotonic() - t0 < 5.0
    # The router is unharmed: the cell's own runtime still gets in.
    with Bus(node_config(pki, "runtime"), CELL, "runtime") as ok:
        assert ok.session is not None


@pytest.fixture
def tls_cell(pki, tls_router):
    """The arm and vicon drivers (their own certificates) and the runtime, on the TLS cell."""
    served: list[tuple[str, str]] = []

    def arm_handler(cmd: m.Command) -> m.Reply:
        served.append((cmd.job_id, cmd.action))
        return m.Reply(job_id=cmd.job_id, seq=cmd.seq, status="done", result={"by": "arm"})

    arm = Bus(BusConfig.from_file(pki.config), CELL, "arm").open()
    vicon = Bus(BusConfig.from_file(pki.config), CELL, "vicon").open()
    runtime = Bus(BusConfig.from_file(pki.config), CELL, "runtime").open()
    try:
        arm.serve("arm", arm_handler)
        arm.declare_alive()
        vicon.declare_alive()
        heard: list[tuple[str, bytes]] = []
        runtime.subscribe_raw(topics.cell_root(CELL), lambda r: heard.append((r.key, r.payload)))
        assert runtime.wait_for({"arm", "vicon"}, 5.0) == set()
        time.sleep(0.3)
        yield SimpleNamespace(arm=arm, vicon=vicon, runtime=runtime, served=served, heard=heard)
    finally:
        for b in (runtime, vicon, arm):
            b.close()


def _snap(job: str) -> m.Snapshot:
    return m.Snapshot(job_id=job, cycle=1, deflection_mm=[0.0, 0.0, -1.0, -3.0, -6.0, -10.0, -15.0, -21.0])


@pytest.mark.timeout(60)
def test_a_valid_certificate_with_another_name_connects_but_can_do_nothing(pki, tls_cell):
    cell = tls_cell
    # The cell works: the runtime commands the arm and hears vicon.
    rep = cell.runtime.request("arm", _cmd("ping", 1, job="job-legit"))
    assert rep.ok and rep.result == {"by": "arm"}
    cell.vicon.publish(topics.VICON_SNAPSHOT, _snap("legit-1"))

    # The intruder: a certificate from the cell's CA, CN "intruder"; it poses as the recorder.
    with Bus(node_config(pki, "intruder"), CELL, "recorder") as intruder:
        eavesdropped: list[str] = []  # job ids of what it hears
        intruder.subscribe_raw(topics.cell_root(CELL), lambda r: eavesdropped.append(json.loads(r.payload)["job_id"]))
        time.sleep(0.3)
        with pytest.raises(BusError, match="no reply from arm"):
            intruder.request("arm", _cmd("run_toolpath", 1, job="job-forged"))
        # (Its own session would answer its own queries from here on: ask nothing more.)
        intruder.serve("arm", lambda c: m.Reply(job_id=c.job_id, seq=c.seq, status="done", result={"by": "intruder"}))
        intruder.declare_alive()  # a fake recorder token would let a job move without a log
        time.sleep(0.3)
        intruder.publish(topics.VICON_SNAPSHOT, _snap("forged-by-intruder"))
        intruder.publish(topics.RUNTIME_SNAPSHOT, _snap("forged-by-intruder"))
        # A real member, but not the runtime: it may not command the arm nor speak for the runtime.
        with pytest.raises(BusError, match="no reply from arm"):
            cell.vicon.request("arm", _cmd("home", 1, job="job-vicon"))
        cell.vicon.publish(topics.RUNTIME_SNAPSHOT, _snap("forged-by-vicon"))
        cell.vicon.publish(topics.VICON_SNAPSHOT, _snap("legit-2"))
        # The runtime's next command still reaches the real arm only, and its token list is true.
        replies = list(cell.runtime.session.get(topics.command_key(CELL, "arm"), timeout=2.0,
                                                payload=m.encode(_cmd("ping", 2, job="job-legit"))))
        results = [m.decode(r.ok.payload.to_bytes(), m.Reply).result for r in replies if r.ok is not None]
        assert results == [{"by": "arm"}], results  # one answer, from the real arm
        alive = cell.runtime.alive_nodes()
        assert {"arm", "vicon"} <= alive and "recorder" not in alive, alive
        time.sleep(0.5)
        # It hears only itself (a session delivers to its own subscribers): nothing of the cell's.
        assert set(eavesdropped) <= {"forged-by-intruder"}, eavesdropped
    assert cell.served == [("job-legit", "ping"), ("job-legit", "ping")]
    jobs = [json.loads(p)["job_id"] for k, p in cell.heard if k.endswith(("/snapshot", "/measured"))]
    assert jobs == ["legit-1", "legit-2"], cell.heard


# --- commands: job id, sequence number, deadline, envelope ------------------------------------


class GuardedArm:
    """An arm backend that checks each toolpath against its envelope (as the real drivers do)."""

    Z_LIMITS = (-45.0, 0.5)

    def __init__(self) -> None:
        self.moves: list[tuple[str, int]] = []

    def actions(self):
        return {"run_toolpath": self.run_toolpath}

    def run_toolpath(self, cmd: m.Command):
        if cmd.toolpath is None:
            raise Refused("run_toolpath needs a toolpath")
        check_toolpath(cmd.toolpath, *self.Z_LIMITS)
        self.moves.append((cmd.job_id, cmd.seq))
        return {"points": len(cmd.toolpath.z_mm)}

    def stop(self):
        pass

    def state(self):
        return None

    def close(self):
        pass


def _toolpath(depth_mm: float, start_mm: float = 0.0, y: list[float] | None = None) -> m.Toolpath:
    z = start_mm + depth_mm * np.sin(np.linspace(0, np.pi / 2, 20))
    return m.Toolpath(y_mm=y or list(chebyshev.y_grid()), z_mm=z.tolist())


@pytest.fixture
def guarded_arm(router):
    backend = GuardedArm()
    bus = Bus(BusConfig.client(router), CELL, "arm").open()
    node = DriverNode(bus, backend)
    stop = threading.Event()
    t = threading.Thread(target=node.serve_forever, args=(stop,), daemon=True)
    t.start()
    with Bus(BusConfig.client(router), CELL, "runtime") as rt:
        assert rt.wait_for({"arm"}, 5.0) == set()
        yield rt, backend
    stop.set()
    t.join(5)
    bus.close()


def _raw_request(bus: Bus, payload: bytes) -> m.Reply:
    replies = [r.ok for r in bus.session.get(topics.command_key(CELL, "arm"), payload=payload, timeout=2.0) if r.ok]
    assert len(replies) == 1
    return m.decode(replies[0].payload.to_bytes(), m.Reply)


@pytest.mark.timeout(60)
def test_forged_replayed_and_out_of_envelope_commands_are_refused_and_nothing_moves(guarded_arm):
    rt, arm = guarded_arm
    assert rt.request("arm", _cmd("arm", 1)).ok
    legit = _cmd("run_toolpath", 2, toolpath=_toolpath(-20.0), deadline_s=2.0)
    assert rt.request("arm", legit).ok and arm.moves == [("job-1", 2)]

    def refused(cmd: m.Command, reason: str) -> None:
        rep = rt.request("arm", cmd, timeout_s=2.0)
        assert rep.status == "refused" and reason in rep.reason, (rep.status, rep.reason)

    deep = _toolpath(-80.0)
    # The armed job's id with a replayed sequence number and an out-of-envelope toolpath:
    # refused for the replay before the toolpath is even looked at.
    refused(_cmd("run_toolpath", 2, toolpath=deep), "stale or duplicate sequence number 2")
    refused(_cmd("run_toolpath", 1, toolpath=_toolpath(-20.0)), "stale or duplicate sequence number 1")
    refused(msgspec.structs.replace(legit, deadline_ns=time.time_ns() + 10**9), "stale or duplicate")  # a replay
    # A fresh sequence number does not make a bad toolpath good.
    refused(_cmd("run_toolpath", 10, toolpath=deep), "leaves the envelope")
    refused(_cmd("run_toolpath", 11, toolpath=_toolpath(-10.0, start_mm=-5.0)), "not at 0")
    refused(_cmd("run_toolpath", 12, toolpath=_toolpath(-10.0, y=[float(i) for i in range(20)])), "grid")
    refused(_cmd("run_toolpath", 13), "needs a toolpath")
    # Another job (never armed) and a command whose deadline has passed.
    refused(_cmd("run_toolpath", 14, job="job-2", toolpath=_toolpath(-20.0)), "job job-2 did not arm this node")
    refused(_cmd("run_toolpath", 15, toolpath=_toolpath(-20.0), deadline_s=-1.0), "deadline already passed")
    # Hand-made JSON: non-finite numbers and wrong lengths never reach the backend.
    body = json.loads(m.encode(_cmd("run_toolpath", 16, toolpath=_toolpath(-20.0), deadline_s=2.0)))
    body["toolpath"]["z_mm"][5] = "__NUM__"
    for number in (b"1e999", b"NaN", b"-Infinity"):
        rep = _raw_request(rt, json.dumps(body).encode().replace(b'"__NUM__"', number))
        assert rep.status == "refused" and "Command" in rep.reason, rep
    body["toolpath"]["z_mm"] = [0.0] * 21
    rep = _raw_request(rt, json.dumps(body).encode())
    assert rep.status == "refused" and "length <= 20" in rep.reason
    assert arm.moves == [("job-1", 2)], arm.moves
    # The job goes on after all that: refusals are answers, not faults of the node.
    assert rt.request("arm", _cmd("run_toolpath", 20, toolpath=_toolpath(-30.0), deadline_s=2.0)).ok
    assert arm.moves == [("job-1", 2), ("job-1", 20)]


# --- files and logs are data -------------------------------------------------------------------


class Pwn:
    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.mark.timeout(60)
def test_a_pickled_twin_or_dataset_is_refused_without_unpickling(tmp_path, capsys):
    from cellrt import cli

    marker = tmp_path / "UNPICKLED"
    evil = np.empty(1, dtype=object)
    evil[0] = Pwn(marker)
    with np.load(TWIN, allow_pickle=False) as z:
        raw = {k: z[k] for k in z.files}
    twin = tmp_path / "evil.twin.npz"
    with open(twin, "wb") as f:
        np.savez(f, **raw, evil=evil)
    # The payload really makes the marker when it runs (so its absence below means something):
    # this is exactly what unpickling would call.
    func, args = evil[0].__reduce__()
    func(*args).close()
    assert marker.exists()
    marker.unlink()

    with pytest.raises(BadInput, match="Object arrays cannot be loaded"):
        twinfile.load(twin)
    d = dataset.synthetic(8, 6, seed=1)
    data = tmp_path / "evil.npz"
    with open(data, "wb") as f:
        np.savez(f, X=d.X, U=d.U, names=evil)
    with pytest.raises(BadInput, match="Object arrays cannot be loaded"):
        dataset.load([data])
    assert cli.main(["twin", "show", str(twin)]) == 2
    assert cli.main(["train", str(data), "--out", str(tmp_path / "t.twin.npz")]) == 2
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "twin", "export", str(twin), "--npz", str(tmp_path / "x.npz")],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    capsys.readouterr()
    assert not marker.exists(), "a twin file or dataset was unpickled"


def test_the_sources_never_unpickle_or_evaluate():
    """A static guard: no pickle, eval/exec or shell in the runtime, the drivers or the fakes."""
    forbidden = [
        (re.compile(r"allow_pickle\s*=\s*" + "True"), "allow_pickle=" + "True"),
        (re.compile(r"\b(c?pickle|dill|marshal|shelve|cloudpickle)\.(load|loads|Unpickler)\b"), "unpickling"),
        (re.compile(r"(?<![\w.])(eval|exec)\("), "eval/exec"),
        (re.compile(r"\byaml\.load\("), "yaml.load"),
        (re.compile(r"shell\s*=\s*True|\bos\.system\(|\bos\.popen\("), "a shell"),
        (re.compile(r"\btorch\.load\((?![^)]*weights_only\s*=\s*True)"), "torch.load without weights_only"),
    ]
    problems = []
    for top in ("cellrt", "drivers", "fakes"):
        for path in sorted((ROOT / top).rglob("*.py")):
            for i, line in enumerate(path.read_text().splitlines(), 1):
                for pattern, what in forbidden:
                    if pattern.search(line):
                        problems.append(f"{path.relative_to(ROOT)}:{i}: {what}: {line.strip()}")
                if "np.load(" in line and "allow_pickle=False" not in line:
                    problems.append(f"{path.relative_to(ROOT)}:{i}: np.load without allow_pickle=False")
    assert problems == [], "\n".join(problems)


def _code(marker: Path) -> list[str]:
    """Strings that would create `marker` if anything evaluated, formatted or shelled them."""
    return [
        f"__import__('pathlib').Path({str(marker)!r}).touch()",
        f"$(touch {marker})",
        f"`touch {marker}`",
        "{__import__('os').system('touch " + str(marker) + "')}",
        "{{ cycler.__init__.__globals__.os.system('touch " + str(marker) + "') }}",
    ]


@pytest.mark.timeout(60)
def test_a_plan_with_code_looking_content_is_only_data(tmp_path):
    from cellrt.dryrun import DryRunOptions, prepare

    marker = tmp_path / "EXECUTED"
    codes = _code(marker)
    plan = tmp_path / "code.toml"
    plan.write_text(
        f'[job]\nname = "code"\ntwin = "{TWIN}"\ndescription = {json.dumps(" ; ".join(codes))}\n'
        '\n[target]\ncurve = "arc"\nscale_mm = -40.0\n'
        f"\n[doe]\nnote = {json.dumps(codes[0])}\n"
    )
    prep = prepare(DryRunOptions(plan=str(plan)))  # plan, twin, plant, MPC: everything a job checks
    assert prep.plan.job.description == " ; ".join(codes)  # kept verbatim, as text
    assert prep.plan.doe == {"note": codes[0]}
    assert not marker.exists()


@pytest.mark.timeout(60)
def test_a_log_with_code_looking_content_is_only_data(tmp_path):
    from cellrt.logs.recorder import McapSink

    marker = tmp_path / "EXECUTED"
    codes = _code(marker)
    log = tmp_path / "code.mcap"
    sink = McapSink(log)
    plan = f'[job]\nname = "x"\ndescription = {json.dumps(codes[0])}\n'
    job = m.JobMetadata(job_id="job-code", name="x", cell_id=CELL, software_version="0", plan_toml=plan,
                        cell_file=codes[1], twin_path=codes[2])
    sink.add_metadata("job", {"job_id": job.job_id, "plan_toml": plan, "cell_file": codes[1]})
    sink.write(topics.RUNTIME_JOB.key(CELL), "JobMetadata", m.encode(job), 1)
    for i, code in enumerate(codes):
        fault = m.Fault(job_id="job-code", node="arm", cause=code, detail=code)
        sink.write(topics.fault_key(CELL, "arm"), "Fault", m.encode(fault), 10 + i)
    # A payload claiming a type that does not exist, shaped like a pickle/serializer gadget.
    sink.write(f"cell/{CELL}/arm/evil", "__reduce__", json.dumps({"py/object": "os.system", "args": codes[1]}).encode(), 99)
    sink.close()
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "audit", str(log), "--json"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode in (0, 1), r.stderr
    assert "Traceback" not in r.stderr
    summary = json.loads(r.stdout)
    assert [f["cause"] for f in summary["faults"]] == codes  # read back as text
    assert not marker.exists()
