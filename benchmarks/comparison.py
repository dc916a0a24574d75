"""Comparing a variant's ensemble with the reference's: Welch and paired 95% intervals, two-sided p-values,
and Holm's step-down correction for the several observables a verdict rests on (benchmarks/speed_accuracy.py).

Welch: Δ = mean(a) − mean(b), standard error se = √(s_a²/n_a + s_b²/n_b), degrees of freedom by
Welch–Satterthwaite, ν = se⁴ / (s_a⁴/(n_a²(n_a − 1)) + s_b⁴/(n_b²(n_b − 1))); interval Δ ± t(0.975, ν)·se.
Paired: the mean of the differences d_r = a_r − b_r of replicas present in both, Student with n − 1 degrees
of freedom. The p-value of t = Δ/se is P(|T_ν| ≥ |t|) = I_{ν/(ν + t²)}(ν/2, 1/2), the regularized
incomplete beta function, computed by its continued fraction (Lentz's method), so no scipy is needed.

Holm (1979): with m p-values sorted p_(1) ≤ … ≤ p_(m), reject H_(1) … H_(k) for the largest k with
p_(j) ≤ α/(m − j + 1) for every j ≤ k. The chance of rejecting any true null hypothesis is at most α,
whatever the dependence between the tests; a variant that differs from the reference in nothing is
then wrongly rejected at most 5% of the time, instead of 1 − 0.95^m (30% for m = 7 independent tests).
"""

from __future__ import annotations

import math

__all__ = ["t975", "mean_sd", "welch", "paired", "t_p_value", "holm"]

# Two-sided 95% Student t quantiles t(0.975, ν) (values of scipy.stats.t.ppf, hard-coded so that the device
# machine needs no scipy); between entries log t is linear in 1/ν (ν = ∞ at 1/ν = 0): error < 0.4%.
T975 = {1: 12.7062, 1.25: 8.028, 1.5: 6.0167, 1.75: 4.9488, 2: 4.3027, 2.5: 3.5747, 3: 3.1824, 3.5: 2.9401,
        4: 2.7764, 5: 2.5706, 6: 2.4469, 7: 2.3646, 8: 2.306, 9: 2.2622, 10: 2.2281, 12: 2.1788, 14: 2.1448,
        16: 2.1199, 18: 2.1009, 20: 2.086, 25: 2.0595, 30: 2.0423, 40: 2.0211, 60: 2.0003, 120: 1.9799,
        math.inf: 1.96}


def t975(df: float) -> float:
    """t(0.975, df) from the table, log t linear in 1/df between entries (df < 1 is treated as 1)."""
    df = max(float(df), 1.0)
    keys = sorted(T975)
    for lo, hi in zip(keys, keys[1:]):
        if lo <= df <= hi:
            x, x0, x1 = 1.0 / df, 1.0 / lo, (0.0 if math.isinf(hi) else 1.0 / hi)
            return math.exp(math.log(T975[lo]) + math.log(T975[hi] / T975[lo]) * (x0 - x) / (x0 - x1))
    return T975[math.inf]


def mean_sd(values: list[float]) -> tuple[float, float]:
    """(mean, sample standard deviation with n − 1; NaN for one value)."""
    n = len(values)
    m = sum(values) / n
    return m, (math.sqrt(sum((v - m) ** 2 for v in values) / (n - 1)) if n > 1 else math.nan)


def _beta_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (modified Lentz), converging for x < (a + 1)/(a + b + 2)."""
    tiny, c, d = 1e-300, 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        for num in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= c * d
        if abs(c * d - 1.0) < 1e-15:
            break
    return h


def _incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), 0 ≤ x ≤ 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return front * _beta_fraction(a, b, x) / a
    return 1.0 - front * _beta_fraction(b, a, 1.0 - x) / b


def t_p_value(t: float, df: float) -> float:
    """Two-sided P(|T| ≥ |t|) for Student's T with df > 0 degrees of freedom (df = inf: the normal)."""
    if math.isinf(df):
        return math.erfc(abs(t) / math.sqrt(2.0))
    return _incomplete_beta(0.5 * df, 0.5, df / (df + t * t))


def welch(a: list[float], b: list[float]) -> dict | None:
    """Δ = mean(a) − mean(b) with Welch's 95% interval and two-sided p; None with fewer than two values on
    a side."""
    if len(a) < 2 or len(b) < 2:
        return None
    (ma, sa), (mb, sb) = mean_sd(a), mean_sd(b)
    va, vb = sa * sa / len(a), sb * sb / len(b)
    diff, se = ma - mb, math.sqrt(va + vb)
    if se == 0.0:  # both ensembles constant: the difference is exact
        return {"diff": diff, "lo": diff, "hi": diff, "df": None, "p": 0.0 if diff != 0.0 else 1.0,
                "significant": diff != 0.0}
    df = (va + vb) ** 2 / ((va * va / (len(a) - 1) if va else 0.0) + (vb * vb / (len(b) - 1) if vb else 0.0))
    half = t975(df) * se
    return {"diff": diff, "lo": diff - half, "hi": diff + half, "df": df, "p": t_p_value(diff / se, df),
            "significant": abs(diff) > half}


def paired(pairs: list[tuple[float, float]]) -> dict | None:
    """Mean of a − b over replicas present in both, Student 95% interval with n − 1 degrees of freedom and
    two-sided p."""
    d = [a - b for a, b in pairs]
    if len(d) < 2:
        return None
    m, s = mean_sd(d)
    se = s / math.sqrt(len(d))
    half = t975(len(d) - 1) * se
    p = t_p_value(m / se, len(d) - 1) if se > 0.0 else (0.0 if m != 0.0 else 1.0)
    return {"diff": m, "lo": m - half, "hi": m + half, "df": len(d) - 1, "n": len(d), "p": p,
            "significant": abs(m) > half}


def holm(p_values: list[float], alpha: float = 0.05) -> list[bool]:
    """Which hypotheses Holm's step-down procedure rejects at family-wise level ``alpha``, in the order given."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    rejected = [False] * len(p_values)
    for rank, i in enumerate(order):
        if p_values[i] > alpha / (len(p_values) - rank):
            break
        rejected[i] = True
    return rejected
