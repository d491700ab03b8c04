"""Fault injection into a real `cellrt dry-run`, and how fast the runtime reacts.

The harness (also used by tests/faults/): start `cellrt dry-run --bus EP` as a
process, join its bus with a probe session that watches the runtime's state
transitions, faults and commands, and when the runtime enters a chosen state
of a chosen cycle send a signal to one process of the cell (a driver, the
recorder, or the runtime itself). Then read the log. Times are wall-clock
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
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil

from cellrt import launch, topics
from cellrt import messages as m
from cellrt.logread import LogState, iter_log
from cellrt.machine import State

ROOT = Path(__file__).resolve().parents[2]
BASE_PLAN = ROOT / "plans" / "large-deformation.toml"
CELL_NODES = ("plant", *topics.DRIVERS)  # fake cell processes (fakes.run NODE)


def plan_text(extra: str = "", replace: dict[str, str] | None = None, base: Path = BASE_PLAN) -> str:
    """The large-deformation plan with its twin path made absolute, some lines replaced, more appended.

    `extra` is TOML appended at the end: it may only add keys to tables that the base plan lacks
    (TOML forbids a table twice), so keys of existing tables go through `replace`.
    """
    text = base.read_text()
    twin = base.parent / "twins" / "default.twin.npz"
    text = text.replace('twin = "twins/default.twin.npz"', f'twin = "{twin}"')
    for old, new in (replace or {}).items():
        if old not in text:
            raise ValueError(f"{old!r} is not in {base}")
        text = text.replace(old, new)
    return text + "\n" + extra


# Lines of the base plan that the fault tests change (see plan_text(replace=...)).
CAPTURE_FRAMES = "capture_frames = 10"
FORCE_LIMIT = "force_limit_n = 400.0"
MAX_CYCLES = "max_cycles = 6"


# The speed the fault jobs run at: a pass takes 0.6 s, home 0.2 s, grip and release 25 ms.
SPEED = 20.0


def fault_plan(tmp: Path, extra: str = "", replace: dict[str, str] | None = None, name: str = "plan.toml") -> Path:
    """The large-deformation plan for fault jobs: 100-frame captures (50 ms at SPEED, long enough to hit)."""
    rep = {CAPTURE_FRAMES: "capture_frames = 100", **(replace or {})}
    p = Path(tmp) / name
    p.write_text(plan_text(extra, rep))
    return p


def _wait_port(ep: str, proc: subprocess.Popen, timeout_s: float) -> None:
    if launch.wait_listening(*launch.endpoint_address(ep), timeout_s, gone=lambda: proc.poll() is not None):
        return
    if proc.poll() is not None:
        raise RuntimeError(f"dry-run exited ({proc.returncode}) before its router listened on {ep}")
    raise RuntimeError(f"no router on {ep} within {timeout_s:.0f} s")


def role_of(p: psutil.Process) -> str:
    """Which process of a dry run this is: router, recorder, plant, arm, vicon, gripper ('' if none)."""
    try:
        cmd = p.cmdline()
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return ""
    for main in ("fakes.run", "drivers.run"):  # the fake cell's nodes; the real drivers (--devices protocol)
        if main in cmd:
            i = cmd.index(main)
            node = cmd[i + 1] if i + 1 < len(cmd) else ""
            return "plant" if node == "world" else node
    if "cellrt.cli" in cmd:
        i = cmd.index("cellrt.cli")
        sub = cmd[i + 1] if i + 1 < len(cmd) else ""
        return {"router": "router", "record": "recorder"}.get(sub, "")
    return ""


def stop_processes(procs_: list[psutil.Process], grace_s: float = 10.0) -> None:
    """Resume (a SIGSTOPped one cannot act on SIGTERM), SIGTERM, then SIGKILL what is left."""
    live = []
    for p in procs_:
        with contextlib.suppress(psutil.Error):
            if p.is_running():
                p.send_signal(signal.SIGCONT)
                p.send_signal(signal.SIGTERM)
                live.append(p)
    alive = _wait_gone(live, grace_s)
    for p in alive:
        with contextlib.suppress(psutil.Error):
            p.kill()
    _wait_gone(alive, 5.0)


def _wait_gone(ps: list[psutil.Process], timeout_s: float) -> list[psutil.Process]:
    """Wait until each has exited; a zombie counts as gone (an orphan waits for init to reap it)."""
    deadline = time.monotonic() + timeout_s
    left = list(ps)
    while left and time.monotonic() < deadline:
        for p in list(left):
            with contextlib.suppress(psutil.Error):
                p.wait(timeout=0)  # reaps it when it is our child
            if not _alive(p):
                left.remove(p)
        if left:
            time.sleep(0.02)
    return left


@dataclass
class FaultCase:
    """Send `sig` to `victim` when the runtime enters `state` in `cycle` (plus `delay_s`).

    victim: a node (arm, vicon, gripper, plant), "recorder", or "runtime" (the dry-run parent);
    None injects nothing (device faults set up by the plan). State names as in cellrt.machine;
    the cycle is the StateTransition's (a transition into `plan` with cycle k follows cycle k's update).
    """

    victim: str | None = None
    sig: int = signal.SIGKILL
    state: str = "stream"
    cycle: int = 1
    delay_s: float = 0.0
    resume_after_s: float | None = None  # SIGCONT the victim this long after the signal (a hang that ends)

    @property
    def name(self) -> str:
        if self.victim is None:
            return "none"
        return f"{signal.Signals(self.sig).name.lower()}-{self.victim}-{self.state}{self.cycle}"


@dataclass
class FaultOutcome:
    case: FaultCase
    returncode: int | None
    stdout: str
    stderr: str
    log_path: Path
    signal_ns: int | None
    # what the probe saw on the bus (independent of the recorder)
    transitions: list[m.StateTransition] = field(default_factory=list)
    faults: list[m.Fault] = field(default_factory=list)
    commands: list[m.Command] = field(default_factory=list)
    runtime_last_ns: int = 0  # newest stamp of anything the runtime published
    log: dict[str, list[dict]] = field(default_factory=dict)
    log_state: LogState | None = None
    children: dict[str, int] = field(default_factory=dict)
    left_over: list[str] = field(default_factory=list)  # processes found alive after the job (should be none)

    # -- facts drawn from the log (or the probe, when the recorder is gone) --

    def runtime_faults(self) -> list[dict]:
        got = [f for f in self.log.get("Fault", []) if f["node"] == topics.RUNTIME]
        return got or [m.to_builtins(f) for f in self.faults if f.node == topics.RUNTIME]

    def first_fault(self) -> dict | None:
        f = self.runtime_faults()
        return min(f, key=lambda x: x["stamp_ns"]) if f else None

    def stop_commands(self) -> list[dict]:
        got = [c for c in self.log.get("Command", []) if c["action"] == "stop"]
        return got or [m.to_builtins(c) for c in self.commands if c.action == "stop"]

    def first_stop_after_signal(self) -> dict | None:
        t = self.signal_ns or 0
        s = [c for c in self.stop_commands() if c["stamp_ns"] >= t]
        return min(s, key=lambda x: x["stamp_ns"]) if s else None

    @property
    def detect_ms(self) -> float | None:
        f = self.first_fault()
        if f is None or self.signal_ns is None:
            return None
        return (f["stamp_ns"] - self.signal_ns) / 1e6

    @property
    def stop_ms(self) -> float | None:
        s = self.first_stop_after_signal()
        if s is None or self.signal_ns is None:
            return None
        return (s["stamp_ns"] - self.signal_ns) / 1e6

    @property
    def react_ms(self) -> float | None:
        """Signal to the arm's stop command; to the fault when the arm is the victim (a stop the runtime
        may still send to a hung arm, before its token lapses, reaches nobody)."""
        return self.detect_ms if self.case.victim == "arm" else self.stop_ms

    def cycle_records(self) -> list[int]:
        return [c["cycle"] for c in self.log.get("CycleRecord", [])]

    def fault_transition(self) -> dict | None:
        for t in self.log.get("StateTransition", []) or [m.to_builtins(x) for x in self.transitions]:
            if t["dest"] == "fault":
                return t
        return None

    def describe(self) -> str:
        return (f"{self.case.name}: rc {self.returncode}, detect {self.detect_ms} ms, stop {self.stop_ms} ms, "
                f"fault {self.first_fault()}, stdout {self.stdout[-600:]!r}, stderr {self.stderr[-1500:]!r}")


def read_log(path: Path) -> tuple[dict[str, list[dict]], LogState | None]:
    """Every message by type (JSON decoded); the `.part` file if the recorder never closed the log."""
    p = path if path.exists() else path.with_name(path.name + ".part")
    if not p.exists():
        return {}, None
    st = LogState(path=p)
    by: dict[str, list[dict]] = {}
    for msg in iter_log(p, st):
        by.setdefault(msg.type_name, []).append(json.loads(msg.data))
    return by, st


def newest_runtime_ns(path: Path, cell_id: str = "cell1") -> int:
    """The newest stamp_ns of what the runtime published (its topics), in the log; 0 if none."""
    p = path if path.exists() else path.with_name(path.name + ".part")
    prefix = f"cell/{cell_id}/{topics.RUNTIME}/"
    newest = 0
    if p.exists():
        for msg in iter_log(p, LogState(path=p)):
            if msg.topic.startswith(prefix):
                newest = max(newest, int(json.loads(msg.data).get("stamp_ns", 0)))
    return newest


class _Probe:
    """A bus session beside the runtime: records what it publishes and fires the injection."""

    def __init__(self, ep: str, cell_id: str, case: FaultCase, fire) -> None:
        from cellrt.bus import Bus, BusConfig

        self.case = case
        self.fire = fire
        self.fired = threading.Event()
        self.started = threading.Event()
        self.out = FaultOutcome(case, None, "", "", Path(), None)
        self._lock = threading.Lock()
        # The dry run's bus admits only the identities its launcher made: listen as its viewer.
        from cellrt import authority

        found = authority.find_config("viewer", cell_id, ep)
        self.bus = Bus(BusConfig.from_file(found) if found is not None else BusConfig.client(ep), cell_id,
                       "faultprobe").open()
        try:
            self.bus.subscribe(topics.RUNTIME_TRANSITION, m.StateTransition, self._on_transition)
            self.bus.subscribe(f"cell/{cell_id}/*/{topics.FAULT_NAME}", m.Fault, self._on_fault)
            self.bus.subscribe(topics.RUNTIME_COMMAND, m.Command, self._on_command)
            self.bus.subscribe_raw(f"cell/{cell_id}/runtime/**", self._on_runtime_raw)
        except BaseException:
            self.bus.close()
            raise

    def _on_transition(self, msg: m.StateTransition, key: str) -> None:
        with self._lock:
            self.out.transitions.append(msg)
        self.started.set()
        c = self.case
        if c.victim is None or self.fired.is_set():
            return
        if msg.dest == c.state and msg.cycle == c.cycle:
            self.fired.set()
            if c.delay_s > 0:
                threading.Timer(c.delay_s, self.fire).start()
            else:
                self.fire()

    def _on_fault(self, msg: m.Fault, key: str) -> None:
        with self._lock:
            self.out.faults.append(msg)

    def _on_command(self, msg: m.Command, key: str) -> None:
        with self._lock:
            self.out.commands.append(msg)

    def _on_runtime_raw(self, r) -> None:
        try:
            stamp = json.loads(r.payload).get("stamp_ns", 0)
        except ValueError:
            return
        with self._lock:
            self.out.runtime_last_ns = max(self.out.runtime_last_ns, int(stamp))

    def close(self) -> None:
        self.bus.close()


def run_fault_job(
    plan: Path,
    case: FaultCase,
    workdir: Path,
    speed: float = SPEED,
    timeout_s: float = 60.0,
    seed: int | None = 2,
    extra_args: tuple[str, ...] = (),
) -> FaultOutcome:
    """One dry run with one injected fault; every process it started is gone when it returns."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / "job.mcap"
    ep = launch.free_endpoint()
    args = [sys.executable, "-m", "cellrt.cli", "dry-run", str(plan), "--log", str(log_path), "--speed", str(speed),
            "--bus", ep, *extra_args]
    if seed is not None:
        args += ["--seed", str(seed)]
    out_f = open(workdir / "stdout.txt", "w+b")  # noqa: SIM115 - closed below
    err_f = open(workdir / "stderr.txt", "w+b")  # noqa: SIM115
    proc = subprocess.Popen(args, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=out_f, stderr=err_f,
                            start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    parent = psutil.Process(proc.pid)
    seen: dict[int, psutil.Process] = {}  # every descendant ever seen, to stop them whatever happens
    roles: dict[str, psutil.Process] = {}
    signal_ns: list[int] = []
    probe: _Probe | None = None

    child_logs: set[str] = set()  # dry-run's folder of its children's output (it removes it, unless killed)

    def scan() -> None:
        with contextlib.suppress(psutil.Error):
            for ch in parent.children(recursive=True):
                if ch.pid not in seen:
                    seen[ch.pid] = ch
                    r = role_of(ch)
                    if r:
                        roles[r] = ch
                    with contextlib.suppress(OSError):
                        out_path = Path(os.readlink(f"/proc/{ch.pid}/fd/1"))
                        if out_path.parent.name.startswith("cellrt-dry-run-"):
                            child_logs.add(str(out_path.parent))

    def fire() -> None:
        victim = case.victim
        if victim != "runtime" and victim not in roles:
            scan()
        target = proc.pid if victim == "runtime" else roles[victim].pid
        signal_ns.append(time.time_ns())
        os.kill(target, case.sig)
        if case.resume_after_s is not None:
            threading.Timer(case.resume_after_s, _cont, args=(target,)).start()

    try:
        _wait_port(ep, proc, 20.0)
        cell_id = "cell1"
        probe = _Probe(ep, cell_id, case, fire)
        # The children exist before the runtime's first transition (the fake cell is up by then).
        if not probe.started.wait(30.0) and proc.poll() is None:
            raise RuntimeError("the runtime never published a transition")
        scan()
        if case.victim == "runtime" and case.sig == signal.SIGKILL:
            # Its children stop by themselves when their lifelines end; whatever is left is stopped in order.
            if not probe.fired.wait(timeout_s):
                raise RuntimeError(f"{case.name}: never saw {case.state} in cycle {case.cycle}")
            proc.wait(timeout=10)
            time.sleep(1.0)  # what the recorder still gets after the kill
            order = [roles[r] for r in CELL_NODES if r in roles]
            stop_processes(order)
            stop_processes([roles[r] for r in ("recorder",) if r in roles], grace_s=20.0)
            stop_processes([roles[r] for r in ("router",) if r in roles])
        else:
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                pass
    finally:
        if probe is not None:
            probe.close()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        left = [p for p in seen.values() if _alive(p)]
        stop_processes(left, grace_s=5.0)
        if case.victim == "runtime" and case.sig == signal.SIGKILL:  # it could not remove its children's output
            for d in child_logs:
                shutil.rmtree(d, ignore_errors=True)
        out_f.seek(0)
        err_f.seek(0)
        stdout, stderr = out_f.read().decode(errors="replace"), err_f.read().decode(errors="replace")
        out_f.close()
        err_f.close()
    res = probe.out if probe is not None else FaultOutcome(case, None, "", "", log_path, None)
    res.returncode = proc.returncode
    res.stdout, res.stderr = stdout, stderr
    res.log_path = log_path
    res.signal_ns = signal_ns[0] if signal_ns else None
    res.children = {r: p.pid for r, p in roles.items()}
    res.left_over = [f"{role_of(p) or p.pid}" for p in left]
    res.log, res.log_state = read_log(log_path)
    return res


def _cont(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGCONT)


def _alive(p: psutil.Process) -> bool:
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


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


def launcher_signal_job(plan: Path, sig: int, workdir: Path, state: str = "stream", timeout_s: float = 60.0,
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
        _wait_port(ep, proc, 60.0)
        probe = _Probe(ep, "cell1", FaultCase("runtime", sig, state, 1), lambda: fired.set())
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
        left = [p for p in seen.values() if _alive(p)]
    finally:
        if probe is not None:
            probe.close()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        stop_processes([p for p in seen.values() if _alive(p)], grace_s=5.0)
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
        _wait_port(ep, proc, 60.0)
        probe = _Probe(ep, "cell1", FaultCase(None), lambda: None)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=timeout_s)
    finally:
        with contextlib.suppress(psutil.Error):
            seen = parent.children(recursive=True)
        if probe is not None:
            probe.close()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=15)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        stop_processes([p for p in seen if _alive(p)], grace_s=5.0)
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
        case = FaultCase("runtime", signal.SIGKILL, "stream", 1, delay_s=0.3)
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
