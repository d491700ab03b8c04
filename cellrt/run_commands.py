"""`cellrt run PLAN --cell plans/cell.toml`: the same job as a dry run, on the real cell.

Order, so that bad input moves nothing and a missing device is one clear line:
1. the plan and twin (as `cellrt dry-run` checks them) and the cell file: bad input is exit 2;
2. a bus router (unless --bus names a running one) and the recorder;
3. preflight: each real driver (drivers/run.py) connects to its device before it joins the bus, within
   the cell file's deadlines; a driver that cannot (wrong address, device off, a controller that never
   answers, a Vicon that sends no frames or not our subject) exits with the reason, and we report it
   naming the device (exit 1) without starting the job;
4. the runtime runs the job; the children are stopped in order afterwards, also on Ctrl-C or a fault.
The order is the dry run's (cellrt/orchestration.py); only the devices' processes differ.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from cellrt.cell_preflight import check_cell as _check_cell


def register(sub) -> None:
    p = sub.add_parser("run", help="run a job on the real cell (the devices in the cell file)")
    p.add_argument("plan", help="job plan")
    p.add_argument("--cell", required=True, metavar="FILE", help="the cell file (plans/cell.toml)")
    p.add_argument("--log", metavar="FILE", help="the MCAP log (default logs/<job>-<time>.mcap)")
    p.add_argument("--no-adapt", action="store_true", help="keep B fixed (no RLS update)")
    p.add_argument("--bus", metavar="ENDPOINT", help="a running router to use (default: start one on a free loopback port, "
                   "with fresh credentials)")
    p.add_argument("--bus-config", metavar="FILE", help="the cell's bus config (TLS, mTLS, access control; docs/security.md)")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    p.add_argument("--twin", metavar="FILE", help="use this twin file instead of the plan's (checked the same way)")
    from cellrt.cli.job_commands import add_campaign_args

    add_campaign_args(p)
    p.set_defaults(handler="cellrt.run_commands:run_main")


def run_main(args: argparse.Namespace) -> int:
    from cellrt.cli.job_commands import campaign_options

    opts = campaign_options(args, args.plan)
    if opts is not None:  # a sequence plan: the campaign on the cell, the operator loads each coupon
        from cellrt.campaign_run import main

        opts.cell, opts.devices = args.cell, "cell"
        return main(opts)
    return run(args.plan, args.cell, log=args.log, adapt=False if args.no_adapt else None, endpoint=args.bus,
               quiet=args.quiet, bus_config=args.bus_config, twin=args.twin)


def run(plan_path: str, cell_path: str, log: str | None = None, adapt: bool | None = None, endpoint: str | None = None,
        quiet: bool = False, bus_config: str | None = None, twin: str | None = None) -> int:
    from cellrt.bus import lifeline

    with lifeline.interrupt_on_signals():  # SIGTERM/SIGHUP from a service manager: as Ctrl-C
        return _run(plan_path, cell_path, log, adapt, endpoint, quiet, bus_config, twin)


def _run(plan_path: str, cell_path: str, log: str | None, adapt: bool | None, endpoint: str | None,
         quiet: bool, bus_config: str | None = None, twin: str | None = None) -> int:
    from cellrt import verdict
    from cellrt.bus.cellbus import CellBus
    from cellrt.cell_preflight import start_drivers
    from cellrt.dryrun import DryRunOptions, prepare
    from cellrt.logs import logtarget
    from cellrt.logs.recorder import job_identity
    from cellrt.orchestration import Launch, drive, job_processes, log_size, print_summary, recorder_job_args
    from cellrt.progress import Display
    from cellrt.runtime import Runtime
    from drivers import cellfile

    t_start = time.monotonic()
    prep = prepare(DryRunOptions(plan=plan_path, twin=twin))
    cell = cellfile.load(cell_path)
    _check_cell(prep.plan, cell)
    plan = prep.plan
    cell_id = plan.job.cell_id
    job_id, default_log = job_identity(plan.job.name, "logs")  # one clock reading: the log is named after the job
    log_path = Path(log) if log else default_log
    logtarget.check(log_path, logtarget.job_bytes(plan.job.max_cycles, log_size(plan.twin_path)), "--log" if log else "log")
    display = Display(quiet, t0=t_start)
    say = display.say
    bus_file = bus_config or cell.bus_config
    joined = endpoint is not None and bus_file is None
    cell_bus = CellBus.join(cell_id, endpoint) if joined else CellBus.open(cell_id, endpoint, bus_file)

    def devices(group, child_logs: Path, recorder) -> str:  # noqa: ANN001
        start_drivers(group, cell_bus, cell_id, cell, cell_path, say)
        return cell.text

    launch = Launch(cell_bus, cell_id, plan.job.name, "run", log_path, devices, recorder_job_args(plan, job_id),
                    bus_file=bus_file, with_router=not joined, temp_prefix="cellrt-run-", before_stop=display.close)
    with job_processes(launch) as running:
        say(f"devices connected; recording to {log_path}")
        result = drive(
            cell_bus.config("runtime"), cell_id, say,
            lambda bus: Runtime(plan, prep.twin, bus, adapt=adapt, twin_hash=prep.twin_hash, progress=say, job_id=job_id,
                                cell_file=running.cell_text, options={"devices": "cell", "cell_file": str(cell_path)},
                                event=display.event, live=display.live),
            entry=running.entry,
        )
    print_summary(result, log_path, time.monotonic() - t_start)
    return verdict.exit_code(result.verdict, result.outcome)
