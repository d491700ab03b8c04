"""Conflicting limits are errors that name the conflict, never a fallback toolpath."""

from __future__ import annotations

import numpy as np
import pytest
from test_mpc_systems import random_system

from cellrt.planning import BOX, CHANGE, ENVELOPE, G2, H2, CondensedMpc, MpcInfeasible, MpcLimits
from cellrt.planning.sparse import SparseMpc
from cellrt.twin import chebyshev

RNG = np.random.default_rng(0)
A = 0.6 * np.eye(10)
B = 0.1 * RNG.standard_normal((10, 5))


def make(cls=CondensedMpc, **limits):
    return cls(A, B, horizon=3, limits=MpcLimits(**limits))


@pytest.mark.parametrize("cls", [CondensedMpc, SparseMpc])
def test_envelope_that_excludes_the_start_conflicts_with_h2(cls) -> None:
    z_min = np.full(20, -10.0)
    z_min[0] = 1.0  # only the start is off: the conflict is with h2 alone
    with pytest.raises(MpcInfeasible) as err:
        make(cls, z_min_mm=z_min, z_max_mm=10.0)
    msg = str(err.value)
    assert H2 in msg and ENVELOPE in msg and "y = 0 mm" in msg
    assert set(err.value.conflicts) == {H2, ENVELOPE}
    assert err.value.exit_code == 2


def test_an_envelope_above_zero_conflicts_with_h2_and_with_g2() -> None:
    with pytest.raises(MpcInfeasible) as err:
        make(z_min_mm=1.0, z_max_mm=10.0)
    assert set(err.value.conflicts) == {H2, G2, ENVELOPE}
    assert str(err.value).count("conflicts with") == 2


def test_g2_margin_below_the_envelope() -> None:
    with pytest.raises(MpcInfeasible) as err:
        make(z_min_mm=-0.2, z_max_mm=10.0, end_margin_mm=0.5)
    msg = str(err.value)
    assert G2 in msg and ENVELOPE in msg and "y = 120 mm" in msg
    assert H2 not in err.value.conflicts


def test_empty_envelope() -> None:
    z_min = np.full(20, -10.0)
    z_min[7] = 6.0
    with pytest.raises(MpcInfeasible, match="envelope is empty"):
        make(z_min_mm=z_min, z_max_mm=5.0)


def test_box_that_forbids_a_zero_start() -> None:
    with pytest.raises(MpcInfeasible) as err:
        # c0 + c2 + c4 >= 5 but c1 + c3 <= 0: no start at 0; yet (5, -15, 0, 0, 0) meets g2 and the envelope.
        make(z_min_mm=-50, z_max_mm=50, coeff_min_mm=[5, -20, 0, -20, 0], coeff_max_mm=[10, -10, 1, 10, 1])
    assert set(err.value.conflicts) == {H2, BOX}


def test_change_bound_against_the_envelope_is_found_at_solve_time() -> None:
    ctl = make(z_min_mm=-20.0, z_max_mm=5.0, max_change_mm=2.0)
    prev = chebyshev.evaluate(np.array([-40.0, -40.0, 0, 0, 0]))  # ends at -80 mm, far below the envelope
    with pytest.raises(MpcInfeasible) as err:
        ctl.solve(np.zeros(10), np.ones(10), z_prev_mm=prev)
    msg = str(err.value)
    assert "first move" in msg and CHANGE in msg and ENVELOPE in msg and "misses the envelope" in msg
    assert "later moves" not in msg  # the later moves have no change bound: they are fine
    # Without a previous toolpath (first cycle) there is no change bound, and the plan exists.
    assert ctl.solve(np.zeros(10), np.ones(10)).status == "solved"


def test_change_bound_against_h2() -> None:
    ctl = make(z_min_mm=-20.0, z_max_mm=5.0, max_change_mm=1.0)
    prev = np.full(20, -3.0)  # a previous path that did not start at 0
    with pytest.raises(MpcInfeasible) as err:
        ctl.solve(np.zeros(10), np.ones(10), z_prev_mm=prev)
    assert {H2, CHANGE} <= set(err.value.conflicts)


@pytest.mark.parametrize("cls", [CondensedMpc, SparseMpc])
def test_feasible_limits_give_a_plan(cls) -> None:
    s = random_system(1, 10, 3)
    res = cls(s.a, s.b, horizon=3, limits=s.limits, u_scale=s.u_scale).solve(s.z0, s.z_ref, z_prev_mm=s.z_prev)
    assert res.status == "solved"
