"""The numpy runtime (lift.py) computes what the torch training model computes."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from cellrt.twin import koopman, train  # noqa: E402
from cellrt.twin.lift import Twin  # noqa: E402


def _model_and_twin(activation: str, seed: int = 0):
    cfg = train.TrainConfig(activation=activation)  # the paper's sizes: 4 -> [48, 48] -> 256 and back
    torch.manual_seed(seed)
    model = koopman.build(cfg, 4, 5)
    with torch.no_grad():  # make every layer matter (default init leaves A = 0.9 I)
        model.A.add_(0.01 * torch.randn_like(model.A))
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn_like(prm))
    model.eval()
    rng = np.random.default_rng(seed)
    x_scale = np.full(4, 12.0)
    u_scale = rng.uniform(1.0, 15.0, 5)
    modes, _ = np.linalg.qr(rng.normal(size=(8, 4)))
    arrays = koopman.export(model, x_scale, u_scale)
    twin = Twin(
        pca_mean=np.zeros(8),
        pca_modes=modes,
        x_scale=x_scale,
        A=arrays.pop("A"),
        B=arrays.pop("B"),
        weights=arrays,
        hidden_enc=(48, 48),
        hidden_dec=(48, 48),
        activation=activation,
    )
    return model, twin, x_scale, u_scale


@pytest.mark.parametrize("activation", ["tanh", "relu", "elu", "silu"])
def test_numpy_lift_equals_torch_lift(activation: str) -> None:
    model, twin, x_scale, u_scale = _model_and_twin(activation)
    rng = np.random.default_rng(1)
    x_mm = rng.normal(scale=20.0, size=(64, 8))
    xt = twin.project(x_mm)
    with torch.no_grad():
        z_torch = model.lift(torch.as_tensor(xt / x_scale, dtype=torch.float32)).double().numpy()
    z_torch[:, -4:] *= x_scale  # the twin's z carries PCA coefficients in mm in its last r entries
    z_np = twin.lift(x_mm)
    assert z_np.shape == (64, 260)
    np.testing.assert_allclose(z_np, z_torch, atol=1e-5, rtol=0)
    # decode and one step of the dynamics, in mm, agree too
    u_mm = rng.normal(scale=10.0, size=(64, 5))
    with torch.no_grad():
        zt = model.lift(torch.as_tensor(xt / x_scale, dtype=torch.float32))
        nxt = (
            model.decode(model.step(zt, torch.as_tensor(u_mm / u_scale, dtype=torch.float32)))
            .double()
            .numpy()
        )
    np.testing.assert_allclose(
        twin.project(twin.predict(x_mm, u_mm)), nxt * x_scale, atol=1e-4 * 12.0, rtol=0
    )


def test_export_keeps_the_spectrum() -> None:
    model, twin, _, _ = _model_and_twin("tanh")
    lam_t = np.sort(np.abs(np.linalg.eigvals(model.A.detach().double().numpy())))
    lam_n = np.sort(np.abs(np.linalg.eigvals(twin.A)))
    np.testing.assert_allclose(lam_n, lam_t, atol=1e-9)


def test_float64_agreement_is_exact() -> None:
    model, twin, x_scale, _ = _model_and_twin("tanh")
    model = model.double()
    x_mm = np.random.default_rng(2).normal(scale=20.0, size=(8, 8))
    xt = twin.project(x_mm)
    with torch.no_grad():
        z = model.lift(torch.as_tensor(xt / x_scale)).numpy()
    z[:, -4:] *= x_scale
    np.testing.assert_allclose(twin.lift(x_mm), z, atol=1e-10)
