"""Training orchestration: config, split, reduction, deep Koopman + DMDc baseline, metrics, twin file.

Normalisation (decided here, documented in `Twin`): the network trains on PCA
coefficients scaled to unit standard deviation per mode (`x_scale`, over the
training snapshots) and on Chebyshev coefficients scaled to unit RMS per term
(`u_scale`, not centred: centring u would add an affine term that the MPC's
z' = A z + B u has no room for). Both scalers are folded into A and B on export
(`koopman.export`), so the twin speaks mm: u = Chebyshev coefficients in mm, and the
last r entries of z are PCA coefficients in mm.

Split: `val_parts` whole parts (default 5 of 80, as the paper) go to validation,
chosen by a seeded shuffle; the PCA, scalers and DMDc are fitted on the training
parts only. With `replicates` > 1 the paper's repeated shuffled splits run, each
with its own shuffle and torch seed; the twin that is saved is replicate 0's
(the seeded split) — picking the replicate with the best validation error would
select on the validation data and report an optimistic error.

Validation figures (mm, against the measured shapes, so PCA truncation counts): one-step =
predict x_{k+1} from the measured x_k for every validation cycle; multi-step = lift the
measured initial shape once and roll out all N cycles in z, decoding each (what the MPC's
horizon relies on); both for the deep twin and for DMDc on the same split.

Torch is imported only inside `fit_replicate` (through koopman), so importing this
module (and parsing a config) stays cheap.
"""

from __future__ import annotations

import json
import math
import time
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta, Struct

from cellrt import __version__
from cellrt.errors import BadInput
from cellrt.twin import chebyshev, dead_zone, dmdc, pod
from cellrt.twin.dataset import Dataset
from cellrt.twin.lift import Twin

PosInt = Annotated[int, Meta(ge=1)]
NonNeg = Annotated[float, Meta(ge=0.0)]


class LossWeights(Struct, kw_only=True, forbid_unknown_fields=True):
    """The paper's loss weights alpha_1..alpha_5 and the l2 factor lambda."""

    recon: NonNeg = 1000.0
    one: NonNeg = 20.0
    multi: NonNeg = 10.0
    stable: NonNeg = 1000.0
    lin: NonNeg = 5.0
    l2: NonNeg = 0.01


