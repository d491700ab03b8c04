from __future__ import annotations

import numpy as np
import pytest
from twin_tiny import TINY

from cellrt.errors import BadInput
from cellrt.twin import dataset, train


def test_deep_twin_beats_dmdc_on_nonlinear_data(tiny_run) -> None:
    _, run = tiny_run
    m = run.saved.metrics
    assert m["val_one_step_mae_mm"] < 0.85 * m["dmdc_val_one_step_mae_mm"], m
    assert m["val_multi_step_mae_mm"] < m["dmdc_val_multi_step_mae_mm"], m
    assert 0.0 <= m["tip_within_5mm_frac"] <= 1.0
    assert m["pca_variance_explained"] > 0.995


def test_dmdc_is_exact_on_the_linear_strip() -> None:
    """The baseline is sound: on a linear plant (uncentred POD, no affine term) it is at the noise floor."""
    from cellrt.twin import chebyshev, dmdc, pod

    d = dataset.synthetic(30, 6, seed=3, nonlinear=False, noise_mm=0.0)
    p = pod.fit(d.X, 4, center=False)
    xt, c = p.project(d.X), chebyshev.fit(d.U)
    model = dmdc.fit(xt, c)
    err = p.reconstruct(model.step(xt[:, :-1], c)) - d.X[:, 1:]
    assert np.abs(err).max() < 0.05  # only the Chebyshev truncation of the toolpath remains


@pytest.mark.parametrize("scheme", ["lagged", "exact"])
def test_stability_loss_pulls_an_unstable_A_inside_the_unit_circle(scheme: str) -> None:
    data = dataset.synthetic(30, 6, seed=1)
    cfg = train.config_from(
        TINY
        | {
            "epochs": 40,
            "init": "identity",
            "a_init": 1.01,
            "lr_operator": 1e-3,
            "stability": scheme,
            "early_stopping": False,
        }
    )
    rep = train.fit_replicate(data, cfg)
    radius = float(np.max(np.abs(np.linalg.eigvals(rep.twin.A))))  # exact, numpy
    assert radius < 1.0
    assert rep.metrics["spectral_radius"] == pytest.approx(radius)
    assert not rep.metrics["stability_projected"]  # the loss did it, not the fallback projection


def test_training_is_deterministic() -> None:
    data = dataset.synthetic(20, 6, seed=2)
    cfg = train.config_from(TINY | {"epochs": 6, "val_parts": 4})
    a, b = train.fit_replicate(data, cfg), train.fit_replicate(data, cfg)
    np.testing.assert_array_equal(a.twin.A, b.twin.A)
    np.testing.assert_array_equal(a.val_idx, b.val_idx)
    c = train.fit_replicate(data, cfg, replicate=1)
    assert not np.array_equal(a.val_idx, c.val_idx)  # another replicate, another shuffled split


def test_replicates_report_a_distribution() -> None:
    data = dataset.synthetic(20, 6, seed=2)
    run = train.train(data, train.config_from(TINY | {"epochs": 4, "val_parts": 4}), replicates=3)
    reps = run.header["metrics"]["replicates"]
    assert reps["count"] == 3 and len(reps["per_replicate_val_one_step_mae_mm"]) == 3
    assert reps["val_one_step_mae_mm"]["min"] <= reps["val_one_step_mae_mm"]["max"]
    assert run.saved is run.replicates[0]


def test_windows_mask_rollouts_past_the_last_cycle() -> None:
    pytest.importorskip("torch")
    from cellrt.twin import koopman

    xs = np.arange(2 * 7 * 4, dtype=float).reshape(2, 7, 4)
    us = np.ones((2, 6, 5))
    w = koopman.windows(xs, us, 4)
    assert len(w) == 12  # one window per (part, start cycle)
    assert w.mask.sum().item() == 2 * (4 + 4 + 4 + 3 + 2 + 1)
    np.testing.assert_array_equal(w.xw[5, :2].numpy(), xs[0, 5:7])


def test_config_errors(tmp_path) -> None:
    with pytest.raises(BadInput, match="unknown field"):
        train.config_from({"epoch": 3})
    with pytest.raises(BadInput, match="Expected `int`"):
        train.config_from({"epochs": "many"})
    with pytest.raises(BadInput, match="loss"):
        train.config_from({"loss": {"recon": -1}})
    p = tmp_path / "c.toml"
    p.write_text('epochs = 7\nstability = "exact"\n[loss]\nlin = 2.5\n')
    cfg = train.load_config(p)
    assert (cfg.epochs, cfg.stability, cfg.loss.lin, cfg.loss.recon) == (7, "exact", 2.5, 1000.0)
    (tmp_path / "c.yaml").write_text("epochs: 3")
    with pytest.raises(BadInput, match=r"\.toml or \.json"):
        train.load_config(tmp_path / "c.yaml")
    (tmp_path / "bad.toml").write_text("epochs = = 3")
    with pytest.raises(BadInput, match="not valid TOML"):
        train.load_config(tmp_path / "bad.toml")


