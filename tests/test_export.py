"""`cellrt export` and `cellrt train LOG.mcap`: logged jobs as a training set, and back into a twin."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from test_audit_support import dry_run_log, run_cli

from cellrt.logs import audit, training_set
from cellrt.twin import dataset, twinfile

TINY = {"n_obs": 8, "hidden_enc": [8], "hidden_dec": [8], "epochs": 3, "val_parts": 1, "batch_size": 8,
        "warmup_epochs": 0}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    """The dry-run log, a copy cut off after a few cycles, and the no-adaptation run."""
    full = dry_run_log()
    d = tmp_path_factory.mktemp("logs")
    cut = d / "cut.mcap.part"
    data = full.read_bytes()
    for frac in np.linspace(0.9, 0.3, 13):  # cut until at least one whole cycle but not all are left
        cut.write_bytes(data[: int(len(data) * frac)])
        n = len(audit.audit(cut)[0]["cycles"])
        if 1 <= n < len(audit.audit(full)[0]["cycles"]):
            break
    cut_mcap = d / "cut.mcap"
    cut.rename(cut_mcap)
    return [full, cut_mcap, dry_run_log("--no-adapt")]


def _config(tmp_path) -> str:
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps(TINY))
    return str(p)


def test_export_npz_truncates_to_the_common_cycle_count(logs, tmp_path, capsys) -> None:
    counts = [len(audit.audit(p)[0]["cycles"]) for p in logs]
    out = tmp_path / "set.npz"
    code, _, err = run_cli(["export", *logs, "--npz", out], capsys)
    assert code == 0, err
    d = dataset.load([out])
    n = min(counts)
    assert d.X.shape == (3, n + 1, 8) and d.U.shape == (3, n, 20)
    s = audit.audit(logs[0])[0]
    assert d.X[0, 0].tolist() == s["initial"]["measured_mm"]
    assert d.X[0, 1:].tolist() == [c["measured_mm"] for c in s["cycles"][:n]]
    assert d.U[0].tolist() == [c["toolpath_mm"] for c in s["cycles"][:n]]
    if len(set(counts)) > 1:
        assert "truncated to the common" in err
        code, _, err = run_cli(["export", *logs, "--npz", tmp_path / "strict.npz", "--strict"], capsys)
        assert code == 2 and "--strict" in err and len(err.strip().splitlines()) == 1


def test_export_csv(logs, tmp_path, capsys) -> None:
    out = tmp_path / "set.csv"
    code, _, err = run_cli(["export", logs[0], "--csv", out], capsys)
    assert code == 0, err
    rows = list(csv.DictReader(out.open()))
    n = len(audit.audit(logs[0])[0]["cycles"])
    assert len(rows) == n + 1 and rows[0]["z1_mm"] == "" and float(rows[1]["z1_mm"]) == pytest.approx(0.0, abs=1e-9)


def test_export_refuses_a_log_without_cycles(tmp_path, capsys) -> None:
    p = tmp_path / "x.mcap"
    p.write_text("not a log")
    code, _, err = run_cli(["export", p, "--npz", tmp_path / "o.npz"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1


def test_export_then_train_and_train_from_logs(logs, tmp_path, capsys) -> None:
    cfg = _config(tmp_path)
    npz = tmp_path / "set.npz"
    assert run_cli(["export", *logs, "--npz", npz], capsys)[0] == 0
    code, _, err = run_cli(["train", npz, "--out", tmp_path / "a.twin.npz", "--config", cfg, "--quiet"], capsys)
    assert code == 0, err
    assert twinfile.load(tmp_path / "a.twin.npz").header["data_hash"] == dataset.load([npz]).source_hash
    # MCAP logs straight into `cellrt train` (equal cycle counts: three copies of one job).
    copies = []
    for i in range(3):
        c = tmp_path / f"job{i}.mcap"
        c.write_bytes(logs[0].read_bytes())
        copies.append(c)
    code, _, err = run_cli(["train", *copies, "--out", tmp_path / "b.twin.npz", "--config", cfg, "--quiet"], capsys)
    assert code == 0, err
    twin = twinfile.load(tmp_path / "b.twin.npz")
    assert twin.header["data_hash"] == training_set.load(copies).source_hash
    # Logs of different lengths: `cellrt train` refuses in one line (export truncates instead).
    if len({len(audit.audit(p)[0]["cycles"]) for p in logs}) > 1:
        code, _, err = run_cli(["train", *logs, "--out", tmp_path / "c.twin.npz", "--config", cfg], capsys)
        assert code == 2 and "cycles per part" in err
