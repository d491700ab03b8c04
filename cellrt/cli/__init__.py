"""The `cellrt` command.

Each group of subcommands lives in a small `*commands` module with a
`register(subparsers)` function that imports nothing heavy: `cellrt --help`
stays fast and torch is imported only by the commands that train. A
subcommand's handler is named as "module:function" and imported when it runs.

Exit codes: 0 success, 1 a job faulted or was aborted (or a command failed), 2 bad input
(nothing ran), 3 a job ran to its end without reaching its tolerance, 130 Ctrl-C. A job's exit
code is its verdict (cellrt/verdict.py): 0 met, 3 not met, 1 faulted or aborted.
Errors are one line on stderr; `--debug` (before or after the subcommand) shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from cellrt import __version__

# Modules that register subcommands; only commands that work are listed.
_COMMAND_MODULES: tuple[str, ...] = (
    "cellrt.cli.bus_commands",
    "cellrt.cli.bench_commands",
    "cellrt.cli.doe_commands",
    "cellrt.cli.job_commands",
    "cellrt.cli.twin_commands",
    "cellrt.cli.audit_commands",
    "cellrt.run_commands",
)


EXIT_CODES = """exit codes:
  0    success; for a job: its tolerance was met
  1    a job faulted or was aborted, or a command failed
  2    bad input (plan, cell file, twin file, arguments): nothing ran
  3    a job ran to its last cycle without reaching its tolerance
  130  interrupted (Ctrl-C)"""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, like every other bad input
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="cellrt",
        description="Runtime for a robotic English-wheel forming cell with an adaptive digital twin.",
        epilog=EXIT_CODES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"cellrt {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks and debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in _COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    _debug_everywhere(sub)
    return parser


def _debug_everywhere(sub: argparse._SubParsersAction) -> None:
    """`cellrt dry-run --debug` as well as `cellrt --debug dry-run`. SUPPRESS as the default keeps a
    subcommand from resetting a --debug given before it."""
    for p in set(sub.choices.values()):
        if not any("--debug" in a.option_strings for a in p._actions):
            p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks and debug logging")
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                _debug_everywhere(a)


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
        sys.stderr.write(f"cellrt {args.command}: interrupted by the operator (Ctrl-C)\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
