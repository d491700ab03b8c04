from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellrt.twin import chebyshev


@pytest.mark.parametrize("degree", range(5))
def test_fit_is_exact_for_polynomials_up_to_degree_4(degree: int) -> None:
    rng = np.random.default_rng(degree)
    s = chebyshev.to_unit(chebyshev.y_grid())
    power = rng.normal(scale=10.0, size=degree + 1)  # a polynomial in the power basis, mm
    z = np.polynomial.polynomial.polyval(s, power)
    c = chebyshev.fit(z)
    np.testing.assert_allclose(chebyshev.evaluate(c), z, atol=1e-9)
    # and the coefficients are the polynomial's own Chebyshev coefficients
    expected = np.zeros(5)
    expected[: degree + 1] = np.polynomial.chebyshev.poly2cheb(power)
    np.testing.assert_allclose(c, expected, atol=1e-9)


def test_degree_5_is_not_representable() -> None:
    s = chebyshev.to_unit(chebyshev.y_grid())
    z = 10.0 * s**5
    assert np.abs(chebyshev.evaluate(chebyshev.fit(z)) - z).max() > 0.1


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-50, 50, allow_nan=False), min_size=5, max_size=5))
def test_fit_inverts_evaluate(coeffs: list[float]) -> None:
    c = np.array(coeffs)
    np.testing.assert_allclose(chebyshev.fit(chebyshev.evaluate(c)), c, atol=1e-9)


def test_start_and_end_rows() -> None:
    c = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    z = chebyshev.evaluate(c)
    assert chebyshev.start_row() @ c == pytest.approx(z[0])
    assert chebyshev.end_row() @ c == pytest.approx(z[-1])
