"""A whole job on the fake cell: router, recorder and fake cell as processes, the runtime here.

Everything the inputs can be checked for is checked before any process starts
(plan, twin file, plant parameters, the MPC's feasibility), so bad input is
exit 2 with nothing started. Afterwards the children are stopped in order
(fake cell, then the recorder, which closes the log, then the router), also on
Ctrl-C and on any fault.
"""

from __future__ import annotations

import logging
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from cellrt import jobfile, lifeline, logtarget, verdict
from cellrt import plan as planlib
from cellrt.bus import Bus, BusConfig
from cellrt.errors import BadInput, CellrtError
from cellrt.jobfile import operator_identity
from cellrt.launch import ProcessGroup
from cellrt.progress import Display
from cellrt.recorder import default_log_path, job_identity
from cellrt.topics import DRIVERS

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


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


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
        _summary(result, log_path, wall)
    return code


def run_job(opts: DryRunOptions):
    """The whole dry run; returns (exit code, JobResult or None, log path, wall seconds)."""
    with lifeline.interrupt_on_signals():  # SIGTERM/SIGHUP from a service manager: as Ctrl-C
        return _run_job(opts)


def _run_job(opts: DryRunOptions):
    from cellrt.launch import start_router
    from cellrt.runtime import Runtime
    from fakes.cell import FakeCellConfig, start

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
    logtarget.check(log_path, logtarget.job_bytes(plan.job.max_cycles, _size(plan.twin_path)),
                    "--log" if opts.log else "log")
    # The fake strip persists next to its log, like a real strip stays in the cell across a crash.
    strip = Path(point.options["strip_state"]) if point is not None and point.options.get("strip_state") else (
        log_path.with_name(log_path.name.removesuffix(".mcap") + ".strip.npz"))
    options = {"devices": opts.devices, "seed": prep.seed, "speed": opts.speed, "strip_state": str(strip)}
    cell_id = plan.job.cell_id
    from cellrt.cellbus import CellBus

    cell_bus = CellBus.open(cell_id, opts.endpoint, opts.bus_config)
    endpoint = cell_bus.connect_endpoint
    display = Display(opts.quiet, t0=t_start)
    say = display.say
    child_logs = Path(tempfile.mkdtemp(prefix="cellrt-dry-run-"))
    result = None
    with cell_bus, ProcessGroup(child_logs) as group, jobfile.registered(
            endpoint, cell_id, plan.job.name, kind="resume" if point is not None else "dry-run", log=str(log_path),
            credentials_dir=_credentials_dir(cell_bus), bus_config=str(opts.bus_config) if opts.bus_config else None,
    ) as entry:
        try:
            start_router(group, cell_bus.endpoint, cell_bus=cell_bus)
            recorder = group.start_cellrt("recorder", "record", *cell_bus.args("recorder"), "--cell-id", cell_id,
                                          "--out", str(log_path), *recorder_job_args(plan, job_id))
            cell_text = ""
            if opts.devices == "protocol":
                from fakes.protocol_cell import ProtocolCellConfig
                from fakes.protocol_cell import start as start_protocol

                pcell = start_protocol(group, ProtocolCellConfig(endpoint, cell_id, prep.plant, prep.seed, 0, opts.speed,
                                                                 work_dir=child_logs, state_file=strip, job_id=job_id,
                                                                 cell_bus=cell_bus))
                cell_text = pcell.cell_file.read_text()
            else:
                start(group, FakeCellConfig(endpoint, cell_id, prep.plant, prep.seed, 0, opts.speed,
                                            (plan.envelope.z_min_mm, plan.envelope.z_max_mm), strip, job_id, cell_bus))
            wait_recorder(group, recorder, cell_bus.config("launcher"), cell_id)
            say(f"{opts.devices} cell up on {endpoint}; recording to {log_path}")
            result = drive(
                cell_bus.config("runtime"), cell_id, say,
                lambda bus: Runtime(plan, prep.twin, bus, adapt=opts.adapt, twin_hash=prep.twin_hash, progress=say,
                                    options=options, job_id=job_id, resume=point, confirm=_confirm(opts), cell_file=cell_text,
                                    event=display.event, live=display.live, confirm_wait_s=opts.confirm_wait_s),
                f", seed {prep.seed}", entry,
            )
        finally:
            display.close()
            stop_cell(group)
    check_recorder(recorder, log_path, child_logs)
    # The children's output is kept only to explain a failed recorder (above); left behind, one
    # directory per job would pile up in the temp dir.
    shutil.rmtree(child_logs, ignore_errors=True)
    wall = time.monotonic() - t_start
    if result is None:
        return 1, None, log_path, wall
    return verdict.exit_code(result.verdict, result.outcome), result, log_path, wall


def recorder_job_args(plan: planlib.Plan, job_id: str) -> list[str]:
    """What the recorder learns from its launcher, never from the bus: the job it records and the
    twin file to attach (docs/security.md)."""
    return ["--job-id", job_id, "--twin", str(plan.twin_path)]


def _credentials_dir(cell_bus) -> str | None:  # noqa: ANN001 - cellrt.cellbus.CellBus
    """Where the cell's per-node credentials are (the operator's among them), for `cellrt ctl`."""
    creds = getattr(cell_bus, "credentials", None)
    return str(creds.dir) if creds is not None else None


def drive(config: BusConfig, cell_id: str, say, make_runtime, detail: str = "", entry=None):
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


def wait_recorder(group: ProcessGroup, recorder, config: BusConfig, cell_id: str, timeout_s: float = 30.0) -> None:  # noqa: ANN001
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


def check_recorder(recorder, log_path: Path, child_logs: Path) -> None:
    if recorder.proc.returncode not in (0, None):
        part = log_path.with_name(log_path.name + ".part")
        kept = part if part.exists() else log_path if log_path.exists() else None
        # Point the operator at what was saved: `cellrt audit` reads a cut-off log up to its last chunk.
        saved = f"the log so far is {kept}" if kept is not None else "no log was written"
        raise CellrtError(f"the recorder failed (exit {recorder.proc.returncode}); {saved}, "
                          f"the recorder's output is in {child_logs}")


class _Confirm:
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


def _confirm(opts: DryRunOptions) -> _Confirm:
    return _Confirm(opts.accept_mismatch)


def _summary(result, log_path: Path, wall_s: float) -> None:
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
