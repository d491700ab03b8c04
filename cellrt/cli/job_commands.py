"""`cellrt dry-run`, `cellrt fake-cell up`, `cellrt ctl`, `cellrt machine --draw`."""

from __future__ import annotations

import argparse

DEFAULT_PLAN = "plans/large-deformation.toml"


def register(sub) -> None:
    from cellrt.cli.bus_commands import add_bus_args

    p = sub.add_parser("dry-run", help="run a whole job on the fake cell (separate processes, real bus)")
    p.add_argument("plan", nargs="?", default=DEFAULT_PLAN, help=f"job plan (default {DEFAULT_PLAN})")
    p.add_argument("--log", metavar="FILE", help="the MCAP log (default logs/<job>-<time>.mcap)")
    p.add_argument("--no-adapt", action="store_true", help="keep B fixed (no RLS update)")
    p.add_argument("--seed", type=int, help="fake plant seed (overrides the plan's [fake] seed)")
    p.add_argument("--speed", type=float, default=0.0, help="motion speed vs real time (0 = as fast as possible)")
    p.add_argument("--devices", choices=["fake", "protocol"], default="fake",
                   help="fake backends, or the real drivers against protocol-level fake controllers")
    p.add_argument("--bus", metavar="ENDPOINT", help="router endpoint (default: a free loopback port)")
    p.add_argument("--bus-config", metavar="FILE", help="the cell's bus config (TLS, mTLS, access control; docs/security.md)")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    p.add_argument("--twin", metavar="FILE", help="use this twin file instead of the plan's (checked the same way)")
    add_campaign_args(p)
    p.add_argument("--operator-coupons", action="store_true",
                   help="campaign: ask the operator for each coupon, as on the cell (the fake world keeps its strip)")
    p.set_defaults(handler="cellrt.cli.job_commands:dry_run_main")

    p = sub.add_parser("resume", help="continue an interrupted job from its log, or a campaign from its folder (re-syncs before any motion)")
    p.add_argument("log", metavar="LOG", help="the interrupted job's MCAP log (.mcap or .mcap.part), or a campaign folder")
    p.add_argument("--fresh-coupon", action="store_true",
                   help="campaign: the interrupted part starts again on a fresh coupon (default: it continues after a re-sync)")
    p.add_argument("--cell", metavar="FILE", help="campaign on the cell: the cell file")
    p.add_argument("--log", dest="new_log", metavar="FILE", help="the new log (default <job>-resumed-<time>.mcap)")
    p.add_argument("--speed", type=float, default=0.0, help="motion speed vs real time (0 = as fast as possible)")
    p.add_argument("--accept-mismatch", action="store_true", help="continue even if the re-sync finds the strip elsewhere")
    p.add_argument("--accept-integrity-problems", action="store_true",
                   help="resume even from a log that fails `cellrt audit`'s checks (damaged, forged, inconsistent)")
    p.add_argument("--confirm-wait", type=float, default=0.0, metavar="S",
                   help="without a terminal, wait up to S s for the operator's answer from `cellrt live --operator` "
                        "(default 0: refuse at once)")
    p.add_argument("--bus", metavar="ENDPOINT", help="router endpoint (default: a free loopback port)")
    p.add_argument("--bus-config", metavar="FILE", help="the cell's bus config (TLS, mTLS, access control; docs/security.md)")
    p.add_argument("--quiet", action="store_true", help="only the summary")
    p.set_defaults(handler="cellrt.cli.job_commands:resume_main")

    p = sub.add_parser("fake-cell", help="the fake cell (plant + fake drivers) as processes")
    fsub = p.add_subparsers(dest="fake_command", metavar="ACTION", required=True)
    up = fsub.add_parser("up", help="start a router and the fake cell; Ctrl-C stops them")
    add_bus_args(up)
    up.add_argument("--plan", help="take the cell id and [fake] plant parameters from a plan")
    up.add_argument("--seed", type=int, default=0)
    up.add_argument("--speed", type=float, default=0.0)
    up.set_defaults(handler="cellrt.cli.job_commands:fake_cell_main")

    p = sub.add_parser(
        "ctl", help="operator commands to a running job: pause, resume, abort, confirm (a coupon is loaded)",
        description="Without --bus, finds the jobs this user runs on this host (each launcher records its bus "
        "in a per-user runtime file); with several, asks which (without a terminal: lists them, exit 2).",
    )
    p.add_argument("action", choices=["pause", "resume", "abort", "confirm"])
    p.add_argument("--job", default="", help="only this job id (default: whichever job runs on the cell)")
    p.add_argument("--reason", default="", help="recorded with the request")
    add_bus_args(p)
    p.set_defaults(handler="cellrt.cli.job_commands:ctl_main", cell_id=None)

    p = sub.add_parser("machine", help="the cycle state machine")
    p.add_argument("--draw", metavar="FILE", required=True, help="render the diagram (.png/.svg/.pdf; needs graphviz)")
    p.set_defaults(handler="cellrt.cli.job_commands:machine_main")


