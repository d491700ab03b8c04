"""The fake cell as processes: start, answer over the bus, die cleanly, and a killed driver is seen."""

import threading
import time

import numpy as np
import procs
import pytest

from cellrt import messages as m
from cellrt.bus.session import Bus, BusConfig
from cellrt.clients import ArmClient, Commander, DeviceError, GripperClient, ViconClient
from cellrt.launch import ProcessGroup
from cellrt.twin import chebyshev
from fakes.cell import NODES, FakeCellConfig, start, start_router


@pytest.fixture
def cell(tmp_path):
    ep = procs.endpoint()
    with ProcessGroup(tmp_path) as group:
        start_router(group, ep)
        start(group, FakeCellConfig(ep, seed=3))
        yield ep, group


def toolpath(depth_mm: float) -> m.Toolpath:
    z = depth_mm * np.sin(np.linspace(0, np.pi / 2, 20))  # starts at 0, ends at depth
    return m.Toolpath(job_id="j", cycle=1, y_mm=chebyshev.y_grid(), z_mm=z)


def test_a_cycle_through_the_fake_cell(cell):
    ep, _ = cell
    with Bus(BusConfig.client(ep), "cell1", "runtime") as bus:
        cmd = Commander(bus, "j")
        arm, vicon, grip = ArmClient(cmd), ViconClient(cmd), GripperClient(cmd)
        for c in (arm, vicon, grip):
            c.arm()
        before = np.array(vicon.capture(10, 5.0).deflection_mm)
        assert np.max(np.abs(before)) < 2.0  # a fresh strip is flat to within its bow and noise
        arm.home(5.0)
        assert grip.grip("both", 5.0) == {"reference_closed": True, "free_closed": True}
        tp = toolpath(-25.0)
        arm.run_toolpath(tp, 5.0, 400.0, "forward")
        res = arm.run_toolpath(tp, 5.0, 400.0, "return")
        assert res["points"] == 20 and res["max_force_n"] > 0
        grip.release("free", 5.0)
        after = np.array(vicon.capture(10, 5.0).deflection_mm)
        assert after[-1] < before[-1] - 5.0, "a 25 mm deep path must bend the tip down"
        with pytest.raises(DeviceError, match="leaves the envelope"):
            arm.run_toolpath(toolpath(-80.0), 5.0, 400.0, "forward")
        with pytest.raises(DeviceError, match="force .* over the limit"):
            arm.run_toolpath(tp, 5.0, 100.0, "forward")


def test_processes_stop_cleanly_on_sigterm(cell):
    _, group = cell
    t0 = time.monotonic()
    group.stop()
    assert time.monotonic() - t0 < 5.0
    assert all(c.proc.returncode == 0 for c in group.children), [(c.name, c.proc.returncode) for c in group.children]


@pytest.mark.parametrize("victim", ["arm", "vicon", "gripper"])
def test_sigkill_of_a_fake_driver_is_seen(cell, victim):
    ep, group = cell
    lost = threading.Event()
    with Bus(BusConfig.client(ep), "cell1", "runtime") as bus:
        bus.watch_alive(lambda node, alive: lost.set() if node == victim and not alive else None)
        assert bus.wait_for(set(NODES), 5.0) == set()
        child = next(c for c in group.children if c.name == victim)
        t0 = time.monotonic()
        procs.kill(child.proc)
        assert lost.wait(2.0)
        assert time.monotonic() - t0 < 0.5
        assert victim not in bus.alive_nodes()


def test_fake_cell_up_command_serves_until_sigterm():
    ep = procs.endpoint()
    p = procs.cellrt("fake-cell", "up", "--bus", ep, "--seed", "4")
    line = p.stdout.readline().decode()
    assert f"fake cell cell1 up on {ep}" in line, p.stderr.read().decode()
    # The default bus admits only the cell's own identities: the launcher's is in its runtime dir.
    from cellrt.bus import authority

    config = authority.find_config("launcher", "cell1", ep)
    assert config is not None and str(config.parent) in line
    with Bus(BusConfig.from_file(config), "cell1", "launcher") as bus:
        assert bus.wait_for(set(NODES), 5.0) == set()
    assert procs.stop(p, timeout=15) == 0
