"""Deep Koopman operator with control, trained with torch (docs/method.md, the deep Koopman twin).

Only `cellrt train` (and tests/benchmarks) import this module: it imports torch at the
top, and importing torch costs about a second. The runtime uses the numpy mirror in
`cellrt.twin.lift`.

Model, in the *scaled* training space (xs = x_tilde / x_scale, us = coeffs_mm / u_scale):
    z = [psi(xs); xs]                 encoder psi: r -> hidden_enc -> n_obs, residual MLP
    z' = A z + B us                   A (d_z x d_z), B (d_z x p): plain linear maps, no dropout
    xs = psi^-1(z[:n_obs])            decoder: n_obs -> hidden_dec -> r, residual MLP
Dropout only inside the encoder/decoder. `export` folds the scalers into A, B so that the
twin file speaks mm (see `Twin`).

Loss (paper): 1000 L_recon + 20 L_one + 10 L_multi + 1000 L_stable + 5 L_lin + 0.01 |W|^2,
multi-step rollouts of S_p = 4 steps. Each training sample is a (part, cycle k) start;
its rollout runs min(S_p, N - k) steps (steps past the part's last cycle are skipped),
so every measured transition counts once in L_one and the batch count is the paper's
(75 parts x 6 cycles = 450 samples = 2 batches of 256 per epoch).

Stability (L_stable = sum_i ReLU(|lambda_i(A)| - (1 - stability_margin)), margin 0 = paper):
- "exact": torch.linalg.eigvals(A) with autograd every step (the paper; its backward
  needs the full eigendecomposition and is most of the training time);
- "lagged" (default): an exact float64 eigendecomposition every `eig_every` epochs; in
  between, each eigenvalue near or outside the unit circle (|lambda| > 1 - band) is
  followed by its first-order perturbation lambda_i(A) ~ w_i^H A v_i / (w_i^H v_i), which
  is exact at the refresh and costs two thin mat-mats per step.
Either way the same exact decomposition gates checkpoints: only an A whose exact spectral
radius is < 1 is ever kept (early stopping restores the best such checkpoint), and
`train` checks the exported A once more with numpy eigvals.

Not in the paper (it gives no initialisation or learning rate), each for a measured reason
on the synthetic strip, each configurable: a least-squares warm start (`warm_start`),
a separate, 10x smaller learning rate for A and B, and a 10-epoch linear lr warm-up.
From torch's default init, 200 epochs (400 Adam steps) did not reach the linear DMDc
baseline; with them the deep twin's validation error is about half of DMDc's.

Threads: torch.set_num_threads(1) by default (config `threads`), chosen by measurement on
the 2-core dev box (paper-size model, 75 x 6 parts, 200 epochs, lagged stability):
1 thread 6.2 s, 2 threads 4.8 s on an idle box, but with one other busy process on the
box (the normal case here: other engineers, CI, a running cell) 1 thread 6.1 s and
2 threads 31 s — torch's second thread waits on a core it cannot get. With exact
eigvals we measured 2 threads slower even on an idle box. Results are
deterministic for a given seed and thread count (the thread count changes summation order).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from cellrt.twin.lift import mlp_names

if TYPE_CHECKING:
    from cellrt.twin.train import TrainConfig

_ACT: dict[str, Callable[[], nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU}


class ResidualMlp(nn.Module):
    """h = act(W0 x); h = h + act(W_i h) for equal widths; out = W_L h + S x (see lift.residual_mlp)."""

    def __init__(self, d_in: int, hidden: list[int], d_out: int, activation: str, dropout: float) -> None:
        super().__init__()
        if not hidden:
            raise ValueError("a residual MLP needs at least one hidden layer")
        dims = [d_in, *hidden, d_out]
        self.layers = nn.ModuleList(nn.Linear(dims[i], dims[i + 1]) for i in range(len(dims) - 1))
        self.skip = nn.Linear(d_in, d_out, bias=False)
        self.act = _ACT[activation]()
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.drop(self.act(self.layers[0](x)))
        for layer in self.layers[1:-1]:
            a = self.drop(self.act(layer(h)))
            h = h + a if a.shape[-1] == h.shape[-1] else a
        return self.layers[-1](h) + self.skip(x)

    def weight_matrices(self) -> list[torch.Tensor]:
        return [layer.weight for layer in self.layers] + [self.skip.weight]


class KoopmanNet(nn.Module):
    def __init__(
        self,
        r: int,
        p: int,
        n_obs: int,
        hidden_enc: list[int],
        hidden_dec: list[int],
        activation: str,
        dropout: float,
        a_init: float,
        b_init_std: float,
    ) -> None:
        super().__init__()
        self.r, self.p, self.n_obs = r, p, n_obs
        self.encoder = ResidualMlp(r, hidden_enc, n_obs, activation, dropout)
        self.decoder = ResidualMlp(n_obs, hidden_dec, r, activation, dropout)
        d_z = n_obs + r
        # A starts as a contraction a_init * I: stable from step one, so the stability term
        # starts at zero and the data terms shape A first.
        self.A = nn.Parameter(a_init * torch.eye(d_z))
        self.B = nn.Parameter(b_init_std * torch.randn(d_z, p))

    @property
    def d_z(self) -> int:
        return self.n_obs + self.r

    def lift(self, xs: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.encoder(xs), xs], dim=-1)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z[..., : self.n_obs])

    def step(self, z: torch.Tensor, us: torch.Tensor) -> torch.Tensor:
        return z @ self.A.T + us @ self.B.T

    def l2(self, with_operator: bool) -> torch.Tensor:
        mats = self.encoder.weight_matrices() + self.decoder.weight_matrices()
        if with_operator:
            mats += [self.A, self.B]
        return sum((w * w).sum() for w in mats)


def build(cfg: TrainConfig, r: int, p: int) -> KoopmanNet:
    return KoopmanNet(
        r,
        p,
        cfg.n_obs,
        list(cfg.hidden_enc),
        list(cfg.hidden_dec),
        cfg.activation,
        cfg.dropout,
        cfg.a_init,
        cfg.b_init_std,
    )


# --- samples ----------------------------------------------------------------------


@dataclass(frozen=True)
class Windows:
    """Rollout windows, scaled: states xw (n, S+1, r), inputs uw (n, S, p), step mask (n, S).

    `states` (M, r) holds every measured state once and `sidx` (n, S+1) indexes it, so that
    a training step lifts each state once instead of once per window it appears in (each
    state sits in up to S_p + 1 windows).
    """

    xw: torch.Tensor
    uw: torch.Tensor
    mask: torch.Tensor
    states: torch.Tensor
    sidx: torch.Tensor

    def __len__(self) -> int:
        return int(self.xw.shape[0])

    def take(self, idx: torch.Tensor) -> Windows:
        return Windows(self.xw[idx], self.uw[idx], self.mask[idx], self.states, self.sidx[idx])


def windows(xs: np.ndarray, us: np.ndarray, steps: int) -> Windows:
    """One window per (part, start cycle k); steps past the last cycle are padded and masked."""
    parts, n1, r = xs.shape
    n = n1 - 1
    p = us.shape[-1]
    xw = np.zeros((parts, n, steps + 1, r))
    uw = np.zeros((parts, n, steps, p))
    mask = np.zeros((parts, n, steps))
    state_id = np.arange(parts * n1).reshape(parts, n1)
    sidx = np.zeros((parts, n, steps + 1), dtype=np.int64)
    for k in range(n):
        m = min(steps, n - k)
        xw[:, k, : m + 1] = xs[:, k : k + m + 1]
        uw[:, k, :m] = us[:, k : k + m]
        mask[:, k, :m] = 1.0
        sidx[:, k, : m + 1] = state_id[:, k : k + m + 1]
        sidx[:, k, m + 1 :] = state_id[:, k + m : k + m + 1]  # padding points at a real state; masked
    f = torch.float32
    return Windows(
        torch.as_tensor(xw.reshape(-1, steps + 1, r), dtype=f),
        torch.as_tensor(uw.reshape(-1, steps, p), dtype=f),
        torch.as_tensor(mask.reshape(-1, steps), dtype=f),
        torch.as_tensor(xs.reshape(-1, r), dtype=f),
        torch.as_tensor(sidx.reshape(-1, steps + 1)),
    )


def data_losses(model: KoopmanNet, w: Windows) -> dict[str, torch.Tensor]:
    """L_recon, L_one, L_multi, L_lin (MSEs in the scaled space) on a batch of windows.

    Two savings that change no loss value: every state is lifted once per step (L_recon is
    the mean over the measured states), and rollout steps past a part's last cycle are not
    computed at all rather than computed and masked — rows are ordered by rollout length,
    and step m runs only on the rows that still have a measured target (at N = 6, S_p = 4
    padding would be 25 % of the rollout, the costliest part: 260 x 260 products).
    """
    n, s1, _ = w.xw.shape
    z_states = model.lift(w.states)  # (M, d_z)
    recon = ((model.decode(z_states) - w.states) ** 2).mean()
    lengths = w.mask.sum(1).long()
    order = torch.argsort(lengths, descending=True, stable=True)
    sidx, uw, lengths = w.sidx[order], w.uw[order], lengths[order]
    zr = z_states[sidx[:, 0]]
    rolled, targets = [], []
    for m in range(s1 - 1):
        rows = int((lengths > m).sum())
        if rows == 0:
            break
        zr = model.step(zr[:rows], uw[:rows, m])
        rolled.append(zr)
        targets.append(sidx[:rows, m + 1])
    zr_all = torch.cat(rolled)  # (valid steps, d_z)
    target = torch.cat(targets)
    err_x = ((model.decode(zr_all) - w.states[target]) ** 2).mean(-1)
    return {
        "recon": recon,
        "one": err_x[:n].mean(),  # step 0 comes first and every row has it
        "multi": err_x.mean(),
        "lin": ((zr_all - z_states[target]) ** 2).mean(-1).mean(),
    }


# --- stability ---------------------------------------------------------------------


class Stability:
    """L_stable and the exact spectral check; see the module docstring for the schemes."""

    def __init__(self, scheme: str, margin: float, band: float) -> None:
        if scheme not in ("exact", "lagged"):
            raise ValueError(f"unknown stability scheme {scheme!r}")
        self.scheme = scheme
        self.limit = 1.0 - margin
        self.band = band
        self._vecs: tuple[torch.Tensor, ...] | None = None  # lagged: tracked eigen-pairs
        self.refresh_s = 0.0

    def refresh(self, A: torch.Tensor) -> float:
        """Exact eigen-decomposition of the current A (float64); returns its spectral radius.

        torch's eig (not scipy's) so that it runs on the one thread torch was given.
        """
        t0 = time.perf_counter()
        a = A.detach().double()
        if self.scheme == "lagged":
            lam, vr = torch.linalg.eig(a)
            idx = torch.nonzero(lam.abs() > self.limit - self.band).flatten()
            if idx.numel():
                # Rows of V^-1 are the left eigenvectors normalised so that w_i^H v_i = 1:
                # lambda_i(A) ~ (V^-1)_i A v_i to first order in the change of A.
                wl = torch.linalg.inv(vr)[idx]  # (k, d_z)
                v = vr[:, idx]  # (d_z, k)
                f = A.dtype
                self._vecs = tuple(x.to(f).contiguous() for x in (wl.real.T, wl.imag.T, v.real, v.imag))
                if not all(bool(torch.isfinite(x).all()) for x in self._vecs):
                    self._vecs = None  # (nearly) defective A: no first-order model until the next refresh
            else:
                self._vecs = None
        else:
            lam = torch.linalg.eigvals(a)
        self.refresh_s += time.perf_counter() - t0
        return float(lam.abs().max())

    def __call__(self, A: torch.Tensor) -> torch.Tensor:
        if self.scheme == "exact":
            return torch.relu(torch.linalg.eigvals(A).abs() - self.limit).sum()
        if self._vecs is None:
            return A.new_zeros(())
        # lambda_i ~ a_i^T A v_i with a = ar + i ai (row i of V^-1), v = vr + i vi.
        ar, ai, vr, vi = self._vecs
        avr, avi = A @ vr, A @ vi  # (d_z, k)
        re = (ar * avr).sum(0) - (ai * avi).sum(0)
        im = (ar * avi).sum(0) + (ai * avr).sum(0)
        mod = torch.sqrt(re * re + im * im + 1e-12)
        return torch.relu(mod - self.limit).sum()


# --- warm start --------------------------------------------------------------------


def _ridge(X: torch.Tensor, Y: torch.Tensor, rel: float) -> torch.Tensor:
    """argmin_W |X W - Y|^2 + alpha |W|^2, alpha = rel * mean diagonal of X'X (float64)."""
    X, Y = X.double(), Y.double()
    g = X.T @ X
    alpha = rel * float(torch.diagonal(g).mean().clamp_min(1e-12))
    return torch.linalg.solve(g + alpha * torch.eye(g.shape[0], dtype=g.dtype), X.T @ Y)


