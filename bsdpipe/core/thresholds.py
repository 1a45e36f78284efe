"""The one rule for whether a confidence threshold qualifies on tuning routes.

A localiser declares "localised" when its confidence reaches a threshold; the threshold is
chosen on TUNING routes (drawn with another seed, never the test routes) so that false
localisations stay under a bound. Every evaluation uses this module for the bound, on exact
counts (``k`` false of ``n`` routes), never on a rounded percentage: 2 false of 600 routes
(0.333... %) does not meet ``max_false_pct = 0.33``.

Bounds:

- ``point``: the tuning false rate itself, ``100 * k / n <= max_false_pct`` (compared as
  exact fractions of the decimal bound as written);
- ``wilson``: its one-sided Wilson upper bound at ``z`` (``z = 1``: 84 %, ``z = 1.645``:
  95 %), ``100 * wilson_hi(k, n, z) <= max_false_pct`` unrounded.

Which qualifying threshold is picked is the caller's objective (``pick``): ``most_within``
(most routes correctly localised within a bound; ties go to the higher, safer threshold) or
``lowest`` (the lowest qualifying threshold of an ascending grid). When none qualifies, the
highest threshold is returned with ``qualified = False``.
"""

from __future__ import annotations

from collections.abc import Sequence
from fractions import Fraction
from typing import Any

from bsdpipe.core.errors import ConfigError
from bsdpipe.core.stats import wilson

BOUNDS = ("point", "wilson")
OBJECTIVES = ("most_within", "lowest")


def _exact(x: float) -> Fraction:
    """The decimal value as written (0.33 is 33/100, not the nearest binary double)."""
    return Fraction(repr(float(x)))


def check_bound(max_false_pct: float, bound: str = "point", z: float = 0.0) -> None:
    """One ConfigError for a bound that cannot be met or is not known."""
    if bound not in BOUNDS:
        raise ConfigError(f"threshold bound {bound!r} unknown; choose from {list(BOUNDS)}.")
    if not isinstance(max_false_pct, (int, float)) or not 0 <= max_false_pct <= 100:
        raise ConfigError(f"the largest false-localisation percentage must be in [0, 100], got "
                          f"{max_false_pct!r}.")
    if bound == "wilson" and not z > 0:
        raise ConfigError(f"a Wilson bound needs z > 0, got {z!r}.")


def false_upper_pct(k: int, n: int, bound: str = "point", z: float = 0.0) -> float:
    """The tuning false percentage the bound is compared with (unrounded)."""
    k, n = int(k), int(n)
    if n <= 0:
        return float("nan")
    if bound == "wilson":
        return 100.0 * wilson(k, n, z)[1]
    return 100.0 * k / n


def qualifies(k: int, n: int, max_false_pct: float, bound: str = "point",
              z: float = 0.0) -> bool:
    """Whether ``k`` false localisations of ``n`` tuning routes meet the bound."""
    check_bound(max_false_pct, bound, z)
    k, n = int(k), int(n)
    if n <= 0:
        return False
    if bound == "point":
        return Fraction(100 * k, n) <= _exact(max_false_pct)
    return 100.0 * wilson(k, n, z)[1] <= float(max_false_pct)


def pick(rows: Sequence[dict[str, Any]], ok: Sequence[bool], objective: str = "most_within",
         key: str = "within") -> tuple[int, bool]:
    """(index of the chosen row, whether it qualified). ``rows`` are in ascending threshold
    order with a ``threshold`` and, for ``most_within``, the count or share under ``key``."""
    if objective not in OBJECTIVES:
        raise ConfigError(f"threshold objective {objective!r} unknown; choose from "
                          f"{list(OBJECTIVES)}.")
    if not rows:
        raise ConfigError("threshold rule: no candidate thresholds.")
    good = [i for i, g in enumerate(ok) if g]
    if not good:
        return max(range(len(rows)), key=lambda i: rows[i]["threshold"]), False
    if objective == "lowest":
        return min(good, key=lambda i: rows[i]["threshold"]), True
    return max(good, key=lambda i: (rows[i][key], rows[i]["threshold"])), True
