"""A whole job on the fake cell: router, recorder and fake cell as processes, the runtime here
(the order around them is cellrt/orchestration.py's, the same as `cellrt run`'s).

Everything the inputs can be checked for is checked before any process starts
(plan, twin file, plant parameters, the MPC's feasibility), so bad input is
exit 2 with nothing started. Afterwards the children are stopped in order
(fake cell, then the recorder, which closes the log, then the router), also on
Ctrl-C and on any fault.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cellrt import plan as planlib
from cellrt import verdict
from cellrt.bus import lifeline
from cellrt.errors import BadInput
from cellrt.jobfile import operator_identity
from cellrt.launch import Child, ProcessGroup
from cellrt.logs import logtarget
from cellrt.logs.recorder import default_log_path, job_identity
from cellrt.orchestration import (
    Launch,
    drive,
    job_processes,
    log_size,
    print_summary,
    recorder_job_args,
    wait_recorder,
)
from cellrt.progress import Display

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
    devices: str = "fake"  # fake backends, or "protocol": real drivers against the protocol-level fakes
    resume_log: str | None = None  # continue the interrupted job of this log
    accept_mismatch: bool = False  # resume even if the re-sync finds the strip elsewhere
    accept_integrity_problems: bool = False  # resume from a log that fails the audit's checks
    bus_config: str | None = None  # a cell file (TLS, mTLS, ACL); default: a loopback bus with fresh credentials
    confirm_wait_s: float = 0.0  # no terminal: how long to wait for an answer over the bus (cellrt live)
    twin: str | None = None  # this twin file instead of the plan's (checked the same way)


@dataclass
class Prepared:
    plan: planlib.Plan
    twin: object
    twin_hash: str
    plant: dict
    seed: int
    resume: object = None  # cellrt.resume.ResumePoint


def prepare(opts: DryRunOptions) -> Prepared:
    """Load and check every input; raises BadInput (exit 2) before anything starts."""
    from cellrt.cycle.controller import check_twin_fits, make_mpc
    from cellrt.planning import MpcInfeasible
    from cellrt.twin import twinfile
    from fakes.plant import PlantParams

    point = None
    if opts.resume_log:
        from cellrt import resume

        point = resume.read(opts.resume_log, opts.accept_integrity_problems)
        job = point.job
        # The plan the job ran with, from the log (never re-read from a file that may have changed).
        plan = planlib.loads(job.plan_toml, f"{opts.resume_log}: plan")
        plan.text, plan.path = job.plan_toml, str(opts.resume_log)
        plan.job.twin = job.twin_path
        if opts.seed is None and "seed" in point.options:
            opts.seed = int(point.options["seed"])
        if opts.adapt is None:
            opts.adapt = job.adapt
    else:
        plan = planlib.load(opts.plan)
        if opts.twin:
            # Absolute, so that it is not read relative to the plan's folder (Plan.twin_path).
            plan.job.twin = str(Path(opts.twin).resolve())
    if plan.job.kind != "mpc":
        raise BadInput(f"{plan.path}: job.kind", "a sequence plan runs as a campaign (`cellrt dry-run PLAN`, "
                       "`cellrt resume FOLDER`), not as one job")
    twin_path = plan.twin_path
    twin = twinfile.load(twin_path)
    check_twin_fits(plan, twin, str(twin_path))
    fake = dict(plan.fake)
    seed = opts.seed if opts.seed is not None else fake.pop("seed", 0)
    fake.pop("seed", None)
    # The seed is checked before anything starts: the fake world would only fail on it after the
    # processes are up.
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        where = "--seed" if opts.seed is not None else f"{plan.path}: fake.seed"
        raise BadInput(where, f"expected an integer >= 0, got {seed!r}")
    PlantParams.from_dict(fake, f"{plan.path}: fake")
    try:
        mpc = make_mpc(plan, twin)
        mpc.raise_if_infeasible(None)  # an envelope the planner cannot meet is the plan's fault: exit 2
    except MpcInfeasible as e:  # its message named neither the plan file nor the keys: name both
        raise BadInput(f"{plan.path}: {_plan_keys(e.conflicts)}", str(e)) from None
    except BadInput as e:  # the planner's own checks say "mpc.<field>": add the plan file
        raise BadInput(f"{plan.path}: {e.where}", e.problem) from None
    twin_hash = twinfile.file_hash(twin_path)
    if point is not None and point.job.twin_hash and point.job.twin_hash != twin_hash:
        raise BadInput(str(twin_path), f"has changed since the job ran (hash {twin_hash[:12]}, the log says {point.job.twin_hash[:12]})")
    return Prepared(plan, twin, twin_hash, fake, seed, point)


def _plan_keys(conflicts: tuple[str, ...]) -> str:
    """The plan keys behind the MPC's conflicting constraint groups (h2, z(0) = 0, has no key)."""
    from cellrt import planning as mpc

    keys = {
        mpc.ENVELOPE: "envelope",
        mpc.G2: "mpc.end_margin_mm",
        mpc.BOX: "mpc.coeff_min_mm/coeff_max_mm",
        mpc.CHANGE: "mpc.max_change_mm",
    }
    named = [keys[c] for c in keys if c in conflicts]
    return ", ".join(named) or "mpc"


def dry_run(opts: DryRunOptions) -> int:
    code, result, log_path, wall = run_job(opts)
    if result is not None:
        print_summary(result, log_path, wall)
    return code


