"""Training data for the twin: measured shapes X and applied toolpaths U, per part.

`Dataset(X, U, source_hash, names)`:
- X: (parts, N+1, 8) mm — the measured deflection before cycle 1 and after each of N cycles;
- U: (parts, N, 20) mm — the z of the toolpath applied in each cycle (at the 20 grid points);
- source_hash: sha256 of the arrays' content (not of the files: re-saving the same data
  gives the same hash); stored in the twin file as the training data's identity;
- names: one label per part ("file.npz#3" or the file's own `names` array).

`load(paths, loaders)` dispatches on the file suffix; by default it reads `.npz` files only.
Job logs are read by cellrt.logs.training_set, which passes its `.mcap` loader: the twin package
never imports the log code, which depends on it. A directory is read by the loader under the
key `FOLDER` when the caller passes one (a campaign folder), else refused.
"""

from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cellrt.errors import BadInput
from cellrt.twin import chebyshev

N_X = 8
N_U = chebyshev.N_POINTS


@dataclass(frozen=True)
class Dataset:
    X: np.ndarray  # (parts, N+1, 8) mm
    U: np.ndarray  # (parts, N, 20) mm
    source_hash: str
    names: tuple[str, ...]

    @property
    def n_parts(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_cycles(self) -> int:
        return int(self.U.shape[1])

    def subset(self, idx: Sequence[int] | np.ndarray) -> Dataset:
        idx = np.asarray(idx, dtype=int)
        X, U = self.X[idx], self.U[idx]
        return Dataset(X, U, content_hash(X, U), tuple(self.names[i] for i in idx))


def content_hash(X: np.ndarray, U: np.ndarray) -> str:
    h = hashlib.sha256(b"cellrt-dataset\0")
    for a in (X, U):
        a = np.ascontiguousarray(a, dtype="<f8")
        h.update(repr(a.shape).encode() + b"\0" + a.tobytes())
    return h.hexdigest()


def validate(X: np.ndarray, U: np.ndarray, where: str) -> None:
    """Shapes and finiteness; one BadInput line naming the source and the problem."""
    if X.ndim != 3 or X.shape[-1] != N_X:
        raise BadInput(where, f"X must be parts x (N+1) x {N_X} (mm), got shape {X.shape}")
    if U.ndim != 3 or U.shape[-1] != N_U:
        raise BadInput(where, f"U must be parts x N x {N_U} (mm), got shape {U.shape}")
    if X.shape[0] != U.shape[0]:
        raise BadInput(where, f"X has {X.shape[0]} parts but U has {U.shape[0]}")
    if X.shape[1] != U.shape[1] + 1:
        raise BadInput(
            where,
            f"X must have one more snapshot than U has cycles (N+1 vs N), got {X.shape[1]} and {U.shape[1]}",
        )
    if U.shape[1] < 1:
        raise BadInput(where, "no cycles (U has N = 0)")
    for name, a in (("X", X), ("U", U)):
        bad = ~np.isfinite(a)
        if bad.any():
            part, k, j = (int(i) for i in np.argwhere(bad)[0])
            raise BadInput(
                where,
                f"{name} has {int(bad.sum())} non-finite values (first at part {part}, index {k}, column {j})",
            )


def load_npz(path: Path) -> Dataset:
    where = str(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("X", "U") if k not in z.files]
            if missing:
                raise BadInput(
                    where, f"missing array(s) {', '.join(missing)} (has: {', '.join(z.files) or 'none'})"
                )
            X, U = z["X"], z["U"]
            names = tuple(str(s) for s in z["names"]) if "names" in z.files else None
    except BadInput:
        raise
    except ValueError as e:  # object arrays need pickle, which we never allow
        raise BadInput(where, f"unreadable npz: {e}") from None
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        raise BadInput(where, f"not an npz file ({e})") from None
    except MemoryError:  # a tampered .npy header can declare any shape: bad input, not a crash
        raise BadInput(where, "unreadable npz: an array declares a size beyond memory") from None
    for name, a in (("X", X), ("U", U)):
        if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise BadInput(where, f"{name} must be real numbers, got dtype {a.dtype}")
    X = X.astype(np.float64)
    U = U.astype(np.float64)
    validate(X, U, where)
    if names is None or len(names) != X.shape[0]:
        names = tuple(f"{path.name}#{i}" for i in range(X.shape[0]))
    return Dataset(X, U, content_hash(X, U), names)


Loader = Callable[[Path], Dataset]
LOADERS: Mapping[str, Loader] = {".npz": load_npz}
FOLDER = "/"  # the loaders' key for a directory (no file suffix can be "/")


def load_one(path: str | Path, loaders: Mapping[str, Loader] = LOADERS) -> Dataset:
    path = Path(path)
    if not path.exists():
        raise BadInput(str(path), "no such file")
    if path.is_dir():
        if FOLDER not in loaders:
            raise BadInput(str(path), "is a directory, not a data file")
        return loaders[FOLDER](path)
    suffix = path.suffix.lower()
    loader = loaders.get(suffix)
    if loader is None:
        known = ", ".join(sorted(k for k in loaders if k != FOLDER))
        raise BadInput(str(path), f"unsupported data file type {suffix or '(none)'!r}; supported: {known}")
    return loader(path)


def load(paths: Sequence[str | Path], loaders: Mapping[str, Loader] = LOADERS) -> Dataset:
    """Load and concatenate datasets (all must have the same number of cycles N)."""
    if not paths:
        raise BadInput("DATA", "no data files given")
    sets = [load_one(p, loaders) for p in paths]
    n = sets[0].n_cycles
    for p, d in zip(paths, sets, strict=True):
        if d.n_cycles != n:
            raise BadInput(str(p), f"has N = {d.n_cycles} cycles per part, but {paths[0]} has {n}")
    if len(sets) == 1:
        return sets[0]
    X = np.concatenate([d.X for d in sets])
    U = np.concatenate([d.U for d in sets])
    return Dataset(X, U, content_hash(X, U), tuple(nm for d in sets for nm in d.names))


def save_npz(path: str | Path, data: Dataset) -> None:
    with open(path, "wb") as f:
        np.savez(f, X=data.X, U=data.U, names=np.array(data.names))


# --- a synthetic, clearly nonlinear strip (tests and the benchmark) --------------


def doe_toolpaths(rng: np.random.Generator, n: int) -> np.ndarray:
    """n toolpaths z (mm) at the 20 grid points after the paper's DOE family.

    z(y) = A sin(2 pi f y + phi) + T y, y in [0, 1]; mostly downward (convex) paths, like
    the paper's 16 of 20, with amplitudes 10..30 mm and f in 0.15..0.5 (single-mode curves,
    which T0..T4 represent to about 0.15 mm). The start is shifted to z = 0 (the
    MPC's h2) so that planned and training paths share a family.
    """
    y = np.linspace(0.0, 1.0, N_U)
    amp = rng.uniform(10.0, 30.0, n)
    f = rng.uniform(0.15, 0.5, n)
    phi = rng.uniform(0.0, 2 * np.pi, n)
    tilt = rng.uniform(-1.0, 1.0, n)
    z = amp[:, None] * np.sin(2 * np.pi * f[:, None] * y + phi[:, None]) + tilt[:, None] * y
    z = z - z[:, :1]
    # Orient each path (no kinks: flip the whole path) so that 80 % press down, 20 % up.
    down = rng.random(n) < 0.8
    flip = (z.mean(axis=1) > 0) == down
    return np.where(flip[:, None], -z, z)


def synthetic(
    n_parts: int = 80,
    n_cycles: int = 6,
    seed: int = 0,
    noise_mm: float = 0.1,
    nonlinear: bool = True,
    gain: float = 4.0,
    springback: float = 0.4,
    saturation_mm: float = 10.0,
    yield_mm: float = 0.0,
) -> Dataset:
    """A toy strip whose springback saturates: deflection at 8 trackers after each toolpath.

    Each pass adds a deflection linear in the toolpath depth (the cantilever double
    integral of a curvature proportional to the depth, from the reference end), and
    then the bent strip x springs back by `springback` * s * tanh(x / s) at each tracker: a
    strip bent a little recovers a fixed fraction, a strip bent a lot recovers at most
    a fixed amount (s = `saturation_mm`). The next shape is a clearly nonlinear function
    of the current shape, plus a linear function of the toolpath — the class the paper's
    model (inputs not lifted) can represent, so a deep twin has something to beat DMDc
    on. `yield_mm` > 0 adds a dead zone on the depth (input nonlinearity, which a
    linear-input Koopman model cannot represent exactly). `nonlinear=False` gives the
    linear strip.
    """
    rng = np.random.default_rng(seed)
    y = np.linspace(0.0, 1.0, N_U)
    s = np.linspace(1.0 / N_X, 1.0, N_X)
    dy = y[1] - y[0]
    # w(s) = int_0^s (s - y) kappa(y) dy: the deflection the curvature at y adds at tracker s.
    kernel = np.maximum(s[:, None] - y[None, :], 0.0) * dy
    X = np.zeros((n_parts, n_cycles + 1, N_X))
    U = doe_toolpaths(rng, n_parts * n_cycles).reshape(n_parts, n_cycles, N_U)
    for k in range(n_cycles):
        depth = -U[:, k]  # (parts, 20) mm, positive = pressed down
        if yield_mm > 0 and nonlinear:
            depth = np.sign(depth) * np.maximum(np.abs(depth) - yield_mm, 0.0)
        bent = X[:, k] + gain * depth @ kernel.T
        if nonlinear:
            X[:, k + 1] = bent - springback * saturation_mm * np.tanh(bent / saturation_mm)
        else:
            X[:, k + 1] = bent - springback * bent
    X += noise_mm * rng.standard_normal(X.shape)
    names = tuple(f"synthetic#{i}" for i in range(n_parts))
    return Dataset(X, U, content_hash(X, U), names)
