"""The forming battery's per-target table and figures (cellrt/battery.py).

Every row is a whole `cellrt dry-run` per mode (adaptive and static) and planning method.
Usage: nice -n 10 python scripts/forming_battery.py [--per-lot 20] [--shipped-seeds 10] [--set 0|1|2]
       [--methods paper,default] [--out FILE.md] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cellrt import battery


def paper_table(runs: list[battery.Run]) -> str:
    """The README's paper table from the shipped targets' runs (seeds in order), one row per method."""
    rows = ["| target | method | RLS update | final max error, mm (seeds in order) | mean | within 1.5 mm | cycles used |",
            "|---|---|---|---|---|---|---|"]
    for name in battery.SHIPPED:
        for method in dict.fromkeys(r.method for r in runs):
            for adapt in (True, False):
                sel = sorted((r for r in runs if r.target.kind == "shipped" and r.target.name.startswith(f"{name}-s")
                              and r.method == method and r.adapt == adapt), key=lambda r: r.target.seed)
                if not sel:
                    continue
                finals = [r.final_mm for r in sel]
                rows.append(f"| {name} | {method} | {'on' if adapt else 'off'} | {', '.join(f'{v:.2f}' for v in finals)} | "
                            f"{sum(finals) / len(finals):.2f} | {sum(r.success for r in sel)}/{len(sel)} | "
                            f"{', '.join(str(r.cycles) for r in sel)} |")
    return "\n".join(rows)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-lot", type=int, default=20, help="reachable targets per lot")
    ap.add_argument("--shipped-seeds", type=int, default=10)
    ap.add_argument("--set", type=int, default=0, choices=(0, 1, 2),
                    help="0: the reported seed set, 1: tuning, 2: checking a choice made on set 1")
    ap.add_argument("--methods", default="plan,paper",
                    help="comma-separated: plan (the plans as shipped), paper (the paper's method)")
    ap.add_argument("--out", help="also write the markdown here")
    ap.add_argument("--json", help="also write every run's course here")
    a = ap.parse_args()
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in battery.METHODS]
    if unknown or not methods:
        print(f"--methods: unknown {', '.join(unknown) or '(none)'}; known: {', '.join(battery.METHODS)}", file=sys.stderr)
        return 2
    targets = battery.battery(a.per_lot, a.shipped_seeds, a.set)
    runs = battery.run_battery(targets, methods, lambda s: print(s, file=sys.stderr, flush=True))
    text = [battery.table(runs), "", paper_table(runs), ""]
    for method in dict.fromkeys(r.method for r in runs):
        figs = battery.figures(runs, method)
        text.append(f"method {method}: " + ", ".join(f"{k} {v:.3g}" for k, v in figs.items()))
    out = "\n".join(text)
    print(out)
    if a.out:
        Path(a.out).write_text(out + "\n")
    if a.json:
        Path(a.json).write_text(json.dumps([{
            "target": r.target.name, "lot": r.target.lot.name, "seed": r.target.seed, "method": r.method,
            "adapt": r.adapt, "exit": r.exit_code, "errors_mm": r.errors_mm, "measured_mm": r.measured_mm,
            "target_mm": list(r.target.deflection_mm), "first_coeffs_mm": r.first_coeffs_mm,
            "rls_updates": r.rls_updates} for r in runs]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
