"""`cellrt bench`."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("bench", help="run the benchmarks (speed targets are checked here, not in tests)")
    p.add_argument("--json", action="store_true", help="print one JSON object {benchmark: {figure: number}}")
    p.add_argument("--only", metavar="NAME[,NAME]", help="run only these benchmarks")
    p.set_defaults(handler="cellrt.bench:main")
