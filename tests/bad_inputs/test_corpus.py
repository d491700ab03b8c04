"""The bad-input corpus: every malformed input is exit 2 and ONE line naming the file, the key and
the problem; no traceback; nothing starts and nothing moves.

Kinds and where their cases live:

- plans (`cellrt dry-run PLAN`): tests/bad_inputs/plans/*.toml, one defect each, run through the
  real CLI in a subprocess. The first lines say what the one line must contain:
  `# expect-key: <key>` (`-` = the file as a whole) and `# expect: <fragment>`. Besides the
  exit code and the line, a dry run must never get past its checks: no log file, no
  `cellrt-dry-run-*` work directory (made just before the first process starts) and, run
  in-process, no subprocess.Popen at all.
- cell files (`cellrt router --bus-config F`, `cellrt record --bus-config F`):
  tests/bad_inputs/cell/*.json5, the same header with `//`, plus `// commands:` naming the
  commands that run it.
- twin files (`cellrt twin show`, `cellrt dry-run`): made in the test from the shipped twin by
  the mutations in TWIN_CASES (binary files: each mutation is documented there).
- datasets (`cellrt train`): made from a synthetic dataset by the mutations in DATA_CASES.
- bus messages: MESSAGE_CASES, decoded by cellrt.messages.decode and sent to a live subscriber,
  which must count and drop every one of them.
- device replies: REPLY_CASES, a tiny bus peer that answers commands with malformed replies;
  the runtime's client must raise DeviceError naming the node.

The file cases run as subprocesses in parallel (each CLI start is 0.3-1 s); twins and datasets
run in-process through cellrt.cli.main, with a few representative ones through a subprocess.
"""

from __future__ import annotations

import io
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time
import zipfile
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from cellrt import cli, topics
from cellrt import messages as m
from cellrt.bus.session import Bus, BusConfig
from cellrt.clients import Commander, DeviceError, ViconClient
from cellrt.errors import BadInput
from cellrt.twin import dataset, twinfile

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
TWIN = ROOT / "plans" / "twins" / "default.twin.npz"
CELL = "cell1"
# The corpus plans are this valid plan plus one defect each.
BASE_PLAN = f"""[job]
name = "corpus"
twin = "{TWIN}"

[target]
curve = "arc"
scale_mm = -40.0
"""
_EXPECT = re.compile(r"^\s*(?:#|//)\s*(expect-key|expect|commands):\s*(.*?)\s*$")


@dataclass(frozen=True)
class FileCase:
    path: Path
    key: str  # "" = the file as a whole
    fragment: str
    commands: tuple[str, ...]

    @property
    def id(self) -> str:
        return self.path.stem


def _file_cases(kind: str, suffix: str, default_commands: tuple[str, ...]) -> list[FileCase]:
    cases = []
    for p in sorted((HERE / kind).glob(f"*{suffix}")):
        head = {}
        for line in p.read_text().splitlines()[:8]:
            if mt := _EXPECT.match(line):
                head[mt.group(1)] = mt.group(2)
        assert "expect-key" in head and "expect" in head, f"{p}: no expect-key/expect header"
        key = "" if head["expect-key"] == "-" else head["expect-key"]
        cmds = tuple(head["commands"].split()) if "commands" in head else default_commands
        cases.append(FileCase(p, key, head["expect"], cmds))
    return cases


PLAN_CASES = _file_cases("plans", ".toml", ("dry-run",))
CELL_CASES = _file_cases("cell", ".json5", ("router", "record"))
_FAKE_CELL_PORTS: dict[str, int] = {}


@dataclass
class Run:
    rc: int
    stdout: str
    stderr: str
    seconds: float
    tmpdir: Path
    out: Path  # the log / output file the command was told to write


def one_line(run: Run | tuple[int, str], command: str) -> str:
    """The single error line of a bad-input run, after checking exit 2 and no traceback."""
    rc, err = (run.rc, run.stderr) if isinstance(run, Run) else run
    assert rc == 2, (rc, err)
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"cellrt {command}: error: "), lines[0]
    return lines[0]


def _cli(argv: list[str], tmpdir: Path, out: Path, timeout: float = 60.0) -> Run:
    tmpdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmpdir), PYTHONUNBUFFERED="1")
    t0 = time.monotonic()
    r = subprocess.run(
        [sys.executable, "-m", "cellrt.cli", *argv], capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env
    )
    return Run(r.returncode, r.stdout, r.stderr, time.monotonic() - t0, tmpdir, out)


