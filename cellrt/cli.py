"""The `cellrt` command.

Each group of subcommands lives in a small `*commands` module with a
`register(subparsers)` function that imports nothing heavy: `cellrt --help`
stays fast and torch is imported only by the commands that train. A
subcommand's handler is named as "module:function" and imported when it runs.

Exit codes: 0 success, 1 a job faulted (or a command failed), 2 bad input.
Errors are one line on stderr; `--debug` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from cellrt import __version__

# Modules that register subcommands; only commands that work are listed.
_COMMAND_MODULES: tuple[str, ...] = (
    "cellrt.bus_commands",
    "cellrt.bench_commands",
    "cellrt.doe_commands",
    "cellrt.job_commands",
    "cellrt.twin_commands",
    "cellrt.audit_commands",
    "cellrt.run_commands",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other bad input
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cellrt",
        description="Runtime for a robotic English-wheel forming cell with an adaptive digital twin.",
    )
    parser.add_argument("--version", action="version", version=f"cellrt {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def _resolve(target: str):
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    from cellrt.errors import CellrtError
    from cellrt.log import setup_logging

    setup_logging(args.debug)
    try:
        code = _resolve(args.handler)(args)
        return int(code or 0)
    except CellrtError as e:
        if args.debug:
            raise
        sys.stderr.write(f"cellrt {args.command}: error: {e}\n")
        return e.exit_code
    except KeyboardInterrupt:
        sys.stderr.write(f"cellrt {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
