"""Job plans: the shipped ones load; every malformed one is one line naming the file and key."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cellrt import plan as planlib
from cellrt.errors import BadInput

ROOT = Path(__file__).resolve().parent.parent
GOOD = (ROOT / "plans" / "large-deformation.toml").read_text()


@pytest.mark.parametrize("name", ["large-deformation", "moderate-deformation", "doe"])
def test_shipped_plans_load(name):
    p = planlib.load(ROOT / "plans" / f"{name}.toml")
    assert p.job.name == name
    if p.job.kind == "mpc":
        assert len(p.target.deflection_mm) == 8 and p.twin_path.name.endswith(".twin.npz")
    else:
        assert len(p.sequence) == 80 and all(len(s.toolpaths_mm) == 6 for s in p.sequence)


def test_named_curve_becomes_eight_values():
    text = GOOD.replace("deflection_mm = [", 'curve = "arc"\nscale_mm = -60.0\n# deflection_mm = [', 1)
    p = planlib.loads(text, "x.toml")
    assert p.target.deflection_mm[-1] == pytest.approx(-60.0, abs=1e-6)
    assert p.target.deflection_mm[0] == pytest.approx(0.0, abs=1e-6)
    assert all(b <= a + 1e-9 for a, b in zip(p.target.deflection_mm, p.target.deflection_mm[1:], strict=False))


@pytest.mark.parametrize(
    "old, new, key, fragment",
    [
        ("max_cycles = 6", 'max_cycles = "six"', "job.max_cycles", "Expected `int`"),
        ("max_cycles = 6", "max_cycles = 0", "job.max_cycles", ">= 1"),
        ("tolerance_mm = 1.5", "tolerance_mm = nan", "job.tolerance_mm", "not a finite number"),
        ("deflection_mm = [", 'curve = "spiral"\n# [', "target.curve", "unknown curve 'spiral'"),
        ("deflection_mm = [", "deflection_mm = [1.0, 2.0]\n# [", "target.deflection_mm", "length >= 8"),
        ("deflection_mm = [", 'curve = "arc"\ndeflection_mm = [', "target", "exactly one of"),
        ("z_min_mm = -45.0", "z_min_mm = 20.0", "envelope", "below z_max_mm"),
        ("z_min_mm = -45.0", "z_min_mm = -45.0\nwidth = 3", "envelope.width", "unknown key"),
        ("stream = 120.0", "stream = -1.0", "timeouts.stream", "> 0"),
        ("stream = 120.0", "bake = 3.0", "timeouts.bake", "not a state with a timeout"),
        ("forgetting = 0.9", "forgetting = 1.5", "adaptation.forgetting", "<= 1"),
        ('twin = "twins/default.twin.npz"', 'twin = ""', "job.twin", "needs a twin file"),
    ],
)
def test_bad_plans_name_the_key(old, new, key, fragment):
    assert old in GOOD
    with pytest.raises(BadInput) as e:
        planlib.loads(GOOD.replace(old, new, 1), "bad.toml")
    text = str(e.value)
    assert text.startswith(f"bad.toml: {key}") and fragment in text and "\n" not in text, text


def test_not_toml_and_missing_file(tmp_path):
    with pytest.raises(BadInput, match="not valid TOML"):
        planlib.loads("[job\nname=", "x.toml")
    with pytest.raises(BadInput, match="plan file not found"):
        planlib.load(tmp_path / "none.toml")
def test_dry_run_with_a_bad_plan_is_exit_2_and_starts_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(GOOD.replace("max_cycles = 6", "max_cycles = -3"))
    r = subprocess.run([sys.executable, "-m", "cellrt.cli", "dry-run", str(bad)], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{bad}: job.max_cycles" in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_the_plan_picks_the_condensed_qp_solver(solver, tmp_path):
    from cellrt.cycle.controller import make_mpc
    from cellrt.twin import twinfile

    text = GOOD.replace("[mpc]\n", f'[mpc]\nsolver = "{solver}"\n', 1)
    text = text.replace('"twins/default.twin.npz"', f'"{ROOT / "plans" / "twins" / "default.twin.npz"}"')
    f = tmp_path / "x.toml"
    f.write_text(text)
    p = planlib.load(f)
    twin = twinfile.load(p.twin_path)
    mpc = make_mpc(p, twin)
    assert mpc.solver == solver
    z0 = twin.lift(np.zeros(8))
    res = mpc.solve(z0, twin.lift(np.asarray(p.target.deflection_mm)), warm_start=False)
    # DAQP is exact; OSQP's answer is its polished point or, where polishing misses the active set,
    # its last ADMM stage's (eps 1e-8: cellrt/planning/condensed.py).
    assert res.solver == solver and res.status == "solved" and res.kkt_residual < (1e-9 if solver == "daqp" else 1e-7)