def clip_spectrum(A: torch.Tensor, radius: float) -> torch.Tensor:
    """A with every eigenvalue of modulus > radius moved radially onto the circle of that radius.

    A = V diag(lambda) V^-1; conjugate pairs stay conjugate, so the result is real (up to
    round-off, which the .real drops). Only the offending modes change.
    """
    lam, v = torch.linalg.eig(A.double())
    mod = lam.abs()
    if float(mod.max()) <= radius:
        return A
    lam = torch.where(mod > radius, lam * (radius / mod), lam)
    return (v @ torch.diag(lam) @ torch.linalg.inv(v)).real.to(A.dtype)


def warm_start(model: KoopmanNet, train: Windows, ridge: float, limit: float) -> None:
    """Least-squares start: the decoder as a linear readout of psi, then (A, B) by EDMDc.

    The paper gives no initialisation. From random weights, 400 Adam steps (200 epochs x
    2 batches) do not even reach the linear DMDc baseline: the autoencoder and A must first
    find each other. Instead: zero the decoder's last layer and fit its linear skip so that
    decode(psi(x)) ~ x; then fit A, B by ridge least squares on the lifted training pairs
    (z' ~ A z + B u: EDMD with control on the random initial observables, which contains
    DMDc because z contains x). Eigenvalues of that A outside the unit circle are pulled
    onto radius 0.999 (`clip_spectrum`; the stable modes are left as they are).
    Training then starts at least as good as the linear baseline and spends its steps on
    the nonlinear part.
    """
    was_training = model.training
    model.eval()
    with torch.no_grad():
        x0, x1, u0 = train.xw[:, 0], train.xw[:, 1], train.uw[:, 0]
        z0, z1 = model.lift(x0), model.lift(x1)
        n = model.n_obs
        last = model.decoder.layers[-1]
        last.weight.zero_()
        last.bias.zero_()
        psi = torch.cat([z0[:, :n], z1[:, :n]])
        xs = torch.cat([x0, x1])
        model.decoder.skip.weight.copy_(_ridge(psi, xs, ridge).T.to(psi.dtype))
        theta = _ridge(torch.cat([z0, u0], dim=1), z1, ridge)  # (d_z + p, d_z)
        model.A.copy_(clip_spectrum(theta[: model.d_z].T, 0.999 * limit).to(model.A.dtype))
        model.B.copy_(theta[model.d_z :].T.to(model.B.dtype))
    model.train(was_training)


