"""A job's verdict against its tolerance: met, not met, faulted or aborted.

The outcome says how the job ended (done, faulted, aborted); the verdict says whether the part is
good. A job that ran to its last cycle without reaching the tolerance is `done` but `not_met`. The
same rule judges the job at its end (the runtime puts it in JobEnd) and an old log whose JobEnd
predates the verdict (the audit derives it from the stored plan's tolerance).

Exit codes of the commands that run a job (`cellrt dry-run`, `run`, `resume`), one per verdict:
0 met, 3 not met, 1 faulted or aborted; 2 stays bad input (nothing ran), 130 Ctrl-C. A job with no
tolerance to judge (an open-loop sequence) exits 0 when done.
"""

from __future__ import annotations

VERDICTS = ("met", "not_met", "faulted", "aborted")

EXIT_CODES = {"met": 0, "not_met": 3, "faulted": 1, "aborted": 1}

# What a person reads, in the progress output, the summary, the audit and the report's banner.
WORDS = {"met": "tolerance met", "not_met": "tolerance NOT met", "faulted": "FAULTED", "aborted": "ABORTED"}


def judge(outcome: str, final_max_error_mm: float | None, tolerance_mm: float | None) -> str | None:
    """The verdict of a job that ended with `outcome`; None when it cannot be judged (a job that
    ended `done` without a measurement or a known tolerance)."""
    if outcome in ("faulted", "aborted"):
        return outcome
    if outcome != "done" or final_max_error_mm is None or tolerance_mm is None:
        return None
    # The runtime stops when max |x - r| < tolerance: the same strict comparison here.
    return "met" if final_max_error_mm < tolerance_mm else "not_met"


def tolerance_met(final_max_error_mm: float | None, tolerance_mm: float | None) -> bool | None:
    """Is the last measurement inside the tolerance (whatever the outcome)? None if unknown."""
    if final_max_error_mm is None or tolerance_mm is None:
        return None
    return final_max_error_mm < tolerance_mm


def describe(verdict: str | None, final_max_error_mm: float | None, tolerance_mm: float | None) -> str:
    """One phrase: 'tolerance NOT met: max error 4.60 mm >= 1.5 mm'."""
    if verdict is None:
        return "no verdict (the job's end is not known)"
    head = WORDS[verdict]
    if final_max_error_mm is None or tolerance_mm is None:
        return head
    if verdict in ("faulted", "aborted"):  # the part was not finished: its last error is only a fact
        return f"{head} (last max error {final_max_error_mm:.2f} mm; tolerance {tolerance_mm:g} mm)"
    rel = "<" if final_max_error_mm < tolerance_mm else ">="
    return f"{head}: max error {final_max_error_mm:.2f} mm {rel} tolerance {tolerance_mm:g} mm"


def exit_code(verdict: str | None, outcome: str = "faulted") -> int:
    """The exit code of a job command; a job that cannot be judged (no tolerance: an open-loop
    sequence) exits by its outcome alone."""
    if verdict is None:
        return 0 if outcome == "done" else 1
    return EXIT_CODES[verdict]
