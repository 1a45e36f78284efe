"""Wilson intervals and the bootstrap over routes (known answers)."""

from __future__ import annotations

import numpy as np
import pytest

from bsdpipe.core.errors import InputError
from bsdpipe.core.stats import bootstrap_pct, diff_ci, fmt_ci, pct_ci, wilson


def test_wilson_known_values():
    # textbook values (Newcombe 1998, method 3): 0/10 -> [0, 0.2775]; 5/10 -> [0.2366, 0.7634]
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    assert all(np.isnan(wilson(0, 0)))


def test_wilson_bad_counts():
    with pytest.raises(InputError, match="0 <= k <= n"):
        wilson(11, 10)


def test_pct_ci_percent_and_counts():
    c = pct_ci(np.array([True] * 125 + [False] * 25))
    assert c["pct"] == 83.3 and c["k"] == 125 and c["n"] == 150
    assert c["lo"] < 83.3 < c["hi"] and c["hi"] - c["lo"] == pytest.approx(11.9, abs=0.2)
    assert fmt_ci(c) == f"83.3 [{c['lo']:.1f}, {c['hi']:.1f}]"
    assert fmt_ci(pct_ci(np.zeros(0, bool))) == "-"


def test_bootstrap_constant_and_paired():
    s, lo, hi = bootstrap_pct(np.ones(50))
    assert s == lo == hi == 100.0
    a = np.array([1, 1, 0, 1] * 25, bool)
    d, lo, hi = diff_ci(a, a)
    assert d == lo == hi == 0.0
    with pytest.raises(InputError, match="same routes"):
        diff_ci(a, a[:10])
    s, lo, hi = bootstrap_pct(a.astype(float), seed=3)
    assert lo < s == 75.0 < hi
