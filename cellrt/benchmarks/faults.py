"""Fault injection into a real `cellrt dry-run`, and how fast the runtime reacts.

The harness (cellrt/benchmarks/fault_harness.py, also used by tests/faults/): start `cellrt
dry-run --bus EP` as a process, join its bus with a probe session that watches the runtime's
state transitions, faults and commands, and when the runtime enters a chosen state of a chosen
cycle send a signal to one process of the cell (a driver, the recorder, or the runtime itself).
Then read the log. Here: the faults of the whole dry run (its launcher signalled, its recorder's
writer failing) and the benchmark over all of them. Times are wall-clock
nanoseconds on one host: the signal's time (taken just before `os.kill`), the
runtime's Fault message's `stamp_ns`, and the `stamp_ns` of the first `stop`
Command the runtime sent after the signal.

Figures (`cellrt bench --only faults`):
- kill_detect_to_stop_ms_p50/_max: each driver SIGKILLed in `home`, `stream`
  and `capture` of cycle 1 (9 jobs); from the signal to the arm's stop command
  (for the arm itself, which cannot be commanded any more, to the runtime's Fault).
- hang_detect_to_stop_ms_p50/_max: each driver SIGSTOPped in `stream` (3 jobs);
  a hung driver is only seen when its ~1 s lease runs out.
- runtime_kill_loss_s: the dry-run parent SIGKILLed mid-stream; the newest
  runtime message a probe saw on the bus minus the newest one in the log
  (0: the recorder outlives the runtime and writes everything it got).
- stop_reaches_controller_ms_p50/_max: a protocol-level job whose fake UR freezes
  its state stream mid-pass, ur_rtde's child busy streaming (3 jobs); from the
  arm's Fault to the first stop the fake controller received
  (cellrt/benchmarks/stop_path.py). Budget 500 ms.
- orphans_after_launcher_kill: `cellrt dry-run` SIGTERMed and SIGKILLed mid-pass;
  how many of its processes still run 3 s after it is gone (0).
- writer_failure_to_stop_ms: the recorder's writer fails mid-job (an injected
  I/O error); from the failure to the runtime's Fault, after which nothing moves.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import psutil

from cellrt import launch, topics
from cellrt import messages as m
from cellrt.benchmarks.fault_harness import (
    ROOT,
    SPEED,
    FaultCase,
    FaultOutcome,
    Probe,
    alive,
    end_launcher,
    fault_plan,
    newest_runtime_ns,
    read_log,
    role_of,
    run_fault_job,
    stop_processes,
    wait_port,
)
from cellrt.logs.logread import LogState
from cellrt.machine import State

ORPHAN_WAIT_S = 3.0  # every child of a launcher that died is gone this long after its death


@dataclass
class OrphanOutcome:
    sig: int
    returncode: int | None
    children: dict[int, str]  # pid -> role, every descendant seen before the signal
    left: list[str]  # roles still running ORPHAN_WAIT_S after the signal
    log_path: Path
    log_state: LogState | None
    stderr: str

    def describe(self) -> str:
        return (f"{signal.Signals(self.sig).name}: rc {self.returncode}, children {sorted(self.children.values())}, "
                f"left {self.left}, log complete {self.log_state is not None and self.log_state.complete}, stderr {self.stderr[-1500:]!r}")


def launcher_signal_job(plan: Path, sig: int, workdir: Path, state: str = State.STREAM, timeout_s: float = 60.0,
                        extra_args: tuple[str, ...] = ()) -> OrphanOutcome:
    """`cellrt dry-run` sent `sig` when its runtime enters `state` of cycle 1; which of its processes
    (router, recorder, fake cell, and theirs) still run ORPHAN_WAIT_S later. Whatever is left is
    stopped here afterwards (counted first)."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / "job.mcap"
    ep = launch.free_endpoint()
    args = [sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--log", str(log_path), "--speed", str(SPEED),
            "--bus", ep, "--seed", "2", *extra_args]
    err_f = open(workdir / "stderr.txt", "w+b")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err_f,
                            start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    parent = psutil.Process(proc.pid)
    seen: dict[int, psutil.Process] = {}
    roles: dict[int, str] = {}
    left: list[psutil.Process] = []
    fired = threading.Event()
    probe = None
    try:
        wait_port(ep, proc, 60.0)
        probe = Probe(ep, "cell1", FaultCase("runtime", sig, state, 1), lambda: fired.set())
        if not fired.wait(timeout_s):
            raise RuntimeError(f"dry-run never reached {state} of cycle 1")
        with contextlib.suppress(psutil.Error):
            for ch in parent.children(recursive=True):
                seen[ch.pid] = ch
                roles[ch.pid] = role_of(ch) or " ".join(ch.cmdline()[1:3])  # the fakes, ur_rtde children
        os.kill(proc.pid, sig)
        probe.close()
        probe = None
        # SIGTERM: the launcher stops its cell in order (with its own deadlines) and exits; SIGKILL: at once.
        # Either way nothing of it may run ORPHAN_WAIT_S after the launcher is gone.
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=30.0)
        time.sleep(ORPHAN_WAIT_S)
        left = [p for p in seen.values() if alive(p)]
    finally:
        if probe is not None:
            probe.close()
        end_launcher(proc, signal.SIGKILL)
        stop_processes([p for p in seen.values() if alive(p)], grace_s=5.0)
        err_f.seek(0)
        stderr = err_f.read().decode(errors="replace")
        err_f.close()
    _, st = read_log(log_path)
    return OrphanOutcome(sig, proc.returncode, roles, [roles[p.pid] for p in left], log_path, st, stderr)