class TrainConfig(Struct, kw_only=True, forbid_unknown_fields=True):
    """Every training hyperparameter; defaults are the paper's (docs/method.md), except where noted."""

    n_modes: Annotated[int, Meta(ge=1, le=8)] = 4
    # Uncentred POD by default: z' = A z + B u has no affine term, and x = 0, u = 0 is the
    # physical fixed point only if the PCA is not centred (see pod.py).
    pca_center: bool = False
    n_obs: PosInt = 256
    hidden_enc: Annotated[list[PosInt], Meta(min_length=1)] = msgspec.field(default_factory=lambda: [48, 48])
    hidden_dec: Annotated[list[PosInt], Meta(min_length=1)] = msgspec.field(default_factory=lambda: [48, 48])
    # The paper does not name the activation; tanh keeps psi smooth for the MPC's z_r = psi(r).
    activation: Literal["tanh", "relu", "elu", "silu"] = "tanh"
    dropout: Annotated[float, Meta(ge=0.0, lt=1.0)] = 0.005
    loss: LossWeights = msgspec.field(default_factory=LossWeights)
    # |W|^2 over the encoder/decoder weight matrices; A and B are left out by default (a
    # 0.01 |A|^2 pull towards 0 fights the near-identity state dynamics of cumulative forming).
    l2_on_operator: bool = False
    # "pooled": one scale for all PCA coefficients, so the scaled MSE stays proportional to the
    # error in mm (mode 0 carries ~99 % of the variance; scaling each mode to unit std would make
    # the loss chase the noise in the small modes). "per_mode": unit std per mode.
    x_scaling: Literal["pooled", "per_mode"] = "pooled"
    rollout_steps: PosInt = 4
    batch_size: PosInt = 256
    epochs: PosInt = 200
    # The paper gives no learning rates. Adam moves each of A's 67600 entries by about lr per
    # step, so A and B get a 10x smaller rate than the networks (chosen on the synthetic strip).
    lr: Annotated[float, Meta(gt=0.0)] = 1e-3
    lr_operator: Annotated[float, Meta(gt=0.0)] | None = 1e-4  # A and B; None: same as lr
    lr_decay: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.9
    lr_decay_every: PosInt = 20  # epochs (the schedule steps once per epoch)
    warmup_epochs: Annotated[int, Meta(ge=0)] = 10  # linear lr warm-up (not in the paper; see koopman.fit)
    early_stopping: bool = True
    patience: PosInt = 50  # epochs without a stable validation improvement
    val_parts: Annotated[int, Meta(ge=1)] = 5
    # Not in the paper: idle cycles as physics knowledge. A cycle with no toolpath leaves the strip
    # as it is, but a DOE never runs one, so A (the free response) is not pinned down by the data
    # and an MPC that "holds" a shape pushes on a model that drifts. idle_parts x (training parts)
    # sequences of one measured shape repeated under u = 0 are added to the training windows.
    idle_parts: Annotated[float, Meta(ge=0.0, le=10.0)] = 0.0
    # Not in the paper: the twin's input is the toolpath's part beyond a forming threshold T (mm),
    # u (1 - T / D) for a toolpath of depth D = max |z| > T, else 0 (cellrt/threshold.py). The strip
    # yields only where the wheel bends it past its yield curvature, so a linear-in-u twin of the raw
    # toolpath fits chord slopes; of the effective one, the response beyond yield. 0: the raw toolpath.
    # A plan that runs such a twin plans with this threshold unless its `[mpc] threshold_mm` names a prior.
    input_threshold_mm: NonNeg = 0.0
    # "scaled": the shape-preserving dead zone above, one threshold for the whole toolpath.
    # "local": the dead zone point by point, each point's threshold raised by input_hardening x what
    # that point already formed in the part's earlier cycles (cellrt/twin/dead_zone.py).
    input_model: Literal["scaled", "local"] = "scaled"
    input_hardening: NonNeg = 0.0
    seed: int = 0
    threads: PosInt = 1
    stability: Literal["exact", "lagged"] = "lagged"
    eig_every: PosInt = 5  # epochs between exact eigendecompositions (lagged refresh, checkpoint checks)
    stability_band: NonNeg = 0.05  # lagged: follow eigenvalues with |lambda| > 1 - margin - band
    stability_margin: Annotated[float, Meta(ge=0.0, lt=1.0)] = 0.0  # hinge at 1 - margin (paper: 0)
    # "lstsq": decoder readout and (A, B) start from least squares (koopman.warm_start);
    # "identity": A = a_init * I, B ~ N(0, b_init_std^2), torch's default init elsewhere.
    init: Literal["lstsq", "identity"] = "lstsq"
    init_ridge: NonNeg = 1e-4
    a_init: float = 0.9
    b_init_std: NonNeg = 0.01

    def to_dict(self) -> dict[str, Any]:
        return msgspec.to_builtins(self)