def _file_argv(case: FileCase, command: str, out: Path) -> list[str]:
    if command == "dry-run":
        return ["dry-run", str(case.path), "--log", str(out), "--quiet"]
    if command == "fake-cell":  # it would start a router there: the test checks nothing listens
        return ["fake-cell", "up", "--plan", str(case.path), "--bus", f"tcp/127.0.0.1:{_FAKE_CELL_PORTS[case.id]}"]
    if command == "router":
        return ["router", "--bus-config", str(case.path)]
    return ["record", "--bus-config", str(case.path), "--out", str(out)]


@pytest.fixture(scope="module")
def file_runs(tmp_path_factory, bad_twins, bad_data):
    """Every subprocess run of the corpus, a few at a time (futures by (case, command)): the plan
    and cell-file cases, and the representative twin, dataset and --seed cases."""
    base = tmp_path_factory.mktemp("runs")
    pool = ThreadPoolExecutor(max_workers=max(2, min(6, 2 * (os.cpu_count() or 1))))
    futures: dict[tuple[str, str], Future[Run]] = {}

    def submit(key: tuple[str, str], argv: list[str], d: Path, out: Path) -> None:
        futures[key] = pool.submit(_cli, argv, d / "tmp", out)

    for case in PLAN_CASES:
        if "fake-cell" in case.commands:
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                _FAKE_CELL_PORTS[case.id] = sock.getsockname()[1]
    for kind, cases in (("plan", PLAN_CASES), ("cell", CELL_CASES)):
        for case in cases:
            for command in case.commands:
                d = base / f"{kind}-{case.id}-{command}"
                submit((case.id, command), _file_argv(case, command, d / "out.mcap"), d, d / "out.mcap")
    for name in REAL_TWIN_CASES:
        d = base / f"twin-{name}"
        d.mkdir()
        plan = d / "plan.toml"
        plan.write_text(BASE_PLAN.replace(str(TWIN), str(bad_twins[name])))
        submit((f"twin:{name}", "dry-run"), ["dry-run", str(plan), "--log", str(d / "x.mcap")], d, d / "x.mcap")
        submit((f"twin:{name}", "twin"), ["twin", "show", str(bad_twins[name])], d, d / "none")
    for name in REAL_DATA_CASES:
        d = base / f"data-{name}"
        submit((f"data:{name}", "train"), ["train", str(bad_data[name]), "--out", str(d / "t.twin.npz"), "--quiet"],
               d, d / "t.twin.npz")
    d = base / "seed"
    d.mkdir()
    (d / "ok.toml").write_text(BASE_PLAN)
    submit(("seed", "dry-run"), ["dry-run", str(d / "ok.toml"), "--seed", "-3", "--log", str(d / "x.mcap")], d, d / "x.mcap")
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def _check_started_nothing(run: Run) -> None:
    assert not run.out.exists() and not run.out.with_name(run.out.name + ".part").exists(), "a log was opened"
    # dry-run makes its children's log directory (mkdtemp) right before the first process starts.
    started = [p.name for p in run.tmpdir.iterdir() if p.name.startswith("cellrt-dry-run-")]
    assert not started, f"the dry run got as far as starting processes: {started}"


# --- the corpus as a whole ---------------------------------------------------------------------


def test_the_corpus_is_big_enough(file_runs):
    # Asking for file_runs starts the subprocess runs: they work while the in-process cases run.
    assert len(PLAN_CASES) >= 30 and len(CELL_CASES) >= 15
    assert len(TWIN_CASES) >= 15 and len(DATA_CASES) >= 15 and len(MESSAGE_CASES) >= 15 and len(REPLY_CASES) >= 10


# --- twin files --------------------------------------------------------------------------------


def _twin_raw() -> tuple[dict[str, np.ndarray], dict]:
    with np.load(TWIN, allow_pickle=False) as z:
        raw = {k: z[k] for k in z.files}
    return raw, json.loads(raw["__header__"].tobytes())


def _write_twin(path: Path, arrays: dict[str, np.ndarray], header: bytes | dict | None = None, resign: bool = True) -> None:
    """Write arrays as a twin file; `resign` recomputes the hash so that the check under test is
    the one that fires (not the hash check)."""
    arrays = dict(arrays)
    old_head = arrays.pop("__header__").tobytes()
    old_hash = arrays.pop("__sha256__").tobytes()
    head = old_head if header is None else header if isinstance(header, bytes) else json.dumps(header).encode()
    digest = twinfile.content_hash(head, arrays).encode() if resign else old_hash
    with open(path, "wb") as f:
        np.savez(f, **arrays, __header__=np.frombuffer(head, np.uint8), __sha256__=np.frombuffer(digest, np.uint8))


class Pwn:
    """Unpickling this creates MARKER: a twin that is ever unpickled leaves the file behind."""

    marker = ""

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _arr(raw, **changes):
    out = dict(raw)
    for k, v in changes.items():
        if v is None:
            del out[k]
        else:
            out[k] = v
    return out


def _pickled(obj) -> np.ndarray:
    a = np.empty(1, dtype=object)
    a[0] = obj
    return a


