"""The stop path and the end of a cell: a stop reaches the controller before anything is torn down, a
clean end leaves no fault behind, and nothing outlives a launcher that is signalled or killed."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest
import rtde_control  # noqa: F401 - the real ur_rtde is what the stop path is about: missing must fail

from cellrt.benchmarks.fault_harness import MAX_CYCLES, fault_plan, read_log
from cellrt.benchmarks.faults import ORPHAN_WAIT_S, launcher_signal_job
from cellrt.benchmarks.stop_path import frozen_mid_pass

STOP_BUDGET_MS = 500.0


@pytest.mark.timeout(150)
def test_a_frozen_controller_mid_pass_gets_a_stop_within_500_ms_of_the_fault(tmp_path):
    out = frozen_mid_pass(tmp_path)
    info = out.describe()
    assert out.returncode == 1, info
    assert out.freeze_ns is not None and out.fault_ns is not None, info
    assert out.fault_ns > out.freeze_ns, info
    # The RTDE link is frozen: its servoStop cannot arrive, the dashboard's stop must (a separate connection).
    assert out.stop_ms is not None and 0.0 <= out.stop_ms <= STOP_BUDGET_MS, info
    assert out.first_stop is not None and out.first_stop[1] == "dashboard", info


@pytest.mark.timeout(200)
def test_a_clean_protocol_level_dry_run_has_no_fault_in_its_log(tmp_path):
    plan = fault_plan(tmp_path, replace={MAX_CYCLES: "max_cycles = 1"})
    log = tmp_path / "job.mcap"
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--devices", "protocol", "--log",
                        str(log), "--quiet"], capture_output=True, text=True, timeout=180)
    assert r.returncode in (0, 3), r.stderr[-3000:]  # one cycle: it ends, tolerance met or not
    by, st = read_log(log)
    assert st is not None and st.complete, st
    assert by.get("JobEnd") and by["JobEnd"][0]["outcome"] == "done"
    assert "Fault" not in by, by.get("Fault")
    assert "ERROR" not in r.stderr, r.stderr[-3000:]


@pytest.mark.timeout(150)
@pytest.mark.parametrize("sig,devices", [(signal.SIGTERM, "fake"), (signal.SIGKILL, "fake"),
                                         (signal.SIGKILL, "protocol")])
def test_no_child_outlives_a_signalled_launcher(tmp_path, sig, devices):
    plan = fault_plan(tmp_path)
    out = launcher_signal_job(plan, sig, tmp_path / "job", extra_args=("--devices", devices))
    info = out.describe()
    assert {"router", "recorder", "arm", "vicon", "gripper"} <= set(out.children.values()), info
    assert out.left == [], f"still running {ORPHAN_WAIT_S} s after the launcher: {info}"
    if sig == signal.SIGTERM:  # handled like Ctrl-C: the job ends aborted, the arm stopped, the log closed
        assert out.returncode == 1 and "interrupted: arm stopped, closing the log" in out.stderr, info
    # The recorder closed the log, whoever ended the launcher.
    assert out.log_state is not None and out.log_state.complete and out.log_path.exists(), info
