"""Confidence intervals for success rates, and the paired tests of two runs on the same episodes."""

from __future__ import annotations

import math
from statistics import NormalDist


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of the success rate `successes / n`, as (low, high) in [0, 1].

    Wilson rather than the normal approximation (p +- z sqrt(p (1 - p) / n)): that one collapses
    to a zero-width interval at 0 or n successes and leaves [0, 1] near them, which is exactly
    where a good pipeline's rates are (94/100 in the paper). (NaN, NaN) for n = 0.
    """
    if n == 0:
        return math.nan, math.nan
    if not 0 <= successes <= n:
        raise ValueError(f"{successes} successes out of {n} trials")
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p, z2 = successes / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # at 0 or n successes that end is exactly 0 or 1, which rounding would miss by an ulp or so
    low = 0.0 if successes == 0 else centre - half
    high = 1.0 if successes == n else centre + half
    return low, high


def mcnemar_exact(fixed: int, broken: int) -> float:
    """The exact (binomial) McNemar test's two-sided p-value on the discordant pairs: under no
    effect each of the `fixed + broken` flips is as likely either way, so the smaller count is
    Binomial(n, 1/2); p = min(1, 2 P(X <= min)). 1.0 when nothing flipped."""
    if fixed < 0 or broken < 0:
        raise ValueError(f"counts must not be negative: {fixed}, {broken}")
    n = fixed + broken
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(fixed, broken) + 1))
    return min(1.0, 2.0 * tail / 2.0**n)


def paired_difference_interval(both: int, only_a: int, only_b: int, neither: int,
                               confidence: float = 0.95) -> tuple[float, float, float]:
    """The change in success rate from run A to run B over the same episodes, p_B - p_A, with
    Newcombe's (1998, method 10) score interval for paired proportions: the two runs' Wilson
    intervals combined through the correlation of the pairs. `both` succeeded in both runs,
    `only_a` only in A (broken by B), `only_b` only in B (fixed), `neither` in neither.
    Returns (difference, low, high); NaN for no pairs."""
    n = both + only_a + only_b + neither
    if n == 0:
        return math.nan, math.nan, math.nan
    p_a, p_b = (both + only_a) / n, (both + only_b) / n
    l_a, u_a = wilson_interval(both + only_a, n, confidence)
    l_b, u_b = wilson_interval(both + only_b, n, confidence)
    margins = (both + only_a) * (only_b + neither) * (both + only_b) * (only_a + neither)
    phi = (both * neither - only_a * only_b) / math.sqrt(margins) if margins else 0.0
    # Newcombe's formula for p_A - p_B, turned around for p_B - p_A
    lower = math.sqrt(max(0.0, (p_a - l_a) ** 2 - 2 * phi * (p_a - l_a) * (u_b - p_b) + (u_b - p_b) ** 2))
    upper = math.sqrt(max(0.0, (u_a - p_a) ** 2 - 2 * phi * (u_a - p_a) * (p_b - l_b) + (p_b - l_b) ** 2))
    difference = p_b - p_a
    return difference, max(-1.0, difference - upper), min(1.0, difference + lower)