def _tw_truncated(p, raw, head):
    """The first half of a good twin file (a copy cut short)."""
    b = TWIN.read_bytes()
    p.write_bytes(b[: len(b) // 2])


def _tw_empty(p, raw, head):
    """A file of zero bytes."""
    p.write_bytes(b"")


def _tw_text(p, raw, head):
    """A text file named .twin.npz (not an npz at all)."""
    p.write_text("A = [[1, 0], [0, 1]]\n")


def _tw_directory(p, raw, head):
    """A directory where the twin file should be."""
    p.mkdir()


def _tw_missing(p, raw, head):
    """No file at all."""


def _tw_tampered_array(p, raw, head):
    """One entry of A changed by 1e-3 after training, the stored hash kept."""
    A = raw["A"].copy()
    A[0, 0] += 1e-3
    _write_twin(p, _arr(raw, A=A), resign=False)


def _tw_tampered_header(p, raw, head):
    """A validation metric edited in the header, the stored hash kept."""
    h = dict(head, metrics=dict(head["metrics"], val_one_step_mae_mm=1e-6))
    _write_twin(p, raw, json.dumps(h, sort_keys=True, separators=(",", ":")).encode(), resign=False)


def _tw_wrong_shape(p, raw, head):
    """A with its last row and column cut (re-signed: the shape check must catch it)."""
    _write_twin(p, _arr(raw, A=raw["A"][:-1, :-1]))


def _tw_wrong_dims(p, raw, head):
    """The header claims 7 trackers; the arrays are for 8 (re-signed)."""
    _write_twin(p, raw, dict(head, arch=dict(head["arch"], n_x=7)))


def _tw_nan(p, raw, head):
    """A NaN in B (re-signed)."""
    B = raw["B"].copy()
    B[3, 1] = np.nan
    _write_twin(p, _arr(raw, B=B))


def _tw_int_dtype(p, raw, head):
    """pca_mean stored as int64 (re-signed)."""
    _write_twin(p, _arr(raw, pca_mean=raw["pca_mean"].astype(np.int64)))


def _tw_missing_array(p, raw, head):
    """x_scale left out (re-signed)."""
    _write_twin(p, _arr(raw, x_scale=None))


def _tw_negative_scale(p, raw, head):
    """x_scale negated (re-signed)."""
    _write_twin(p, _arr(raw, x_scale=-raw["x_scale"]))


def _tw_version(p, raw, head):
    """A format version this cellrt does not read."""
    _write_twin(p, raw, dict(head, version=99))


def _tw_header_not_json(p, raw, head):
    """A header that is not JSON."""
    _write_twin(p, raw, b"{format: cellrt-twin")


def _tw_no_arch(p, raw, head):
    """A header without its architecture."""
    _write_twin(p, raw, {k: v for k, v in head.items() if k != "arch"})


def _tw_code_activation(p, raw, head):
    """Code where the activation's name belongs: a name that does not exist, never run."""
    _write_twin(p, raw, dict(head, arch=dict(head["arch"], activation="__import__('os').system('id')")))


def _tw_plain_export(p, raw, head):
    """What `cellrt twin export` writes: arrays without header and hash."""
    twinfile.export_plain(twinfile.load(TWIN), p)


def _tw_pickled_extra(p, raw, head):
    """An extra object array whose unpickling would create the marker file."""
    with open(p, "wb") as f:
        np.savez(f, **raw, evil=_pickled(Pwn()))


def _tw_pickled_a(p, raw, head):
    """A itself replaced by an object array (pickle)."""
    with open(p, "wb") as f:
        np.savez(f, **_arr(raw, A=_pickled(Pwn())))


def _tw_huge_shape(p, raw, head):
    """A tiny member whose .npy header declares 10^11 floats (bad input, not a MemoryError)."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.zeros(3))
    bomb = buf.getvalue().replace(b"(3,)", b"(100000000000,)")
    with zipfile.ZipFile(p, "w") as z:
        for k, v in raw.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, v)
            z.writestr(k + ".npy", b.getvalue())
        z.writestr("bomb.npy", bomb)


def _tw_unpacks_huge(p, raw, head):
    """An extra array of 300 MB of zeros, deflated to a few hundred kB: a reader that unpacks every
    array, whole, before checking the names would need the 300 MB."""
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for k, v in raw.items():
            b = io.BytesIO()
            np.lib.format.write_array(b, v)
            z.writestr(k + ".npy", b.getvalue())
        with z.open("extra.npy", "w", force_zip64=True) as f:
            n = 300 * 1024 * 1024 // 8
            np.lib.format.write_array_header_1_0(f, {"descr": "<f8", "fortran_order": False, "shape": (n,)})
            chunk = bytes(8 * 1024 * 1024)
            for _ in range(n * 8 // len(chunk)):
                f.write(chunk)


def _tw_header_float(p, raw, head):
    """The header stored as floats instead of UTF-8 bytes."""
    with open(p, "wb") as f:
        np.savez(f, **_arr(raw, __header__=raw["__header__"].astype(np.float64)))


# name -> (mutation, fragment of the one line, the array/key it names or "")
TWIN_CASES = {
    "truncated": (_tw_truncated, "not a twin file", ""),
    "empty": (_tw_empty, "not a twin file", ""),
    "not-an-npz": (_tw_text, "not a twin file", ""),
    "directory": (_tw_directory, "is a directory", ""),
    "missing": (_tw_missing, "no such twin file", ""),
    "tampered-array": (_tw_tampered_array, "content hash mismatch", ""),
    "tampered-header": (_tw_tampered_header, "content hash mismatch", ""),
    "wrong-shape": (_tw_wrong_shape, "has shape (259, 259), expected (260, 260)", "'A'"),
    "wrong-dimensions": (_tw_wrong_dims, "has shape (8,), expected (7,)", "'pca_mean'"),
    "nan": (_tw_nan, "non-finite values", "'B'"),
    "int-dtype": (_tw_int_dtype, "expected float", "'pca_mean'"),
    "missing-array": (_tw_missing_array, "is missing", "'x_scale'"),
    "negative-scale": (_tw_negative_scale, "must be positive", "x_scale"),
    "unknown-version": (_tw_version, "version 99 is not supported", ""),
    "header-not-json": (_tw_header_not_json, "header is not valid JSON", ""),
    "header-floats": (_tw_header_float, "malformed header arrays", ""),
    "no-arch": (_tw_no_arch, "no valid 'arch'", "arch"),
    "code-activation": (_tw_code_activation, "unknown activation", ""),
    "plain-export": (_tw_plain_export, "no __header__/__sha256__", ""),
    "pickled-extra": (_tw_pickled_extra, "Object arrays cannot be loaded", ""),
    "pickled-A": (_tw_pickled_a, "Object arrays cannot be loaded", ""),
    "huge-declared-shape": (_tw_huge_shape, "declares 800000000000 bytes, its entry holds", "'bomb.npy'"),
    "unpacks-huge": (_tw_unpacks_huge, "its arrays unpack to 311 MB, at most 268 MB", ""),
}


@pytest.fixture(scope="module")
def unpickled_marker(tmp_path_factory) -> Path:
    """Where a Pwn in any corpus file would leave its mark if anything unpickled it."""
    p = tmp_path_factory.mktemp("marker") / "UNPICKLED"
    Pwn.marker = str(p)
    return p


@pytest.fixture(scope="module")
def bad_twins(tmp_path_factory, unpickled_marker) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("twins")
    raw, head = _twin_raw()
    out = {}
    for name, (mutate, _, _) in TWIN_CASES.items():
        p = d / f"{name}.twin.npz"
        mutate(p, dict(raw), dict(head))
        out[name] = p
    return out


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", list(TWIN_CASES))
def test_bad_twin_is_exit_2_one_line(name, bad_twins, capsys):
    _, fragment, key = TWIN_CASES[name]
    path = bad_twins[name]
    line = one_line((cli.main(["twin", "show", str(path)]), capsys.readouterr().err), "twin")
    assert f"error: {path}: " in line and fragment in line and key in line, line
    assert not Path(Pwn.marker).exists(), "a twin file was unpickled"


REAL_TWIN_CASES = ("truncated", "tampered-array", "pickled-extra")


@pytest.mark.timeout(180)
@pytest.mark.parametrize("name", REAL_TWIN_CASES)
def test_bad_twin_through_a_real_dry_run_starts_nothing(name, bad_twins, file_runs):
    path = bad_twins[name]
    run = file_runs[(f"twin:{name}", "dry-run")].result()
    line = one_line(run, "dry-run")
    assert f"error: {path}: " in line and TWIN_CASES[name][1] in line, line
    _check_started_nothing(run)
    assert TWIN_CASES[name][1] in one_line(file_runs[(f"twin:{name}", "twin")].result(), "twin")
    assert not Path(Pwn.marker).exists()


# --- datasets for `cellrt train` --------------------------------------------------------------


def _good_data():
    d = dataset.synthetic(12, 6, seed=5)
    return d.X.copy(), d.U.copy()


def _save(p: Path, **arrays) -> None:
    with open(p, "wb") as f:
        np.savez(f, **arrays)


def _ds(mutate):
    def make(p: Path) -> None:
        X, U = _good_data()
        _save(p, **mutate(X, U))

    make.__doc__ = mutate.__doc__
    return make


def _nan(X, U):
    """A NaN in X."""
    X[2, 3, 4] = np.nan
    return dict(X=X, U=U)


def _inf(X, U):
    """An infinity in U."""
    U[0, 0, 0] = np.inf
    return dict(X=X, U=U)


def _raw_bytes(data: bytes):
    def make(p: Path) -> None:
        p.write_bytes(data)

    return make


def _truncated(p: Path) -> None:
    """A good dataset cut to half its bytes."""
    X, U = _good_data()
    buf = io.BytesIO()
    np.savez(buf, X=X, U=U)
    p.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])


def _pickled_names(p: Path) -> None:
    """`names` as an object array whose unpickling would create the marker file."""
    X, U = _good_data()
    _save(p, X=X, U=U, names=_pickled(Pwn()))


def _pickled_x(p: Path) -> None:
    """X as an object array (pickle)."""
    _, U = _good_data()
    _save(p, X=_pickled(Pwn()), U=U)


def _directory(p: Path) -> None:
    """A directory named like a dataset."""
    p.mkdir()


# name -> (maker, fragment); every case names its file (`DATA` files are tmp/<name>.npz)
DATA_CASES = {
    "nan": (_ds(_nan), "X has 1 non-finite values"),
    "inf": (_ds(_inf), "U has 1 non-finite values"),
    "x-2d": (_ds(lambda X, U: dict(X=X[..., 0], U=U)), "X must be parts x (N+1) x 8"),
    "x-7-trackers": (_ds(lambda X, U: dict(X=X[..., :7], U=U)), "X must be parts x (N+1) x 8"),
    "u-19-points": (_ds(lambda X, U: dict(X=X, U=U[..., :19])), "U must be parts x N x 20"),
    "parts-differ": (_ds(lambda X, U: dict(X=X[:5], U=U)), "X has 5 parts but U has 12"),
    "cycles-differ": (_ds(lambda X, U: dict(X=X, U=U[:, :5])), "one more snapshot"),
    "no-cycles": (_ds(lambda X, U: dict(X=X[:, :1], U=U[:, :0])), "no cycles"),
    "too-few-parts": (_ds(lambda X, U: dict(X=X[:3], U=U[:3])), "too few parts: 3"),
    "zero-parts": (_ds(lambda X, U: dict(X=X[:0], U=U[:0])), "too few parts: 0"),
    "string-dtype": (_ds(lambda X, U: dict(X=X.astype(str), U=U)), "X must be real numbers"),
    "bool-dtype": (_ds(lambda X, U: dict(X=X, U=U > 0)), "U must be real numbers"),
    "complex-dtype": (_ds(lambda X, U: dict(X=X.astype(complex), U=U)), "X must be real numbers"),
    "missing-x": (_ds(lambda X, U: dict(U=U)), "missing array(s) X"),
    "missing-u": (_ds(lambda X, U: dict(X=X)), "missing array(s) U"),
    "scalar-x": (_ds(lambda X, U: dict(X=np.float64(3.0), U=U)), "got shape ()"),
    "truncated": (_truncated, "not an npz file"),
    "empty": (_raw_bytes(b""), "not an npz file"),
    "not-an-npz": (_raw_bytes(b"X,U\n1,2\n"), "unreadable npz"),
    "pickled-names": (_pickled_names, "Object arrays cannot be loaded"),
    "pickled-x": (_pickled_x, "Object arrays cannot be loaded"),
    # `cellrt train` reads a directory as a campaign folder: one without a manifest is refused as that.
    "directory": (_directory, "not a campaign folder (no manifest.json)"),
}


@pytest.fixture(scope="module")
def bad_data(tmp_path_factory, unpickled_marker) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("data")
    out = {}
    for name, (make, _) in DATA_CASES.items():
        p = d / f"{name}.npz"
        make(p)
        out[name] = p
    return out


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", list(DATA_CASES))
def test_bad_dataset_is_exit_2_one_line(name, bad_data, capsys, tmp_path):
    path, out = bad_data[name], tmp_path / "t.twin.npz"
    code = cli.main(["train", str(path), "--out", str(out), "--quiet"])
    line = one_line((code, capsys.readouterr().err), "train")
    assert f"error: {path}: " in line and DATA_CASES[name][1] in line, line
    assert not out.exists() and not Path(Pwn.marker).exists()


@pytest.mark.timeout(60)
def test_datasets_with_different_cycle_counts_name_the_odd_file(tmp_path, capsys):
    X, U = _good_data()
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    _save(a, X=X, U=U)
    _save(b, X=X[:, :6], U=U[:, :5])
    line = one_line((cli.main(["train", str(a), str(b), "--out", str(tmp_path / "t.twin.npz")]), capsys.readouterr().err), "train")
    assert f"error: {b}: has N = 5 cycles per part, but {a} has 6" in line


REAL_DATA_CASES = ("nan", "truncated", "missing-x", "pickled-x")


@pytest.mark.timeout(180)
@pytest.mark.parametrize("name", REAL_DATA_CASES)
def test_bad_dataset_through_a_real_train(name, bad_data, file_runs):
    path, run = bad_data[name], file_runs[(f"data:{name}", "train")].result()
    line = one_line(run, "train")
    assert f"error: {path}: " in line and DATA_CASES[name][1] in line, line
    assert not run.out.exists() and not Path(Pwn.marker).exists()


# --- bus messages ------------------------------------------------------------------------------


def _snapshot(**over) -> bytes:
    d = {"job_id": "j", "cycle": 1, "deflection_mm": [0.0, 0.0, -1.0, -3.0, -6.0, -10.0, -15.0, -21.0], "frames": 10}
    d.update(over)
    return json.dumps(d).encode()


_Y = [6.0 * i * 120 / 114 for i in range(20)]

# name -> (type, payload, fragment of the BadInput)
MESSAGE_CASES: dict[str, tuple[type[m.Message], bytes, str]] = {
    "not-json": (m.Snapshot, b"deflection_mm: [0, 0]", "not a JSON Snapshot"),
    "empty": (m.Snapshot, b"", "not a JSON Snapshot"),
    "binary": (m.Snapshot, b"\x00\xff\xfe\x81", "not a JSON Snapshot"),
    "truncated": (m.Snapshot, _snapshot()[:40], "not a JSON Snapshot"),
    "array-not-object": (m.Snapshot, b"[1, 2, 3]", "Expected `object`, got `array`"),
    "missing-field": (m.Snapshot, b'{"job_id": "j", "cycle": 1}', "missing required field `deflection_mm`"),
    "wrong-type": (m.Snapshot, _snapshot(cycle="one"), "Expected `int`, got `str` - at `$.cycle`"),
    "wrong-length": (m.Snapshot, _snapshot(deflection_mm=[1.0, 2.0]), "length >= 8 - at `$.deflection_mm`"),
    "string-in-vector": (m.Snapshot, _snapshot(deflection_mm=["0"] * 8), "at `$.deflection_mm[0]`"),
    "negative-cycle": (m.Snapshot, _snapshot(cycle=-1), ">= 0 - at `$.cycle`"),
    "unknown-field": (m.Snapshot, _snapshot(extra=1), "unknown field `extra`"),
    "nan-token": (m.Snapshot, _snapshot().replace(b"-21.0", b"NaN"), "not a JSON Snapshot"),
    "infinity-token": (m.Snapshot, _snapshot().replace(b"-21.0", b"-Infinity"), "not a JSON Snapshot"),
    "overflow-to-inf": (m.Snapshot, _snapshot().replace(b"-21.0", b"-1e999"), "Number out of range"),
    "deeply-nested": (m.Reply, b'{"job_id": "j", "seq": 1, "status": "done", "result": {"x": ' + b"[" * 200_000 + b"]" * 200_000 + b"}}", "nested too deeply"),
    "bad-enum": (m.Reply, b'{"job_id": "j", "seq": 1, "status": "ok"}', "Invalid enum value 'ok'"),
    "toolpath-21-points": (m.Toolpath, json.dumps({"y_mm": _Y + [120.0], "z_mm": [0.0] * 21}).encode(), "length <= 20"),
    "command-bad-action": (m.Command, b'{"job_id": "j", "seq": 1, "deadline_ns": 1, "action": "Run; rm -rf /"}', "matching regex"),
    "heartbeat-bad-node": (m.Heartbeat, b'{"node": "../arm", "seq": 1}', "matching regex"),
}


@pytest.mark.parametrize("name", list(MESSAGE_CASES))
def test_bad_message_is_one_line_naming_where(name):
    cls, payload, fragment = MESSAGE_CASES[name]
    with pytest.raises(BadInput) as e:
        m.decode(payload, cls, where="cell/cell1/vicon/snapshot")
    text = str(e.value)
    assert text.startswith("cell/cell1/vicon/snapshot: ") and fragment in text and "\n" not in text, text


@pytest.mark.timeout(30)
def test_a_live_subscriber_counts_and_drops_every_bad_message(router):
    key = topics.VICON_SNAPSHOT.key(CELL)
    bad = [payload for cls, payload, _ in MESSAGE_CASES.values() if cls is m.Snapshot]
    with Bus(BusConfig.client(router), CELL, "vicon") as pub, Bus(BusConfig.client(router), CELL, "runtime") as sub:
        got: list[m.Message] = []
        done = threading.Event()
        sub.subscribe(topics.VICON_SNAPSHOT, m.Snapshot, lambda msg, k: (got.append(msg), done.set()))
        time.sleep(0.3)
        for payload in bad:
            pub.session.put(key, payload, attachment=b"Snapshot")
        good = m.Snapshot(job_id="j", cycle=1, deflection_mm=[0.0] * 8)
        pub.publish(key, good)  # after the bad ones: once it is here, they have all arrived
        assert done.wait(5.0), f"the good snapshot never came ({sub.decode_errors} dropped)"
        time.sleep(0.1)
    assert got == [good]
    assert sub.decode_errors == len(bad)


# --- device replies ----------------------------------------------------------------------------


def _reply(cmd: m.Command, **over) -> bytes:
    d = {"job_id": cmd.job_id, "seq": cmd.seq, "status": "done", "reason": "", "result": {}}
    d.update(over)
    return json.dumps(d).encode()


# action -> (what the fake driver answers, fragment of the DeviceError); the client must never
# take one of these for a "done".
REPLY_CASES = {
    "not_json": (lambda c: b"done", "malformed reply: reply from arm: not a JSON Reply"),
    "empty": (lambda c: b"", "malformed reply"),
    "not_object": (lambda c: b'["done"]', "Expected `object`"),
    "no_status": (lambda c: json.dumps({"job_id": c.job_id, "seq": c.seq}).encode(), "missing required field `status`"),
    "bad_status": (lambda c: _reply(c, status="ok"), "Invalid enum value 'ok'"),
    "seq_as_string": (lambda c: _reply(c, seq=str(c.seq)), "Expected `int`, got `str` - at `$.seq`"),
    "unknown_field": (lambda c: _reply(c, moved=True), "unknown field `moved`"),
    "nan_result": (lambda c: _reply(c).replace(b'"result": {}', b'"result": {"force_n": NaN}'), "not a JSON Reply"),
    "overflow_result": (lambda c: _reply(c).replace(b'"result": {}', b'"result": {"force_n": 1e999}'), "Number out of range"),
    "deep_result": (lambda c: _reply(c).replace(b'"result": {}', b'"result": {"x": ' + b"[" * 200_000 + b"]" * 200_000 + b"}"), "nested too deeply"),
    "wrong_seq": (lambda c: _reply(c, seq=c.seq + 1), "answers job job-1 #"),
    "replayed_seq": (lambda c: _reply(c, seq=0), "answers job job-1 #0"),
    "wrong_job": (lambda c: _reply(c, job_id="other-job"), "answers job other-job"),
    "refused": (lambda c: _reply(c, status="refused", reason="not armed"), "refused: not armed"),
    "error_reply": (None, "no reply from arm"),
}


@pytest.fixture
def fake_arm(router):
    """A driver that answers each command with the malformed reply its action names."""
    bus = Bus(BusConfig.client(router), CELL, "arm").open()
    key = topics.command_key(CELL, "arm")

    def on_query(query):
        try:
            cmd = m.decode(query.payload.to_bytes(), m.Command)
            make = REPLY_CASES[cmd.action][0] if cmd.action in REPLY_CASES else None
            if make is None:
                query.reply_err(b"the device caught fire")
            else:
                query.reply(key, make(cmd), attachment=b"Reply")
        finally:
            query.drop()

    bus._keep(bus.session.declare_queryable(key, on_query))
    bus.declare_alive()
    with Bus(BusConfig.client(router), CELL, "runtime") as rt:
        assert rt.wait_for({"arm"}, 5.0) == set()
        yield rt
    bus.close()


@pytest.mark.timeout(60)
def test_malformed_device_replies_are_device_errors_naming_the_node(fake_arm):
    commander = Commander(fake_arm, "job-1")
    for action, (_, fragment) in REPLY_CASES.items():
        t0 = time.monotonic()
        with pytest.raises(DeviceError) as e:
            commander.send("arm", action, 2.0)
        assert e.value.node == "arm" and str(e.value).startswith(f"arm {action}: "), (action, str(e.value))
        assert fragment in str(e.value), (action, str(e.value))
        assert "\n" not in str(e.value)
        assert time.monotonic() - t0 < 2.5, action


@pytest.mark.timeout(60)
def test_a_malformed_snapshot_in_a_done_reply_is_a_device_error(router):
    bus = Bus(BusConfig.client(router), CELL, "vicon").open()
    key = topics.command_key(CELL, "vicon")
    answers = iter([{"deflection_mm": [1.0, 2.0]}, {"deflection_mm": [0.0] * 8, "cycle": "x"}, None])

    def on_query(query):
        cmd = m.decode(query.payload.to_bytes(), m.Command)
        query.reply(key, _reply(cmd, result={"snapshot": next(answers)}), attachment=b"Reply")
        query.drop()

    bus._keep(bus.session.declare_queryable(key, on_query))
    try:
        with Bus(BusConfig.client(router), CELL, "runtime") as rt:
            vicon = ViconClient(Commander(rt, "job-1"))
            for fragment in ("length >= 8", "Expected `int`", "Expected `object`, got `null`"):
                with pytest.raises(DeviceError, match=f"vicon capture: malformed snapshot: .*{re.escape(fragment)}"):
                    vicon.capture(10, 2.0)
    finally:
        bus.close()


# --- plans (their subprocess runs started with the first test) ---------------------------------


@pytest.mark.timeout(180)
@pytest.mark.parametrize("case", PLAN_CASES, ids=lambda c: c.id)
def test_bad_plan_is_exit_2_one_line_and_starts_nothing(case, file_runs):
    run = file_runs[(case.id, "dry-run")].result()
    line = one_line(run, "dry-run")
    assert f"error: {case.path}" in line, line
    if case.key:
        assert f"{case.path}: {case.key}" in line, line
    assert case.fragment in line, line
    assert run.stdout == ""
    _check_started_nothing(run)


@pytest.mark.timeout(180)
@pytest.mark.parametrize("case", [c for c in PLAN_CASES if "fake-cell" in c.commands], ids=lambda c: c.id)
def test_bad_plan_for_the_fake_cell_is_exit_2_and_starts_no_router(case, file_runs):
    run = file_runs[(case.id, "fake-cell")].result()
    line = one_line(run, "fake-cell")
    assert f"error: {case.path}: {case.key}" in line and case.fragment in line, line
    with socket.socket() as sock:  # the router it would have started listens nowhere
        assert sock.connect_ex(("127.0.0.1", _FAKE_CELL_PORTS[case.id])) != 0


@pytest.mark.timeout(60)
def test_bad_plans_in_process_never_spawn_a_process(monkeypatch, capsys, tmp_path, file_runs):
    """The same corpus through cellrt.cli.main with process creation made impossible."""
    for f in file_runs.values():  # the subprocess runs must be over before Popen is disabled
        f.result()
    spawned: list[object] = []

    class NoPopen:
        def __init__(self, *a, **kw):
            spawned.append(a)
            raise AssertionError("a process was started for a bad plan")

    monkeypatch.setattr(subprocess, "Popen", NoPopen)
    monkeypatch.setattr(os, "fork", NoPopen)
    for case in PLAN_CASES:
        code = cli.main(["dry-run", str(case.path), "--log", str(tmp_path / "x.mcap"), "--quiet"])
        line = one_line((code, capsys.readouterr().err), "dry-run")
        assert case.fragment in line, (case.id, line)
    assert spawned == [] and not (tmp_path / "x.mcap").exists()


@pytest.mark.timeout(180)
def test_dry_run_with_a_negative_seed_option_is_bad_input(file_runs):
    # The --seed option reaches the same check as the plan's fake.seed (it once killed the fake world).
    run = file_runs[("seed", "dry-run")].result()
    assert "--seed: expected an integer >= 0" in one_line(run, "dry-run")
    _check_started_nothing(run)


# --- cell (bus config) files -------------------------------------------------------------------


@pytest.mark.timeout(180)
@pytest.mark.parametrize(
    "case, command", [(c, cmd) for c in CELL_CASES for cmd in c.commands], ids=lambda x: getattr(x, "id", x)
)
def test_bad_cell_file_is_exit_2_one_line(case, command, file_runs):
    run = file_runs[(case.id, command)].result()
    line = one_line(run, command)
    assert f"error: {case.path}" in line, line
    if case.key:
        assert f"{case.path}: {case.key}" in line, line
    assert case.fragment in line, line
    assert not run.out.exists() and not run.out.with_name(run.out.name + ".part").exists()


def test_an_unstable_twin_is_refused_unless_the_plan_allows_it(tmp_path):
    """A with spectral radius 1.47 (re-signed): run, such a twin ends a job `done` 19 mm off its target."""
    from cellrt.dryrun import DryRunOptions, prepare

    raw, _ = _twin_raw()
    A = raw["A"].astype(np.float64)
    A *= 1.47 / float(np.max(np.abs(np.linalg.eigvals(A))))
    twin = tmp_path / "unstable.twin.npz"
    _write_twin(twin, _arr(raw, A=A))
    plan = tmp_path / "plan.toml"
    plan.write_text(BASE_PLAN.replace(str(TWIN), str(twin)))
    with pytest.raises(BadInput, match=r"A has spectral radius 1\.470 >= 1: .*allow_unstable_twin = true") as e:
        prepare(DryRunOptions(plan=str(plan)))
    assert e.value.where == str(twin)
    plan.write_text(BASE_PLAN.replace(str(TWIN), str(twin)) + "\n[mpc]\nallow_unstable_twin = true\n")
    assert prepare(DryRunOptions(plan=str(plan))).twin.A.shape == A.shape
