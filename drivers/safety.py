"""The arm driver's own check of every toolpath before the arm moves (the check itself: cellrt/safety.py).

Defence in depth: the runtime validates each toolpath against the plan's envelope, and each arm
driver validates it again against its own limits before the arm moves, so neither a planner bug
nor a forged command moves the arm outside its envelope.
"""

from __future__ import annotations

from cellrt import messages as m
from cellrt.safety import ENVELOPE_TOLERANCE_MM, START_TOLERANCE_MM, toolpath_problem
from drivers.node import Refused

__all__ = ["ENVELOPE_TOLERANCE_MM", "START_TOLERANCE_MM", "check_toolpath", "toolpath_problem"]


def check_toolpath(tp: m.Toolpath, z_min_mm: float, z_max_mm: float) -> None:
    problem = toolpath_problem(tp, z_min_mm, z_max_mm)
    if problem:
        raise Refused(problem)
