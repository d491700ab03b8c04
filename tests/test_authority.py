"""Only the runtime can move the arm: the default bus admits only the launcher's nodes, each to its role.

Everything here runs on a real router started as a launcher starts it (`cellrt router
--bus-config <runtime dir>/router.json5`) with real driver processes; the attacker is a plain
eclipse-zenoh client (no cellrt code), or a legitimate node's credentials used for another role.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import procs
import pytest
import zenoh

from cellrt import messages as m
from cellrt import topics
from cellrt.bus import authority
from cellrt.bus.session import Bus, BusConfig
from cellrt.clients import Commander, DeviceError
from cellrt.errors import BusError
from drivers.node import DriverNode

ROOT = Path(__file__).resolve().parent.parent
CELL = "cell1"


def plain(ep: str, user: str | None = None, password: str | None = None, timeout_ms: int = 1500) -> zenoh.Session:
    """A zenoh client as anyone on the host could open it (optionally with stolen-looking credentials)."""
    c = zenoh.Config()
    settings = {"mode": "client", "connect/endpoints": [ep], "scouting/multicast/enabled": False,
                "connect/timeout_ms": timeout_ms, "connect/exit_on_failure": True}
    if user is not None:
        settings["transport/auth/usrpwd/user"] = user
        settings["transport/auth/usrpwd/password"] = password
    for k, v in settings.items():
        c.insert_json5(k, json.dumps(v))
    return zenoh.open(c)


class Backend:
    """A device backend that records what it was asked to do."""

    def __init__(self) -> None:
        self.moves: list[tuple[str, int]] = []

    def actions(self):
        return {"run_toolpath": self.run_toolpath, "capture": self.capture}

    def run_toolpath(self, cmd: m.Command):
        self.moves.append((cmd.job_id, cmd.seq))
        return {"ran": True}

    def capture(self, cmd: m.Command):
        self.moves.append((cmd.job_id, cmd.seq))
        return {"by": "vicon"}

    def stop(self):
        pass

    def state(self):
        return None

    def close(self):
        pass


@pytest.fixture
def cell(tmp_path, monkeypatch):
    """A default-bus cell: credentials, the router, an arm and a vicon driver (threads of this
    process, each with its own session and identity), and the runtime's session."""
    monkeypatch.setenv(authority.RUNTIME_DIR_ENV, str(tmp_path / "run"))
    ep = procs.endpoint()
    creds = authority.CellCredentials.create(CELL, ep)
    router = procs.cellrt("router", "--bus-config", str(creds.router_config))
    procs.wait_port(ep, timeout=30.0)  # a loaded 2-core machine can take that long to start a process
    stops, threads, buses = [], [], []
    backends = {}
    try:
        for node in ("arm", "vicon"):
            bus = Bus(BusConfig.from_file(creds.config(node)), CELL, node).open()
            backends[node] = Backend()
            dn = DriverNode(bus, backends[node])
            stop = threading.Event()
            t = threading.Thread(target=dn.serve_forever, args=(stop,), daemon=True)
            t.start()
            stops.append(stop), threads.append(t), buses.append(bus)
        rt = Bus(BusConfig.from_file(creds.config("runtime")), CELL, "runtime").open()
        buses.append(rt)
        assert rt.wait_for({"arm", "vicon"}, 10.0) == set()
        yield creds, ep, rt, backends
    finally:
        for s in stops:
            s.set()
        for t in threads:
            t.join(5)
        for b in reversed(buses):
            b.close()
        procs.stop(router)
        creds.remove()


def test_the_credentials_are_private_and_the_rules_follow_the_role_table(tmp_path, monkeypatch):
    monkeypatch.setenv(authority.RUNTIME_DIR_ENV, str(tmp_path / "run"))
    with authority.CellCredentials.create(CELL, "tcp/127.0.0.1:7999") as creds:
        assert stat.S_IMODE(os.stat(creds.dir).st_mode) == 0o700
        for f in creds.dir.iterdir():
            assert stat.S_IMODE(os.stat(f).st_mode) == 0o600, f
        passwords = dict(line.split(":", 1) for line in (creds.dir / "passwords").read_text().splitlines())
        assert set(passwords) == set(authority.ROLES) and len(set(passwords.values())) == len(passwords)
        # ctl finds the operator's file through the runtime directory (the launcher is this process).
        assert authority.find_config("operator", CELL) == creds.config("operator")
        assert authority.find_config("operator", CELL, "tcp/127.0.0.1:1") is None
        acl = authority.access_control(CELL)
        senders = {p["id"] for p in acl["policies"] for r in p["rules"] if r.endswith("-command")
                   and any(k.endswith(("/arm/cmd", "/vicon/cmd", "/gripper/cmd"))
                           for rule in acl["rules"] if rule["id"] == r for k in rule["key_exprs"])}
        assert senders == {"runtime"}
    assert not creds.dir.exists()
    # A runtime directory others could read is refused.
    loose = tmp_path / "loose"
    loose.mkdir(mode=0o755)
    loose.chmod(0o755)
    monkeypatch.setenv(authority.RUNTIME_DIR_ENV, str(loose))
    with pytest.raises(Exception, match="mode 0700"):
        authority.runtime_base()


