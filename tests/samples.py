"""One valid instance of every message type, for round trips and recorder tests."""

from __future__ import annotations

from cellrt import messages as m

Y = [6.0 * i * 120 / 114 for i in range(20)]
Z = [-0.5 * i for i in range(20)]


S = {"stamp_ns": 1_797_000_000_000_000_000}  # fixed, so samples made in two processes are equal


def all_samples() -> dict[str, m.Message]:
    tp = m.Toolpath(**S, job_id="j1", cycle=1, y_mm=Y, z_mm=Z, coeffs=[-2.0, -4.0, -1.0, 0.5, 0.5])
    markers = [m.Marker(label=f"T{i}L", position_mm=[1.0 * i, 2.0, 3.0]) for i in range(1, 9)]
    out = [
        tp,
        m.RobotState(**S,
            tcp_pose=[0.1, 0.2, 0.3, 0.0, 3.14, 0.0],
            joints=[0.0] * 6,
            tcp_force=[1.0, 2.0, 30.0, 0.0, 0.0, 0.0],
            robot_mode=7,
            safety_mode=1,
            program_running=True,
        ),
        m.GripperState(**S, reference_closed=True, free_closed=False),
        m.MarkerFrame(**S, frame_number=42, markers=markers + [m.Marker(label="G1", position_mm=[0.0, 0.0, 0.0], occluded=True)]),
        m.Snapshot(**S, job_id="j1", cycle=2, deflection_mm=[0.0, 0.1, -1.0, -3.0, -6.0, -10.0, -15.0, -21.0], frames=10,
                   spread_mm={"T1L": 0.1}, markers=markers),
        m.Command(**S, job_id="j1", seq=3, deadline_ns=10**19, action="run_toolpath", toolpath=tp, args={"speed": 0.5}),
        m.Reply(**S, job_id="j1", seq=3, status="done", result={"duration_s": 1.5}),
        m.Heartbeat(**S, node="arm", seq=9),
        m.StateTransition(**S, job_id="j1", cycle=1, source="plan", dest="home", trigger="planned", elapsed_ms=1.2),
        m.TwinPrediction(**S, job_id="j1", cycle=1, predicted_mm=[0.0] * 8, reduced=[1.0, 2.0, 3.0, 4.0]),
        m.RlsUpdate(**S, job_id="j1", cycle=2, trigger="stagnation", max_error_mm=1.0, max_change_mm=2.0,
                    delta_b=[[0.0] * 5 for _ in range(4)], p_trace=0.004),
        m.PlanResult(**S, job_id="j1", cycle=1, status="solved", coeffs=[[0.0] * 5] * 6, toolpaths_mm=[Z] * 6,
                     predicted_mm=[[0.0] * 8] * 6, objective=1.5, iterations=25, solve_ms=0.12),
        m.Fault(**S, job_id="j1", node="arm", state="stream", cause="protective_stop", detail="joint 3"),
        m.JobMetadata(**S, job_id="j1", name="large", cell_id="cell1", software_version="0.1.0", plan_toml="[job]\n"),
        m.CycleRecord(**S, job_id="j1", cycle=1, toolpath_mm=Z, measured_mm=[0.0] * 8, predicted_mm=[0.0] * 8,
                      max_error_mm=3.0, rls_updated=True, solve_ms=0.2),
        m.JobEnd(**S, job_id="j1", outcome="done", cycles=6, final_max_error_mm=1.2, verdict="met", tolerance_mm=1.5),
        m.RecorderStats(**S, received=10, written=10, dropped=0),
        m.Operator(**S, action="pause", reason="check", who="ana@cell-pc", via="ctl"),
        m.OperatorEvent(**S, job_id="j1", cycle=2, state="plan", action="pause", outcome="paused", reason="check",
                        who="ana@cell-pc", via="ctl"),
    ]
    samples = {type(x).__name__: x for x in out}
    assert set(samples) == set(m.MESSAGE_TYPES), set(m.MESSAGE_TYPES) - set(samples)
    return samples
