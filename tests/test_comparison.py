"""The speed–accuracy study's statistics (benchmarks/comparison.py, benchmarks/speed_accuracy.py): Student
p-values against quadrature of the t density and against the 95% table, and the rule's confirmation of
rejected variants on more replicas, over simulated studies with and without a true difference."""

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from comparison import T975, paired, t_p_value, welch  # noqa: E402


def p_by_quadrature(t: float, df: float) -> float:
    """2 ∫_|t|^∞ of Student's density, by Simpson's rule after t = |t| + s/(1 − s), s in [0, 1)."""
    s = np.linspace(0.0, 1.0, 40001)[:-1]
    x = abs(t) + s / (1.0 - s)
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    f = np.exp(log_norm - (df + 1) / 2 * np.log1p(x * x / df)) / (1.0 - s) ** 2
    f = np.append(f, 0.0 if df > 1 else math.exp(log_norm) * df)  # the limit at s = 1: (1 - s)^(df - 1) · const
    h = 1.0 / (len(f) - 1)
    return 2.0 * h / 3.0 * (f[0] + f[-1] + 4.0 * f[1:-1:2].sum() + 2.0 * f[2:-1:2].sum())


@pytest.mark.parametrize("t, df", [(0.5, 1), (2.0, 1), (1.0, 3), (2.5, 4.7), (3.0, 12), (0.2, 30), (4.0, 7)])
def test_p_values_match_quadrature_of_the_t_density(t, df):
    assert t_p_value(t, df) == pytest.approx(p_by_quadrature(t, df), rel=1e-6)


def test_p_values_at_the_tabulated_quantiles_are_five_percent():
    """The hard-coded t(0.975, ν) table has 4–5 significant digits, so p there is 0.05 to about 1e-4."""
    for df, t in T975.items():
        assert t_p_value(t, df) == pytest.approx(0.05, abs=2e-4), df
    assert t_p_value(0.0, 5) == pytest.approx(1.0)
    assert t_p_value(1.0, 1) == pytest.approx(0.5)  # Cauchy: P(|T| ≥ 1) = 1/2


def test_welch_and_paired_p_agree_with_their_intervals():
    """p < 0.05 exactly when the 95% interval excludes 0 (up to the table's interpolation)."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = rng.normal(0.0, 1.0, 8), rng.normal(rng.uniform(-2, 2), rng.uniform(0.3, 3), 8)
        for result in (welch(list(a), list(b)), paired(list(zip(a, b)))):
            if abs(result["p"] - 0.05) > 2e-3:
                assert result["significant"] == (result["p"] < 0.05)


def synthetic_runs(means: dict, spread: float, seed: int, replicas: int = 8) -> list[dict]:
    """Replicas of a variant whose observables are normal around ``means`` (relative sd ``spread``)."""
    rng = np.random.default_rng(seed)
    return [{"replica": r, "error": None, "wall_s": 2.0 + 0.01 * rng.normal(), "sim_s": 1.0, "chemistry_s": 1.0,
             "minimization_s": 0.8, "cg_iterations": 80, "windows": 100,
             "observables": {k: m * (1.0 + spread * rng.normal()) for k, m in means.items()}} for r in range(replicas)]


def test_a_variant_without_confirmation_is_compared_with_the_references_first_replicas():
    from speed_accuracy import OBSERVABLES, summarize, summarize_variant

    means = {key: 100.0 for key in OBSERVABLES}
    reference = synthetic_runs(means, 0.05, seed=1, replicas=16)
    runs = {"reference": reference, "float32": synthetic_runs(means, 0.05, seed=2),
            "window_0.05": synthetic_runs(means, 0.05, seed=3, replicas=16)}
    summary = summarize(runs, replicas=8)
    assert summary["float32"] == summarize_variant("float32", runs["float32"], reference[:8])
    assert summary["window_0.05"] == summarize_variant("window_0.05", runs["window_0.05"], reference)


def test_confirmation_clears_most_chance_rejections_and_keeps_real_ones():
    """Simulated studies of one variant against the reference, observables normal with a relative sd of 8%.
    With no true difference, the rule rejects the variant on its first 8 replicas in about 32% of the
    studies (seven observables); run again on 24 more (both sides, the speed–accuracy default) and judged on
    all 32, at most a quarter of those rejections stand (measured: 4% of the studies). With a true +15% in
    bound linkers, at least 95% of the first rejections stand. 300 studies per case, fixed seeds."""
    from speed_accuracy import OBSERVABLES, assess, summarize

    means = {key: 100.0 for key in OBSERVABLES}

    def verdicts(shift: float, seed: int) -> tuple[bool, bool]:
        """(rejected on the first 8 replicas, rejected at the end)."""
        rng = np.random.default_rng(seed)
        ref = synthetic_runs(means, 0.08, seed=int(rng.integers(1 << 30)), replicas=32)
        variant = synthetic_runs(dict(means, bound_linkers=100.0 * (1 + shift)), 0.08,
                                 seed=int(rng.integers(1 << 30)), replicas=32)
        first = assess({"summary": summarize({"reference": ref, "float32": variant[:8]}, 8)}, 5.0)["float32"]
        if first["acceptable"]:
            return False, False
        assert first["observables_off"]
        final = assess({"summary": summarize({"reference": ref, "float32": variant}, 8)}, 5.0)["float32"]
        return True, not final["acceptable"]

    null = np.array([verdicts(0.0, seed) for seed in range(300)])
    assert null[:, 0].sum() >= 60  # the chance rejections that confirmation is for
    assert null[:, 1].sum() <= null[:, 0].sum() / 4
    real = np.array([verdicts(0.15, 10_000 + seed) for seed in range(300)])
    assert real[:, 1].sum() >= 0.95 * real[:, 0].sum()
    assert real[:, 0].sum() >= 0.85 * 300
