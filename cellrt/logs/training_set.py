"""Logged jobs as a training set for the twin (`cellrt export`, `cellrt train LOG.mcap`).

One part per log (job). X (parts, N+1, 8) mm is the measured shape before cycle 1 and after
each of N cycles; U (parts, N, 20) mm the toolpath applied in each cycle, both from the
runtime's cycle records (only whole cycles: a cut-off log gives the cycles that finished).
Logs with different cycle counts (a job that reached its tolerance early, or was cut off):
every part is truncated to the common (smallest) count, and what was cut is said on stderr;
`--strict` refuses instead. `cellrt train a.mcap b.mcap` loads each log as its own part and,
like any `cellrt train` input, refuses parts of different lengths.

`load(paths)` is the training data loader of the CLI: the twin's own `.npz` files
(cellrt.twin.dataset) and job logs, dispatched on the suffix, and campaign folders
(cellrt/campaign.py: each finished part from its own logs, resumed parts joined). The twin package knows nothing
of logs; the dependency runs from the logs to the twin.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellrt.errors import BadInput
from cellrt.twin import dataset
from cellrt.twin.dataset import Dataset, content_hash, load_npz, save_npz, validate


@dataclass(frozen=True)
class Part:
    name: str
    X: list[list[float]]  # (N+1, 8)
    U: list[list[float]]  # (N, 20)


def part_from_log(path: str | Path) -> Part:
    """One job's whole cycles; BadInput when the log has no complete forming cycle."""
    return part_from_logs([path])


def part_from_logs(paths: Sequence[str | Path], name: str | None = None) -> Part:
    """One job's whole cycles from its logs in order (a resumed job continues in a new log: the
    resumed log's records of a cycle replace the interrupted one's)."""
    from cellrt.logs.joblog import read_log

    logs = [read_log(p) for p in paths]
    log = logs[-1]
    where = " + ".join(str(lg.path) for lg in logs)
    cycles: dict = {}
    for lg in logs:
        cycles.update(lg.cycles)
    if 0 not in cycles:
        raise BadInput(where, "no initial measurement (cycle 0) in the log: not a training part")
    X = [list(cycles[0].measured_mm)]
    U: list[list[float]] = []
    k = 1
    while k in cycles:
        rec = cycles[k]
        if rec.toolpath_mm is None:
            raise BadInput(where, f"cycle {k}'s record holds no toolpath")
        X.append(list(rec.measured_mm))
        U.append(list(rec.toolpath_mm))
        k += 1
    later = [c for c in cycles if c > k]
    if later:
        raise BadInput(where, f"cycle {k} is missing but cycles {later} are in the log")
    if not U:
        raise BadInput(where, "no completed forming cycle in the log")
    job = log.job.job_id if log.job else "?"
    return Part(name or f"{log.path.name}#{job}", X, U)


def dataset_from_logs(
    paths: Sequence[str | Path], strict: bool = False, note: Callable[[str], None] | None = None
) -> Dataset:
    """The parts of several logs as one Dataset (the policy for unequal cycle counts: module doc)."""
    if not paths:
        raise BadInput("LOG", "no logs given")
    return dataset_from_parts([part_from_log(p) for p in paths], [str(p) for p in paths], strict, note)


def dataset_from_parts(
    parts: Sequence[Part], paths: Sequence[str] | str, strict: bool = False, note: Callable[[str], None] | None = None
) -> Dataset:
    """Parts as one Dataset; `paths` names where each part came from (or one source for all)."""
    where = paths if isinstance(paths, str) else ", ".join(str(p) for p in paths)
    if isinstance(paths, str):
        paths = [f"{paths}: {p.name}" for p in parts]
    n = min(len(p.U) for p in parts)
    longer = [(str(path), len(p.U)) for path, p in zip(paths, parts, strict=True) if len(p.U) > n]
    if longer:
        shortest = next(str(path) for path, p in zip(paths, parts, strict=True) if len(p.U) == n)
        if strict:
            path, got = longer[0]
            raise BadInput(path, f"has {got} cycles but {shortest} has {n} (--strict: all parts must have the same count)")
        if note is not None:
            note(f"parts truncated to the common {n} cycles ({shortest} has {n}): "
                 + ", ".join(f"{p} ({c} -> {n})" for p, c in longer))
    X = np.array([p.X[: n + 1] for p in parts], dtype=float)
    U = np.array([p.U[:n] for p in parts], dtype=float)
    validate(X, U, where)
    return Dataset(X, U, content_hash(X, U), tuple(p.name for p in parts))


def load_mcap(path: Path) -> Dataset:
    """One log, one part."""
    return dataset_from_logs([path])


def write_npz(path: str | Path, data: Dataset) -> None:
    try:
        save_npz(path, data)
    except OSError as e:
        raise BadInput(str(path), f"cannot write ({e.strerror or e})") from None


def write_csv(path: str | Path, data: Dataset) -> None:
    """One row per part and cycle: x1..x8 after the cycle, z1..z20 of its toolpath (empty for cycle 0)."""
    import csv

    head = ["part", "name", "cycle", *(f"x{i}_mm" for i in range(1, 9)), *(f"z{i}_mm" for i in range(1, 21))]
    try:
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(head)
            for i, name in enumerate(data.names):
                for k in range(data.X.shape[1]):
                    u = [repr(float(v)) for v in data.U[i, k - 1]] if k > 0 else [""] * data.U.shape[2]
                    w.writerow([i, name, k, *(repr(float(v)) for v in data.X[i, k]), *u])
    except OSError as e:
        raise BadInput(str(path), f"cannot write ({e.strerror or e})") from None




LOADERS: dict[str, Callable[[Path], Dataset]] = {".npz": load_npz, ".mcap": load_mcap}


def load(paths: Sequence[str | Path], folder: Callable[[Path], Dataset] | None = None) -> Dataset:
    """Training data from `.npz` files and job logs, concatenated (all with the same cycle count).
    `folder`: how a directory is read (`cellrt train` passes cellrt.campaign.dataset: a campaign
    folder's finished parts; that module reads its logs through this one)."""
    loaders = dict(LOADERS)
    if folder is not None:
        loaders[dataset.FOLDER] = folder
    return dataset.load(paths, loaders)