def test_paper_defaults() -> None:
    c = train.TrainConfig()
    assert (c.n_modes, c.n_obs, c.hidden_enc, c.hidden_dec, c.dropout) == (4, 256, [48, 48], [48, 48], 0.005)
    assert (c.loss.recon, c.loss.one, c.loss.multi, c.loss.stable, c.loss.lin, c.loss.l2) == (
        1000,
        20,
        10,
        1000,
        5,
        0.01,
    )
    assert (c.rollout_steps, c.batch_size, c.epochs, c.lr_decay, c.lr_decay_every) == (4, 256, 200, 0.9, 20)
    assert c.early_stopping and c.val_parts == 5 and c.threads == 1


def test_dataset_files_concatenate_and_must_agree(tmp_path) -> None:
    a, b = dataset.synthetic(5, 6, seed=1), dataset.synthetic(4, 6, seed=2)
    dataset.save_npz(tmp_path / "a.npz", a)
    dataset.save_npz(tmp_path / "b.npz", b)
    both = dataset.load([tmp_path / "a.npz", tmp_path / "b.npz"])
    assert both.n_parts == 9 and both.names[5] == "synthetic#0"
    np.testing.assert_array_equal(both.X[5:], b.X)
    assert both.source_hash == dataset.content_hash(both.X, both.U) != a.source_hash
    c = dataset.synthetic(3, 5, seed=3)
    dataset.save_npz(tmp_path / "c.npz", c)
    with pytest.raises(BadInput, match="N = 5 cycles"):
        dataset.load([tmp_path / "a.npz", tmp_path / "c.npz"])


def test_effective_inputs_are_the_toolpath_beyond_the_threshold() -> None:
    from cellrt import threshold as thr
    from cellrt.twin import chebyshev

    y = chebyshev.y_grid() / chebyshev.y_grid()[-1]
    deep = -20.0 * np.sin(0.75 * np.pi * y)  # a downward toolpath, ~20 mm deep
    shallow = 0.2 * deep
    u = np.stack([deep, shallow, -deep])[None]  # (1 part, 3 cycles, 20): an upward one too
    c = train.effective_inputs(u, 6.0)
    raw = chebyshev.fit(u)
    d = float(np.max(np.abs(deep)))
    np.testing.assert_allclose(c[0, 0], raw[0, 0] * (1 - 6.0 / d))  # the shape, 6 mm less deep
    # as the controller says (it takes the depth of the 5-term fit, not of the 20 points)
    np.testing.assert_allclose(c[0, 0], thr.effective(raw[0, 0], 6.0), rtol=1e-3)
    np.testing.assert_array_equal(c[0, 1], np.zeros(5))  # shallower than the threshold: nothing
    np.testing.assert_allclose(c[0, 2], -c[0, 0])  # the dead zone is symmetric
    np.testing.assert_array_equal(train.effective_inputs(u, 0.0), raw)  # 0: the raw toolpath


def test_a_twin_trained_beyond_a_threshold_says_so_and_plans_default_to_it(tmp_path) -> None:
    import copy
    import dataclasses
    from pathlib import Path

    from cellrt import plan as planlib
    from cellrt.cycle.controller import FormingController, input_threshold_mm

    data = dataset.synthetic(20, 6, seed=2)
    run = train.train(data, train.config_from(TINY | {"epochs": 2, "val_parts": 4, "input_threshold_mm": 6.0}),
                      replicates=1)
    assert run.header["config"]["input_threshold_mm"] == 6.0
    twin = dataclasses.replace(run.saved.twin, header=run.header)  # the header a saved file carries
    assert input_threshold_mm(twin) == 6.0
    assert input_threshold_mm(dataclasses.replace(twin, header={})) == 0.0  # a twin of the raw toolpath
    root = Path(__file__).resolve().parents[2]
    plan = planlib.load(root / "plans" / "large-deformation.toml")
    # A plan that names no threshold plans with the twin's: its input is never the raw toolpath.
    silent = copy.deepcopy(plan)
    silent.mpc.threshold_mm = None
    assert FormingController(silent, twin, True).threshold.mm == 6.0
    assert FormingController(plan, twin, True).threshold.mm == plan.mpc.threshold_mm  # the plan's prior wins
    assert FormingController(silent, dataclasses.replace(twin, header={}), True).threshold is None


def test_a_twin_of_the_local_input_is_trained_on_it_and_says_so() -> None:
    import dataclasses

    from cellrt.twin import dead_zone

    data = dataset.synthetic(20, 6, seed=2)
    cfg = train.config_from(TINY | {"epochs": 2, "val_parts": 4, "input_threshold_mm": 6.0,
                                    "input_model": "local", "input_hardening": 0.1})
    # The inputs: each part's toolpaths in cycle order through the local map, memory per part.
    c = train.effective_inputs(data.U, 6.0, "local", 0.1)
    np.testing.assert_allclose(c[3], dead_zone.part_inputs(data.U[3], 6.0, 0.1))
    assert not np.allclose(c, train.effective_inputs(data.U, 6.0))  # not the one-threshold input
    run = train.train(data, cfg, replicates=1)
    twin = dataclasses.replace(run.saved.twin, header=run.header)
    assert dead_zone.InputModel.of(twin.header) == dead_zone.InputModel("local", 6.0, 0.1)
    with pytest.raises(BadInput, match="input_model"):
        train.config_from(TINY | {"input_model": "global"})
