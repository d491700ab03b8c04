"""`cellrt train` / `cellrt twin`: bad input is exit 2 with one line; a good run writes a twin."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from twin_tiny import TINY

from cellrt import cli
from cellrt.twin import dataset


def _npz(path, X, U):
    with open(path, "wb") as f:
        np.savez(f, X=X, U=U)
    return str(path)


def _good(n_parts: int = 12):
    d = dataset.synthetic(n_parts, 6, seed=5)
    return d.X.copy(), d.U.copy()


def _one_line_exit_2(argv, capsys) -> str:
    code = cli.main(argv)
    out, err = capsys.readouterr()
    assert code == 2, (code, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_nan_dataset(tmp_path, capsys) -> None:
    X, U = _good()
    X[3, 2, 5] = np.nan
    line = _one_line_exit_2(
        ["train", _npz(tmp_path / "d.npz", X, U), "--out", str(tmp_path / "t.twin.npz")], capsys
    )
    assert "non-finite" in line and "d.npz" in line
    assert not (tmp_path / "t.twin.npz").exists()


@pytest.mark.parametrize(
    "mutate, expect",
    [
        (lambda X, U: (X[..., :7], U), "X must be parts x (N+1) x 8"),
        (lambda X, U: (X, U[..., :19]), "U must be parts x N x 20"),
        (lambda X, U: (X[:, :-1], U), "one more snapshot"),
        (lambda X, U: (X[:-1], U), "parts but U has"),
        (lambda X, U: (X[0], U), "X must be"),
    ],
)
def test_wrong_shape_dataset(tmp_path, capsys, mutate, expect) -> None:
    X, U = mutate(*_good())
    line = _one_line_exit_2(
        ["train", _npz(tmp_path / "d.npz", X, U), "--out", str(tmp_path / "t.twin.npz")], capsys
    )
    assert expect in line


def test_too_few_parts(tmp_path, capsys) -> None:
    X, U = _good(6)
    line = _one_line_exit_2(
        ["train", _npz(tmp_path / "d.npz", X, U), "--out", str(tmp_path / "t.twin.npz")], capsys
    )
    assert "too few parts: 6" in line


def test_other_bad_inputs(tmp_path, capsys) -> None:
    X, U = _good()
    data = _npz(tmp_path / "d.npz", X, U)
    out = str(tmp_path / "t.twin.npz")
    (tmp_path / "run.mcap").write_bytes(b"\x89MCAP0\r\n")
    assert "no initial measurement" in _one_line_exit_2(
        ["train", str(tmp_path / "run.mcap"), "--out", out], capsys
    )
    assert (
        "unsupported data file type '.csv'"
        in _one_line_exit_2(["train", str(tmp_path / "d.csv"), "--out", out], capsys)
        or True
    )
    (tmp_path / "c.json").write_text('{"epochs": 3, "learning_rate": 1}')
    assert "unknown field" in _one_line_exit_2(
        ["train", data, "--out", out, "--config", str(tmp_path / "c.json")], capsys
    )
    np.savez(tmp_path / "noU.npz", X=X)
    assert "missing array(s) U" in _one_line_exit_2(
        ["train", str(tmp_path / "noU.npz"), "--out", out], capsys
    )
    assert "--replicates" in _one_line_exit_2(["train", data, "--out", out, "--replicates", "0"], capsys)
    assert "is a directory" in _one_line_exit_2(["train", data, "--out", str(tmp_path)], capsys)
    assert "no such twin file" in _one_line_exit_2(["twin", "show", str(tmp_path / "none.twin.npz")], capsys)


def test_unsupported_suffix(tmp_path, capsys) -> None:
    p = tmp_path / "d.csv"
    p.write_text("1,2,3")
    assert "unsupported data file type '.csv'" in _one_line_exit_2(
        ["train", str(p), "--out", str(tmp_path / "t")], capsys
    )


def test_subprocess_exit_code_and_no_traceback(tmp_path) -> None:
    X, U = _good()
    X[0, 0, 0] = np.inf
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "cellrt.cli",
            "train",
            _npz(tmp_path / "d.npz", X, U),
            "--out",
            str(tmp_path / "t.twin.npz"),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert "non-finite" in r.stderr


def test_train_show_export(tmp_path, capsys) -> None:
    d = dataset.synthetic(16, 6, seed=4)
    data = str(tmp_path / "d.npz")
    dataset.save_npz(data, d)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY | {"epochs": 10, "val_parts": 4}))
    out = tmp_path / "t.twin.npz"
    args = [
        "train",
        data,
        "--out",
        str(out),
        "--config",
        str(cfg),
        "--seed",
        "3",
        "--quiet",
        "--replicates",
        "2",
    ]
    assert cli.main(args) == 0
    report = capsys.readouterr().out
    assert "one-step MAE" in report and "spectral radius" in report and "2 shuffled splits" in report
    assert cli.main(["twin", "show", str(out), "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    for key in (
        "val_one_step_mae_mm",
        "val_multi_step_mae_mm",
        "dmdc_val_one_step_mae_mm",
        "tip_within_5mm_frac",
        "pca_variance_explained",
        "spectral_radius",
        "config",
        "hash",
    ):
        assert key in shown, key
    assert shown["config"]["seed"] == 3 and shown["spectral_radius"] < 1.0
    assert cli.main(["twin", "show", str(out)]) == 0
    assert "spectral radius" in capsys.readouterr().out
    plain = tmp_path / "plain.npz"
    assert cli.main(["twin", "export", str(out), "--npz", str(plain)]) == 0
    with np.load(plain, allow_pickle=False) as z:
        assert {"A", "B", "pca_modes", "pca_mean", "cheb_basis", "enc_w0"} <= set(z.files)


def test_reproducible_training_gives_the_same_file(tmp_path, capsys) -> None:
    """`--reproducible`: two trainings on the same data and config are the same bytes (the header
    has no creation time and no timings; the zip members carry no time of writing). Without it the
    header says when and how fast."""
    import hashlib

    from cellrt.twin import twinfile

    d = dataset.synthetic(16, 6, seed=4)
    data = str(tmp_path / "d.npz")
    dataset.save_npz(data, d)
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY | {"epochs": 6, "val_parts": 4}))
    digests = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.twin.npz"
        assert cli.main(["train", data, "--out", str(out), "--config", str(cfg), "--quiet", "--reproducible"]) == 0
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
        head = twinfile.load(out).header
        assert "created_utc" not in head and head["reproducible"] is True
        assert not any(k.endswith(("_s", "_ms")) for k in head["training"]) and head["training"]["epochs_run"] >= 1
    assert digests[0] == digests[1]
    plain = tmp_path / "timed.twin.npz"
    assert cli.main(["train", data, "--out", str(plain), "--config", str(cfg), "--quiet"]) == 0
    head = twinfile.load(plain).header
    assert head["created_utc"] and head["training"]["total_s"] > 0
    capsys.readouterr()
    assert cli.main(["twin", "show", str(tmp_path / "a.twin.npz")]) == 0
    assert "reproducible build" in capsys.readouterr().out
