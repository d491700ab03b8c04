"""The real drivers against the protocol-level fakes: toolpath streaming, snapshots, connect, protective stops.

servo_period_p50_ms / _p99_ms: the period between servoL commands as the fake controller receives them
    (its 500 Hz cycle; the target is p99 jitter <= 1 ms, i.e. p99 <= 3 ms), over whole passes, with the
    cell file's timing (absolute schedule, SCHED_FIFO where permitted); servo_period_waitperiod_*: the
    same with ur_rtde's initPeriod/waitPeriod at normal priority. sleep_loop_p99_ms: the baseline, a bare
    500 Hz sleep loop on the same machine in the same run (the floor for any of them).
driver_period_p99_ms: the period measured at the driver's loop.
movel_handshake_ms: what one moveL costs beyond its motion (the script's ready/done handshake): the
    price per point of the alternative to streaming, moveL from toolpath point to toolpath point.
snapshot_latency_ms: one Vicon capture of K = 10 frames at 100 Hz (no settle frames) through the SDK.
stale_state_to_servo_stop_ms: mid-pass the fake controller's state stream freezes (it still takes
    commands); from then to the last servoL it receives (median of 5 at 500 Hz, with the cell file's
    default servo_stale_s of 3 ms; the target is <= 4 ms: the stale bound plus at most one period).
    stale_false_stops: passes that this busy machine's stream slips stopped before the freeze (retried).
vicon_capture_s_100hz / _500hz: one capture as the runtime asks for it (K = 10 frames, the cell file's
    default settle_s of 0.2 s) against a fake Tracker at that rate (median of 5).
vicon_requests_per_frame: frame requests the fake Tracker received per frame the driver consumed
    (settle and capture frames) over those captures, the worse of the two rates (target <= 1.5).
connect_s: a fresh UR connection (receive + control interfaces, script upload) in its child process.
pstop_to_fault_ms: from the fake controller's protective stop to the driver's Fault message, mid-pass
    (median of a few; the runtime's fault follows over the bus within a millisecond or so).
"""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import numpy as np

from cellrt import launch
from cellrt.benchmarks.procs import percentile, spawn, stop

K_FRAMES = 10


def _wait_port(host: str, port: int, timeout_s: float = 30.0) -> None:
    if not launch.wait_listening(host, port, timeout_s):
        raise RuntimeError(f"nothing listens on {host}:{port}")


def _control(host: str, port: int, command: str) -> str:
    with socket.create_connection((host, port), timeout=3.0) as s:
        s.sendall((command + "\n").encode())
        return s.makefile().readline().strip()


@contextlib.contextmanager
def _fake(module: str, host: str, port: int, *extra: str) -> Iterator[subprocess.Popen]:
    p = spawn("-m", module, "--host", host, *extra)
    try:
        _wait_port(host, port)
        yield p
    finally:
        stop(p)


def _toolpath(depth_mm: float):
    from cellrt import messages as m
    from cellrt.twin import chebyshev

    z = depth_mm * np.sin(np.linspace(0, np.pi / 2, 20))
    return m.Toolpath(y_mm=chebyshev.y_grid(), z_mm=z)


def _cmd(tp, direction: str):  # noqa: ANN001, ANN202
    from cellrt import messages as m

    return m.Command(job_id="bench", seq=1, deadline_ns=time.time_ns() + 60 * 10**9, action="run_toolpath",
                     toolpath=tp, args={"pass": direction, "force_limit_n": 400.0})


