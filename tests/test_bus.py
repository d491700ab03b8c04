"""The bus between real processes on a real zenoh router (random loopback ports)."""

import json
import subprocess
import sys
import threading
import time

import procs
import psutil
import pytest

from cellrt import messages as m
from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import BadInput, BusError

CELL = "cell1"


def start_peer(role: str, ep: str, *args: str) -> subprocess.Popen:
    p = procs.spawn([sys.executable, "tests/peer.py", role, ep, *args])
    if role == "serve":
        line = p.stdout.readline().decode()
        assert line.strip() == "ready", p.stderr.read().decode()
    return p


def cmd(action: str, seq: int = 1, deadline_s: float = 2.0, **args) -> m.Command:
    return m.Command(job_id="job1", seq=seq, deadline_ns=time.time_ns() + int(deadline_s * 1e9), action=action, args=args)


def test_pub_sub_between_processes(router):
    peer = start_peer("serve", router)
    got: list[m.Heartbeat] = []
    done = threading.Event()
    with Bus(BusConfig.client(router), CELL, "runtime") as bus:

        def on_pong(msg, key):
            got.append(msg)
            if len(got) == 20:
                done.set()

        bus.subscribe(f"cell/{CELL}/test/pong", m.Heartbeat, on_pong)
        time.sleep(0.2)
        for i in range(20):
            bus.publish(f"cell/{CELL}/test/ping", m.Heartbeat(node="runtime", seq=i))
        assert done.wait(5.0), f"only {len(got)} of 20 came back"
    assert [h.seq for h in got] == list(range(20))
    procs.stop(peer)


def test_query_with_deadline_reply_and_timeout(router):
    start_peer("serve", router)
    with Bus(BusConfig.client(router), CELL, "runtime") as bus:
        rep = bus.request("arm", cmd("home"))
        assert rep.ok and rep.result == {"action": "home"} and rep.seq == 1
        assert bus.request("arm", cmd("refuse", seq=2)).status == "refused"
        t0 = time.monotonic()
        with pytest.raises(BusError, match="no reply from arm to 'sleep' within 0.30 s"):
            bus.request("arm", cmd("sleep", seq=3, deadline_s=0.3, s=2.0))
        assert time.monotonic() - t0 < 1.5
        # Nobody serves this node: an error at once, not a wait for the deadline.
        t0 = time.monotonic()
        with pytest.raises(BusError, match=r"no reply from vicon to 'capture': the query ended after .* \(is vicon running\?\)"):
            bus.request("vicon", cmd("capture", seq=4, deadline_s=3.0))
        assert time.monotonic() - t0 < 2.0


def test_liveliness_loss_on_sigkill(router):
    peer = start_peer("serve", router)
    lost = threading.Event()
    seen: list[tuple[str, bool]] = []
    with Bus(BusConfig.client(router), CELL, "runtime") as bus:

        def on_change(node, alive):
            seen.append((node, alive))
            if node == "arm" and not alive:
                lost.set()

        bus.watch_alive(on_change)
        assert bus.wait_for({"arm"}, 5.0) == set()
        t_kill = time.monotonic()
        procs.kill(peer)
        assert lost.wait(3.0), seen
        detect_s = time.monotonic() - t_kill
        assert ("arm", True) in seen
        assert "arm" not in bus.alive_nodes()
    assert detect_s < 1.0


def test_malformed_message_is_dropped_and_counted(router):
    with Bus(BusConfig.client(router), CELL, "a") as a, Bus(BusConfig.client(router), CELL, "b") as b:
        got = []
        b.subscribe(f"cell/{CELL}/x/tp", m.Toolpath, lambda msg, key: got.append(msg))
        time.sleep(0.2)
        a.session.put(f"cell/{CELL}/x/tp", b'{"y_mm": [1, 2]}', attachment=b"Toolpath")
        a.publish(f"cell/{CELL}/x/tp", m.Toolpath(y_mm=[0.0] * 20, z_mm=[0.0] * 20))
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not got:
            time.sleep(0.02)
        assert len(got) == 1 and b.decode_errors == 1


def test_no_router_is_an_error_not_an_empty_session():
    ep = procs.endpoint()  # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(BusError, match="cannot open the bus"):
        Bus(BusConfig.client(ep, connect_timeout_ms=500), CELL, "runtime").open()
    assert time.monotonic() - t0 < 3.0


def test_default_router_listens_on_loopback_only(bus_endpoint):
    p = procs.start_router(bus_endpoint)
    port = int(bus_endpoint.rsplit(":", 1)[1])
    conns = psutil.Process(p.pid).net_connections(kind="inet")
    listening = [c for c in conns if c.status == psutil.CONN_LISTEN]
    assert listening, "the router listens on nothing"
    assert all(c.laddr.ip == "127.0.0.1" for c in listening), listening
    assert any(c.laddr.port == port for c in listening)
    udp = [c for c in conns if c.type == 2]  # SOCK_DGRAM: multicast scouting would show here
    assert udp == [], udp
    procs.stop(p)


def test_bus_config_file(tmp_path):
    f = tmp_path / "cell.json5"
    f.write_text("{router: 'tcp/127.0.0.1:7999', lease_ms: 500, // comment\n}")
    c = BusConfig.from_file(f)
    assert c.mode == "client" and c.connect == ["tcp/127.0.0.1:7999"] and c.lease_ms == 500
    r = BusConfig.from_file(f, role="router")
    assert r.mode == "router" and r.listen == ["tcp/127.0.0.1:7999"]
    f.write_text("{router: 'tcp/127.0.0.1:7999', leese_ms: 500}")
    with pytest.raises(BadInput, match="unknown key 'leese_ms'"):
        BusConfig.from_file(f)


@pytest.mark.parametrize(
    "text, fragment",
    [("{router: 7447}", "router: expected an endpoint"), ("{lease_ms: 5}", "lease_ms: expected an integer"), ("{{", "JSON5")],
)
def test_bad_bus_config_is_exit_2_one_line(tmp_path, text, fragment):
    f = tmp_path / "bus.json5"
    f.write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "cellrt.cli", "router", "--bus-config", str(f)], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and str(f) in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_sessions_close_so_processes_exit(router):
    # A peer with a callback subscriber and a queryable must exit promptly on SIGTERM.
    peer = start_peer("serve", router)
    t0 = time.monotonic()
    assert procs.stop(peer, timeout=5.0) == 0
    assert time.monotonic() - t0 < 5.0


def test_json_attachment_names_the_type(router):
    with Bus(BusConfig.client(router), CELL, "a") as a, Bus(BusConfig.client(router), CELL, "b") as b:
        got = []
        b.subscribe_raw(f"cell/{CELL}/**", got.append)
        time.sleep(0.2)
        a.publish(f"cell/{CELL}/a/heartbeat", m.Heartbeat(node="a", seq=1))
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and not got:
            time.sleep(0.02)
        assert got[0].type_name == "Heartbeat" and json.loads(got[0].payload)["seq"] == 1
