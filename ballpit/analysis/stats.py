"""Confidence intervals for success rates."""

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
