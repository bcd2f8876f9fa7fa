"""Our single-factor ANOVA, F and t distributions against scipy on the same data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special
import scipy.stats

from cellctl.experiment.stats import anova_markdown, anova_oneway, betainc, f_ppf, f_sf, paired, t_sf_two_sided


@pytest.mark.parametrize("seed", range(6))
def test_anova_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    sizes = [12, 12] if seed < 3 else [5, 9, 14]  # the paper's layout, then unequal groups
    groups = {f"g{i}": rng.normal(150 + 20 * i * (seed % 2), 25 + 5 * i, n) for i, n in enumerate(sizes)}
    ours = anova_oneway(groups)
    ref = scipy.stats.f_oneway(*groups.values())
    assert ours.f == pytest.approx(ref.statistic, rel=1e-10)
    assert ours.p_value == pytest.approx(ref.pvalue, rel=1e-8, abs=1e-15)
    df_b, df_w = len(sizes) - 1, sum(sizes) - len(sizes)
    assert (ours.df_between, ours.df_within) == (df_b, df_w)
    assert ours.f_crit == pytest.approx(scipy.stats.f.ppf(0.95, df_b, df_w), rel=1e-9)
    for g, (name, values) in zip(ours.groups, groups.items(), strict=True):
        assert g.name == name and g.count == len(values)
        assert g.total == pytest.approx(values.sum()) and g.average == pytest.approx(values.mean())
        assert g.variance == pytest.approx(np.var(values, ddof=1))
    grand = np.concatenate(list(groups.values()))
    assert ours.ss_total == pytest.approx(((grand - grand.mean()) ** 2).sum())


def test_the_papers_figures_are_reproduced_by_the_f_distribution():
    # F = 17.065 with 1 and 22 degrees of freedom (12 + 12 participants) gives p = 0.00044
    assert f_sf(17.065, 1, 22) == pytest.approx(0.00044, abs=5e-6)
    assert f_sf(10.164, 1, 22) == pytest.approx(0.00425, abs=5e-6)
    assert f_ppf(0.95, 1, 22) == pytest.approx(4.30095, abs=1e-5)


@pytest.mark.parametrize("a, b, x", [(0.5, 0.5, 0.3), (11.0, 0.5, 0.99), (0.5, 11.0, 0.01), (100.0, 80.0, 0.55),
                                     (3.0, 7.0, 0.0), (3.0, 7.0, 1.0), (1.0, 1.0, 0.42)])
def test_betainc_matches_scipy(a, b, x):
    assert betainc(a, b, x) == pytest.approx(scipy.special.betainc(a, b, x), rel=1e-11, abs=1e-14)


@pytest.mark.parametrize("df1, df2, q", [(1, 22, 0.95), (2, 30, 0.99), (4, 7, 0.5), (10, 100, 0.05)])
def test_f_quantiles_match_scipy(df1, df2, q):
    assert f_ppf(q, df1, df2) == pytest.approx(scipy.stats.f.ppf(q, df1, df2), rel=1e-9)


def test_paired_test_matches_scipy():
    rng = np.random.default_rng(7)
    a = rng.normal(200, 30, 12)
    b = a - rng.normal(40, 20, 12)
    ours = paired(a, b)
    ref = scipy.stats.ttest_rel(b, a)
    assert ours.t == pytest.approx(ref.statistic, rel=1e-10)
    assert ours.p_value == pytest.approx(ref.pvalue, rel=1e-8)
    assert ours.improved + ours.worse == 12 and ours.mean_diff == pytest.approx(float(np.mean(b - a)))
    assert t_sf_two_sided(2.0, 11) == pytest.approx(2 * scipy.stats.t.sf(2.0, 11), rel=1e-10)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="two groups"):
        anova_oneway({"a": [1.0, 2.0]})
    with pytest.raises(ValueError, match="finite"):
        anova_oneway({"a": [1.0, math.nan], "b": [1.0, 2.0]})
    with pytest.raises(ValueError, match="more values than groups"):
        anova_oneway({"a": [1.0], "b": [2.0]})
    with pytest.raises(ValueError):
        f_ppf(1.5, 1, 2)


def test_markdown_tables_have_the_papers_columns():
    text = anova_markdown("Execution time", anova_oneway({"baseline": [190.0, 200.0, 210.0],
                                                           "proposed": [150.0, 140.0, 160.0]}))
    for word in ("Groups", "Count", "Sum", "Average", "Variance", "Between Groups", "Within Groups", "F crit",
                 "P-value", "| baseline | 3 | 600.00 | 200.00 | 100.00 |"):
        assert word in text