# --- training ----------------------------------------------------------------------


@dataclass
class FitResult:
    model: KoopmanNet
    best_epoch: int
    epochs_run: int
    spectral_radius: float  # exact (numpy) radius of the returned model's A
    projected: bool  # True when no stable checkpoint existed and A had to be scaled
    history: list[dict[str, float]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


def _total(cfg: TrainConfig, parts: dict[str, torch.Tensor]) -> torch.Tensor:
    w = cfg.loss
    return w.recon * parts["recon"] + w.one * parts["one"] + w.multi * parts["multi"] + w.lin * parts["lin"]


def fit(
    cfg: TrainConfig,
    train: Windows,
    val: Windows,
    r: int,
    p: int,
    seed: int,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> FitResult:
    """Train one model; returns the best stable checkpoint by validation loss."""
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        return _fit(cfg, train, val, r, p, seed, on_epoch)
    finally:
        torch.set_num_threads(prev_threads)


def _fit(
    cfg: TrainConfig,
    train: Windows,
    val: Windows,
    r: int,
    p: int,
    seed: int,
    on_epoch: Callable[[int, dict[str, float]], None] | None,
) -> FitResult:
    t_start = time.perf_counter()
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = build(cfg, r, p)
    if cfg.init == "lstsq":
        warm_start(model, train, cfg.init_ridge, 1.0 - cfg.stability_margin)
    # A and B get their own learning rate: Adam moves every one of A's 67600 entries by about
    # lr per step, so at the networks' rate A's spectrum jumps by O(d_z * lr) per step.
    operator = [model.A, model.B]
    nets = [q for name, q in model.named_parameters() if name not in ("A", "B")]
    lr_op = cfg.lr if cfg.lr_operator is None else cfg.lr_operator
    opt = torch.optim.Adam([{"params": nets, "lr": cfg.lr}, {"params": operator, "lr": lr_op}])

    # The paper's x0.9 every 20 epochs, after a linear warm-up: Adam's first steps move every
    # weight by about lr regardless of the gradient, which throws away the least-squares start.
    def lr_factor(e: int) -> float:
        return min(1.0, (e + 1) / (cfg.warmup_epochs + 1)) * cfg.lr_decay ** (e // cfg.lr_decay_every)

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_factor)
    stab = Stability(cfg.stability, cfg.stability_margin, cfg.stability_band)
    best: dict[str, Any] | None = None
    best_val = math.inf
    best_epoch = -1
    since_best = 0
    history: list[dict[str, float]] = []
    stab_s = 0.0
    steps = 0
    epoch = 0

    def check(epoch: int) -> bool:
        """Exact radius + validation loss; checkpoint a stable improvement. True = stop early."""
        nonlocal best, best_val, best_epoch, since_best
        radius = stab.refresh(model.A)
        model.eval()
        with torch.no_grad():
            # Checkpoints are chosen on what the twin is used for: one- and multi-step prediction.
            if len(val):
                vparts = data_losses(model, val)
                vloss = float(cfg.loss.one * vparts["one"] + cfg.loss.multi * vparts["multi"])
            else:
                vloss = math.nan
        model.train()
        history.append({"epoch": epoch, "val_loss": vloss, "spectral_radius": radius})
        score = vloss if len(val) else -epoch  # no validation split: keep the latest stable model
        if radius < 1.0 and score < best_val:
            best, best_val, best_epoch, since_best = copy.deepcopy(model.state_dict()), score, epoch, 0
        else:
            since_best += 1
        return cfg.early_stopping and since_best * cfg.eig_every >= cfg.patience

    model.train()
    n = len(train)
    for epoch in range(cfg.epochs):
        if epoch % cfg.eig_every == 0 and check(epoch):
            break
        perm = torch.randperm(n, generator=gen)
        info: dict[str, float] = {}
        for start in range(0, n, cfg.batch_size):
            batch = train.take(perm[start : start + cfg.batch_size])
            parts = data_losses(model, batch)
            t0 = time.perf_counter()
            l_stable = stab(model.A)
            stab_s += time.perf_counter() - t0
            loss = (
                _total(cfg, parts) + cfg.loss.stable * l_stable + cfg.loss.l2 * model.l2(cfg.l2_on_operator)
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            steps += 1
            info = {k: float(v.detach()) for k, v in parts.items()} | {
                "stable": float(l_stable.detach()),
                "loss": float(loss.detach()),
            }
        sched.step()
        if on_epoch is not None:
            on_epoch(epoch, info)
    else:
        epoch = cfg.epochs
        check(epoch)  # the final model competes too
    epochs_run = epoch
    projected = False
    if best is not None:
        model.load_state_dict(best)
        radius = history[[h["epoch"] for h in history].index(best_epoch)]["spectral_radius"]
    else:
        # Never stable at a check (e.g. far too few epochs): pull the unstable eigenvalues onto
        # radius 0.999, so the twin is still a stable linear system; the report says so.
        radius = stab.refresh(model.A)
        if radius >= 1.0:
            with torch.no_grad():
                model.A.copy_(clip_spectrum(model.A, 1.0 - 1e-3))
            radius = stab.refresh(model.A)
            projected = True
        best_epoch = epochs_run
    model.eval()
    total_s = time.perf_counter() - t_start
    return FitResult(
        model=model,
        best_epoch=best_epoch,
        epochs_run=epochs_run,
        spectral_radius=radius,
        projected=projected,
        history=history,
        timings={
            "total_s": total_s,
            "steps": float(steps),
            "stability_forward_s": stab_s,
            "eig_refresh_s": stab.refresh_s,
            "per_epoch_ms": 1e3 * total_s / max(epochs_run, 1),
        },
    )


# --- export ------------------------------------------------------------------------


def export(model: KoopmanNet, x_scale: np.ndarray, u_scale: np.ndarray) -> dict[str, np.ndarray]:
    """Weights and the operator in the twin's units (float64 numpy).

    With D = diag(1 (n_obs), x_scale): the twin's z is D z_train, so A_twin = D A D^-1 (same
    eigenvalues) and B_twin = D B diag(1 / u_scale) takes Chebyshev coefficients in mm.
    """

    def np64(t: torch.Tensor) -> np.ndarray:
        return t.detach().double().numpy().copy()

    d = np.concatenate([np.ones(model.n_obs), np.asarray(x_scale, dtype=float)])
    A = np64(model.A)
    B = np64(model.B)
    out = {"A": d[:, None] * A / d[None, :], "B": d[:, None] * B / np.asarray(u_scale, dtype=float)[None, :]}
    for prefix, net in (("enc", model.encoder), ("dec", model.decoder)):
        names = mlp_names(prefix, len(net.layers) - 1)
        for i, layer in enumerate(net.layers):
            out[names[2 * i]] = np64(layer.weight)
            out[names[2 * i + 1]] = np64(layer.bias)
        out[names[-1]] = np64(net.skip.weight)
    return out