def run_job(opts: DryRunOptions):
    """The whole dry run; returns (exit code, JobResult or None, log path, wall seconds)."""
    with lifeline.interrupt_on_signals():  # SIGTERM/SIGHUP from a service manager: as Ctrl-C
        return _run_job(opts)


def _run_job(opts: DryRunOptions):
    from cellrt.bus.cellbus import CellBus
    from cellrt.runtime import Runtime

    t_start = time.monotonic()
    prep = prepare(opts)
    plan = prep.plan
    point = prep.resume
    # One clock reading names the job and its log; a resumed job keeps its id, its log is a new file.
    job_id, default_log = job_identity(plan.job.name, opts.log_dir)
    if point is not None:
        job_id = point.job.job_id
        default_log = default_log_path(f"{plan.job.name}-resumed", str(point.log.parent))
    log_path = Path(opts.log) if opts.log else default_log
    logtarget.check(log_path, logtarget.job_bytes(plan.job.max_cycles, log_size(plan.twin_path)),
                    "--log" if opts.log else "log")
    # The fake strip persists next to its log, like a real strip stays in the cell across a crash.
    strip = Path(point.options["strip_state"]) if point is not None and point.options.get("strip_state") else (
        log_path.with_name(log_path.name.removesuffix(".mcap") + ".strip.npz"))
    options = {"devices": opts.devices, "seed": prep.seed, "speed": opts.speed, "strip_state": str(strip)}
    cell_id = plan.job.cell_id
    cell_bus = CellBus.open(cell_id, opts.endpoint, opts.bus_config)
    display = Display(opts.quiet, t0=t_start)
    say = display.say

    def devices(group: ProcessGroup, child_logs: Path, recorder: Child) -> str:
        text = start_fakes(group, cell_bus, cell_id, opts.devices, prep.plant, prep.seed, 0, opts.speed,
                           (plan.envelope.z_min_mm, plan.envelope.z_max_mm), strip, job_id, child_logs)
        wait_recorder(group, recorder, cell_bus.config("launcher"), cell_id)
        return text

    launch = Launch(cell_bus, cell_id, plan.job.name, "resume" if point is not None else "dry-run", log_path, devices,
                    recorder_job_args(plan, job_id), bus_file=opts.bus_config, temp_prefix="cellrt-dry-run-",
                    before_stop=display.close)
    with job_processes(launch) as cell:
        say(f"{opts.devices} cell up on {cell_bus.connect_endpoint}; recording to {log_path}")
        result = drive(
            cell_bus.config("runtime"), cell_id, say,
            lambda bus: Runtime(plan, prep.twin, bus, adapt=opts.adapt, twin_hash=prep.twin_hash, progress=say,
                                options=options, job_id=job_id, resume=point, confirm=_confirm(opts),
                                cell_file=cell.cell_text, event=display.event, live=display.live,
                                confirm_wait_s=opts.confirm_wait_s),
            f", seed {prep.seed}", cell.entry,
        )
    wall = time.monotonic() - t_start
    return verdict.exit_code(result.verdict, result.outcome), result, log_path, wall


def start_fakes(group: ProcessGroup, cell_bus, cell_id: str, devices: str, plant: dict, seed: int, coupon: int,  # noqa: ANN001
                speed: float, envelope_mm: tuple[float, float], strip: Path, job_id: str, work_dir: Path) -> str:
    """The fake cell's devices: the fake backends, or (devices "protocol") the real drivers against the
    protocol-level fakes; returns the cell file those drivers run from ("" for the fake backends)."""
    endpoint = cell_bus.connect_endpoint
    if devices == "protocol":
        from fakes.protocol_cell import ProtocolCellConfig
        from fakes.protocol_cell import start as start_protocol

        pcell = start_protocol(group, ProtocolCellConfig(endpoint, cell_id, plant, seed, coupon, speed, work_dir=work_dir,
                                                         state_file=strip, job_id=job_id, cell_bus=cell_bus))
        return pcell.cell_file.read_text()
    from fakes.cell import FakeCellConfig, start

    start(group, FakeCellConfig(endpoint, cell_id, plant, seed, coupon, speed, envelope_mm, strip, job_id, cell_bus))
    return ""


class OperatorConfirm:
    """Ask the operator at a terminal; without one, only --accept-mismatch says yes. Who answered and
    how (`who`, `via`, `how`) goes into the job's log with the answer."""

    def __init__(self, accept: bool) -> None:
        self.accept = accept
        self.who = operator_identity()
        self.via = "terminal"
        self.how = ""
        # False: nobody here to ask, so the runtime may ask over the bus instead.
        self.interactive = accept or sys.stdin.isatty()

    def __call__(self, question: str) -> bool:
        if self.accept:
            self.via, self.how = "command line", "--accept-mismatch"
            return True
        if not sys.stdin.isatty():
            self.via, self.who, self.how = "none", "", "no terminal to ask: refused"
            return False
        sys.stderr.write(f"{question} [y/N] ")
        sys.stderr.flush()
        yes = sys.stdin.readline().strip().lower() in ("y", "yes")
        self.how = "answered at the terminal"
        return yes


def _confirm(opts: DryRunOptions) -> OperatorConfirm:
    return OperatorConfirm(opts.accept_mismatch)
