"""The driver node skeleton: arming, sequence numbers, deadlines, one motion at a time, stop preempts."""

import threading
import time

import pytest

from cellrt import messages as m
from cellrt.bus.session import Bus, BusConfig
from cellrt.clients import Commander, DeviceError
from drivers.node import ActionError, DriverNode, Refused

CELL = "cell1"


class SlowBackend:
    def __init__(self):
        self.node = None
        self.stops = 0

    def actions(self):
        return {"move": self.move, "bad": self.bad, "crash": self.crash}

    def move(self, cmd):
        # A long motion that ends early when the node is told to stop.
        if self.node.stop_requested.wait(float(cmd.args.get("s", 0.0))):
            raise ActionError("stopped")
        return {"moved": True}

    def bad(self, cmd):
        raise Refused("not with these arguments")

    def crash(self, cmd):
        raise ZeroDivisionError("backend bug")

    def stop(self):
        self.stops += 1

    def state(self):
        return m.Heartbeat(node="arm", seq=0)

    def close(self):
        pass


@pytest.fixture
def node(router):
    backend = SlowBackend()
    bus = Bus(BusConfig.client(router), CELL, "arm").open()
    n = DriverNode(bus, backend)
    backend.node = n
    stop = threading.Event()
    t = threading.Thread(target=n.serve_forever, args=(stop,), daemon=True)
    t.start()
    with Bus(BusConfig.client(router), CELL, "probe") as probe:
        assert probe.wait_for({"arm"}, 5.0) == set()
    yield n, backend, router
    stop.set()
    t.join(5)
    bus.close()


def test_commands_need_arming_by_the_same_job(node):
    n, backend, ep = node
    with Bus(BusConfig.client(ep), CELL, "runtime") as bus:
        job = Commander(bus, "job-a")
        with pytest.raises(DeviceError, match="job job-a did not arm this node"):
            job.send("arm", "move", 2.0)
        job.send("arm", "arm", 2.0)
        assert job.send("arm", "move", 2.0).result == {"moved": True}
        other = Commander(bus, "job-b")
        with pytest.raises(DeviceError, match=r"job job-b did not arm this node \(armed: job-a\)"):
            other.send("arm", "move", 2.0)
        with pytest.raises(DeviceError, match="refused: not with these arguments"):
            job.send("arm", "bad", 2.0)
        with pytest.raises(DeviceError, match="failed: ZeroDivisionError: backend bug"):
            job.send("arm", "crash", 2.0)
        with pytest.raises(DeviceError, match="unknown action 'jump'"):
            job.send("arm", "jump", 2.0)


def test_stale_duplicate_and_expired_commands_are_refused(node):
    n, _, ep = node
    with Bus(BusConfig.client(ep), CELL, "runtime") as bus:
        job = Commander(bus, "job-a")
        job.send("arm", "arm", 2.0)
        cmd = job.command("move", 2.0)
        assert bus.request("arm", cmd).ok
        again = bus.request("arm", cmd)  # the same command replayed
        assert again.status == "refused" and "stale or duplicate sequence number" in again.reason
        late = m.Command(job_id="job-a", seq=999, deadline_ns=time.time_ns() - 1, action="move")
        rep = bus.request("arm", late, timeout_s=2.0)
        assert rep.status == "refused" and rep.reason == "deadline already passed"


def test_stop_preempts_a_running_motion_and_busy_is_refused(node):
    n, backend, ep = node
    with Bus(BusConfig.client(ep), CELL, "runtime") as bus:
        job = Commander(bus, "job-a")
        job.send("arm", "arm", 2.0)
        result = {}

        def long_move():
            try:
                job.send("arm", "move", 10.0, s=5.0)
                result["status"] = "done"
            except DeviceError as e:
                result["status"] = str(e)

        t = threading.Thread(target=long_move)
        t.start()
        time.sleep(0.3)
        with pytest.raises(DeviceError, match="busy with move"):
            job.send("arm", "move", 2.0)
        t0 = time.monotonic()
        # stop is never refused: not for arming, not for sequence numbers
        stranger = Commander(bus, "someone-else")
        assert stranger.send("arm", "stop", 1.0).result == {"stopped": True}
        t.join(5)
        assert time.monotonic() - t0 < 1.0
        assert result["status"] == "arm move: failed: stopped"
        assert backend.stops >= 1
