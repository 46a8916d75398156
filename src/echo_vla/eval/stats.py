"""Statistics for paired success-rate comparisons: Wilson intervals, exact McNemar, paired bootstrap.

Every arm of a protocol runs the same episodes (configuration and noise), so two arms are compared on
the pairs where they disagree (McNemar) and by resampling the pairs (bootstrap), never as two independent
samples.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate ``successes / n`` (``(0, 1)`` when ``n = 0``).

    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0 or n successes.
    """
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact(wins: int, losses: int) -> float:
    """Two-sided exact McNemar p-value: the binomial test of ``wins`` vs ``losses`` discordant pairs at 1/2.

    ``wins``: pairs where arm A succeeded and arm B failed; ``losses``: the reverse. 1.0 with no discordant
    pair (nothing distinguishes the arms).
    """
    if wins < 0 or losses < 0:
        raise ValueError(f"wins and losses must be >= 0, got {wins}, {losses}")
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    # P(X <= k) for X ~ Binomial(n, 1/2), in log space so large n does not underflow term by term
    log_terms = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2.0)
                 for i in range(k + 1)]
    m = max(log_terms)
    tail = math.exp(m) * sum(math.exp(t - m) for t in log_terms)
    return min(1.0, 2.0 * tail)


def paired_counts(a: Sequence[bool], b: Sequence[bool]) -> tuple[int, int]:
    """``(wins, losses)`` of arm ``a`` over arm ``b`` on paired outcomes."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    x, y = np.asarray(a, bool), np.asarray(b, bool)
    return int((x & ~y).sum()), int((~x & y).sum())


def paired_bootstrap_ci(a: Sequence[float], b: Sequence[float], *, resamples: int = 10000, seed: int = 0,
                        level: float = 0.95, groups: Sequence[int | str] | None = None) -> tuple[float, float]:
    """Percentile bootstrap interval of ``mean(a) - mean(b)`` resampling the pairs.

    ``groups`` (one id per pair) resamples whole groups instead, e.g. every episode of one configuration
    together when a configuration contributes several pairs.
    """
    x, y = np.asarray(a, float), np.asarray(b, float)
    if x.shape != y.shape or x.ndim != 1 or x.size == 0:
        raise ValueError(f"paired samples need equal non-empty 1-d shapes, got {x.shape} and {y.shape}")
    d = x - y
    rng = np.random.default_rng(seed)
    if groups is None:
        idx = rng.integers(0, d.size, size=(resamples, d.size))
        stats = d[idx].mean(axis=1)
    else:
        g = np.asarray(groups)
        if g.shape != d.shape:
            raise ValueError(f"groups must have one id per pair, got {g.shape} for {d.shape}")
        _, inv = np.unique(g, return_inverse=True)
        sums = np.bincount(inv, weights=d)
        counts = np.bincount(inv).astype(float)
        pick = rng.integers(0, sums.size, size=(resamples, sums.size))
        stats = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
    lo, hi = np.quantile(stats, [(1 - level) / 2, 1 - (1 - level) / 2])
    return float(lo), float(hi)


def rate_summary(outcomes: Sequence[bool]) -> dict[str, float | int | list[float]]:
    """``{"success_rate", "ci95": [lo, hi], "episodes", "successes"}`` of a list of outcomes."""
    n, k = len(outcomes), int(np.sum(np.asarray(outcomes, bool))) if len(outcomes) else 0
    lo, hi = wilson_interval(k, n)
    return {"success_rate": k / n if n else 0.0, "ci95": [lo, hi], "episodes": n, "successes": k}


def paired_summary(a: Sequence[bool], b: Sequence[bool], groups: Sequence[int | str] | None = None) -> dict[str, float | int | list[float]]:
    """``{"wins", "losses", "p_value", "diff", "diff_ci95"}`` of arm ``a`` against arm ``b``."""
    wins, losses = paired_counts(a, b)
    diff = float(np.mean(np.asarray(a, float)) - np.mean(np.asarray(b, float)))
    return {"wins": wins, "losses": losses, "p_value": mcnemar_exact(wins, losses), "diff": diff,
            "diff_ci95": list(paired_bootstrap_ci(a, b, groups=groups))}


__all__ = ["wilson_interval", "mcnemar_exact", "paired_counts", "paired_bootstrap_ci", "rate_summary",
           "paired_summary"]
