from __future__ import annotations

import numpy as np
import pytest

from cellrt.errors import BadInput
from cellrt.twin import pod


def _low_rank(rank: int, m: int = 60, n: int = 8, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(m, rank)) @ rng.normal(size=(rank, n)) * 10.0


@pytest.mark.parametrize("center", [True, False])
def test_reconstruction_exact_when_modes_span_the_data(center: bool) -> None:
    x = _low_rank(3) + (np.linspace(0, 5, 8) if center else 0.0)
    p = pod.fit(x, 3 if not center else 3, center=center)
    np.testing.assert_allclose(p.reconstruct(p.project(x)), x, atol=1e-9)
    assert p.variance_explained == pytest.approx(1.0)
    np.testing.assert_allclose(p.modes.T @ p.modes, np.eye(3), atol=1e-12)
    if not center:
        assert np.all(p.mean == 0)


def test_truncation_error_is_the_dropped_singular_values() -> None:
    x = np.random.default_rng(1).normal(size=(50, 8)) * np.arange(1, 9)
    p = pod.fit(x, 4)
    resid = x - p.reconstruct(p.project(x))
    assert (resid**2).sum() == pytest.approx((p.singular_values[4:] ** 2).sum())
    s2 = p.singular_values**2
    assert p.variance_explained == pytest.approx(s2[:4].sum() / s2.sum())


def test_modes_do_not_depend_on_snapshot_order() -> None:
    x = _low_rank(5, seed=2)
    a, b = pod.fit(x, 4), pod.fit(x[::-1], 4)
    np.testing.assert_allclose(a.modes, b.modes, atol=1e-10)


def test_bad_mode_count() -> None:
    with pytest.raises(BadInput):
        pod.fit(_low_rank(2), 9)
