"""The exceptions that map onto the command line's exit codes.

Exit 2 = the input was wrong (nothing moved); exit 1 = a job faulted.
Every message is one line that names the file/key/field and what was expected.
"""

from __future__ import annotations


class CellrtError(Exception):
    """Base of every error that the command line reports as one clean line."""

    exit_code = 1


class BadInput(CellrtError):
    """A plan, cell file, twin file, dataset, bus message or device reply is malformed."""

    exit_code = 2

    def __init__(self, where: str, problem: str) -> None:
        self.where = where
        self.problem = problem
        super().__init__(f"{where}: {problem}" if where else problem)


class BusError(CellrtError):
    """The bus could not be opened or a peer did not answer in time."""

    exit_code = 1


class JobFault(CellrtError):
    """A job stopped on a fault (the arm was told to stop)."""

    exit_code = 1
