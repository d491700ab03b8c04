"""The fault-injection harness: a real `cellrt dry-run` as a process, a probe on its bus, and one
signal to one process of the cell when the runtime enters a chosen state of a chosen cycle.

Used by the fault benchmark (cellrt/benchmarks/faults.py, whose module doc says what is timed)
and by tests/faults/. `run_fault_job` returns what the probe saw (the runtime's transitions,
faults and commands, with wall-clock stamps on one host) and the log; every process it started is
gone when it returns.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil

from cellrt import launch, topics
from cellrt import messages as m
from cellrt.logs.logread import LogState, iter_log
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


def wait_port(ep: str, proc: subprocess.Popen, timeout_s: float) -> None:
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
            if not alive(p):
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
    state: str = State.STREAM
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


class Probe:
    """A bus session beside the runtime: records what it publishes and fires the injection."""

    def __init__(self, ep: str, cell_id: str, case: FaultCase, fire) -> None:
        from cellrt.bus.session import Bus, BusConfig

        self.case = case
        self.fire = fire
        self.fired = threading.Event()
        self.started = threading.Event()
        self.out = FaultOutcome(case, None, "", "", Path(), None)
        self._lock = threading.Lock()
        # The dry run's bus admits only the identities its launcher made: listen as its viewer.
        from cellrt.bus import authority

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
    probe: Probe | None = None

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
        wait_port(ep, proc, 20.0)
        cell_id = "cell1"
        probe = Probe(ep, cell_id, case, fire)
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
        end_launcher(proc)
        left = [p for p in seen.values() if alive(p)]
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


def alive(p: psutil.Process) -> bool:
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.Error:
        return False


def end_launcher(proc: subprocess.Popen, first: int = signal.SIGTERM, grace_s: float = 15.0) -> None:
    """A dry run still running when its case is over: `first` (by default the orderly SIGTERM), then
    SIGKILL when it has not exited within `grace_s`."""
    if proc.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.kill(proc.pid, first)
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
