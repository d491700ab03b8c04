"""The planner's errors, and the names of the constraint groups its messages use."""

from __future__ import annotations

from cellrt.errors import CellrtError

# Constraint group names, as they appear in error messages.
H2 = "h2 (path starts at z = 0)"
G2 = "g2 (path ends below its start by the margin)"
BOX = "coefficient box"
ENVELOPE = "envelope"
CHANGE = "change bound (first move vs previous toolpath)"


class MpcError(CellrtError):
    """The MPC could not produce a plan (the solver did not converge): the job must not move."""

    exit_code = 1

    def __init__(self, message: str, *, status: str = "", conflicts: tuple[str, ...] = ()) -> None:
        self.status = status
        self.conflicts = conflicts
        super().__init__(message)


class MpcInfeasible(MpcError):
    """The constraints admit no toolpath; `conflicts` names the groups that clash.

    Exit 2: the limits given (plan envelope, box, margin, change bound) are inconsistent; nothing moved.
    """

    exit_code = 2
