"""`cellrt audit LOG --report DIR`: a self-contained page, checked by loading it in headless Chromium."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess

import numpy as np
import pytest
from test_audit_support import dry_run_log

from cellrt import cli
from cellrt.report import FIGURES

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def log():
    return dry_run_log()


def _report(log, out) -> str:
    code = cli.main(["audit", str(log), "--report", str(out), "--json"])
    assert code == 0
    return (out / "index.html").read_text()


@pytest.fixture(scope="module")
def report_dir(log, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    _report(log, out)
    return out


def test_report_is_self_contained(report_dir) -> None:
    page = (report_dir / "index.html").read_text()
    uris = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(uris) == len(FIGURES)
    for (name, _, _), uri in zip(FIGURES, uris, strict=True):
        png = (report_dir / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and base64.b64decode(uri) == png
    assert "<script" not in page.lower() and "http://" not in page and "https://" not in page
    assert "Content-Security-Policy" in page and "COMPLETE; integrity OK" in page


def test_report_of_cut_off_log(log, tmp_path, capsys) -> None:
    cut = tmp_path / "cut.mcap.part"
    cut.write_bytes(log.read_bytes()[: len(log.read_bytes()) // 2])
    page = _report(cut, tmp_path / "rep")
    assert "TRUNCATED" in page
    capsys.readouterr()


def _colours(png) -> tuple[int, float]:
    import matplotlib.image as mpimg

    img = (mpimg.imread(png)[..., :3] * 255).astype(np.uint8).reshape(-1, 3)
    keys = img[:, 0].astype(np.int64) << 16 | img[:, 1].astype(np.int64) << 8 | img[:, 2]
    _, counts = np.unique(keys, return_counts=True)
    return len(counts), counts.max() / keys.size


def test_report_renders_in_chromium(report_dir, tmp_path) -> None:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is not installed (scripts/setup-system.sh installs it)")
    shot = tmp_path / "shot.png"
    r = subprocess.run(
        [exe, *CHROMIUM_FLAGS, f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
         "--window-size=1200,2000", (report_dir / "index.html").as_uri()],
        capture_output=True, text=True, timeout=60,
    )
    assert shot.exists(), r.stderr[-2000:]
    distinct, dominant = _colours(shot)
    # A blank or broken page is one colour; the figures (colormaps, antialiased lines) make hundreds.
    assert distinct > 300 and dominant < 0.95, (distinct, dominant)
