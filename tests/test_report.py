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
from cellrt.logs.report import FIGURES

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


def test_report_renders_in_chromium(log, report_dir, tmp_path) -> None:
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
    # The verdict banner is drawn in its verdict's colour, near the top of the page.
    import matplotlib.image as mpimg

    from cellrt.logs import audit
    from cellrt.logs.report import VERDICT_COLOURS

    s, _ = audit.audit(log)
    want = np.array([int(VERDICT_COLOURS[s["verdict"]][i:i + 2], 16) for i in (1, 3, 5)])
    top = (mpimg.imread(shot)[:300, :, :3] * 255).astype(int)
    hits = (np.abs(top - want).sum(-1) <= 6).sum()
    assert hits > 20_000, hits  # a banner about 1000 x 40 px


def test_page_text_has_the_verdict_banner_details_and_every_figure(log, report_dir) -> None:
    from cellrt.logs import audit

    s, _ = audit.audit(log)
    page = (report_dir / "index.html").read_text()
    banner = re.search(r"<div class='verdict v-(\w+)' id='verdict'>([^<]+)</div>", page)
    assert banner is not None and banner.group(1) == s["verdict"]
    assert banner.group(2).startswith({"met": "tolerance met", "not_met": "tolerance NOT met"}[s["verdict"]])
    assert "id=\"integrity\">log: <b>COMPLETE; integrity OK</b>" in page  # integrity, separately
    for _, title, _ in FIGURES:
        assert f"<h2>{title}</h2><img alt='{title}'" in page
    job = s["job"]
    for label, value in (("started", "UTC"), ("plan file", job["plan_path"]), ("plan sha256", job["plan_sha256"]),
                         ("tolerance", f"{s['tolerance_mm']:g} mm in at most"), ("seed", str(job["seed"]))):
        assert re.search(rf"<th>{label}</th><td class=l>[^<]*{re.escape(value)}", page), label
    assert job["plan_path"].endswith("plans/large-deformation.toml") and len(job["plan_sha256"]) == 64


def test_error_axis_is_linear_from_cycle_0_and_colours_are_distinct(log) -> None:
    from cellrt.logs import audit, report

    s, _ = audit.audit(log)
    plt = report._plt()
    fig = report.fig_errors(s, plt)
    ax = fig.axes[0]
    assert ax.get_yscale() == "linear" and ax.get_ylim()[0] == 0.0
    assert ax.get_xlim()[0] < 0 <= ax.get_xlim()[1]  # cycle 0 shown whole
    assert ax.get_ylim()[1] >= s["initial"]["max_error_mm"]
    plt.close(fig)
    cols = np.array([c[:3] for c in report._colors(7)])
    d = np.sqrt(((cols[:, None, :] - cols[None, :, :]) ** 2).sum(-1))
    assert d[~np.eye(7, dtype=bool)].min() > 0.15  # no two cycles in near-identical colours