MOTIONS = ("home", "grip", "release", "run_toolpath")


@dataclass
class WriterFailure:
    returncode: int | None
    stderr: str
    faults: list[m.Fault]
    commands: list[m.Command]

    @property
    def recorder_fault(self) -> m.Fault | None:
        f = [x for x in self.faults if x.node == topics.RECORDER]
        return min(f, key=lambda x: x.stamp_ns) if f else None

    def commands_after_failure(self, actions: tuple[str, ...] = MOTIONS) -> list[m.Command]:
        f = self.recorder_fault
        return [] if f is None else [c for c in self.commands if c.action in actions and c.stamp_ns > f.stamp_ns]

    @property
    def stop_ms(self) -> float | None:
        """From the recorder's Fault (its writer failed) to the runtime's stop command to the arm."""
        stops = self.commands_after_failure(("stop",))
        f = self.recorder_fault
        return None if f is None or not stops else (min(c.stamp_ns for c in stops) - f.stamp_ns) / 1e6

    def describe(self) -> str:
        return (f"rc {self.returncode}, recorder fault {self.recorder_fault}, stop_ms {self.stop_ms}, motions after "
                f"{[c.action for c in self.commands_after_failure()]}, stderr {self.stderr[-1500:]!r}")


def writer_failure_job(plan: Path, workdir: Path, max_file_bytes: int, timeout_s: float = 90.0) -> WriterFailure:
    """A dry run whose processes may write no file beyond `max_file_bytes` (RLIMIT_FSIZE, as a small disk
    would stop them: writes past it fail with EFBIG): the recorder's log hits it, its writer fails. A
    probe on the bus sees the recorder's Fault and every command the runtime sends after it."""
    import resource

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    ep = launch.free_endpoint()
    args = [sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--log", str(workdir / "job.mcap"), "--speed",
            str(SPEED), "--bus", ep, "--seed", "2"]

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_file_bytes, max_file_bytes))

    err_f = open(workdir / "stderr.txt", "w+b")  # noqa: SIM115 - closed below
    # The limit is set in the child between fork and exec (no Python threads run there).
    proc = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err_f,
                            start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"), preexec_fn=limit)
    parent = psutil.Process(proc.pid)
    seen: list[psutil.Process] = []
    probe = None
    try:
        wait_port(ep, proc, 60.0)
        probe = Probe(ep, "cell1", FaultCase(None), lambda: None)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=timeout_s)
    finally:
        with contextlib.suppress(psutil.Error):
            seen = parent.children(recursive=True)
        if probe is not None:
            probe.close()
        end_launcher(proc)
        stop_processes([p for p in seen if alive(p)], grace_s=5.0)
        err_f.seek(0)
        stderr = err_f.read().decode(errors="replace")
        err_f.close()
    out = probe.out if probe is not None else FaultOutcome(FaultCase(None), None, "", "", Path(), None)
    return WriterFailure(proc.returncode, stderr, list(out.faults), list(out.commands))


# --- the benchmark ----------------------------------------------------------------------------


def _percentile(xs: list[float], q: float) -> float:
    from cellrt.benchmarks.procs import percentile

    return percentile(xs, q)


# Where the benchmark injects: kills in a motion, between motions and in a capture; hangs mid-pass.
KILL_STATES = (State.HOME.value, State.STREAM.value, State.CAPTURE.value)
HANG_STATES = (State.STREAM.value,)


