"""The paper's adaptive-versus-static table, reproduced on the fake cell.

Every entry is a whole `cellrt dry-run` (router, recorder, fake world and drivers as processes,
the real bus), 10 plant seeds per row. Usage: python scripts/paper_table.py [--seeds 10] [--out FILE.md]
(`scripts/forming_battery.py` prints the same table from its shipped-target runs, both methods.)
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from cellrt.dryrun import DryRunOptions, run_job

PAPER = {("large", True): "2.79 mm, 6 cycles", ("large", False): "12.64 mm, stagnates from cycle 3",
         ("moderate", True): "1.09 mm, 5 cycles", ("moderate", False): "7.34 mm"}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--out", help="also write the markdown table here")
    a = ap.parse_args()
    rows = ["| target | RLS update | final max error, mm (seeds 1..N) | mean | cycles used | paper |",
            "|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as d:
        for target in ("large", "moderate"):
            for adapt in (True, False):
                finals, cycles = [], []
                for seed in range(1, a.seeds + 1):
                    opts = DryRunOptions(plan=f"plans/{target}-deformation.toml", log=str(Path(d) / f"{target}-{adapt}-{seed}.mcap"),
                                         adapt=adapt, seed=seed, quiet=True)
                    code, res, _, _ = run_job(opts)
                    if res is None or res.final_max_error_mm is None:
                        print(f"{target} adapt={adapt} seed={seed}: no result (exit {code})", file=sys.stderr)
                        continue
                    finals.append(res.final_max_error_mm)
                    cycles.append(len(res.cycles) - 1)
                    print(f"{target} adapt={adapt} seed={seed}: {res.final_max_error_mm:.2f} mm in {cycles[-1]} cycles",
                          file=sys.stderr)
                rows.append(f"| {target} | {'on' if adapt else 'off'} | {', '.join(f'{v:.2f}' for v in finals)} | "
                            f"{statistics.mean(finals):.2f} | {', '.join(map(str, cycles))} | {PAPER[(target, adapt)]} |")
    table = "\n".join(rows)
    print(table)
    if a.out:
        Path(a.out).write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
