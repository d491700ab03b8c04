"""Twins judged on data they were not fitted to: one-step and multi-step MAE on held-out DOEs, beside
plain least-squares DMDc fitted to the same training data with the same inputs.

Usage: python scripts/twin_heldout.py --train DATA [DATA ...] --test DATA [DATA ...] --twin TWIN [TWIN ...]
DATA: an NPZ (X, U) or a campaign folder / job logs (cellrt/twin/dataset.py). Each twin is fed its own
inputs (the toolpath beyond the threshold it was trained with, cellrt/twin/train.py); the DMDc of a
twin is fitted to --train with that twin's inputs and PCA settings (4 uncentred modes).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from cellrt.twin import dataset, dead_zone, dmdc, pod, train, twinfile


def load(paths: list[str]) -> dataset.Dataset:
    """What `cellrt train` reads: NPZ files, job logs, or a campaign folder."""
    from cellrt import campaign
    from cellrt.logs import training_set

    return training_set.load(paths, folder=campaign.dataset)


def figures(predict, rollout, X: np.ndarray, C: np.ndarray) -> dict[str, float]:
    err1 = train.one_step_errors(predict, X, C)
    errm = rollout(X[:, 0], C) - X[:, 1:]
    return {"one_step_mae_mm": float(np.abs(err1).mean()), "multi_step_mae_mm": float(np.abs(errm).mean()),
            "tip_within_5mm_frac": float(np.mean(np.abs(err1[..., -1]) <= 5.0)), "predictions": int(err1[..., 0].size)}


def dmdc_predictors(pca: pod.Pca, base: dmdc.Dmdc):
    """DMDc's one-step and rollout predictions in mm, as the twin's."""
    return (lambda x, c: pca.reconstruct(base.step(pca.project(x), c)),
            lambda x0, c: pca.reconstruct(base.rollout(pca.project(x0), c)))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", nargs="+", required=True, help="what the DMDc baselines are fitted to")
    ap.add_argument("--test", nargs="+", required=True, help="held-out data, each judged on its own")
    ap.add_argument("--twin", nargs="+", required=True)
    a = ap.parse_args()
    fit_data = load(a.train)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for path in a.twin:
        twin = twinfile.load(path)
        im = dead_zone.InputModel.of(twin.header)

        def inputs(u: np.ndarray, im: dead_zone.InputModel = im) -> np.ndarray:
            return train.effective_inputs(u, im.threshold_mm, im.kind, im.hardening)

        pca = pod.fit(fit_data.X, twin.r, center=False)
        base = dmdc.fit(pca.project(fit_data.X), inputs(fit_data.U))
        rows: dict[str, dict[str, float]] = {}
        for test in a.test:
            d = load([test])
            C = inputs(d.U)
            rows[test] = {"twin": figures(twin.predict, twin.rollout, d.X, C),
                          "dmdc": figures(*dmdc_predictors(pca, base), d.X, C)}
        out[path] = rows
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
