"""Devices that fail while alive, set up by the plan (no signal): each must fault the job cleanly.

- Vicon occlusion beyond its retries: [fake] occlusion_rate = 0.6 and 3-frame captures; a
  marker is missing from all 4 tries (FakeVicon retries 3 times) at the initial capture.
- TCP force over the limit: [motion] force_limit_n = 100 N, below the wheel's ~150 N pinch;
  the arm stops itself at the first point of the first pass.
- MPC infeasible mid-job: [mpc] max_change_mm = 5e-5 mm on OSQP. The previous toolpath is always
  inside the change bound, so the bound alone cannot empty the problem; but an OSQP plan meets the
  envelope only to ADMM's precision (cycle 2's path reaches -45.00005 mm, inside the arm's 1 um
  safety tolerance), and a change bound finer than that conflicts with the envelope: the plan
  for cycle 3 fails with the diagnosis "envelope conflicts with change bound". DAQP, the default
  solver, meets the envelope exactly, so the same plan on it never becomes infeasible: that is
  checked too.
- The twin's prediction off the measurement by more than [motion] max_model_error_mm = 0.5 mm
  (the stiffer coupon's second cycle is ~0.9 mm off): the update of that cycle faults, and the
  cycle is not accepted.

Each: exit 1, a Fault from the runtime with its cause, the arm commanded to stop, a complete
log with the CycleRecords of the finished cycles. Fast (--speed 0).
"""

from __future__ import annotations

import pytest
from faultcheck import STOP_AFTER_FAULT_MS, check_job_faulted

from cellrt.benchmarks.fault_harness import CAPTURE_FRAMES, FORCE_LIMIT, FaultCase, fault_plan, run_fault_job

# The paper's planning and update settings on the paper's twin (the shipped plan's are the safe-side
# approach on the coverage twin): the infeasibility below is a property of OSQP's precision on the
# trajectory these settings make.
PAPER_METHOD = {'method = "safe"': 'method = "paper"', "error_trigger_mm = 0.2": "error_trigger_mm = 3.0",
                "exclude_h2 = true": "exclude_h2 = false", 'mode = "gain"': 'mode = "rls"',
                "threshold_mm = 8.0": "", "r = 1e-3": "r = 1e-5",
                "stop_without_gain_mm = 0.5": "", "twins/default.twin.npz": "twins/paper-doe.twin.npz"}


def run_device_fault(tmp_path, replace: dict[str, str], seed: int = 2):
    plan = fault_plan(tmp_path, replace=replace)
    out = run_fault_job(plan, FaultCase(None), tmp_path / "job", speed=0.0, seed=seed)
    stops = out.stop_commands()
    fault = out.first_fault()
    assert stops and fault, out.describe()
    assert abs(stops[0]["stamp_ns"] - fault["stamp_ns"]) / 1e6 <= STOP_AFTER_FAULT_MS, out.describe()
    return out


@pytest.mark.timeout(60)
def test_vicon_occluded_beyond_retries(tmp_path):
    out = run_device_fault(tmp_path, {"material_scale = 1.4": "material_scale = 1.4\nocclusion_rate = 0.6",
                                      CAPTURE_FRAMES: "capture_frames = 3"})
    fault = check_job_faulted(out, "vicon")
    assert "markers occluded in all 4 tries" in fault["cause"], fault
    assert fault["state"] == "capture" and out.cycle_records() == []
    assert "Toolpath" not in out.log  # nothing moved


@pytest.mark.timeout(60)
def test_force_over_the_limit(tmp_path):
    out = run_device_fault(tmp_path, {FORCE_LIMIT: "force_limit_n = 100.0"})
    fault = check_job_faulted(out, "arm")
    assert "TCP force 150 N over the limit 100 N at point 0" in fault["cause"], fault
    assert fault["state"] == "stream" and out.cycle_records() == [0]
    failed = [r for r in out.log["Reply"] if r["status"] == "failed"]
    assert failed and "over the limit" in failed[0]["reason"]


@pytest.mark.timeout(60)
def test_mpc_infeasible_mid_job(tmp_path):
    fine = "end_margin_mm = 0.5\nmax_change_mm = 5e-5"
    out = run_device_fault(tmp_path, {"end_margin_mm = 0.5": fine + '\nsolver = "osqp"', **PAPER_METHOD}, seed=5)
    fault = check_job_faulted(out, "MPC")
    assert fault["state"] == "plan", fault
    assert "MPC infeasible: first move: envelope conflicts with change bound" in fault["cause"], fault
    assert "misses the envelope" in fault["cause"]
    # Mid-job: cycles were formed and recorded before the plan that failed, and no toolpath followed it.
    records = out.cycle_records()
    assert len(records) >= 3, records
    assert len(out.log["Toolpath"]) == len(records) - 1


@pytest.mark.timeout(60)
def test_an_exact_solver_keeps_a_fine_change_bound_feasible(tmp_path):
    """The same plan on DAQP: its plans meet the envelope exactly, the job runs to its end."""
    plan = fault_plan(tmp_path, replace={"end_margin_mm = 0.5": "end_margin_mm = 0.5\nmax_change_mm = 5e-5", **PAPER_METHOD})
    out = run_fault_job(plan, FaultCase(None), tmp_path / "job", speed=0.0, seed=5)
    # It runs to its end: 0 (tolerance met) or 3 (not met), never a fault (1).
    assert out.first_fault() is None and out.returncode in (0, 3), out.describe()
    assert len(out.cycle_records()) >= 4, out.describe()


@pytest.mark.timeout(60)
def test_twin_prediction_off_the_measurement(tmp_path):
    out = run_device_fault(tmp_path, {FORCE_LIMIT: "force_limit_n = 400.0\nmax_model_error_mm = 0.5"})
    fault = check_job_faulted(out, "the twin's prediction is")
    assert "(limit 0.5 mm)" in fault["cause"] and fault["state"] == "update", fault
    # The cycle whose update faulted was formed and measured (its snapshot is there), not accepted.
    formed = len(out.log["Snapshot"]) - 1
    assert formed >= 1 and out.cycle_records() == list(range(formed)), (formed, out.cycle_records())