MAX_SPEED = 1000.0


def check_speed(speed: float) -> float:
    """--speed: 0 (as fast as possible) or a factor of real time up to MAX_SPEED."""
    import math

    from cellrt.errors import BadInput

    if not math.isfinite(speed) or not 0.0 <= speed <= MAX_SPEED:
        raise BadInput("--speed", f"expected 0 (as fast as possible) or a factor of real time up to "
                       f"{MAX_SPEED:g}, got {speed:g}")
    return speed


def _check_wait(seconds: float) -> float:
    import math

    from cellrt.errors import BadInput

    if not math.isfinite(seconds) or not 0.0 <= seconds <= 3600.0:
        raise BadInput("--confirm-wait", f"expected seconds from 0 to 3600, got {seconds:g}")
    return seconds


def add_campaign_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", metavar="FOLDER", help="campaign (a sequence plan): its folder (default logs/<campaign id>/)")
    p.add_argument("--parts", type=int, metavar="N", help="campaign: run only the plan's first N parts")
    p.add_argument("--campaign-id", metavar="ID", help="campaign: its id (default <plan name>-<time>-<random>)")


def campaign_options(args: argparse.Namespace, plan_path: str):
    """The campaign a sequence plan asks for; None for a closed-loop plan (one job)."""
    from cellrt import plan as planlib
    from cellrt.errors import BadInput

    plan = planlib.load(plan_path)
    campaign_only = [f for f in ("out", "parts", "campaign_id") if getattr(args, f, None) is not None]
    if plan.job.kind != "sequence":
        if campaign_only or getattr(args, "operator_coupons", False):
            flag = "--" + (campaign_only[0].replace("_", "-") if campaign_only else "operator-coupons")
            raise BadInput(flag, f"only for a campaign (a sequence plan); {plan_path} is a closed-loop job")
        return None
    from cellrt.campaign_run import CampaignOptions

    if getattr(args, "log", None):
        raise BadInput("--log", "a campaign writes a folder of logs, one per part: use --out FOLDER")
    if getattr(args, "twin", None) or getattr(args, "no_adapt", False):
        raise BadInput("--twin" if args.twin else "--no-adapt", "a campaign runs open loop: it uses no twin")
    return CampaignOptions(plan=plan_path, folder=args.out, campaign_id=args.campaign_id, parts=args.parts,
                           seed=getattr(args, "seed", None), speed=getattr(args, "speed", 0.0), endpoint=args.bus,
                           bus_config=getattr(args, "bus_config", None), quiet=args.quiet, devices=getattr(args, "devices", "fake"),
                           operator_coupons=getattr(args, "operator_coupons", False), loaded_plan=plan)


def dry_run_main(args: argparse.Namespace) -> int:
    from cellrt.dryrun import DryRunOptions, dry_run

    check_speed(args.speed)
    opts = campaign_options(args, args.plan)
    if opts is not None:
        from cellrt.campaign_run import main

        return main(opts)
    return dry_run(
        DryRunOptions(
            plan=args.plan,
            log=args.log,
            adapt=False if args.no_adapt else None,
            seed=args.seed,
            speed=args.speed,
            endpoint=args.bus,
            quiet=args.quiet,
            devices=args.devices,
            bus_config=args.bus_config,
            twin=args.twin,
        )
    )


