"""`cellrt router` (the bus hub) and `cellrt record` (the recorder process)."""

from __future__ import annotations

import argparse
import contextlib


def add_bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--bus", metavar="ENDPOINT", help="router endpoint (default tcp/127.0.0.1:7447 or $CELLRT_BUS)")
    p.add_argument("--bus-config", metavar="FILE", help="cell bus config (JSON5) for a multi-host cell")
    p.add_argument("--cell-id", default="cell1", help="the cell's id on the bus (default cell1)")


def bus_config(args: argparse.Namespace, role: str = "client", node: str | None = None):
    """--bus-config FILE; else, for a node of a cell this user's launcher runs (the cell id, and
    --bus when given, say which), that node's credentials from the cell's runtime directory; else
    a plain session on --bus (a router started without a config admits anyone)."""
    from cellrt.bus.session import BusConfig

    if getattr(args, "bus_config", None):
        return BusConfig.from_file(args.bus_config, role=role)
    if node is not None and role != "router":
        from cellrt.bus import authority

        found = authority.find_config(node, args.cell_id, args.bus or None)
        if found is not None:
            return BusConfig.from_file(found)
    return BusConfig.router(args.bus) if role == "router" else BusConfig.client(args.bus)


def register(sub) -> None:
    p = sub.add_parser("router", help="run the cell's bus hub (a zenoh router, loopback by default)")
    add_bus_args(p)
    p.set_defaults(handler="cellrt.cli.bus_commands:router_main")

    p = sub.add_parser("record", help="record everything on the cell's bus into one MCAP file")
    add_bus_args(p)
    p.add_argument("--out", metavar="FILE", help="the MCAP file (default logs/<cell-id>-<time>.mcap)")
    p.add_argument("--flush-period", type=float, default=0.5, metavar="S", help="close a chunk at least this often")
    p.add_argument("--twin", metavar="FILE", help="attach this twin file to the log (when the job's metadata names its hash)")
    p.add_argument("--job-id", default="", metavar="ID", help="only this job's metadata becomes the log's job record")
    p.add_argument("--split-jobs", metavar="DIR",
                   help="a new log per job in DIR, named after its job id (a campaign); --out holds what precedes the first job")
    p.set_defaults(handler="cellrt.cli.bus_commands:record_main")


def router_main(args: argparse.Namespace) -> int:
    from cellrt.bus.session import run_router, terminate_on_signals

    cfg = bus_config(args, role="router")
    with terminate_on_signals() as stop:
        run_router(cfg.listen[0], stop, cfg)
    return 0


DRIVERS_GONE_S = 1.5  # below the lifeline's backstop (cellrt/bus/lifeline.py: ORPHAN_EXIT_S)


def record_main(args: argparse.Namespace) -> int:
    import logging
    import sys
    from pathlib import Path

    from cellrt.bus.session import Bus, terminate_on_signals
    from cellrt.errors import BadInput
    from cellrt.logs.recorder import Recorder, default_log_path

    out = Path(args.out) if args.out else default_log_path(args.cell_id)
    bus = Bus(bus_config(args, node="recorder"), args.cell_id, "recorder")
    with terminate_on_signals() as stop:
        try:
            rec = Recorder(bus, out, flush_period_s=args.flush_period, twin=args.twin, job_id=args.job_id,
                           split_dir=args.split_jobs)
        except FileExistsError:
            raise BadInput(f"--out {out}", "a file of that name exists: a log is never written over") from None
        except OSError as e:
            raise BadInput(f"--out {out}", f"cannot create the log: {e.strerror or e}") from None
        try:
            bus.open()
        except BaseException:
            rec.sink.discard()  # nothing was recorded: leave no empty .part behind to block the name
            raise
        rec.start()
        logging.getLogger("cellrt.logs.recorder").info("recording cell %s into %s", args.cell_id, rec.sink.part)
        sys.stderr.flush()
        try:
            while not stop.wait(0.2):
                if not rec.healthy:
                    break
            # Asked to stop, or the launcher died: the drivers may still be stopping their devices.
            # Their last states belong in the log, so wait (briefly) until they have left the bus.
            if rec.healthy:
                from cellrt import topics

                with contextlib.suppress(Exception):
                    bus.wait_gone(set(topics.DRIVERS), DRIVERS_GONE_S)
        finally:
            path = rec.stop()
    if not rec.healthy and rec._error is not None:
        sys.stderr.write(f"cellrt record: error: the writer failed: {rec._error}\n")
        return 1
    sys.stderr.write(f"cellrt record: log closed: {path}\n")
    return 0
