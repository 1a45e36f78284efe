"""Error bars for percentages measured on sampled test routes.

A figure like "83.3 % localised within 20 nodes" comes from N routes; its 95 % interval is
the Wilson score interval of k successes out of N (``wilson``), or a bootstrap over routes
(``bootstrap_pct``) for statistics that are not a plain proportion. ``pct_ci`` is what a
report prints: the percentage with its interval, in percent, rounded.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k / n`` as fractions (lo, hi); (nan, nan)
    when n = 0."""
    k, n = int(k), int(n)
    if n < 0 or k < 0 or k > n:
        raise InputError(f"wilson interval: need 0 <= k <= n, got k={k}, n={n}.")
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    z2 = z * z
    den = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def pct_ci(mask: Any, digits: int = 1) -> dict[str, Any]:
    """``{"pct", "lo", "hi", "k", "n"}`` for a boolean array (one entry per route): the
    percentage true and its 95 % Wilson interval, in percent."""
    m = np.asarray(mask, dtype=bool).ravel()
    k, n = int(m.sum()), int(m.size)
    lo, hi = wilson(k, n)
    r = (lambda x: round(100.0 * x, digits) if x == x else None)  # noqa: E731 - tiny helper
    return {"pct": r(k / n) if n else None, "lo": r(lo), "hi": r(hi), "k": k, "n": n}


def fmt_ci(c: dict[str, Any]) -> str:
    """``"83.3 [76.5, 88.5]"`` (or ``"-"`` when undefined)."""
    if c.get("pct") is None:
        return "-"
    return f"{c['pct']:.1f} [{c['lo']:.1f}, {c['hi']:.1f}]"


def bootstrap_pct(values: Any, stat: Callable[[np.ndarray], float] | None = None,
                  n_boot: int = 2000, seed: int = 0, level: float = 0.95
                  ) -> tuple[float, float, float]:
    """(statistic, lo, hi): ``stat`` (default: the mean x 100) of per-route values and its
    percentile bootstrap interval, resampling routes with replacement."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 0 or v.shape[0] == 0:
        raise InputError("bootstrap: no values (one per route) given.")
    f = stat or (lambda x: 100.0 * float(np.mean(x)))
    rng = np.random.default_rng([int(seed), 0xB007])
    idx = rng.integers(0, v.shape[0], size=(int(n_boot), v.shape[0]))
    boots = np.array([f(v[i]) for i in idx])
    a = (1.0 - level) / 2
    return float(f(v)), float(np.quantile(boots, a)), float(np.quantile(boots, 1 - a))


def diff_ci(a: Any, b: Any, n_boot: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """Paired bootstrap of the difference in % between two methods on the SAME routes
    (per-route booleans ``a`` and ``b``): (diff, lo, hi) in percentage points."""
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        raise InputError(f"paired difference: per-route arrays differ in shape ({x.shape} vs "
                         f"{y.shape}); compare methods on the same routes.")
    return bootstrap_pct(x - y, n_boot=n_boot, seed=seed)