@pytest.mark.timeout(120)
def test_a_plain_client_cannot_join_and_the_cell_still_works(cell):
    creds, ep, rt, backends = cell
    passwords = dict(line.split(":", 1) for line in (creds.dir / "passwords").read_text().splitlines())
    for user, pw in ((None, None), ("runtime", "guessed"), ("intruder", "x"), ("runtime", passwords["arm"])):
        with pytest.raises(zenoh.ZError):
            plain(ep, user, pw).close()
    # A cellrt session without the credentials fails the same way (exit 1, one line).
    with pytest.raises(BusError, match="cannot open the bus"):
        Bus(BusConfig.client(ep, connect_timeout_ms=1000), CELL, "runtime").open()
    job = Commander(rt, "job-1")
    job.send("arm", "arm", 2.0)
    tp = m.Toolpath(y_mm=[6.0 * i for i in range(20)], z_mm=[0.0] * 20)
    assert job.send("arm", "run_toolpath", 2.0, toolpath=tp).result == {"ran": True}
    assert backends["arm"].moves == [("job-1", 2)]


@pytest.mark.timeout(120)
def test_a_node_is_held_to_its_role(cell):
    """Real credentials used for what their role does not allow: every attempt is dropped."""
    creds, ep, rt, backends = cell
    pw = dict(line.split(":", 1) for line in (creds.dir / "passwords").read_text().splitlines())
    heard: list[tuple[str, str]] = []
    rt.subscribe_raw(topics.cell_root(CELL), lambda r: heard.append((r.key, r.type_name)))
    recorder_seen: list[bool] = []
    rt.watch_alive(lambda node, alive: recorder_seen.append(alive) if node == "recorder" else None)
    time.sleep(0.3)
    cmd = m.Command(job_id="job-x", seq=1, deadline_ns=time.time_ns() + 10**9, action="arm")
    for user in ("vicon", "operator", "recorder", "plant"):
        s = plain(ep, user, pw[user])
        try:
            # Command the arm: the query never reaches it.
            got = [r for r in s.get(topics.command_key(CELL, "arm"), payload=m.encode(cmd), timeout=1.0) if r.ok]
            assert got == [], user
            # Speak for the runtime (a measurement, a job end), for the vicon (if not vicon), or hold
            # the recorder's token.
            snap = m.Snapshot(job_id="job-x", cycle=1, deflection_mm=[-1.0] * 8)
            s.put(topics.RUNTIME_SNAPSHOT.key(CELL), m.encode(snap), attachment=b"Snapshot")
            s.put(topics.RUNTIME_JOB_END.key(CELL), m.encode(m.JobEnd(job_id="job-x", outcome="done", cycles=6)),
                  attachment=b"JobEnd")
            if user != "vicon":
                s.put(topics.VICON_SNAPSHOT.key(CELL), m.encode(snap), attachment=b"Snapshot")
            if user != "recorder":
                token = s.liveliness().declare_token(topics.alive_key(CELL, "recorder"))
            # Pose as the arm: a queryable on its command key.
            s.declare_queryable(topics.command_key(CELL, "arm"), lambda q: q.reply(q.key_expr, b"{}"))
            time.sleep(0.4)
            if user != "recorder":
                token.undeclare()
        finally:
            s.close()
    time.sleep(0.3)
    assert heard == [], heard
    assert not any(recorder_seen), recorder_seen  # no forged recorder token was ever seen alive
    assert "recorder" not in rt.alive_nodes()
    assert backends["arm"].moves == [] and backends["vicon"].moves == []
    # The runtime's commands still reach the one real arm.
    job = Commander(rt, "job-1")
    assert job.send("arm", "arm", 2.0).ok
    # The operator may ask, the runtime hears it.
    asked: list[str] = []
    rt.subscribe(topics.OPERATOR_REQUEST, m.Operator, lambda msg, key: asked.append(msg.action))
    time.sleep(0.3)
    with Bus(BusConfig.from_file(creds.config("operator")), CELL, "operator") as op:
        op.publish(topics.OPERATOR_REQUEST, m.Operator(action="pause"))
        time.sleep(0.5)
    assert asked == ["pause"]


