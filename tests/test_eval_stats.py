"""Statistics of the paired protocols: Wilson intervals, exact McNemar, paired bootstrap."""

import math

import numpy as np
import pytest

from echo_vla.eval.stats import (
    mcnemar_exact,
    paired_bootstrap_ci,
    paired_counts,
    paired_summary,
    rate_summary,
    wilson_interval,
)


def test_wilson_matches_the_closed_form_and_stays_in_the_unit_interval():
    lo, hi = wilson_interval(10, 100)
    # the textbook value for 10/100 at 95%: [0.0552, 0.1744]
    assert lo == pytest.approx(0.0552, abs=5e-4) and hi == pytest.approx(0.1744, abs=5e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2  # not degenerate at zero successes
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and 0.8 < lo < 0.9
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 3)


def test_mcnemar_is_the_exact_two_sided_binomial_test():
    # 9 wins / 1 loss: 2 * P(X <= 1 | n=10, p=1/2) = 2 * 11 / 1024
    assert mcnemar_exact(9, 1) == pytest.approx(22 / 1024)
    assert mcnemar_exact(1, 9) == pytest.approx(22 / 1024)
    assert mcnemar_exact(5, 5) == 1.0
    assert mcnemar_exact(0, 0) == 1.0
    # large counts do not underflow: 150 vs 50 is far beyond p = 1e-10
    assert 0.0 < mcnemar_exact(150, 50) < 1e-10
    # the audit's 6 wins / 3 losses (p = 0.51)
    assert mcnemar_exact(6, 3) == pytest.approx(0.508, abs=1e-3)


def test_paired_counts_and_bootstrap_interval():
    a = [True, True, False, True, False, True]
    b = [False, True, False, False, True, False]
    assert paired_counts(a, b) == (3, 1)
    rng = np.random.default_rng(0)
    x = rng.random(400) < 0.6
    y = rng.random(400) < 0.3
    lo, hi = paired_bootstrap_ci(x, y)
    diff = x.mean() - y.mean()
    assert lo < diff < hi and lo > 0.15 and hi < 0.45
    # grouped resampling (several pairs per configuration) gives an interval around the same difference
    glo, ghi = paired_bootstrap_ci(x, y, groups=np.arange(400) // 2)
    assert glo < diff < ghi
    with pytest.raises(ValueError, match="equal"):
        paired_bootstrap_ci([1.0, 0.0], [1.0])


def test_summaries_carry_what_the_results_tables_print():
    r = rate_summary([True] * 30 + [False] * 70)
    assert r["success_rate"] == pytest.approx(0.3) and r["episodes"] == 100 and r["successes"] == 30
    assert r["ci95"][0] < 0.3 < r["ci95"][1]
    p = paired_summary([True] * 20 + [False] * 10, [False] * 20 + [True] * 2 + [False] * 8)
    assert p["wins"] == 20 and p["losses"] == 2 and p["p_value"] < 1e-3
    assert p["diff"] == pytest.approx(18 / 30) and p["diff_ci95"][0] > 0
    assert math.isfinite(p["p_value"])
