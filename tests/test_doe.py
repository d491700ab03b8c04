"""The design of experiments: base paths, Latin hypercube sequences, the plan, the simulated set."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from cellrt import cli, doe
from cellrt.twin.chebyshev import y_grid


@pytest.fixture(scope="module")
def design() -> doe.Design:
    return doe.design(0)


def test_shape_and_determinism(design: doe.Design) -> None:
    assert design.toolpaths_mm.shape == (80, 6, 20) and design.index.shape == (80, 6)
    again = doe.design(0)
    assert np.array_equal(again.toolpaths_mm, design.toolpaths_mm)
    other = doe.design(1)
    assert not np.array_equal(other.index, design.index)
    assert other.base != design.base


def test_base_parameters_in_the_papers_ranges(design: doe.Design) -> None:
    assert len(design.base) == 20
    for b in design.base:
        assert 10.0 <= b.A <= 30.0
        assert 0.0 < b.f < 1.0
        assert 0.0 <= b.phi < 2.0 * math.pi
        assert -1.0 <= b.T <= 1.0
    dirs = [b.direction for b in design.base]
    assert dirs == ["down"] * 16 + ["up"] * 4


def test_base_paths_follow_the_formula_and_start_at_zero(design: doe.Design) -> None:
    y = y_grid() / 120.0
    for b in design.base:
        z = b.A * np.sin(2 * math.pi * b.f * y + b.phi) + b.T * y
        assert np.allclose(b.toolpath_mm(), z - z[0])
    assert np.allclose(design.toolpaths_mm[:, :, 0], 0.0, atol=1e-12)


def test_down_and_up_without_oscillation(design: doe.Design) -> None:
    fine = np.linspace(0.0, 1.0, 1001)
    for b in design.base:
        s = 1.0 if b.direction == "down" else -1.0
        z = s * b.z(fine)
        assert z.max() <= 0.5  # stays on its side of the start
        assert z[-1] <= -1.0  # down: ends below its start (up: above)
        assert 0.5 * b.A <= -z.min() <= 1.25 * b.A  # a real depth
        dz = np.diff(z)
        turns = np.count_nonzero(np.diff(np.sign(dz[np.abs(dz) > 1e-9])))
        assert turns <= 1  # single mode


def test_lhs_uses_every_base_path_equally_often_per_slot(design: doe.Design) -> None:
    for slot in range(6):
        counts = np.bincount(design.index[:, slot], minlength=20)
        assert np.all(counts == 4)
    assert len({tuple(r) for r in design.index}) == 80  # every part its own combination
    assert not all(np.array_equal(design.index[:, 0], design.index[:, k]) for k in range(1, 6))
    odd = doe.lhs_sequences(3, n_parts=30)
    for slot in range(6):
        c = np.bincount(odd[:, slot], minlength=20)
        assert c.max() - c.min() <= 1


def test_toml_plan_reads_back(design: doe.Design) -> None:
    plan = tomllib.loads(doe.to_toml(design))
    assert plan["job"] == {"name": "doe", "kind": "sequence", "max_cycles": 6}
    assert plan["doe"]["seed"] == 0 and len(plan["doe"]["base_params"]) == 20
    assert np.allclose(plan["doe"]["y_mm"], y_grid())
    bp = plan["doe"]["base_params"][3]
    assert set(bp) == {"index", "direction", "A", "f", "phi", "T", "z0_mm"}
    assert bp["A"] == design.base[3].A
    seqs = plan["sequence"]
    assert len(seqs) == 80 and [s["part"] for s in seqs] == list(range(80))
    u = np.array([s["toolpaths_mm"] for s in seqs])
    assert u.shape == (80, 6, 20)
    assert np.allclose(u, design.toolpaths_mm, atol=0.5e-4 + 1e-12)
    assert np.array_equal(np.array([s["base"] for s in seqs]), design.index)


def test_cli_writes_the_plan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sub" / "doe.toml"
    assert cli.main(["doe", "--out", str(out), "--seed", "4"]) == 0
    plan = tomllib.loads(out.read_text())
    assert plan["doe"]["seed"] == 4 and len(plan["sequence"]) == 80
    assert cli.main(["doe", "--out", str(out), "--parts", "0"]) == 2
    assert "--parts" in capsys.readouterr().err


def test_cli_simulates_to_npz(tmp_path: Path) -> None:
    out = tmp_path / "doe.npz"
    assert cli.main(["doe", "--simulate", "--out", str(out), "--parts", "20", "--seed", "2"]) == 0
    a = np.load(out, allow_pickle=False)
    assert a["X"].shape == (20, 7, 8) and a["U"].shape == (20, 6, 20)
    assert str(a["schema"]) == doe.SCHEMA and int(a["seed"]) == 2 and int(a["plant_seed"]) == 2
    assert json.loads(str(a["params_json"]))["seed"] == 2
    assert cli.main(["doe", "--simulate", "--out", str(tmp_path / "x.toml")]) == 2


def test_cli_takes_fake_params_and_refuses_bad_keys(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fake = tmp_path / "plan.toml"
    fake.write_text("[fake]\nhardening = 0.2\nvicon_noise_mm = 0.0\n")
    out = tmp_path / "doe.npz"
    assert cli.main(["doe", "--simulate", "--out", str(out), "--parts", "20", "--fake", str(fake)]) == 0
    a = np.load(out, allow_pickle=False)
    assert json.loads(str(a["params_json"]))["hardening"] == 0.2
    assert np.allclose(a["X"], a["X_true"], atol=1e-9)  # no Vicon noise
    fake.write_text("[fake]\nhardness = 0.2\n")
    assert cli.main(["doe", "--simulate", "--out", str(out), "--fake", str(fake)]) == 2
    assert "[fake].hardness" in capsys.readouterr().err


def test_simulated_set_is_tens_of_mm_and_low_rank(design: doe.Design) -> None:
    a = doe.simulate(design)
    x, xt = a["X"], a["X_true"]
    assert x.shape == (80, 7, 8) and np.all(np.isfinite(x))
    assert np.all(np.abs(x[:, 0]) < 2.0)  # the initial shape: flat, a small bow, noise
    tip = x[:, -1, -1]
    assert -60.0 < np.median(tip) < -10.0 and tip.min() < -40.0  # tens of mm
    assert np.sqrt(np.mean((x - xt) ** 2)) < 0.3  # measured through markers and geometry
    s = x.reshape(-1, 8)
    sv = np.linalg.svd(s - s.mean(axis=0), compute_uv=False)
    assert np.sum(sv[:4] ** 2) / np.sum(sv**2) >= 0.995  # the paper's r = 4 modes, > 99.5 %
    # hardening: the same base path forms less late in a job than early
    inc = np.diff(xt[:, :, -1], axis=1)
    early = [inc[j, 0] for j in range(80) if design.base[design.index[j, 0]].direction == "down"]
    late = [inc[j, 5] for j in range(80) if design.base[design.index[j, 5]].direction == "down"]
    assert np.mean(late) > 0.6 * np.mean(early)  # less negative


def test_the_coverage_design_is_what_the_forming_planner_can_plan() -> None:
    from cellrt import plan as planlib
    from cellrt.battery import admissible_coeffs
    from cellrt.twin import chebyshev

    d = doe.coverage_design(0, n_parts=12)
    assert d.toolpaths_mm.shape == (12, 6, 20) and d.kind == "coverage" and d.base == ()
    assert np.array_equal(doe.coverage_design(0, n_parts=12).toolpaths_mm, d.toolpaths_mm)
    assert not np.array_equal(doe.coverage_design(1, n_parts=12).toolpaths_mm, d.toolpaths_mm)
    plan = planlib.load(Path(__file__).resolve().parent.parent / "plans" / "large-deformation.toml")
    c = chebyshev.fit(d.toolpaths_mm)
    # Every toolpath is one the planner could make: starts at 0, ends below, in its box and envelope,
    assert all(admissible_coeffs(ci, plan) for ci in c.reshape(-1, 5))
    # and the shape terms span the box (the paper's DOE keeps |T3|, |T4| < 0.5 mm).
    assert np.abs(c[..., 3]).max() > 0.8 and np.abs(c[..., 4]).max() > 0.4
    depth = -d.toolpaths_mm.min(axis=-1)
    assert depth.min() < 10.0 and depth.max() > 30.0
    # Every other part's passes get shallower (the depth cap shrinks by 0.6 per cycle).
    assert depth[1::2, -1].mean() < depth[0::2, -1].mean()


def test_the_coverage_plan_reads_back_as_a_sequence_plan(tmp_path: Path) -> None:
    from cellrt import plan as planlib

    out = tmp_path / "cov.toml"
    assert cli.main(["doe", "--design", "coverage", "--parts", "3", "--out", str(out)]) == 0
    raw = tomllib.loads(out.read_text())
    assert raw["doe"]["design"] == "coverage" and "base_params" not in raw["doe"]
    plan = planlib.load(out)
    assert plan.job.kind == "sequence" and len(plan.sequence) == 3 and plan.sequence[0].base == []
    u = np.array([p.toolpaths_mm for p in plan.sequence])
    np.testing.assert_allclose(u, doe.coverage_design(0, 3).toolpaths_mm, atol=0.5e-4 + 1e-12)
    assert plan.envelope.z_min_mm <= u.min() and u.max() <= plan.envelope.z_max_mm


def test_the_shipped_coverage_plan_is_the_design() -> None:
    from cellrt import plan as planlib

    plan = planlib.load(Path(__file__).resolve().parent.parent / "plans" / "doe-coverage.toml")
    u = np.array([p.toolpaths_mm for p in plan.sequence])
    np.testing.assert_allclose(u, doe.coverage_design(0).toolpaths_mm, atol=0.5e-4 + 1e-12)
