"""Benchmark: training the twin at the paper's size (`cellrt bench --only train`).

75 training + 5 validation parts x 6 cycles of the synthetic nonlinear strip
(`dataset.synthetic`), the paper's configuration, 200 epochs (early stopping off so
that every run does the same work). Trained twice: with the default "lagged"
stability scheme and with the paper's exact eigvals every step, in the same run.

Figures:
- paper_config_s, per_epoch_ms, spectral_radius, val_one_step_mae_mm,
  val_multi_step_mae_mm, dmdc_val_one_step_mae_mm: the default (lagged) scheme;
- exact_eig_paper_config_s, exact_eig_per_epoch_ms, exact_eig_spectral_radius,
  exact_eig_val_one_step_mae_mm: eigvals with autograd every step;
- where the time goes, per optimiser step at batch 256: core_step_ms (losses forward +
  backward + Adam, no stability term), eig_ms_per_step (exact eigvals forward+backward),
  lagged_ms_per_step (the surrogate), eig_refresh_ms (one exact eigendecomposition of
  the lagged scheme), and the fractions eig_frac (exact eigvals' share of the exact run)
  and stability_frac (surrogate forward + refreshes, share of the default run);
- paper_config_2_threads_s, core_step_ms_2_threads: the default run and the core step on
  2 torch threads (the default is 1 thread).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import msgspec
import numpy as np


def _median_ms(fn: Callable[[], None], n: int = 15, warmup: int = 3) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def run(report: Callable[[str], None]) -> dict[str, float]:
    import torch

    from cellrt.twin import chebyshev, dataset, koopman, pod, train

    data = dataset.synthetic(80, 6, seed=0)
    base = train.TrainConfig(early_stopping=False)  # the paper's configuration, all 200 epochs
    out: dict[str, float] = {}

    runs = {}
    variants = (
        ("lagged", base),
        ("exact", msgspec.structs.replace(base, stability="exact")),
        ("lagged, 2 threads", msgspec.structs.replace(base, threads=2)),
    )
    for label, cfg in variants:
        report(f"bench train: 200 epochs, stability={label}")
        rep = train.fit_replicate(data, cfg)
        runs[label] = rep
        report(
            f"bench train: {label}: {rep.fit_info['total_s']:.2f} s, radius {rep.metrics['spectral_radius']:.4f}, "
            f"val one-step {rep.metrics['val_one_step_mae_mm']:.3f} mm (DMDc {rep.metrics['dmdc_val_one_step_mae_mm']:.3f})"
        )
    lag, ex = runs["lagged"], runs["exact"]
    out["paper_config_2_threads_s"] = runs["lagged, 2 threads"].fit_info["total_s"]
    out["paper_config_s"] = lag.fit_info["total_s"]
    out["per_epoch_ms"] = lag.fit_info["per_epoch_ms"]
    out["spectral_radius"] = lag.metrics["spectral_radius"]
    out["val_one_step_mae_mm"] = lag.metrics["val_one_step_mae_mm"]
    out["val_multi_step_mae_mm"] = lag.metrics["val_multi_step_mae_mm"]
    out["dmdc_val_one_step_mae_mm"] = lag.metrics["dmdc_val_one_step_mae_mm"]
    out["dmdc_val_multi_step_mae_mm"] = lag.metrics["dmdc_val_multi_step_mae_mm"]
    out["tip_within_5mm_frac"] = lag.metrics["tip_within_5mm_frac"]
    out["exact_eig_paper_config_s"] = ex.fit_info["total_s"]
    out["exact_eig_per_epoch_ms"] = ex.fit_info["per_epoch_ms"]
    out["exact_eig_spectral_radius"] = ex.metrics["spectral_radius"]
    out["exact_eig_val_one_step_mae_mm"] = ex.metrics["val_one_step_mae_mm"]
    out["speedup_x"] = ex.fit_info["total_s"] / lag.fit_info["total_s"]

    # --- where the time goes: one batch of 256 windows, the paper's model ------------
    report("bench train: per-step breakdown")
    C = chebyshev.fit(data.U)
    p = pod.fit(data.X, 4, center=False)
    xt = p.project(data.X)
    w = koopman.windows(xt / xt.std(), C / np.sqrt((C**2).mean(axis=(0, 1))), 4)
    batch = w.take(torch.arange(256))
    prev = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        torch.manual_seed(0)
        model = koopman.build(base, 4, 5)
        koopman.warm_start(model, w, base.init_ridge, 1.0)
        opt = torch.optim.Adam(model.parameters(), lr=1e-6)

        def core() -> None:
            parts = koopman.data_losses(model, batch)
            loss = sum(parts.values()) + base.loss.l2 * model.l2(False)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        exact = koopman.Stability("exact", 0.0, base.stability_band)
        lagged = koopman.Stability("lagged", 0.0, 1.0)  # band 1: follow every eigenvalue (worst case)

        def stab(s: koopman.Stability) -> Callable[[], None]:
            def f() -> None:
                model.A.grad = None
                (s(model.A) + 0.0 * model.A.sum()).backward()

            return f

        out["core_step_ms"] = _median_ms(core)
        out["eig_ms_per_step"] = _median_ms(stab(exact))
        out["eig_refresh_ms"] = _median_ms(lambda: lagged.refresh(model.A), n=7)
        out["lagged_ms_per_step"] = _median_ms(stab(lagged))
        torch.set_num_threads(2)
        out["core_step_ms_2_threads"] = _median_ms(core)
    finally:
        torch.set_num_threads(prev)
    steps_ex = ex.fit_info["steps"]
    out["eig_frac"] = min(1.0, out["eig_ms_per_step"] * 1e-3 * steps_ex / ex.fit_info["total_s"])
    stab_s = lag.fit_info["stability_forward_s"] + lag.fit_info["eig_refresh_s"]
    out["stability_frac"] = stab_s / lag.fit_info["total_s"]
    out["steps"] = float(lag.fit_info["steps"])
    return out