def run(report) -> dict[str, float]:  # noqa: ANN001 - the harness's progress callback
    from drivers import cellfile
    from drivers.ur import UrArm
    from drivers.vicon import ViconBackend
    from fakes.protocol_cell import FRAME, PINS, free_loopback_host, protocol_cell_file

    out: dict[str, float] = {}
    ur_host = free_loopback_host()
    vicon_host = free_loopback_host({ur_host})
    # The nominal feed (10 mm/s) would take 12 s a pass; 60 mm/s keeps the run short with the same 500 Hz stream.
    cell = cellfile.loads(protocol_cell_file(ur_host, vicon_host, "cell1", 60.0), "bench cell")
    with _fake("fakes.ur_controller", ur_host, 30010, "--frame", json.dumps(FRAME), "--pins", PINS):
        faults: list[tuple[float, object]] = []
        connects = []
        arm = UrArm(None, cell, lambda f: faults.append((time.time(), f)))
        # The servo-period figures time the command clock: a slip of this machine's fake stream must not
        # end those passes. The stale bound is measured on its own (_stale_state), at the cell's default.
        arm.cfg.servo_stale_s = 1.0
        try:
            connects.append(arm.connect_s)
            report(f"drivers: connected to the fake UR at {ur_host} in {arm.connect_s:.2f} s")
            tp = _toolpath(-20.0)
            arm.home()
            out["sleep_loop_p99_ms"] = _sleep_loop_p99()  # baseline: this machine's own wake-up jitter, now
            # The cell file's way (absolute schedule, SCHED_FIFO where permitted), then initPeriod/waitPeriod
            # at normal priority (the ur_rtde examples' way), on the same warm controller.
            for name, timing, prio in (("", "absolute", cell.arm.rt_priority), ("_waitperiod", "ur_rtde", 0)):
                arm.cfg.servo_timing, arm.cfg.rt_priority = timing, prio
                _control(ur_host, 30010, "servo_periods")  # reset the controller's record
                driver_p99 = []
                for _ in range(2):
                    for direction in ("forward", "return"):
                        res = arm.run_toolpath(_cmd(tp, direction))
                        driver_p99.append(res["period_p99_ms"])
                periods = json.loads(_control(ur_host, 30010, "servo_periods"))
                periods = [p for p in periods if p < 50.0]  # pauses between passes are not command periods
                out[f"servo_period{name}_p50_ms"] = percentile(periods, 50)
                out[f"servo_period{name}_p99_ms"] = percentile(periods, 99)
                out[f"servo_period{name}_max_ms"] = max(periods)
                out[f"driver_period{name}_p99_ms"] = float(np.median(driver_p99))
                if not name:
                    out["servo_commands"] = len(periods) + 1
                    out["servo_realtime"] = 1 if res.get("realtime") else 0
                report(f"drivers: servo ({timing}, priority {prio}) period p50 {out[f'servo_period{name}_p50_ms']:.3f} ms, "
                       f"p99 {out[f'servo_period{name}_p99_ms']:.3f} ms")
            arm.cfg.servo_timing, arm.cfg.rt_priority = cell.arm.servo_timing, cell.arm.rt_priority
            # The alternative: one moveL per toolpath point (1.2 mm apart at 60 mm/s: 20 ms of motion each).
            w = arm.worker
            assert w is not None
            hand = []
            for i in range(10):
                pose = cell.arm.toolpath_frame.pose(6.0 * (i % 2), 0.0)
                t0 = time.perf_counter()
                res = w.call("move_linear", 5.0, pose=pose, speed=0.06, acceleration=1.0, gen=w.stop_gen,
                             timeout_s=3.0, tolerance_m=1e-5, deceleration=2.0)
                hand.append((time.perf_counter() - t0) * 1e3 - 0.006 / 0.06 * 1e3)
            out["movel_handshake_ms"] = float(np.median(hand))
            arm.home()
            # Protective stops mid-pass: controller's stop time -> the driver's Fault.
            lat = []
            for _ in range(3):
                faults.clear()
                th = threading.Thread(target=_swallow, args=(arm.run_toolpath, _cmd(tp, "forward")))
                th.start()
                time.sleep(0.3)
                _control(ur_host, 30010, "pstop")
                th.join(10)
                deadline = time.monotonic() + 2.0
                while not faults and time.monotonic() < deadline:
                    time.sleep(0.005)
                pstop_at = json.loads(_control(ur_host, 30010, "status"))["pstop_at"]
                if faults:
                    lat.append((faults[0][1].stamp_ns / 1e9 - pstop_at) * 1e3)
                _control(ur_host, 30010, "clear")
                t0 = time.monotonic()
                arm.connect(force=True)  # a fresh connection re-uploads the control script
                connects.append(time.monotonic() - t0)
                arm.home()
            out["pstop_to_fault_ms"] = float(np.median(lat)) if lat else float("nan")
            out["pstop_to_fault_max_ms"] = float(max(lat)) if lat else float("nan")
            out["connect_s"] = float(np.median(connects))
            out.update(_stale_state(arm, ur_host, tp, report))
        finally:
            arm.close()
    with _fake("fakes.vicon_server", vicon_host, 30011, "--standalone-seed", "1"):
        v = ViconBackend(None, cell)
        try:
            v.cfg.settle_s = 0.0
            from cellrt import messages as m

            cmd = m.Command(job_id="bench", seq=1, deadline_ns=time.time_ns() + 10**10, action="capture",
                            args={"frames": K_FRAMES})
            lat = []
            for _ in range(10):
                t0 = time.perf_counter()
                v.capture(cmd)
                lat.append((time.perf_counter() - t0) * 1e3)
            out["snapshot_latency_ms"] = float(np.median(lat))
            out["snapshot_frames"] = K_FRAMES
            out["vicon_connect_s"] = v.connect_s
        finally:
            v.close()
    per_frame = []
    for rate in (100, 500):
        capture_s, requests = _vicon_capture(cell, vicon_host, rate)
        out[f"vicon_capture_s_{rate}hz"] = capture_s
        per_frame.append(requests)
        report(f"drivers: Vicon capture at {rate} Hz {capture_s:.3f} s, {requests:.3f} requests per frame")
    out["vicon_requests_per_frame"] = max(per_frame)
    return out


