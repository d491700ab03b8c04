"""Does a stop reach the controller? A protocol-level job whose fake UR freezes its state stream mid-pass.

The harness (also used by tests/faults/test_fault_failsafe.py): a router, the fake world and the
protocol fakes (fakes/protocol_cell.py) are started here; `cellrt run PLAN --cell FILE` runs the job
with the real drivers (ur_rtde, the Vicon SDK) against them. A probe on the bus watches the runtime's
transitions; once the runtime is `delay_s` into the forward pass of cycle 1 the fake controller is
told to `freeze`: it stops sending state and ignores everything on RTDE, while the ur_rtde child
is busy streaming. The first Fault after that (the arm's monitor: a frozen stream; or the runtime:
the pass failed on stale state) is "the fault"; the fake controller logs the wall time and channel (rtde, script, dashboard) of every
stop it receives. The figure is the time from the fault to the first stop the controller received
after the freeze. The fake stays frozen until the job has ended: a stop that only arrives when
the cell is torn down shows up as a late stop, or none.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from cellrt import launch, topics
from cellrt import messages as m
from cellrt.logs.logread import LogState, iter_log
from cellrt.machine import State

ROOT = Path(__file__).resolve().parents[2]
PLAN = ROOT / "plans" / "large-deformation.toml"


@dataclass
class StopOutcome:
    returncode: int | None
    output: str
    log_path: Path
    freeze_ns: int | None = None
    fault_ns: int | None = None  # the first Fault after the freeze (the arm's or the runtime's), as logged
    stops: list[tuple[float, str]] = field(default_factory=list)  # (wall s, channel) at the controller
    faults: list[dict] = field(default_factory=list)

    @property
    def first_stop(self) -> tuple[float, str] | None:
        if self.freeze_ns is None:
            return None
        after = [s for s in self.stops if s[0] * 1e9 >= self.freeze_ns]
        return min(after) if after else None

    @property
    def stop_ms(self) -> float | None:
        """From the arm's fault to the first stop the controller received."""
        s = self.first_stop
        if s is None or self.fault_ns is None:
            return None
        return (s[0] * 1e9 - self.fault_ns) / 1e6

    def describe(self) -> str:
        return (f"rc {self.returncode}, freeze {self.freeze_ns}, fault {self.fault_ns}, stops {self.stops}, "
                f"stop_ms {self.stop_ms}, faults {self.faults}, output {self.output[-2500:]!r}")


def frozen_mid_pass(workdir: Path, delay_s: float = 0.15, timeout_s: float = 90.0,
                    arm_options: dict | None = None) -> StopOutcome:
    """One protocol-level job with the fake UR frozen `delay_s` into the first forward pass."""
    from cellrt.bus.session import Bus, BusConfig
    from cellrt.launch import ProcessGroup, start_router
    from fakes.protocol_cell import ProtocolCellConfig, start_fakes

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    log_path = workdir / "job.mcap"
    ep = launch.free_endpoint()
    freeze_ns: list[int] = []
    with ProcessGroup(workdir) as group:
        start_router(group, ep)
        cell = start_fakes(group, ProtocolCellConfig(ep, "cell1", {}, seed=1, work_dir=workdir,
                                                             arm_options=dict(arm_options or {})))

        def freeze() -> None:
            freeze_ns.append(time.time_ns())
            cell.control("ur", "freeze")

        def on_transition(msg: m.StateTransition, key: str) -> None:
            if msg.dest == State.STREAM and msg.cycle == 1 and not freeze_ns:
                threading.Timer(delay_s, freeze).start()

        with Bus(BusConfig.client(ep), "cell1", "stopprobe") as probe:
            probe.subscribe(topics.RUNTIME_TRANSITION, m.StateTransition, on_transition)
            out_path = workdir / "run.out"
            with open(out_path, "w+b") as out:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "cellrt.cli", "run", str(PLAN), "--cell", str(cell.cell_file), "--bus", ep,
                     "--log", str(log_path), "--quiet"],
                    cwd=ROOT, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                    env=dict(os.environ, PYTHONUNBUFFERED="1"),
                )
                try:
                    proc.wait(timeout=timeout_s)
                except subprocess.TimeoutExpired:
                    proc.terminate()
                    proc.wait(timeout=20)
                out.seek(0)
                output = out.read().decode(errors="replace")
        status = json.loads(cell.control("ur", "status"))
    res = StopOutcome(proc.returncode, output, log_path, freeze_ns[0] if freeze_ns else None,
                      stops=[(float(t), str(how)) for t, how in status.get("stop_log", [])])
    if log_path.exists():
        for msg in iter_log(log_path, LogState(path=log_path)):
            if msg.type_name == "Fault":
                res.faults.append(json.loads(msg.data))
    # The first fault after the freeze, whoever saw it first: the arm's monitor (a frozen or hung stream),
    # or the runtime (the pass failed when the servo loop found its state stale).
    after = [int(f["stamp_ns"]) for f in res.faults if res.freeze_ns is not None and int(f["stamp_ns"]) >= res.freeze_ns]
    if after:
        res.fault_ns = min(after)
    return res
