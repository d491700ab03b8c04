"""The twin file: one `.twin.npz` holding everything the runtime needs, and nothing executable.

Why one file (not a directory): the runtime logs the twin's hash with every job,
and an operator copies twins between machines; a single file is copied, renamed
and replaced atomically (we write a temp file and `os.replace` it), so a job can
never load half of an old twin and half of a new one, and its hash is simply
the hash of what is in it.

Layout (an ordinary npz, read with `np.load(..., allow_pickle=False)`; never pickle):
- numeric arrays: `pca_mean` (8,), `pca_modes` (8, r), `x_scale` (r,), `A` (d_z, d_z),
  `B` (d_z, p), `cheb_y_mm` (20,), `cheb_basis` (20, p), the encoder/decoder weights
  `enc_w{i}`, `enc_b{i}`, `enc_skip`, `dec_...` (stored (out, in)), and extras
  (`dmdc_A`, `dmdc_B`, `pca_singular_values`, `train_u_scale`, ...);
- `__header__`: uint8 array of UTF-8 JSON: format name, format version, architecture,
  the training config, the training data's hash, validation metrics, software version;
- `__sha256__`: uint8 array of the hex sha256 over the header bytes and every other array
  (name, dtype, shape, bytes, in name order). A file whose hash, version or shapes do not
  check out is refused with one BadInput line naming the file and the problem.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cellrt.errors import BadInput
from cellrt.twin.lift import Twin, mlp_names

FORMAT = "cellrt-twin"
VERSION = 1
SUFFIX = ".twin.npz"
# The name the recorder attaches a job's twin file under in its log (for `cellrt replay`), and the
# size from which it names the twin by hash only, so a huge twin cannot swell every log.
TWIN_ATTACHMENT = "twin.npz"
TWIN_ATTACH_MAX_BYTES = 5 * 1024 * 1024
_HEADER = "__header__"
_HASH = "__sha256__"


def content_hash(header_bytes: bytes, arrays: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    h.update(FORMAT.encode() + b"\0" + header_bytes + b"\0")
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(
            name.encode() + b"\0" + a.dtype.str.encode() + b"\0" + json.dumps(list(a.shape)).encode() + b"\0"
        )
        h.update(a.tobytes())
    return h.hexdigest()


def arch_of(twin: Twin) -> dict[str, Any]:
    return {
        "n_x": twin.n_x,
        "r": twin.r,
        "p": twin.p,
        "n_obs": twin.n_obs,
        "d_z": twin.d_z,
        "n_u": int(twin.cheb_basis.shape[0]),
        "hidden_enc": list(twin.hidden_enc),
        "hidden_dec": list(twin.hidden_dec),
        "activation": twin.activation,
    }


def twin_arrays(twin: Twin) -> dict[str, np.ndarray]:
    arrays = {
        "pca_mean": twin.pca_mean,
        "pca_modes": twin.pca_modes,
        "x_scale": twin.x_scale,
        "A": twin.A,
        "B": twin.B,
        "cheb_y_mm": twin.cheb_y_mm,
        "cheb_basis": twin.cheb_basis,
    }
    arrays.update(twin.weights)
    return {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in arrays.items()}


def _canonical(obj: Any) -> bytes:
    # allow_nan=False: a NaN metric would be written as a bare NaN token that strict JSON readers refuse.
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def save(
    path: str | Path, twin: Twin, header: Mapping[str, Any], extras: Mapping[str, np.ndarray] | None = None
) -> str:
    """Write the twin atomically; returns the content hash."""
    path = Path(path)
    arrays = twin_arrays(twin)
    for k, v in (extras or {}).items():
        if k in arrays or k.startswith("__"):
            raise ValueError(f"extra array name {k!r} is reserved")
        arrays[k] = np.ascontiguousarray(v, dtype=np.float64)
    head = dict(header)
    head.update(format=FORMAT, version=VERSION, arch=arch_of(twin), arrays=sorted(arrays))
    head_bytes = _canonical(head)
    digest = content_hash(head_bytes, arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            _write_npz(f, {**arrays, _HEADER: np.frombuffer(head_bytes, dtype=np.uint8),
                           _HASH: np.frombuffer(digest.encode(), dtype=np.uint8)})
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; the runtime may run as another user
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return digest


# Every member's zip timestamp (the earliest a zip can hold): np.savez stamps the time of writing,
# so two trainings of the same twin would differ in those bytes alone. The header says when it was made.
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def _write_npz(f: Any, members: Mapping[str, np.ndarray]) -> None:
    """What np.savez writes (one stored `.npy` per array, in order), with fixed member timestamps:
    the same twin is the same bytes."""
    with zipfile.ZipFile(f, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, arr in members.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.external_attr = 0o644 << 16
            with zf.open(info, "w", force_zip64=True) as out:
                np.lib.format.write_array(out, np.asanyarray(arr), allow_pickle=False)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    where = str(path)
    if not path.exists():
        raise BadInput(where, "no such twin file")
    if path.is_dir():
        raise BadInput(where, f"is a directory, expected a {SUFFIX} file")
    _check_sizes(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except ValueError as e:  # object arrays (pickle) are refused by allow_pickle=False
        raise BadInput(where, f"not a twin file: {e}") from None
    except (zipfile.BadZipFile, OSError, EOFError, KeyError) as e:
        raise BadInput(where, f"not a twin file (unreadable npz: {e})") from None
    except MemoryError:  # a tampered .npy header can declare any shape: bad input, not a crash
        raise BadInput(where, "not a twin file (an array declares a size beyond memory)") from None


MAX_ARRAYS = 256
MAX_UNPACKED_BYTES = 256 * 1024 * 1024  # a paper-size twin unpacks to about 1 MB


def _check_sizes(path: Path) -> None:
    """Before anything is decompressed: the entries' unpacked sizes (zip directory) and each array's
    declared size (its .npy header) are bounded and agree, so a small file cannot unpack to gigabytes."""
    where = str(path)
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_ARRAYS:
                raise BadInput(where, f"not a twin file ({len(infos)} arrays, at most {MAX_ARRAYS})")
            total = sum(i.file_size for i in infos)
            if total > MAX_UNPACKED_BYTES:
                raise BadInput(where, f"not a twin file (its arrays unpack to {total / 1e6:.0f} MB, "
                                      f"at most {MAX_UNPACKED_BYTES / 1e6:.0f} MB)")
            for info in infos:
                with zf.open(info) as f:
                    major, _ = np.lib.format.read_magic(f)
                    read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
                    shape, _, dtype = read(f, max_header_size=10_000)
                declared = int(np.prod(shape, dtype=object)) * dtype.itemsize
                if declared > info.file_size:
                    raise BadInput(where, f"not a twin file (array {info.filename!r} declares {declared} bytes, "
                                          f"its entry holds {info.file_size})")
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as e:
        raise BadInput(where, f"not a twin file (unreadable npz: {e})") from None


def load(path: str | Path) -> Twin:
    """Read and verify a twin file; every problem is one BadInput naming the file."""
    return load_with_extras(path)[0]


def load_with_extras(path: str | Path) -> tuple[Twin, dict[str, np.ndarray]]:
    """The verified twin and its extra arrays (DMDc baseline, singular values, ...)."""
    path = Path(path)
    where = str(path)
    raw = _read_npz(path)
    if _HEADER not in raw or _HASH not in raw:
        raise BadInput(where, "not a twin file (no __header__/__sha256__: a plain export or another npz?)")
    head_bytes = raw.pop(_HEADER)
    stored_hash = raw.pop(_HASH)
    if head_bytes.dtype != np.uint8 or head_bytes.ndim != 1 or stored_hash.dtype != np.uint8:
        raise BadInput(where, "malformed header arrays")
    head_raw = head_bytes.tobytes()
    try:
        header = json.loads(head_raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadInput(where, f"header is not valid JSON ({e})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise BadInput(where, f"not a {FORMAT} file")
    if header.get("version") != VERSION:
        raise BadInput(
            where,
            f"twin format version {header.get('version')!r} is not supported (this cellrt reads {VERSION})",
        )
    digest = content_hash(head_raw, raw)
    if digest != stored_hash.tobytes().decode("ascii", "replace"):
        raise BadInput(where, "content hash mismatch: the file was modified or corrupted after training")
    twin = _build(where, raw, {**header, "content_sha256": digest})
    return twin, {k: raw[k] for k in twin.header["extras"]}


def _build(where: str, raw: dict[str, np.ndarray], header: dict[str, Any]) -> Twin:
    arch = header.get("arch")
    try:
        n_x, r, p, n_obs, d_z, n_u = (int(arch[k]) for k in ("n_x", "r", "p", "n_obs", "d_z", "n_u"))
        hidden_enc = tuple(int(h) for h in arch["hidden_enc"])
        hidden_dec = tuple(int(h) for h in arch["hidden_dec"])
        activation = str(arch["activation"])
    except (TypeError, KeyError, ValueError) as e:
        raise BadInput(where, f"header has no valid 'arch' ({e!r})") from None
    from cellrt.twin.lift import ACTIVATIONS

    if activation not in ACTIVATIONS:
        raise BadInput(where, f"unknown activation {activation!r}")
    if d_z != n_obs + r:
        raise BadInput(where, f"d_z {d_z} != n_obs {n_obs} + r {r}")
    expected: dict[str, tuple[int, ...]] = {
        "pca_mean": (n_x,),
        "pca_modes": (n_x, r),
        "x_scale": (r,),
        "A": (d_z, d_z),
        "B": (d_z, p),
        "cheb_y_mm": (n_u,),
        "cheb_basis": (n_u, p),
    }
    expected.update(_mlp_shapes("enc", r, hidden_enc, n_obs))
    expected.update(_mlp_shapes("dec", n_obs, hidden_dec, r))
    for name, shape in expected.items():
        if name not in raw:
            raise BadInput(where, f"array {name!r} is missing")
        a = raw[name]
        if a.shape != shape:
            raise BadInput(where, f"array {name!r} has shape {a.shape}, expected {shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise BadInput(where, f"array {name!r} has dtype {a.dtype}, expected float")
        if not np.all(np.isfinite(a)):
            raise BadInput(where, f"array {name!r} has non-finite values")
    if np.any(raw["x_scale"] <= 0):
        raise BadInput(where, "x_scale must be positive")
    weights = {k: raw[k].astype(np.float64) for k in expected if k.startswith(("enc_", "dec_"))}
    return Twin(
        pca_mean=raw["pca_mean"].astype(np.float64),
        pca_modes=raw["pca_modes"].astype(np.float64),
        x_scale=raw["x_scale"].astype(np.float64),
        A=raw["A"].astype(np.float64),
        B=raw["B"].astype(np.float64),
        weights=weights,
        hidden_enc=hidden_enc,
        hidden_dec=hidden_dec,
        activation=activation,
        cheb_y_mm=raw["cheb_y_mm"].astype(np.float64),
        cheb_basis=raw["cheb_basis"].astype(np.float64),
        header={**header, "extras": sorted(set(raw) - set(expected))},
    )


def _mlp_shapes(prefix: str, d_in: int, hidden: tuple[int, ...], d_out: int) -> dict[str, tuple[int, ...]]:
    dims = [d_in, *hidden, d_out]
    names = mlp_names(prefix, len(hidden))
    shapes: dict[str, tuple[int, ...]] = {}
    for i in range(len(hidden) + 1):
        shapes[names[2 * i]] = (dims[i + 1], dims[i])
        shapes[names[2 * i + 1]] = (dims[i + 1],)
    shapes[names[-1]] = (d_out, d_in)
    return shapes


def file_hash(path: str | Path) -> str:
    """The verified content hash of a twin file (what a job log records as the twin's identity)."""
    return str(load(path).header["content_sha256"])


def export_plain(twin: Twin, out: str | Path, extras: Mapping[str, np.ndarray] | None = None) -> None:
    """A plain npz (no header/hash arrays) for other tools: arrays plus the header as a JSON string."""
    arrays = twin_arrays(twin)
    arrays.update({k: np.asarray(v, dtype=np.float64) for k, v in (extras or {}).items()})
    header = {k: v for k, v in twin.header.items() if k not in ("extras", "arrays", _HASH)}
    # A 0-d unicode array, not an object array: it loads with allow_pickle=False.
    arrays["header_json"] = np.array(json.dumps(header, sort_keys=True))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        np.savez(f, **arrays)
