"""drivers/ur.py with the real ur_rtde against fakes/ur_controller.py: motion, force, and every injected fault."""

from __future__ import annotations

import json
import os
import signal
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
    assert res["max_force_n"] < 5.0  # nothing gripped: no load, only the sensor's noise
    # The gripper's outputs are the UR's: hold the strip and the wheel loads the TCP.
    ur("force 25")
    time.sleep(0.05)
    assert backend.state().tcp_force[2] == pytest.approx(25.0, abs=3.0)
    assert not faults.items


@pytest.mark.timeout(30)
def test_envelope_and_arguments_are_checked_in_the_driver(arm):
    backend, ur, _ = arm
    start = ur.status()["pose"]
    with pytest.raises(Refused, match="leaves the envelope"):
        backend.run_toolpath(command(toolpath(-80.0)))
    with pytest.raises(BadArgs, match="Invalid enum value 'sideways' - at `\\$.pass`"):
        backend.run_toolpath(command(toolpath(-10.0), "sideways"))
    with pytest.raises(Refused, match="needs a toolpath"):
        backend.run_toolpath(command(None))
    assert ur.status()["pose"] == start  # nothing moved


@pytest.mark.timeout(30)
def test_force_limit_stops_the_arm(arm):
    backend, ur, _ = arm
    backend.home()  # the fake arm starts away from home, as a real one does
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


# --- what a real controller does that a convenient fake would hide ---------------------------------


def _arm_with(ur, faults: Faults | None = None, **settings) -> UrArm:
    return UrArm(None, cell(ur.host, **settings), faults)


@pytest.mark.timeout(40)
def test_a_frozen_state_stream_stops_servol_within_a_period_of_going_stale():
    """The controller keeps taking commands but sends no state: no servoL may go out on that blind state."""
    with fake_ur() as ur:
        # 50 ms: this shared test machine's fake slips by tens of ms; the cell's default is 3 ms (the benchmark).
        backend = _arm_with(ur, servo_stale_s=0.05, stream_speed_mm_s=60.0)
        try:
            backend.home()
            threading.Timer(0.5, lambda: ur("freeze_state")).start()
            with pytest.raises(ActionError, match=r"no fresh robot state for \d+\.\d ms \(limit 50\.0 ms\) at sample "
                                                  r"\d+/\d+: streaming stopped"):
                backend.run_toolpath(command(toolpath(-20.0)))
            after = json.loads(ur("after_freeze"))
            # Stale at 50 ms, then at most one 2 ms period (plus this busy machine's wake-up jitter); without
            # the check the stream went on until the monitor's 0.25 s stale bound stopped it.
            assert 0.0 < after["last_servo_ms"] < 150.0, after
            deadline = time.monotonic() + 2.0
            while ur.status()["runtime_state"] != 1 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert ur.status()["runtime_state"] == 1  # the program was stopped (dashboard, else the watchdog)
            ur("freeze_state off")
        finally:
            backend.close()


@pytest.mark.timeout(40)
@pytest.mark.parametrize("reading", ["force", "pose"])
def test_a_stuck_sensor_reading_stops_the_pass(reading):
    """A force (or pose) that repeats exactly while the TCP is commanded to move is not a measurement."""
    with fake_ur() as ur:
        backend = _arm_with(ur)
        try:
            backend.home()
            backend.run_toolpath(command(toolpath(-20.0)))  # a normal pass: the sensor's noise is no stuck reading
            backend.run_toolpath(command(toolpath(-20.0), "return"))
            ur(f"stuck {reading}")
            with pytest.raises(ActionError, match=f"TCP {reading} reading stuck at .* for 0.1\\d s while the TCP was "
                                                  "commanded"):
                backend.run_toolpath(command(toolpath(-20.0)))
            assert ur.status()["stops"] >= 1
        finally:
            ur("stuck off")
            backend.close()


@pytest.mark.timeout(40)
def test_the_controller_enforces_the_rtde_watchdog_when_the_driver_hangs():
    with fake_ur() as ur:
        # The monitor's own stale bound is set long here, so that what stops the program is the controller.
        backend = _arm_with(ur, watchdog_hz=4.0, stale_state_s=5.0)
        try:
            assert ur.status()["watchdog_s"] == pytest.approx(0.25)
            time.sleep(1.0)  # idle: the driver's heartbeat keeps the program running
            st = ur.status()
            assert st["runtime_state"] == 2 and st["watchdog_trips"] == 0, st
            w = backend.worker
            assert w is not None and w._proc is not None
            os.kill(w._proc.pid, signal.SIGSTOP)  # the driver's ur_rtde process hangs
            try:
                deadline = time.monotonic() + 3.0
                while ur.status()["watchdog_trips"] == 0 and time.monotonic() < deadline:
                    time.sleep(0.05)
                st = ur.status()
                assert st["watchdog_trips"] == 1 and st["runtime_state"] == 1, st
            finally:
                os.kill(w._proc.pid, signal.SIGCONT)
        finally:
            backend.close()


@pytest.mark.timeout(30)
def test_remote_control_off_is_said_clearly():
    with fake_ur("--local-control") as ur:
        assert ur.status()["version"].startswith("5.23")  # a current PolyScope 5: ur_rtde asks the dashboard
        with pytest.raises(ActionError, match=f"the UR at {ur.host} is in local control: switch it to Remote Control"):
            UrArm(None, cell(ur.host), None)
        ur("remote on")
        backend = UrArm(None, cell(ur.host), None)
        backend.close()


@pytest.mark.timeout(30)
def test_the_fake_arm_starts_away_from_home_and_homing_is_a_real_motion(arm):
    backend, ur, _ = arm
    start = np.asarray(ur.status()["pose"][:3])
    home = np.asarray(backend.cfg.home_pose[:3])
    assert np.linalg.norm(start - home) > 0.1
    res = backend.home()
    assert res["duration_s"] > 0.1 / backend.cfg.home_speed_m_s * 0.9  # at most the cell's homing speed
    assert np.allclose(ur.status()["pose"][:3], home, atol=1e-3)
