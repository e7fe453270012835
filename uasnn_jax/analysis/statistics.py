"""Statistics of Monte Carlo outcomes: binomial intervals, percentiles, paired tests."""

from __future__ import annotations

import math

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes, n, z=Z95):
    """95 % Wilson score interval of a binomial proportion (NaN, NaN for n = 0)."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return (centre - half, centre + half)


def rate(ok) -> dict:
    """A success rate with its count and 95 % Wilson interval."""
    ok = np.asarray(ok, dtype=bool)
    k, n = int(ok.sum()), int(ok.size)
    return {"rate": k / n if n else float("nan"), "successes": k, "n": n, "interval_95": wilson_interval(k, n)}


def percentiles(x, qs=(5, 25, 50, 75, 95)) -> dict:
    """{"p5": …, …} of the finite values of x (NaN where there are none)."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    return {f"p{q}": float(np.percentile(x, q)) if x.size else float("nan") for q in qs}


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p value for paired binary outcomes: b = pairs where only the
    first succeeds, c = pairs where only the second does (a binomial test of b ~ Bin(b + c, ½))."""
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    # integers throughout, one correctly rounded division at the end: 2.0**n overflows past n = 1023
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def mcnemar_power(n: int, share: float, alpha: float = 0.05) -> float:
    """The probability that ``mcnemar_exact`` rejects at ``alpha`` on ``n`` discordant pairs when each
    favours the better arm with probability ``share``: the binomial mass of the counts it rejects."""
    return sum(math.comb(n, k) * share**k * (1.0 - share) ** (n - k) for k in range(n + 1)
               if mcnemar_exact(k, n - k) < alpha)


def discordant_pairs_needed(share: float, alpha: float = 0.05, power: float = 0.8, limit: int = 10_000) -> int:
    """The fewest discordant pairs at which ``mcnemar_exact`` tells two arms apart at ``alpha`` with
    probability ≥ ``power``, when each discordant pair favours the better one with probability ``share``
    (½ < share ≤ 1): how many draws a paired comparison needs, at the rate its draws are discordant."""
    if not 0.5 < share <= 1.0:
        raise ValueError(f"share: must be in (0.5, 1], got {share!r}")
    for n in range(1, limit + 1):
        if mcnemar_power(n, share, alpha) >= power:
            return n
    raise ValueError(f"share: {share} needs more than {limit} discordant pairs")


def paired(ok_a, ok_b) -> dict:
    """Paired outcomes of two controllers on the same draws: the four counts and McNemar's p."""
    a, b = np.asarray(ok_a, dtype=bool), np.asarray(ok_b, dtype=bool)
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    return {"both": int((a & b).sum()), "only_first": only_a, "only_second": only_b, "neither": int((~a & ~b).sum()),
            "mcnemar_p": mcnemar_exact(only_a, only_b)}


def difference_interval(k1: int, n1: int, k2: int, n2: int, z=Z95) -> dict:
    """p₁ − p₂ of two independent proportions with Newcombe's 95 % hybrid score interval (method
    10 of Newcombe 1998: the Wilson intervals of each proportion combined in quadrature)."""
    if n1 == 0 or n2 == 0:
        return {"difference": float("nan"), "interval_95": (float("nan"), float("nan"))}
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1, z)
    l2, u2 = wilson_interval(k2, n2, z)
    d = p1 - p2
    return {"difference": d, "interval_95": (d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2),
                                             d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2))}
