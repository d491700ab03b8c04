"""The harness behind `cellrt bench`.

Each benchmark is a function `run(report) -> dict[str, float]` in
cellrt/benchmarks/<name>.py, imported only when it is asked for. Figure names
end in their unit (`_us`, `_ms`, `_s`, `_per_s`, `_x`, `_mm`, `_bytes`,
`_frac`, or a plain count). `--json` prints one object
`{benchmark: {figure: number}}` on stdout; progress goes to stderr.
"""

from __future__ import annotations

import importlib
import json
import sys
import time
from collections.abc import Callable

from cellrt.errors import BadInput

# name -> "module" (its run()) or "module:function"; the order is the order they run in.
BENCHMARKS: dict[str, str] = {
    "bus": "cellrt.benchmarks.bus",
    "recorder": "cellrt.benchmarks.recorder",
    "plant": "cellrt.benchmarks.plant",
    "train": "cellrt.benchmarks.train",
    "mpc": "cellrt.benchmarks.mpc",
    "cycle": "cellrt.benchmarks.cycle",
    "dry_run": "cellrt.benchmarks.cycle:run_dry_run",
    "audit": "cellrt.benchmarks.audit",
    "drivers": "cellrt.benchmarks.drivers",
    "faults": "cellrt.benchmarks.faults",
    "soak": "cellrt.benchmarks.soak",
    "forming": "cellrt.benchmarks.forming",
    "campaign": "cellrt.benchmarks.campaign",
}


# Run only when named in --only: hundreds of whole dry runs (tens of minutes), not part of a full run.
ON_REQUEST = frozenset({"forming"})


def select(only: str | None) -> list[str]:
    if not only:
        return [n for n in BENCHMARKS if n not in ON_REQUEST]
    names = [n.strip() for n in only.split(",") if n.strip()]
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise BadInput("--only", f"unknown benchmark {', '.join(unknown)} (known: {', '.join(BENCHMARKS)})")
    return names


def run(names: list[str], report: Callable[[str], None]) -> dict[str, dict[str, float]]:
    results: dict[str, dict[str, float]] = {}
    for name in names:
        report(f"bench {name}: running")
        t0 = time.perf_counter()
        module, _, func = BENCHMARKS[name].partition(":")
        figures = getattr(importlib.import_module(module), func or "run")(report)
        # Seven significant digits, not decimals: a figure of 8e-15 (max_abs_du) must not print as 0.
        results[name] = {k: (float(f"{v:.7g}") if isinstance(v, float) else v) for k, v in figures.items()}
        report(f"bench {name}: done in {time.perf_counter() - t0:.1f} s")
    return results


def main(args) -> int:
    names = select(args.only)

    def report(line: str) -> None:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()

    results = run(names, report)
    if args.json:
        sys.stdout.write(json.dumps(results, indent=None) + "\n")
    else:
        for name, figures in results.items():
            for fig, val in figures.items():
                sys.stdout.write(f"{name}.{fig:<34} {val}\n")
    return 0
