"""The evaluation's shared defaults and the one check of a per-bit accuracy.

``Q`` is the paper's classifier accuracy (about 75 % per bit); every simulated observation,
every assumed observation model and every command defaults to it. ``BOUNDS`` are the paper's
route lengths "localised within 0-L" on 40-node routes; ``LONG_BOUNDS`` those of 200-capture
routes over a whole city.
"""

from __future__ import annotations

import numbers
from typing import Any

from bsdpipe.core.errors import ConfigError

#: the paper's per-bit classifier accuracy
Q: float = 0.75
#: a per-bit accuracy: 0.5 carries no information; below it a classifier is inverted (flip
#: its outputs); 1 is the map itself
Q_RANGE: tuple[float, float] = (0.5, 1.0)
#: localised within 0-L on the paper's 40-node routes
BOUNDS: tuple[int, ...] = (5, 10, 15, 20, 25, 30, 35, 40)
#: localised within 0-L captures on a whole city's long routes
LONG_BOUNDS: tuple[int, ...] = (10, 20, 40, 60, 100, 150, 200)


def check_accuracy(value: Any, what: str = "q", optional: bool = False) -> float | None:
    """``value`` as a float in ``Q_RANGE``, or one ConfigError naming ``what``."""
    if value is None and optional:
        return None
    lo, hi = Q_RANGE
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not ok or value != value or not lo <= float(value) <= hi:
        raise ConfigError(f"{what} = {value!r}: a per-bit classifier accuracy is in [{lo:g}, "
                          f"{hi:g}] (0.5 carries no information; e.g. {Q}).")
    return float(value)
