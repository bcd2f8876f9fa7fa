"""Single-factor ANOVA as the paper reports it, and a paired comparison, with our own distributions.

The tables follow the spreadsheet layout the paper's figures come from: a summary per group
(Count, Sum, Average, Variance — sample variance, n − 1) and the ANOVA table (SS, df, MS, F,
P-value, F crit at α = 0.05). The F and Student-t distributions are computed here from the
regularized incomplete beta function (continued fraction, modified Lentz), so the experiment
needs no statistics package; the tests compare every figure with scipy.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

_EPS = 1e-15
_TINY = 1e-300


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the incomplete beta function (modified Lentz), for x < (a + 1)/(a + b + 2)."""
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 10_000):
        m2 = 2 * m
        even = m * (b - m) * x / ((a + m2 - 1.0) * (a + m2))
        odd = -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1.0))
        for num in (even, odd):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + num / c
            c = c if abs(c) > _TINY else _TINY
            h *= d * c
        if abs(d * c - 1.0) < _EPS:
            break
    return h


def betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta I_x(a, b) for a, b > 0 and 0 ≤ x ≤ 1."""
    if not (a > 0 and b > 0):
        raise ValueError(f"betainc needs a, b > 0, got {a}, {b}")
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def f_sf(f: float, df1: float, df2: float) -> float:
    """P(F > f) for the F distribution with (df1, df2) degrees of freedom."""
    if not f > 0.0:
        return 1.0
    return betainc(0.5 * df2, 0.5 * df1, df2 / (df2 + df1 * f))


def f_ppf(q: float, df1: float, df2: float) -> float:
    """The q quantile of the F distribution (bisection on the CDF, then to 1e-12 relative)."""
    if not 0.0 < q < 1.0:
        raise ValueError(f"q must be in (0, 1), got {q}")
    lo, hi = 0.0, 1.0
    while 1.0 - f_sf(hi, df1, df2) < q:
        hi *= 2.0
        if hi > 1e12:
            return math.inf
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if 1.0 - f_sf(mid, df1, df2) < q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def t_sf_two_sided(t: float, df: float) -> float:
    """P(|T| > |t|) for Student's t with ``df`` degrees of freedom."""
    if math.isnan(t):
        return math.nan
    return betainc(0.5 * df, 0.5, df / (df + t * t))


@dataclass(frozen=True)
class GroupSummary:
    name: str
    count: int
    total: float
    average: float
    variance: float


@dataclass(frozen=True)
class Anova:
    """A single-factor ANOVA and its groups (α = 0.05 for ``f_crit``)."""

    groups: tuple[GroupSummary, ...]
    ss_between: float
    ss_within: float
    df_between: int
    df_within: int
    ms_between: float
    ms_within: float
    f: float
    p_value: float
    f_crit: float
    alpha: float = 0.05

    @property
    def ss_total(self) -> float:
        return self.ss_between + self.ss_within

    @property
    def df_total(self) -> int:
        return self.df_between + self.df_within


def anova_oneway(groups: dict[str, Sequence[float]], alpha: float = 0.05) -> Anova:
    """Single-factor ANOVA of ``{group name: values}`` (at least two groups, at least one with n > 1)."""
    if len(groups) < 2:
        raise ValueError("ANOVA needs at least two groups")
    data = {k: [float(x) for x in v] for k, v in groups.items()}
    if any(not v for v in data.values()):
        raise ValueError("every group needs at least one value")
    if any(not math.isfinite(x) for v in data.values() for x in v):
        raise ValueError("ANOVA values must be finite")
    n_total = sum(len(v) for v in data.values())
    grand = sum(sum(v) for v in data.values()) / n_total
    summaries, ss_b, ss_w = [], 0.0, 0.0
    for name, v in data.items():
        n = len(v)
        mean = sum(v) / n
        ss = sum((x - mean) ** 2 for x in v)
        summaries.append(GroupSummary(name, n, sum(v), mean, ss / (n - 1) if n > 1 else math.nan))
        ss_b += n * (mean - grand) ** 2
        ss_w += ss
    df_b, df_w = len(data) - 1, n_total - len(data)
    if df_w <= 0:
        raise ValueError("ANOVA needs more values than groups")
    ms_b, ms_w = ss_b / df_b, ss_w / df_w
    f = ms_b / ms_w if ms_w > 0 else math.inf
    p = f_sf(f, df_b, df_w) if math.isfinite(f) else 0.0
    return Anova(tuple(summaries), ss_b, ss_w, df_b, df_w, ms_b, ms_w, f, p, f_ppf(1.0 - alpha, df_b, df_w), alpha)


@dataclass(frozen=True)
class Paired:
    """Paired comparison (second − first per participant): mean difference, its t test, wins."""

    n: int
    mean_diff: float
    sd_diff: float
    t: float
    p_value: float
    improved: int  # participants whose value went down
    worse: int


def paired(first: Sequence[float], second: Sequence[float]) -> Paired:
    if len(first) != len(second) or len(first) < 2:
        raise ValueError("a paired comparison needs two equally long series of at least two values")
    d = [float(b) - float(a) for a, b in zip(first, second, strict=True)]
    n = len(d)
    mean = sum(d) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1))
    t = mean / (sd / math.sqrt(n)) if sd > 0 else (math.inf if mean else math.nan)
    p = t_sf_two_sided(t, n - 1) if math.isfinite(t) else (0.0 if mean else math.nan)
    return Paired(n, mean, sd, t, p, sum(x < 0 for x in d), sum(x > 0 for x in d))


def anova_markdown(title: str, result: Anova, unit: str = "s") -> str:
    """The paper's two tables (SUMMARY and ANOVA) as Markdown."""
    lines = [f"### {title}", "", "**SUMMARY**", "",
             f"| Groups | Count | Sum ({unit}) | Average ({unit}) | Variance ({unit}²) |", "|---|---:|---:|---:|---:|"]
    for g in result.groups:
        lines.append(f"| {g.name} | {g.count} | {g.total:.2f} | {g.average:.2f} | {g.variance:.2f} |")
    lines += ["", "**ANOVA**", "", "| Source of Variation | SS | df | MS | F | P-value | F crit |",
              "|---|---:|---:|---:|---:|---:|---:|",
              f"| Between Groups | {result.ss_between:.2f} | {result.df_between} | {result.ms_between:.2f} | "
              f"{result.f:.3f} | {_p(result.p_value)} | {result.f_crit:.3f} |",
              f"| Within Groups | {result.ss_within:.2f} | {result.df_within} | {result.ms_within:.2f} | | | |",
              f"| Total | {result.ss_total:.2f} | {result.df_total} | | | | |", ""]  # fmt: skip
    return "\n".join(lines)


def _p(p: float) -> str:
    return f"{p:.5f}" if p >= 1e-5 else f"{p:.2e}"
