"""One orchestration for every job a launcher runs (`cellrt dry-run`, `cellrt run`, a campaign):
what differs is which processes play the cell's devices (the fake cell, the protocol-level fakes
or the real drivers), never the order around them.

`job_processes(launch)`, in order: the bus (its credentials), the job file `cellrt ctl` finds the
job by, the router (unless the job joins a running one), the recorder, then the devices (the
launcher's `devices` callback starts them and waits until they and the recorder are up); the job
runs in the `with` body (`drive`: the runtime in this process); whatever happened, the children
are stopped in order (`stop_cell`). After a job that ended normally, a failed recorder is reported
(`check_recorder`) and the children's output, kept only to explain that, is removed.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellrt import jobfile, verdict
from cellrt.bus.session import Bus, BusConfig
from cellrt.errors import CellrtError
from cellrt.launch import Child, ProcessGroup, start_router
from cellrt.topics import DRIVERS

# (the process group, the children's output folder, the recorder) -> the cell file the devices run
# from ("" for the fake cell, whose devices have none)
StartDevices = Callable[[ProcessGroup, Path, Child], str]


@dataclass
class Launch:
    """What one launcher's job is: its bus, its log and its devices."""

    cell_bus: Any  # cellrt.bus.cellbus.CellBus
    cell_id: str
    name: str  # the job's (or campaign's) name, for the job file
    kind: str  # the job file's kind: dry-run, resume, run, campaign
    log: Path  # the recorder's output
    devices: StartDevices
    recorder_args: list[str] = field(default_factory=list)
    bus_file: str | None = None  # the cell's bus config, where one was given
    with_router: bool = True  # False: the job joins a router that runs already
    registered_log: str | None = None  # what the job file names as the log (default: `log`)
    temp_prefix: str = "cellrt-job-"
    before_stop: Callable[[], None] | None = None  # e.g. the display's close, before the children stop


@dataclass
class Session:
    """The running cell of one launch."""

    group: ProcessGroup
    entry: Any  # the job file's entry (jobfile.registered)
    recorder: Child
    child_logs: Path
    cell_text: str


@contextmanager
def job_processes(launch: Launch) -> Iterator[Session]:
    """The job's processes, up in order, stopped in order (the module doc)."""
    child_logs = Path(tempfile.mkdtemp(prefix=launch.temp_prefix))
    bus = launch.cell_bus
    with bus, ProcessGroup(child_logs) as group, jobfile.registered(
            bus.connect_endpoint, launch.cell_id, launch.name, kind=launch.kind,
            log=launch.registered_log or str(launch.log), credentials_dir=credentials_dir(bus),
            bus_config=str(launch.bus_file) if launch.bus_file else None) as entry:
        try:
            if launch.with_router:
                start_router(group, bus.endpoint, cell_bus=bus)
            recorder = group.start_cellrt("recorder", "record", *bus.args("recorder"), "--cell-id", launch.cell_id,
                                          "--out", str(launch.log), *launch.recorder_args)
            cell_text = launch.devices(group, child_logs, recorder)
            yield Session(group, entry, recorder, child_logs, cell_text)
        finally:
            if launch.before_stop is not None:
                launch.before_stop()
            stop_cell(group)
    check_recorder(recorder, launch.log, child_logs)
    shutil.rmtree(child_logs, ignore_errors=True)


def recorder_job_args(plan: Any, job_id: str) -> list[str]:
    """What the recorder learns from its launcher, never from the bus: the job it records and the
    twin file to attach (docs/security.md)."""
    return ["--job-id", job_id, "--twin", str(plan.twin_path)]


def credentials_dir(cell_bus: Any) -> str | None:
    """Where the cell's per-node credentials are (the operator's among them), for `cellrt ctl`."""
    creds = getattr(cell_bus, "credentials", None)
    return str(creds.dir) if creds is not None else None


def log_size(path: Path) -> int:
    """A file's size for the log's room estimate (0 when it cannot be read: the estimate is a floor)."""
    try:
        return path.stat().st_size
    except OSError:
        return 0


