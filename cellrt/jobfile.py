"""Where this user's running jobs are: one small JSON file per launcher, so `cellrt ctl` finds the bus.

A launcher (`cellrt dry-run`, `run`, `resume`, `fake-cell up`) writes `<pid>.json` into the user's
runtime directory while it runs and removes it when it exits; a file whose process is gone (a
launcher killed with SIGKILL) is stale and is removed by the next reader.

The directory: `$XDG_RUNTIME_DIR/cellrt` (per user, on tmpfs, removed at logout), else
`<tmp>/cellrt-<uid>`, created 0700 and refused when another user owns it or others may write it:
an endpoint read from someone else's file could send the operator's abort to a stranger's bus.

The file (a JSON object; readers ignore keys they do not know, so it can grow):
    {"version": 1, "endpoint": "tcp/127.0.0.1:40123", "cell_id": "cell1", "job": "large-deformation",
     "job_id": "...", "pid": 1234, "started_ns": ..., "kind": "dry-run", "log": "logs/....mcap",
     "bus_config": null, "credentials_dir": null}
`bus_config` (a cell bus config file) and `credentials_dir` (the operator's certificates) say how
a client must join a secured bus; `ctl` uses `bus_config` when it is set.
"""

from __future__ import annotations

import contextlib
import getpass
import json
import os
import socket
import stat
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cellrt.errors import CellrtError

VERSION = 1


def operator_identity() -> str:
    """user@host: who asked, for the record (not an authentication)."""
    try:
        user = getpass.getuser()
    except Exception:  # no passwd entry (a container): the uid still says who
        user = f"uid{os.getuid()}"
    return f"{user}@{socket.gethostname()}"


def runtime_dir(create: bool = False) -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    d = Path(base) / "cellrt" if base and Path(base).is_dir() else Path(tempfile.gettempdir()) / f"cellrt-{os.getuid()}"
    if create:
        d.mkdir(mode=0o700, parents=False, exist_ok=True)
    if d.exists():
        st = d.lstat()
        if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o022:
            raise CellrtError(f"{d}: the job directory must be a directory of yours that only you can write "
                              f"(remove it and try again)")
        if create and st.st_mode & 0o077:
            os.chmod(d, 0o700)
    return d


@dataclass
class Entry:
    """One running job as its launcher recorded it."""

    path: Path
    data: dict[str, Any] = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return str(self.data.get("endpoint", ""))

    @property
    def cell_id(self) -> str:
        return str(self.data.get("cell_id", "cell1"))

    @property
    def pid(self) -> int:
        return int(self.data.get("pid", 0))

    def label(self) -> str:
        d = self.data
        job = d.get("job_id") or d.get("job") or "(no job yet)"
        return f"{job}  cell {self.cell_id}  bus {self.endpoint}  ({d.get('kind', '?')}, pid {self.pid})"

    def update(self, **values: Any) -> None:
        self.data.update(values)
        _write(self.path, self.data)


def _write(path: Path, data: dict[str, Any]) -> None:
    # Write then rename: a reader never sees half a file.
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(data, f)
    os.replace(tmp, path)


def process_alive(pid: int) -> bool:
    """Whether a process with this id exists (a launcher that left its file behind has not)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def registered(endpoint: str, cell_id: str, job: str, kind: str = "dry-run", **extra: Any) -> Iterator[Entry]:
    """Record a running job for as long as the block runs."""
    d = runtime_dir(create=True)
    path = d / f"{os.getpid()}.json"
    data = {"version": VERSION, "endpoint": endpoint, "cell_id": cell_id, "job": job, "job_id": "", "pid": os.getpid(),
            "started_ns": time.time_ns(), "kind": kind, "bus_config": None, "credentials_dir": None, **extra}
    entry = Entry(path, data)
    _write(path, data)
    try:
        yield entry
    finally:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def running() -> list[Entry]:
    """This user's running jobs, oldest first; stale files (their process is gone) are removed."""
    d = runtime_dir()
    if not d.is_dir():
        return []
    out: list[Entry] = []
    for p in sorted(d.glob("*.json")):
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError):
            continue  # being written, or not ours to judge
        if not isinstance(data, dict) or not isinstance(data.get("endpoint"), str):
            continue
        e = Entry(p, data)
        if not process_alive(e.pid):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            continue
        out.append(e)
    out.sort(key=lambda e: int(e.data.get("started_ns", 0)))
    return out