def _stale_state(arm, ur_host: str, tp, report) -> dict[str, float]:  # noqa: ANN001 - UrArm, Toolpath, callback
    """Freeze the state stream mid-pass; how long after it does the controller still get servoL?"""
    import msgspec

    from drivers.cellfile import ArmSection

    default = next(f.default for f in msgspec.structs.fields(ArmSection) if f.name == "servo_stale_s")
    kept = arm.cfg.servo_stale_s
    arm.cfg.servo_stale_s = default
    lat: list[float] = []
    false_stops = 0
    try:
        for _ in range(15):
            if len(lat) >= 5:
                break
            arm.connect(force=True)  # the last trial's program was stopped on purpose
            arm.home()
            th = threading.Thread(target=_swallow, args=(arm.run_toolpath, _cmd(tp, "forward")))
            th.start()
            time.sleep(0.3)
            _control(ur_host, 30010, "freeze_state")
            th.join(10)
            after = json.loads(_control(ur_host, 30010, "after_freeze"))
            _control(ur_host, 30010, "freeze_state off")
            if after["last_servo_ms"] < 0:  # stopped by a slip of this machine's stream before the freeze
                false_stops += 1
                continue
            lat.append(after["last_servo_ms"])
    finally:
        arm.cfg.servo_stale_s = kept
        _control(ur_host, 30010, "freeze_state off")
    report(f"drivers: frozen state -> last servoL {np.median(lat) if lat else float('nan'):.2f} ms "
           f"(servo_stale_s {default * 1e3:.1f} ms; {false_stops} false stops)")
    return {"stale_state_to_servo_stop_ms": float(np.median(lat)) if lat else float("nan"),
            "stale_state_to_servo_stop_max_ms": float(max(lat)) if lat else float("nan"),
            "stale_false_stops": false_stops}


def _vicon_capture(cell, host: str, rate: int) -> tuple[float, float]:  # noqa: ANN001 - a CellFile
    """(median capture time in s, frame requests per consumed frame) against a fake Tracker at `rate`."""
    import msgspec

    from cellrt import messages as m
    from drivers.cellfile import ViconSection
    from drivers.vicon import ViconBackend

    settle = next(f.default for f in msgspec.structs.fields(ViconSection) if f.name == "settle_s")
    with _fake("fakes.vicon_server", host, 30011, "--standalone-seed", "2", "--rate", str(rate)):
        v = ViconBackend(None, cell)
        try:
            v.cfg.settle_s = settle
            cmd = m.Command(job_id="bench", seq=1, deadline_ns=time.time_ns() + 10**10, action="capture",
                            args={"frames": K_FRAMES})
            times, frames = [], 0
            before = json.loads(_control(host, 30011, "status"))["requests"]
            for _ in range(5):
                t0 = time.perf_counter()
                res = v.capture(cmd)
                times.append(time.perf_counter() - t0)
                frames += (res["frame_numbers"][1] - res["frame_numbers"][0] + 1 + res["settle_frames"]) * res["attempts"]
            requests = json.loads(_control(host, 30011, "status"))["requests"] - before
        finally:
            v.close()
    return float(np.median(times)), requests / max(frames, 1)


def _sleep_loop_p99(n: int = 2000) -> float:
    """p99 period of a bare 500 Hz sleep loop in this process: what the machine allows at all, right now."""
    t, nxt = [], time.perf_counter()
    for _ in range(n):
        nxt += 0.002
        d = nxt - time.perf_counter()
        if d > 0:
            time.sleep(d)
        t.append(time.perf_counter())
    return float(np.percentile(np.diff(t) * 1e3, 99))


def _swallow(fn, *args):  # noqa: ANN001, ANN202
    try:
        return fn(*args)
    except Exception as e:  # the pass is meant to fail: that is what is measured
        return e


if __name__ == "__main__":
    print(json.dumps(run(lambda line: print(line, file=sys.stderr))))