def run(report) -> dict[str, float]:
    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="cellrt-bench-faults-") as d:
        tmp = Path(d)
        plan = fault_plan(tmp)
        for label, sig, states in (("kill", signal.SIGKILL, KILL_STATES), ("hang", signal.SIGSTOP, HANG_STATES)):
            times: list[float] = []
            for victim in topics.DRIVERS:
                for state in states:
                    case = FaultCase(victim, sig, state, 1)
                    out = run_fault_job(plan, case, tmp / case.name)
                    if out.returncode != 1 or out.react_ms is None:
                        raise RuntimeError(f"faults: {out.describe()}")
                    times.append(out.react_ms)
                    stop = "-" if out.stop_ms is None else f"{out.stop_ms:.1f}"
                    report(f"faults: {case.name}: fault after {out.detect_ms:.1f} ms, stop command after {stop} ms")
            figures[f"{label}_detect_to_stop_ms_p50"] = _percentile(times, 50)
            figures[f"{label}_detect_to_stop_ms_max"] = max(times)
        case = FaultCase("runtime", signal.SIGKILL, State.STREAM, 1, delay_s=0.3)
        out = run_fault_job(plan, case, tmp / case.name)
        newest = newest_runtime_ns(out.log_path)
        if not newest or not out.runtime_last_ns:
            raise RuntimeError(f"faults: runtime kill: nothing of the runtime's in the log; {out.describe()}")
        loss = max(0.0, (out.runtime_last_ns - newest) / 1e9)
        whole = "complete" if out.log_state and out.log_state.complete else "cut off"
        report(f"faults: runtime SIGKILLed: log {whole}, {loss:.3f} s of the runtime's messages missing")
        figures["runtime_kill_loss_s"] = loss
        # Resume that interrupted job from its log: rebuild, re-sync, finish (process start-up included).
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "cellrt.cli", "resume", str(out.log_path), "--quiet",
                            "--log", str(tmp / "resumed.mcap")], cwd=ROOT, capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"faults: resume failed (exit {r.returncode}): {r.stderr.strip().splitlines()[-1:]}")
        figures["resume_s"] = time.perf_counter() - t0
        report(f"faults: resumed the killed job to its end in {figures['resume_s']:.1f} s")
        figures.update(_writer_failure(report, tmp, plan))
        figures.update(_stop_path(report, tmp))
        figures.update(_orphans(report, tmp, plan))
    return figures


STOP_PATH_RUNS = 3
WRITER_LIMIT_BYTES = 930_000  # past the job's start (the attached twin is ~0.8 MB), inside its first cycles


def _writer_failure(report, tmp: Path, plan: Path) -> dict[str, float]:
    out = writer_failure_job(plan, tmp / "writer-failure", WRITER_LIMIT_BYTES)
    if out.stop_ms is None or out.commands_after_failure():
        raise RuntimeError(f"faults: writer failure: {out.describe()}")
    report(f"faults: the recorder's writer failed (file size limit): the arm's stop {out.stop_ms:.1f} ms later, "
           "no motion after it")
    return {"writer_failure_to_stop_ms": out.stop_ms}


def _stop_path(report, tmp: Path) -> dict[str, float]:
    """The fake UR frozen mid-pass (ur_rtde's child busy streaming): fault to the first stop the controller got."""
    from cellrt.benchmarks.stop_path import frozen_mid_pass

    times = []
    for i in range(STOP_PATH_RUNS):
        out = frozen_mid_pass(tmp / f"stop-path-{i}")
        if out.stop_ms is None:
            raise RuntimeError(f"faults: stop path: no stop reached the controller; {out.describe()}")
        times.append(out.stop_ms)
        report(f"faults: frozen UR mid-pass: a stop ({out.first_stop[1]}) reached the controller "  # type: ignore[index]
               f"{out.stop_ms:.1f} ms after the fault")
    return {"stop_reaches_controller_ms_p50": _percentile(times, 50), "stop_reaches_controller_ms_max": max(times)}


def _orphans(report, tmp: Path, plan: Path) -> dict[str, float]:
    """`cellrt dry-run` SIGTERMed and SIGKILLed mid-pass: its processes still running ORPHAN_WAIT_S later."""
    left = 0
    for sig in (signal.SIGTERM, signal.SIGKILL):
        out = launcher_signal_job(plan, sig, tmp / f"orphans-{sig}")
        left += len(out.left)
        report(f"faults: dry-run {signal.Signals(sig).name}: {len(out.children)} processes, {len(out.left)} left "
               f"after {ORPHAN_WAIT_S:.0f} s {out.left or ''}")
    return {"orphans_after_launcher_kill": float(left)}
