"""`cellrt audit`, `cellrt replay`, `cellrt export`, `cellrt live`: what a log says, and the live view.

Registering imports nothing heavy: matplotlib (the report), the twin and the MPC (replay),
and foxglove-sdk (live) are imported by the handlers that need them.
"""

from __future__ import annotations

import argparse
import json
import sys


def register(sub) -> None:
    p = sub.add_parser("audit", help="summarise a job's log and check its integrity (complete, states, envelope, gaps)")
    p.add_argument("log", metavar="LOG", help="an MCAP log (a cut-off .mcap.part is read up to its last complete chunk), "
                   "or a campaign folder (parts done, refused, faulted, missing; every part's log audited)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--report", metavar="DIR", help="also write a self-contained HTML report with figures into DIR")
    p.set_defaults(handler="cellrt.cli.audit_commands:audit_main")

    p = sub.add_parser("replay", help="re-run the twin and the MPC on a log's measurements and compare the decisions")
    p.add_argument("log", metavar="LOG")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--twin", metavar="TWIN", help="the twin file (default: the job's twin_path, else the copy attached to the log)")
    p.add_argument("--tol", type=float, default=1e-9, metavar="MM", help="largest difference counted as identical (default 1e-9 mm)")
    p.set_defaults(handler="cellrt.cli.audit_commands:replay_main")

    p = sub.add_parser("export", help="measured states and applied toolpaths of logged jobs as a training set")
    p.add_argument("logs", nargs="+", metavar="LOG", help="MCAP logs, one part (job) each")
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--npz", metavar="FILE", help="X (parts x (N+1) x 8 mm), U (parts x N x 20 mm), names: what `cellrt train` reads")
    out.add_argument("--csv", metavar="FILE", help="one row per part and cycle: x1..x8, z1..z20")
    p.add_argument("--strict", action="store_true",
                   help="refuse logs with different cycle counts (default: truncate every part to the common count)")
    p.set_defaults(handler="cellrt.cli.audit_commands:export_main")

    from cellrt.cli.bus_commands import add_bus_args

    p = sub.add_parser("live", help="a Foxglove WebSocket server that shows the cell's bus live (extra [live])")
    add_bus_args(p)
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1, loopback only)")
    p.add_argument("--port", type=int, default=8765, help="port (default 8765, Foxglove's)")
    p.add_argument("--operator", action="store_true",
                   help="join as the operator and offer pause, resume, abort and confirm as Foxglove services")
    p.set_defaults(handler="cellrt.cli.audit_commands:live_main")


def audit_main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from cellrt.logs import audit

    if Path(args.log).is_dir():
        from cellrt import campaign

        s = campaign.summary(args.log)
        sys.stdout.write(json.dumps(s, allow_nan=False) + "\n" if args.json else campaign.format_summary(s))
        return 0 if s["integrity_ok"] else 1

    summary, log = audit.audit(args.log)
    if args.report:
        from cellrt.logs.report import write_report

        index = write_report(summary, log, args.report)
        sys.stderr.write(f"cellrt audit: report written to {index}\n")
    if args.json:
        sys.stdout.write(json.dumps(summary, allow_nan=False) + "\n")
    else:
        sys.stdout.write(audit.format_text(summary))
    # A cut-off log is what a crash leaves: reading it is a success. Broken rules are not.
    return 0 if summary["integrity_ok"] else 1


def replay_main(args: argparse.Namespace) -> int:
    from cellrt.logs import replay

    result = replay.replay(args.log, twin=args.twin, tol_mm=args.tol)
    if args.json:
        sys.stdout.write(json.dumps(result, allow_nan=False) + "\n")
    else:
        sys.stdout.write(replay.format_text(result))
    return 0 if result["identical"] else 1


def export_main(args: argparse.Namespace) -> int:
    from cellrt.logs import training_set

    def note(line: str) -> None:
        sys.stderr.write(f"cellrt export: {line}\n")

    data = training_set.dataset_from_logs(args.logs, strict=args.strict, note=note)
    target = args.npz or args.csv
    if args.npz:
        training_set.write_npz(args.npz, data)
    else:
        training_set.write_csv(args.csv, data)
    note(f"wrote {target}: {data.n_parts} parts x {data.n_cycles} cycles")
    return 0


def live_main(args: argparse.Namespace) -> int:
    from cellrt import live

    return live.live(args)