def resume_main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cellrt.dryrun import DryRunOptions, dry_run
    from cellrt.errors import BadInput

    check_speed(args.speed)
    if Path(args.log).is_dir():
        from cellrt.campaign_run import CampaignOptions, main

        if args.new_log:
            raise BadInput("--log", "a campaign continues in its own folder")
        return main(CampaignOptions(resume=args.log, speed=args.speed, endpoint=args.bus, bus_config=args.bus_config,
                                    quiet=args.quiet,
                                    fresh_coupon=args.fresh_coupon, accept_mismatch=args.accept_mismatch,
                                    cell=args.cell))
    if args.fresh_coupon or args.cell:
        raise BadInput("--fresh-coupon" if args.fresh_coupon else "--cell", "only for a campaign folder")

    return dry_run(
        DryRunOptions(
            plan="", log=args.new_log, speed=args.speed, endpoint=args.bus, quiet=args.quiet, bus_config=args.bus_config,
            resume_log=args.log, accept_mismatch=args.accept_mismatch,
            accept_integrity_problems=args.accept_integrity_problems, confirm_wait_s=_check_wait(args.confirm_wait),
        )
    )


def fake_cell_main(args: argparse.Namespace) -> int:
    import tempfile
    from pathlib import Path

    from cellrt.bus.session import default_endpoint
    from fakes.cell import up

    check_speed(args.speed)
    return up(None if args.bus_config else (args.bus or default_endpoint()), args.cell_id, args.plan, args.seed,
              args.speed, Path(tempfile.mkdtemp(prefix="cellrt-fake-")), bus_config=args.bus_config)


def ctl_main(args: argparse.Namespace) -> int:
    import os
    import sys
    import time

    from cellrt import messages as m
    from cellrt import topics
    from cellrt.bus.session import Bus, BusError
    from cellrt.cli.bus_commands import bus_config
    from cellrt.errors import CellrtError
    from cellrt.jobfile import operator_identity

    where = ""
    if not args.bus and not args.bus_config and not os.environ.get("CELLRT_BUS"):
        found = _find_job(args.job)
        if found is None:
            return 2
        args.bus, where = found.endpoint, f" ({found.label()})"
        args.bus_config = found.data.get("bus_config") or None
        args.cell_id = args.cell_id or found.cell_id
        args.job = args.job or str(found.data.get("job_id") or "")
    cell_id = args.cell_id = args.cell_id or "cell1"
    # The operator's identity: --bus-config, else the running cell's own credentials (found in this
    # user's runtime directory: docs/security.md), else a plain session (a router without auth).
    bus = Bus(bus_config(args, node=topics.OPERATOR), cell_id, topics.OPERATOR)
    try:
        bus.open()
    except BusError as e:
        raise CellrtError(f"{e}{where}") from None
    with bus:
        if topics.RUNTIME not in bus.alive_nodes():
            sys.stderr.write(f"cellrt ctl: no job is running on cell {cell_id}{where}\n")
            return 1
        bus.publish(topics.OPERATOR_REQUEST, m.Operator(action=args.action, job_id=args.job, reason=args.reason,
                                                        who=operator_identity(), via="ctl"))
        time.sleep(0.2)  # let the sample leave before the session closes
    sys.stderr.write(f"cellrt ctl: {args.action} sent to cell {cell_id}{where}\n")
    return 0


def _find_job(job_id: str):
    """The one running job of this user (or the one with this id); asks at a terminal when several run.
    None after saying why (exit 2: the command cannot tell where to send)."""
    import sys

    from cellrt import jobfile

    jobs = jobfile.running()
    if job_id:
        jobs = [j for j in jobs if j.data.get("job_id") == job_id] or jobs
    if len(jobs) == 1:
        return jobs[0]
    if not jobs:
        sys.stderr.write(f"cellrt ctl: error: no running job found in {jobfile.runtime_dir()} "
                         "(start one, or name its bus with --bus)\n")
        return None
    listing = "".join(f"  {i}. {j.label()}\n" for i, j in enumerate(jobs, 1))
    if not sys.stdin.isatty():
        sys.stderr.write(f"cellrt ctl: error: {len(jobs)} jobs are running; name one with --job ID or --bus:\n{listing}")
        return None
    sys.stderr.write(f"{len(jobs)} jobs are running:\n{listing}which one? [1-{len(jobs)}] ")
    sys.stderr.flush()
    answer = sys.stdin.readline().strip()
    if not answer.isdigit() or not 1 <= int(answer) <= len(jobs):
        sys.stderr.write(f"cellrt ctl: error: {answer!r} is not one of 1-{len(jobs)}\n")
        return None
    return jobs[int(answer) - 1]


def machine_main(args: argparse.Namespace) -> int:
    import sys

    from cellrt.machine import draw

    path = draw(args.draw)
    sys.stderr.write(f"cellrt machine: diagram written to {path}\n")
    return 0
