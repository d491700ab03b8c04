"""A whole job on the fake cell: router, recorder and fake cell as processes, the runtime here.

Everything the inputs can be checked for is checked before any process starts
(plan, twin file, plant parameters, the MPC's feasibility), so bad input is
exit 2 with nothing started. Afterwards the children are stopped in order
(fake cell, then the recorder, which closes the log, then the router), also on
Ctrl-C and on any fault.
"""

from __future__ import annotations

import logging
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from cellrt import plan as planlib
from cellrt.bus import Bus, BusConfig
from cellrt.errors import BadInput, CellrtError
from cellrt.launch import ProcessGroup
from cellrt.recorder import default_log_path

log = logging.getLogger("cellrt.dryrun")


@dataclass
class DryRunOptions:
    plan: str
    log: str | None = None
    adapt: bool | None = None
    seed: int | None = None
    speed: float = 0.0
    endpoint: str | None = None
    quiet: bool = False
    log_dir: str = "logs"


@dataclass
class Prepared:
    plan: planlib.Plan
    twin: object
    twin_hash: str
    plant: dict
    seed: int


def prepare(opts: DryRunOptions) -> Prepared:
    """Load and check every input; raises BadInput (exit 2) before anything starts."""
    from cellrt.runtime import check_twin_fits, make_mpc
    from cellrt.twin import twinfile
    from fakes.plant import PlantParams

    plan = planlib.load(opts.plan)
    if plan.job.kind != "mpc":
        raise BadInput(f"{plan.path}: job.kind", "dry-run runs closed-loop (mpc) jobs; a sequence plan is for `cellrt doe --simulate`")
    twin_path = plan.twin_path
    twin = twinfile.load(twin_path)
    check_twin_fits(plan, twin, str(twin_path))
    fake = dict(plan.fake)
    seed = int(opts.seed if opts.seed is not None else fake.pop("seed", 0))
    fake.pop("seed", None)
    PlantParams.from_dict(fake, f"{plan.path}: fake")
    mpc = make_mpc(plan, twin)
    mpc.raise_if_infeasible(None)  # an envelope the planner cannot meet is the plan's fault: exit 2
    return Prepared(plan, twin, twinfile.file_hash(twin_path), fake, seed)


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def dry_run(opts: DryRunOptions) -> int:
    code, result, log_path, wall = run_job(opts)
    if result is not None:
        _summary(result, log_path, wall)
    return code


def run_job(opts: DryRunOptions):
    """The whole dry run; returns (exit code, JobResult or None, log path, wall seconds)."""
    from cellrt.runtime import Runtime
    from fakes.cell import FakeCellConfig, start, start_router

    t_start = time.monotonic()
    prep = prepare(opts)
    plan = prep.plan
    log_path = Path(opts.log) if opts.log else default_log_path(plan.job.name, opts.log_dir)
    endpoint = opts.endpoint or _free_endpoint()
    cell_id = plan.job.cell_id
    say = (lambda line: None) if opts.quiet else (lambda line: sys.stderr.write(f"[{time.monotonic() - t_start:6.1f}s] {line}\n"))
    child_logs = Path(tempfile.mkdtemp(prefix="cellrt-dry-run-"))
    result = None
    with ProcessGroup(child_logs) as group:
        try:
            start_router(group, endpoint)
            recorder = group.start_cellrt("recorder", "record", "--bus", endpoint, "--cell-id", cell_id, "--out", str(log_path))
            start(group, FakeCellConfig(endpoint, cell_id, prep.plant, prep.seed, 0, opts.speed,
                                        (plan.envelope.z_min_mm, plan.envelope.z_max_mm)))
            say(f"fake cell up on {endpoint}; recording to {log_path}")
            with Bus(BusConfig.client(endpoint), cell_id, "runtime") as bus:
                rt = Runtime(plan, prep.twin, bus, adapt=opts.adapt, twin_hash=prep.twin_hash, progress=say)
                say(f"job {rt.job_id}: {plan.job.name}, adaptation {'on' if rt.adapt else 'off'}, seed {prep.seed}")
                try:
                    result = rt.run()
                except KeyboardInterrupt:
                    result = rt.result
                    say("interrupted: arm stopped, closing the log")
                time.sleep(0.3)  # let the last records reach the recorder
        finally:
            group.stop([c.name for c in group.children if c.name not in ("recorder", "router")])
            group.stop(["recorder"], grace_s=20.0)
            group.stop(["router"])
    if recorder.proc.returncode not in (0, None):
        raise CellrtError(f"the recorder failed (exit {recorder.proc.returncode}); its output is in {child_logs}")
    wall = time.monotonic() - t_start
    if result is None:
        return 1, None, log_path, wall
    return (0 if result.outcome == "done" else 1), result, log_path, wall


def _summary(result, log_path: Path, wall_s: float) -> None:
    out = sys.stdout
    cycles = [c for c in result.cycles if c.index > 0]
    out.write(f"job {result.job_id}: {result.outcome}" + (f" ({result.fault})" if result.fault else "") + "\n")
    out.write(f"{'cycle':>5}  {'max |x - r| mm':>14}  {'RLS':>4}  {'solve ms':>8}\n")
    for c in result.cycles:
        out.write(f"{c.index:>5}  {c.max_error_mm:>14.2f}  {'yes' if c.rls_updated else '':>4}  {c.solve_ms:>8.2f}\n")
    fin = result.final_max_error_mm
    out.write(f"final max error: {fin:.2f} mm after {len(cycles)} cycles; wall {wall_s:.1f} s\n" if fin is not None else "")
    times = ", ".join(f"{k} {v:.2f}s" for k, v in sorted(result.state_times_s.items(), key=lambda kv: -kv[1]) if v > 0.005)
    out.write(f"time per state: {times}\n")
    out.write(f"log: {log_path}\n")
    out.flush()