def drive(config: BusConfig, cell_id: str, say: Callable[[str], None], make_runtime: Callable[[Bus], Any],
          detail: str = "", entry: Any = None) -> Any:
    """Join the bus as the runtime, run the job; Ctrl-C still ends in a safe stop and a closed log."""
    with Bus(config, cell_id, "runtime") as bus:
        rt = make_runtime(bus)
        if entry is not None:  # `cellrt ctl` finds the job by its id from here on
            entry.update(job_id=rt.job_id)
        say(f"job {rt.job_id}: {rt.plan.job.name}, adaptation {'on' if rt.adapt else 'off'}{detail}; "
            f"tolerance {rt.plan.job.tolerance_mm:g} mm in at most {rt.plan.job.max_cycles} cycles")
        try:
            result = rt.run()
        except KeyboardInterrupt:
            result = rt.result
            say("interrupted: arm stopped, closing the log")
        time.sleep(0.3)  # let the last records reach the recorder
    r = result
    say(f"job {r.job_id}: {r.outcome}; " + verdict.describe(r.verdict, r.final_max_error_mm, r.tolerance_mm))
    return result


def wait_recorder(group: ProcessGroup, recorder: Child, config: BusConfig, cell_id: str, timeout_s: float = 30.0) -> None:
    """The recorder on the bus (it holds its token only once it records) before the runtime publishes
    anything: the job's metadata comes first and must not go past a recorder still starting."""
    deadline = time.monotonic() + timeout_s
    with Bus(config, cell_id, "launcher") as bus:
        while bus.wait_for({"recorder"}, 0.5):
            if recorder.proc.poll() is not None:
                raise CellrtError(f"the recorder exited ({recorder.proc.returncode}): {group.tail(recorder, 3)}")
            if time.monotonic() > deadline:
                raise CellrtError(f"the recorder did not come up within {timeout_s:.0f} s")


def stop_cell(group: ProcessGroup) -> None:
    """Stop a job's processes in order: the drivers first (they stop their devices while the devices
    and the bus still answer), then the rest, then the recorder (it closes the log), the router last."""
    group.stop(list(DRIVERS))
    group.stop([c.name for c in group.children if c.name not in ("recorder", "router")])
    group.stop(["recorder"], grace_s=20.0)
    group.stop(["router"])


def check_recorder(recorder: Child, log_path: Path, child_logs: Path) -> None:
    if recorder.proc.returncode not in (0, None):
        part = log_path.with_name(log_path.name + ".part")
        kept = part if part.exists() else log_path if log_path.exists() else None
        # Point the operator at what was saved: `cellrt audit` reads a cut-off log up to its last chunk.
        saved = f"the log so far is {kept}" if kept is not None else "no log was written"
        raise CellrtError(f"the recorder failed (exit {recorder.proc.returncode}); {saved}, "
                          f"the recorder's output is in {child_logs}")


def print_summary(result: Any, log_path: Path, wall_s: float) -> None:
    """The job's table on stdout: outcome, verdict, every cycle's error, the time per state, the log."""
    out = sys.stdout
    cycles = [c for c in result.cycles if c.index > 0]
    out.write(f"job {result.job_id}: {result.outcome}" + (f" ({result.fault})" if result.fault else "") + "\n")
    out.write("verdict: " + verdict.describe(result.verdict, result.final_max_error_mm, result.tolerance_mm) + "\n")
    out.write(f"{'cycle':>5}  {'max |x - r| mm':>14}  {'RLS':>4}  {'solve ms':>8}\n")
    for c in result.cycles:
        out.write(f"{c.index:>5}  {c.max_error_mm:>14.2f}  {'yes' if c.rls_updated else '':>4}  {c.solve_ms:>8.2f}\n")
    fin = result.final_max_error_mm
    out.write(f"final max error: {fin:.2f} mm after {len(cycles)} cycles; wall {wall_s:.1f} s\n" if fin is not None else "")
    times = ", ".join(f"{k} {v:.2f}s" for k, v in sorted(result.state_times_s.items(), key=lambda kv: -kv[1]) if v > 0.005)
    out.write(f"time per state: {times}\n")
    out.write(f"log: {log_path}\n")
    out.flush()
