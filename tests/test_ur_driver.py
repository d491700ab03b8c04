"""drivers/ur.py with the real ur_rtde against fakes/ur_controller.py: motion, force, and every injected fault."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rtde_control  # noqa: F401 - these tests need the real library: a missing one must fail, not skip
import rtde_receive  # noqa: F401
from test_protocol_fakes import cell, fake_ur

from cellrt import messages as m
from cellrt.contracts import BadArgs
from cellrt.twin import chebyshev
from drivers.node import ActionError, Refused
from drivers.ur import UrArm


def toolpath(depth_mm: float) -> m.Toolpath:
    z = depth_mm * np.sin(np.linspace(0, np.pi / 2, 20))
    return m.Toolpath(job_id="j", cycle=1, y_mm=chebyshev.y_grid(), z_mm=z)


def command(tp: m.Toolpath | None, direction: str = "forward", limit: float = 400.0) -> m.Command:
    return m.Command(job_id="j", seq=1, deadline_ns=time.time_ns() + 30 * 10**9, action="run_toolpath",
                     toolpath=tp, args={"pass": direction, "force_limit_n": limit})


class Faults:
    def __init__(self) -> None:
        self.items: list[tuple[float, m.Fault]] = []
        self.event = threading.Event()

    def __call__(self, f: m.Fault) -> None:
        self.items.append((time.monotonic(), f))
        self.event.set()


@pytest.fixture
def arm():
    with fake_ur() as ur:
        faults = Faults()
        backend = UrArm(None, cell(ur.host), faults)
        try:
            yield backend, ur, faults
        finally:
            backend.close()


@pytest.mark.timeout(40)
def test_connect_home_whole_toolpath_and_force(arm):
    backend, ur, faults = arm
    assert backend.connect_s < 5.0
    st = backend.state()
    assert st is not None and st.robot_mode == 7 and st.safety_mode == 1 and st.program_running
    backend.home()
    assert np.allclose(backend.state().tcp_pose[:3], backend.cfg.home_pose[:3], atol=1e-4)
    tp = toolpath(-20.0)
    ur("force 0")
    res = backend.run_toolpath(command(tp, "forward"))
    status = ur.status()
    assert abs(status["y_mm"] - 120.0) < 0.3 and abs(status["z_mm"] - tp.z_mm[-1]) < 0.3
    assert res["points"] == 20 and res["samples"] > 100
    # The command period at 500 Hz (the benchmark measures its jitter; here only that it streams at rate).
    assert res["period_p99_ms"] < 20.0 and res["duration_s"] < 2.0
    res = backend.run_toolpath(command(tp, "return"))
    status = ur.status()
    assert abs(status["y_mm"]) < 0.3 and abs(status["z_mm"]) < 0.3
    assert res["max_force_n"] == 0.0  # nothing gripped: no load
    # The gripper's outputs are the UR's: hold the strip and the wheel loads the TCP.
    ur("force 25")
    time.sleep(0.05)
    assert backend.state().tcp_force[2] == pytest.approx(25.0)
    assert not faults.items


@pytest.mark.timeout(30)
def test_envelope_and_arguments_are_checked_in_the_driver(arm):
    backend, ur, _ = arm
    with pytest.raises(Refused, match="leaves the envelope"):
        backend.run_toolpath(command(toolpath(-80.0)))
    with pytest.raises(BadArgs, match="Invalid enum value 'sideways' - at `\\$.pass`"):
        backend.run_toolpath(command(toolpath(-10.0), "sideways"))
    with pytest.raises(Refused, match="needs a toolpath"):
        backend.run_toolpath(command(None))
    assert ur.status()["y_mm"] == pytest.approx(0.0, abs=1e-6)  # nothing moved


@pytest.mark.timeout(30)
def test_force_limit_stops_the_arm(arm):
    backend, ur, _ = arm
    ur("force 300")
    t0 = time.monotonic()
    with pytest.raises(ActionError, match="over the limit 250 N"):
        backend.run_toolpath(command(toolpath(-20.0), limit=250.0))
    assert time.monotonic() - t0 < 1.0
    st = ur.status()
    assert st["y_mm"] < 1.0 and st["mode"] == "idle" and st["stops"] >= 1


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("inject", "cause", "reason"), [("pstop", "protective_stop", "protective stop"),
                                                         ("estop", "emergency_stop", "robot emergency stop")])
def test_safety_stops_are_faults_within_their_deadline(arm, inject, cause, reason):
    backend, ur, faults = arm
    tp = toolpath(-20.0)
    threading.Timer(0.3, lambda: ur(inject)).start()
    t0 = time.monotonic()
    with pytest.raises(ActionError, match=reason):
        backend.run_toolpath(command(tp))
    assert time.monotonic() - t0 < 1.5
    assert faults.event.wait(1.0)
    t_fault, fault = faults.items[0]
    assert fault.cause == cause and fault.node == "arm" and fault.severity == "fault"
    if inject == "pstop":
        assert fault.stamp_ns / 1e9 - ur.status()["pstop_at"] < 0.1  # seen in well under 100 ms
    assert backend.stop_count >= 1  # the driver told the arm to stop
    with pytest.raises(ActionError, match=f"not ready: {reason}"):
        backend.home()
    # Once the operator has cleared it, the next motion reconnects (uploading the control script) and runs.
    ur("clear")
    time.sleep(0.1)  # the cleared state reaches the driver at the controller's rate
    assert backend.home()["pose"] == backend.cfg.home_pose


@pytest.mark.timeout(30)
def test_dropped_connection_is_a_fault_and_never_a_hang(arm):
    backend, ur, faults = arm
    threading.Timer(0.3, lambda: ur("drop")).start()
    t0 = time.monotonic()
    with pytest.raises(ActionError):
        backend.run_toolpath(command(toolpath(-20.0)))
    assert time.monotonic() - t0 < 5.0
    assert faults.event.wait(2.0)
    # A dropped link shows first either as the socket closing or as the state going silent
    # (whichever the monitor sees first); both are this fault.
    assert faults.items[0][1].cause in ("connection", "hung"), faults.items[0][1]
    assert backend.stop_count >= 1
    t0 = time.monotonic()
    with pytest.raises(ActionError, match="cannot reach the UR controller"):
        backend.home()  # reconnects once, and says clearly why it cannot
    assert time.monotonic() - t0 < 3.0


@pytest.mark.timeout(30)
def test_frozen_stream_is_a_fault_and_the_arm_is_told_to_stop(arm):
    backend, ur, faults = arm
    threading.Timer(0.3, lambda: ur("freeze")).start()
    t0 = time.monotonic()
    with pytest.raises(ActionError):
        backend.run_toolpath(command(toolpath(-20.0)))
    assert time.monotonic() - t0 < 5.0
    assert faults.event.wait(2.0)
    t_fault, fault = faults.items[0]
    assert fault.cause in ("frozen", "hung"), fault
    ur("unfreeze")
    assert backend.stop_count >= 1
    assert ur.status()["stops"] >= 1  # the backup stop through the dashboard reached the controller


@pytest.mark.timeout(20)
def test_nothing_listening_fails_fast_with_a_clear_reason():
    from test_protocol_fakes import free_loopback_host

    t0 = time.monotonic()
    with pytest.raises(ActionError, match=r"cannot reach the UR controller at 127\.0\.0\.\d+ .*wrong address or robot off"):
        UrArm(None, cell(free_loopback_host()), None)
    assert time.monotonic() - t0 < 3.0


@pytest.mark.timeout(20)
def test_a_controller_that_never_answers_is_an_error_within_the_deadline():
    with fake_ur() as ur:
        ur("silent")
        t0 = time.monotonic()
        with pytest.raises(ActionError, match="no answer from the UR .* within 1.5 s"):
            UrArm(None, cell(ur.host, connect_timeout_s=1.5), None)
        assert time.monotonic() - t0 < 3.0
