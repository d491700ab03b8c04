"""Preflight for a job's log, before anything starts: a new file, in a directory we can write, with room.

One job, one log: a log is never written over (a finished one or a cut-off `.part`), so `--log`
naming an existing file is bad input (exit 2) and the recorder creates its file exclusively. A log
directory that is read-only, not a directory, or too full for the job is found here, in well under
a second, naming the directory, rather than by a recorder that dies after the cell has started.
"""

from __future__ import annotations

import os
from pathlib import Path

from cellrt.errors import BadInput

# Room a job needs, generously: the recorder's start (metadata, the attached twin file), then per
# cycle the bus traffic of a cycle at real-time speed (measured logs: well under 1 MB per cycle).
BASE_BYTES = 8 * 1024 * 1024
PER_CYCLE_BYTES = 4 * 1024 * 1024


def job_bytes(cycles: int, twin_bytes: int = 0) -> int:
    return BASE_BYTES + twin_bytes + max(1, cycles) * PER_CYCLE_BYTES


def check(path: Path, need_bytes: int, where: str = "--log") -> None:
    """Raise BadInput (exit 2) unless `path` is a new log name in a writable directory with room."""
    from cellrt.logs.recorder import part_path

    for p in (path, part_path(path)):
        if p.exists() or p.is_symlink():
            raise BadInput(f"{where} {p}", "a file of that name exists: a log is never written over (name a new one)")
    folder = path.parent if str(path.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BadInput(str(folder), f"cannot create the log directory: {e.strerror or e}") from None
    if not folder.is_dir():
        raise BadInput(str(folder), "the log directory is not a directory")
    # Access bits do not tell a read-only mount or a full inode table: create (exclusively) and remove a file.
    probe = folder / f".cellrt-write-check-{os.getpid()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            os.write(fd, b"x")
        finally:
            os.close(fd)
            probe.unlink()
    except OSError as e:
        raise BadInput(str(folder), f"cannot write a log there: {e.strerror or e}") from None
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    if free < need_bytes:
        raise BadInput(str(folder), f"{free / 1e6:.1f} MB free, the job's log needs about {need_bytes / 1e6:.0f} MB")
