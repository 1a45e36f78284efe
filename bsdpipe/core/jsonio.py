"""The one JSON cleaner: nested dicts / lists / tuples / numpy scalars -> plain JSON values."""

from __future__ import annotations

import math
from typing import Any


def to_jsonable(x: Any, strict: bool = False) -> Any:
    """``x`` with tuples as lists and numpy scalars as Python numbers; with ``strict``, NaN and
    +-inf floats become None (strict JSON has no NaN)."""
    if isinstance(x, dict):
        return {k: to_jsonable(v, strict) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v, strict) for v in x]
    if hasattr(x, "dtype") and getattr(x, "ndim", None) == 0:  # numpy scalar
        return to_jsonable(x.item(), strict)
    if strict and isinstance(x, float) and not math.isfinite(x):
        return None
    return x
