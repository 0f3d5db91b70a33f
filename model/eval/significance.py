"""How far a recall measured on few targets can be trusted: the Wilson score interval of one recall,
and the exact McNemar test of two methods scored on the same targets.

On the 75 targets of a ten-photo split one target is 1.3 points, and a recall of 13 % has a 95 %
interval of about 7 to 23 %; two models that differ by a few targets are usually not different. The
paired test looks only at the targets where exactly one of the two methods succeeds.

Pure functions of counts; fractions in [0, 1]."""

from __future__ import annotations

import math
from collections.abc import Hashable, Iterable

__all__ = ["Z95", "wilson_interval", "mcnemar_exact", "paired_comparison"]

Z95 = 1.959963984540054  # two-sided 95 % quantile of the standard normal


def wilson_interval(hits: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a proportion ``hits / n``: the p for which the observed
    proportion lies within ``z`` standard errors sqrt(p (1 - p) / n). (0, 1) when ``n`` is 0."""
    if n < 0 or hits < 0 or hits > n:
        raise ValueError(f"need 0 <= hits <= n, got hits={hits} n={n}")
    if n == 0:
        return 0.0, 1.0
    p = hits / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    lo = 0.0 if hits == 0 else max(0.0, centre - half)  # exactly 0 / 1 at the edges, not rounding noise
    hi = 1.0 if hits == n else min(1.0, centre + half)
    return lo, hi


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for paired successes: under "the two methods are equally good"
    each of the ``only_a + only_b`` discordant targets is won by either side with probability 1/2.
    p = min(1, 2 P(X <= min(only_a, only_b))) for X ~ Binomial(only_a + only_b, 1/2); 1 with no
    discordant target."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"counts must be >= 0, got {only_a}, {only_b}")
    m = only_a + only_b
    if m == 0:
        return 1.0
    k = min(only_a, only_b)
    tail = sum(math.comb(m, i) for i in range(k + 1)) / 2.0 ** m
    return min(1.0, 2.0 * tail)


def paired_comparison(hits_a: Iterable[Hashable], hits_b: Iterable[Hashable], targets: Iterable[Hashable]) -> dict:
    """Compare two methods on the same ``targets`` (keys), given the keys each one gets right.
    Returns counts (``n``, ``a``, ``b``, ``both``, ``only_a``, ``only_b``, ``neither``), the recalls
    with their 95 % Wilson intervals (``recall_a``, ``ci95_a``, ...) and ``p_value`` (exact McNemar)."""
    keys = set(targets)
    a, b = set(hits_a) & keys, set(hits_b) & keys
    n = len(keys)
    out = {"n": n, "a": len(a), "b": len(b), "both": len(a & b), "only_a": len(a - b), "only_b": len(b - a),
           "neither": n - len(a | b)}
    for side, s in (("a", a), ("b", b)):
        out[f"recall_{side}"] = len(s) / n if n else 0.0
        out[f"ci95_{side}"] = list(wilson_interval(len(s), n))
    out["p_value"] = mcnemar_exact(out["only_a"], out["only_b"])
    return out
