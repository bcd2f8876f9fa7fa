"""The one-variable scaling LP: closed form on hand-made cases, and against PIQP on random ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cellctl.safety.lp import PiqpLp, solve_closed_form, solve_piqp
from cellctl.safety.ssm import INSIDE


def test_upper_rows_and_cap():
    assert solve_closed_form([2.0, 1.0], [1.0, 0.8]) == (0.5, 0, True)
    assert solve_closed_form([1.0], [3.0]) == (1.0, -1, True)  # the cap α ≤ 1 binds
    assert solve_closed_form([], []) == (1.0, -1, True)


def test_lower_rows():
    alpha, row, feasible = solve_closed_form([-1.0, 1.0], [-0.2, 0.7])  # α ≥ 0.2, α ≤ 0.7
    assert (alpha, row, feasible) == (0.7, 1, True)
    alpha, row, feasible = solve_closed_form([-1.0, 1.0], [-0.8, 0.7])  # α ≥ 0.8 > 0.7
    assert feasible is False and alpha == 0.7 and row == 1


def test_zero_rows():
    assert solve_closed_form([0.0, 1.0], [0.0, 0.5])[2] is True  # 0·α ≤ 0 holds for every α
    assert solve_closed_form([1e-13, 1.0], [1.0, 0.5]) == (0.5, 1, True)
    alpha, _, feasible = solve_closed_form([0.0, 1.0], [-0.1, 0.5])  # 0·α ≤ −0.1: never
    assert feasible is False and alpha == 0.5


def test_negative_bound_on_approaching_row_is_infeasible():
    alpha, row, feasible = solve_closed_form([0.3, 1.0], [-0.05, 2.0])
    assert feasible is False and alpha == 0.0 and row == 0


def test_inside_and_nan_rows():
    assert solve_closed_form([0.5, 1.0], [INSIDE, 1.0])[2] is False
    assert solve_closed_form([0.0, 1.0], [INSIDE, 1.0])[2] is False
    assert solve_closed_form([-0.5, 1.0], [INSIDE, 1.0])[2] is False
    assert solve_closed_form([np.nan, 1.0], [1.0, 1.0]) == (0.0, -1, False)
    assert solve_closed_form([1.0, 1.0], [np.nan, 1.0]) == (0.0, -1, False)
    assert solve_piqp([1.0, 1.0], [np.nan, 1.0]) == (0.0, -1, False)
    assert solve_piqp([0.5, 1.0], [INSIDE, 1.0])[2] is False


def random_instance(rng: np.random.Generator, m: int):
    """Rows scaled like the real ones (SSM ~1, velocity ~1, acceleration ~1/t_ctrl), with a margin
    of at least 1e-3 either way so the verdict is well defined."""
    a = rng.normal(size=m) * rng.choice([0.3, 1.0, 500.0], size=m)
    a[rng.random(m) < 0.1] = 0.0
    target = rng.uniform(0.0, 1.0)
    b = a * target + rng.uniform(1e-3, 1.0, size=m) * np.abs(a).clip(1e-3)
    kind = rng.choice([0, 0, 0, 1, 2, 3])
    if kind == 1:  # an approaching row with a negative bound
        i = rng.integers(m)
        a[i], b[i] = abs(a[i]) + 0.1, -rng.uniform(1e-3, 1.0)
    elif kind == 2:  # conflicting lower and upper rows
        a[0], b[0] = -1.0, -rng.uniform(0.5, 1.0)
        a[1], b[1] = 1.0, rng.uniform(0.0, 0.45)
    elif kind == 3:  # a zero row that can never hold
        a[0], b[0] = 0.0, -rng.uniform(1e-3, 1.0)
    return a, b


def test_closed_form_matches_piqp_on_random_instances():
    rng = np.random.default_rng(20)
    solver = PiqpLp()
    counts = {True: 0, False: 0}
    for _ in range(1200):
        a, b = random_instance(rng, int(rng.integers(5, 40)))
        alpha_cf, row_cf, feas_cf = solve_closed_form(a, b)
        alpha_qp, row_qp, feas_qp = solver(a, b)
        assert feas_cf == feas_qp, (a, b)
        counts[feas_cf] += 1
        if feas_cf:
            assert abs(alpha_cf - alpha_qp) < 1e-6
            assert np.all(a * alpha_cf <= b + 1e-9) and 0.0 <= alpha_cf <= 1.0
    assert counts[True] >= 300 and counts[False] >= 300, counts  # both verdicts well represented


def test_piqp_solver_reuse_across_sizes():
    solver = PiqpLp()
    assert solver([1.0, 2.0], [0.5, 0.5])[0] == pytest.approx(0.25, abs=1e-8)
    assert solver([1.0, 2.0, 4.0], [0.5, 0.5, 0.5])[0] == pytest.approx(0.125, abs=1e-8)
    assert solver([1.0, 2.0], [0.8, 4.0])[0] == pytest.approx(0.8, abs=1e-8)
    assert math.isclose(solver([1.0], [0.3])[0], 0.3, abs_tol=1e-8)
