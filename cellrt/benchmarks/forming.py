"""The forming battery (cellrt/battery.py): reachable targets on two lots and the shipped targets,
each a whole dry run through the real processes, adaptive and static, every planning method.

CPU heavy (hundreds of dry runs): run it niced, in the background (`nice -n 10 cellrt bench --only
forming`). Figures of the plan's default method are `forming.<figure>`, those of the paper's method
`forming.paper_<figure>`. The per-target table: `python scripts/forming_battery.py`.
"""

from __future__ import annotations

from cellrt import battery

METHODS = ("plan", "paper")


def run(report) -> dict[str, float]:
    targets = battery.battery()
    runs = battery.run_battery(targets, METHODS, report)
    out: dict[str, float] = {}
    names = list(dict.fromkeys(r.method for r in runs))
    for i, method in enumerate(names):
        prefix = "" if i == 0 else f"{method}_"
        out.update({f"{prefix}{k}": v for k, v in battery.figures(runs, method).items()})
    return out