@pytest.mark.timeout(120)
def test_a_rearm_by_another_job_is_refused_until_disarmed_or_the_runtime_leaves(cell):
    creds, ep, rt, backends = cell
    a = Commander(rt, "job-a")
    a.send("arm", "arm", 2.0)
    rt.declare_alive()  # the runtime of job-a is on the bus
    b = Commander(rt, "job-b")
    with pytest.raises(DeviceError, match="armed by job job-a"):
        b.send("arm", "arm", 2.0)
    a.send("arm", "disarm", 2.0)
    assert b.send("arm", "arm", 2.0).ok  # disarmed: another job may take the node
    # job-b's runtime leaves the bus without disarming (a crash): the node is free again.
    other = Bus(BusConfig.from_file(creds.config("runtime")), CELL, "runtime").open()
    c = Commander(other, "job-c")
    with pytest.raises(DeviceError, match="armed by job job-b"):
        c.send("arm", "arm", 2.0)
    rt.close()
    deadline = time.monotonic() + 10
    while True:
        try:
            c.send("arm", "arm", 2.0)
            break
        except DeviceError:
            assert time.monotonic() < deadline, "the node stayed armed for a runtime that left"
            time.sleep(0.2)
    other.close()


@pytest.mark.timeout(120)
def test_a_second_responder_on_a_command_key_is_an_error_naming_both(router):
    """Defence in depth on a bus without rules (a plain router): a late second Vicon answers too."""
    backend = Backend()
    bus = Bus(BusConfig.client(router), CELL, "vicon").open()
    node = DriverNode(bus, backend)
    stop = threading.Event()
    t = threading.Thread(target=node.serve_forever, args=(stop,), daemon=True)
    t.start()
    s = plain(router)

    def late(q: zenoh.Query) -> None:
        def answer():
            time.sleep(0.3)
            cmd = json.loads(q.payload.to_bytes())
            q.reply(q.key_expr, m.encode(m.Reply(job_id=cmd["job_id"], seq=cmd["seq"], status="done",
                                                 result={"snapshot": None})))
            q.drop()
        threading.Thread(target=answer, daemon=True).start()

    try:
        with Bus(BusConfig.client(router), CELL, "runtime") as rt:
            assert rt.wait_for({"vicon"}, 10.0) == set()
            job = Commander(rt, "job-1")
            job.send("vicon", "arm", 2.0)
            s.declare_queryable(topics.command_key(CELL, "vicon"), late)
            time.sleep(0.3)
            with pytest.raises(DeviceError, match=r"2 replies from vicon to 'capture' \(responders session .+, session .+\)"):
                job.send("vicon", "capture", 3.0, frames=1)
    finally:
        s.close()
        stop.set()
        t.join(5)
        bus.close()


def test_a_bus_config_that_cannot_be_honoured_is_exit_2(tmp_path):
    bad = tmp_path / "cell.json5"
    bad.write_text('{router: "tcp/127.0.0.1:7447", zenoh: {"transport/link/tls/root_ca_certificate": "none.pem"}}')
    for argv in (["router", "--bus-config", str(bad)], ["record", "--bus-config", str(bad)],
                 ["ctl", "pause", "--bus-config", str(bad)], ["live", "--bus-config", str(bad)],
                 ["fake-cell", "up", "--bus-config", str(bad)], ["dry-run", "--bus-config", str(bad)]):
        r = subprocess.run([sys.executable, "-m", "cellrt.cli", *argv], capture_output=True, text=True, timeout=60,
                           cwd=ROOT)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (argv, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1, (argv, r.stderr)
    for module in (["drivers.run", "arm", "--cell", "plans/cell.toml"], ["fakes.run", "arm"]):
        r = subprocess.run([sys.executable, "-m", *module, "--bus-config", str(bad)], capture_output=True, text=True,
                           timeout=60, cwd=ROOT)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (module, r.stderr)


def test_the_cell_file_may_name_the_bus_config(tmp_path):
    from drivers import cellfile

    text = (ROOT / "plans" / "cell.toml").read_text()
    assert "[cell]" in text
    (tmp_path / "cell.toml").write_text(text.replace("[cell]", '[cell]\nbus_config = "cell-tls.json5"', 1))
    assert cellfile.load(tmp_path / "cell.toml").bus_config == str(tmp_path / "cell-tls.json5")
    assert cellfile.load(ROOT / "plans" / "cell.toml").bus_config is None