def load_config(path: str | Path | None) -> TrainConfig:
    """A TOML (.toml) or JSON (.json) training config; unknown keys and wrong types are BadInput."""
    if path is None:
        return TrainConfig()
    path = Path(path)
    where = str(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise BadInput(where, f"cannot read config ({e.strerror or e})") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(raw.decode())
        elif suffix == ".json":
            data = json.loads(raw)
        else:
            raise BadInput(where, f"config must be .toml or .json, got {suffix or 'no suffix'!r}")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BadInput(where, f"not valid {suffix[1:].upper()}: {e}") from None
    return config_from(data, where)


def config_from(data: Any, where: str = "config") -> TrainConfig:
    try:
        return msgspec.convert(data, TrainConfig)
    except msgspec.ValidationError as e:
        raise BadInput(where, str(e)) from None


# --- metrics -----------------------------------------------------------------------


def one_step_errors(
    predict: Callable[[np.ndarray, np.ndarray], np.ndarray], X: np.ndarray, C: np.ndarray
) -> np.ndarray:
    """Signed errors (parts, N, 8) mm of one-step predictions from each measured state."""
    return predict(X[:, :-1], C) - X[:, 1:]


def metrics(twin: Twin, X: np.ndarray, C: np.ndarray, model: dmdc.Dmdc, pca: pod.Pca) -> dict[str, Any]:
    """Validation figures (mm) of the deep twin and the DMDc baseline on the same parts."""
    err1 = one_step_errors(twin.predict, X, C)
    errm = twin.rollout(X[:, 0], C) - X[:, 1:]
    xt = pca.project(X)
    d_err1 = pca.reconstruct(model.step(xt[:, :-1], C)) - X[:, 1:]
    d_errm = pca.reconstruct(model.rollout(xt[:, 0], C)) - X[:, 1:]
    return {
        "val_one_step_mae_mm": float(np.abs(err1).mean()),
        "val_multi_step_mae_mm": float(np.abs(errm).mean()),
        "val_one_step_mae_per_tracker_mm": np.abs(err1).mean(axis=(0, 1)).tolist(),
        "val_multi_step_mae_per_tracker_mm": np.abs(errm).mean(axis=(0, 1)).tolist(),
        "val_one_step_max_abs_mm": float(np.abs(err1).max()),
        "tip_within_5mm_frac": float(np.mean(np.abs(err1[..., -1]) <= 5.0)),
        "dmdc_val_one_step_mae_mm": float(np.abs(d_err1).mean()),
        "dmdc_val_multi_step_mae_mm": float(np.abs(d_errm).mean()),
        "dmdc_val_one_step_mae_per_tracker_mm": np.abs(d_err1).mean(axis=(0, 1)).tolist(),
        "dmdc_spectral_radius": model.spectral_radius,
    }


def clip_spectrum(A: np.ndarray, radius: float) -> np.ndarray:
    """Eigenvalues of modulus > radius moved radially onto it (numpy twin of koopman.clip_spectrum)."""
    lam, v = np.linalg.eig(A)
    mod = np.abs(lam)
    lam = np.where(mod > radius, lam * radius / np.maximum(mod, 1e-300), lam)
    return np.real(v @ np.diag(lam) @ np.linalg.inv(v))


# --- one replicate -----------------------------------------------------------------


@dataclass
class Replicate:
    index: int
    train_idx: np.ndarray
    val_idx: np.ndarray
    twin: Twin
    pca: pod.Pca
    dmdc: dmdc.Dmdc
    u_scale: np.ndarray
    metrics: dict[str, Any]
    fit_info: dict[str, Any] = field(default_factory=dict)


def split(n_parts: int, val_parts: int, seed: int, replicate: int) -> tuple[np.ndarray, np.ndarray]:
    perm = np.random.default_rng([seed, replicate]).permutation(n_parts)
    return np.sort(perm[val_parts:]), np.sort(perm[:val_parts])


def check_sizes(data: Dataset, cfg: TrainConfig) -> None:
    need = cfg.val_parts + 2
    if data.n_parts < need:
        raise BadInput(
            "DATA",
            f"too few parts: {data.n_parts} (need at least {need}: {cfg.val_parts} for validation and 2 for training)",
        )


def effective_inputs(u_mm: np.ndarray, threshold_mm: float, model: str = "scaled",
                     hardening: float = 0.0) -> np.ndarray:
    """The twin's inputs (Chebyshev coefficients, mm) of toolpaths (..., 20): their part beyond
    the threshold. "scaled": shape kept, depth D = max |z| reduced by T, nothing below it. "local":
    point by point, with each part's hardening memory ((parts, cycles, 20) in cycle order)."""
    if model == "local":
        return dead_zone.part_inputs(u_mm, threshold_mm, hardening)
    c = chebyshev.fit(u_mm)
    if threshold_mm <= 0.0:
        return c
    depth = np.max(np.abs(np.asarray(u_mm, dtype=float)), axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = np.where(depth > threshold_mm, 1.0 - threshold_mm / depth, 0.0)
    return c * share


def fit_replicate(
    data: Dataset,
    cfg: TrainConfig,
    replicate: int = 0,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> Replicate:
    from cellrt.twin import koopman  # torch: only when training

    check_sizes(data, cfg)
    train_idx, val_idx = split(data.n_parts, cfg.val_parts, cfg.seed, replicate)
    C = effective_inputs(data.U, cfg.input_threshold_mm, cfg.input_model, cfg.input_hardening)  # (parts, N, 5) mm
    pca = pod.fit(data.X[train_idx], cfg.n_modes, center=cfg.pca_center)
    xt = pca.project(data.X)
    # Unit std per PCA mode, unit RMS per Chebyshev term, floored so a mode/term that never
    # varies in the data does not blow up by division by ~0.
    flat = xt[train_idx].reshape(-1, cfg.n_modes)
    if cfg.x_scaling == "pooled":
        x_scale = np.full(cfg.n_modes, float(np.sqrt((flat.var(axis=0)).mean())))
    else:
        x_scale = flat.std(axis=0)
    x_scale = np.maximum(x_scale, 1e-6 * max(float(x_scale.max()), 1e-9))
    u_scale = np.sqrt((C[train_idx] ** 2).reshape(-1, C.shape[-1]).mean(axis=0))
    u_scale = np.maximum(u_scale, 1e-6 * max(float(u_scale.max()), 1e-9))
    steps = min(cfg.rollout_steps, data.n_cycles)
    xt_tr, c_tr = xt[train_idx], C[train_idx]
    n_idle = round(cfg.idle_parts * len(train_idx))
    if n_idle:
        rng = np.random.default_rng([cfg.seed, replicate, 7])
        part = rng.integers(0, len(train_idx), n_idle)
        cycle = rng.integers(0, xt_tr.shape[1], n_idle)
        xt_idle = np.repeat(xt_tr[part, cycle][:, None, :], xt_tr.shape[1], axis=1)
        xt_tr = np.concatenate([xt_tr, xt_idle])
        c_tr = np.concatenate([c_tr, np.zeros((n_idle, *c_tr.shape[1:]))])
    tr = koopman.windows(xt_tr / x_scale, c_tr / u_scale, steps)
    va = koopman.windows(xt[val_idx] / x_scale, C[val_idx] / u_scale, steps)
    torch_seed = cfg.seed * 1009 + replicate
    res = koopman.fit(cfg, tr, va, cfg.n_modes, C.shape[-1], torch_seed, on_epoch)
    arrays = koopman.export(res.model, x_scale, u_scale)
    twin = Twin(
        pca_mean=pca.mean,
        pca_modes=pca.modes,
        x_scale=x_scale,
        A=arrays.pop("A"),
        B=arrays.pop("B"),
        weights=arrays,
        hidden_enc=tuple(cfg.hidden_enc),
        hidden_dec=tuple(cfg.hidden_dec),
        activation=cfg.activation,
    )
    projected = res.projected
    radius = float(np.max(np.abs(np.linalg.eigvals(twin.A))))  # exact, numpy, in the twin's units
    if radius >= 1.0:  # only float32 -> float64 round-off of a radius within ~1e-7 of 1 can get here
        twin = twin.with_A(clip_spectrum(twin.A, 1.0 - 1e-6))
        radius, projected = float(np.max(np.abs(np.linalg.eigvals(twin.A)))), True
    base = dmdc.fit(xt[train_idx], C[train_idx])
    m = metrics(twin, data.X[val_idx], C[val_idx], base, pca)
    m["spectral_radius"] = radius
    m["pca_variance_explained"] = pca.variance_explained
    m["stability_projected"] = projected
    info = {"best_epoch": res.best_epoch, "epochs_run": res.epochs_run, **res.timings}
    return Replicate(replicate, train_idx, val_idx, twin, pca, base, u_scale, m, info)


# --- the whole run -----------------------------------------------------------------


@dataclass
class TrainRun:
    saved: Replicate
    replicates: list[Replicate]
    header: dict[str, Any]
    extras: dict[str, np.ndarray]
    wall_s: float


def reproducible(header: Mapping[str, Any]) -> dict[str, Any]:
    """The header without what depends on the machine and the moment (creation time, the training's
    wall-clock figures): what is left depends only on the data, the config and the software, so the
    same training gives the same file (`cellrt train --reproducible`)."""
    head = {k: v for k, v in header.items() if k != "created_utc"}
    head["training"] = {k: v for k, v in header.get("training", {}).items() if not k.endswith(("_s", "_ms"))}
    head["reproducible"] = True
    return head


def summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "min": float(a.min()),
        "max": float(a.max()),
        "std": float(a.std()),
    }


def train(
    data: Dataset,
    cfg: TrainConfig,
    replicates: int = 1,
    on_epoch: Callable[[int, int, dict[str, float]], None] | None = None,
) -> TrainRun:
    """Train `replicates` shuffled splits; replicate 0 is the twin that gets saved."""
    if replicates < 1:
        raise BadInput("--replicates", f"must be >= 1, got {replicates}")
    check_sizes(data, cfg)
    t0 = time.perf_counter()
    reps: list[Replicate] = []
    for i in range(replicates):
        cb = (lambda e, info, i=i: on_epoch(i, e, info)) if on_epoch else None
        reps.append(fit_replicate(data, cfg, i, cb))
    saved = reps[0]
    metrics_ = dict(saved.metrics)
    if replicates > 1:
        metrics_["replicates"] = {
            "count": replicates,
            "val_one_step_mae_mm": summary([r.metrics["val_one_step_mae_mm"] for r in reps]),
            "val_multi_step_mae_mm": summary([r.metrics["val_multi_step_mae_mm"] for r in reps]),
            "dmdc_val_one_step_mae_mm": summary([r.metrics["dmdc_val_one_step_mae_mm"] for r in reps]),
            "spectral_radius": summary([r.metrics["spectral_radius"] for r in reps]),
            # Pooled over every replicate's validation parts (equal counts: the mean of the fractions),
            # as the paper aggregates its tip errors across the 15 splits.
            "tip_within_5mm_frac": float(np.mean([r.metrics["tip_within_5mm_frac"] for r in reps])),
            "per_replicate_val_one_step_mae_mm": [r.metrics["val_one_step_mae_mm"] for r in reps],
        }
    header = {
        "software_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": cfg.to_dict(),
        "data_hash": data.source_hash,
        "data": {
            "parts": data.n_parts,
            "cycles": data.n_cycles,
            "train_parts": [data.names[i] for i in saved.train_idx],
            "val_parts": [data.names[i] for i in saved.val_idx],
        },
        "metrics": _finite(metrics_),
        "training": _finite(saved.fit_info),
    }
    extras = {
        "dmdc_A": saved.dmdc.A,
        "dmdc_B": saved.dmdc.B,
        "pca_singular_values": saved.pca.singular_values,
        "train_u_scale": saved.u_scale,
    }
    return TrainRun(saved, reps, header, extras, time.perf_counter() - t0)


def _finite(obj: Any) -> Any:
    """JSON-safe: non-finite floats become None (strict JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        return _finite(obj.item())
    return obj
