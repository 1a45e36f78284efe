"""The one threshold rule (bsdpipe.core.thresholds): exact counts, never a rounded rate."""

from __future__ import annotations

import numpy as np
import pytest

from bsdpipe.core import thresholds as th
from bsdpipe.core.errors import ConfigError


def test_point_bound_is_exact_not_rounded():
    # 2 of 600 = 0.333... %: a rounded rate (0.33) would pass 0.33; the exact count does not
    assert not th.qualifies(2, 600, 0.33)
    assert th.qualifies(2, 600, 0.34)
    assert th.qualifies(1, 300, 0.5) and not th.qualifies(2, 300, 0.5)  # at the bound passes
    assert th.qualifies(1, 100, 1.0) and not th.qualifies(2, 100, 1.0)
    assert th.qualifies(0, 150, 0.0) and not th.qualifies(1, 150, 0.0)
    assert not th.qualifies(0, 0, 1.0)  # no tuning routes: nothing qualifies


def test_wilson_bound_is_stricter_than_the_point_rate():
    # 1 of 150 (0.67 %) meets a 1 % point bound; its Wilson upper bound at z = 1 does not
    assert th.qualifies(1, 150, 1.0)
    assert not th.qualifies(1, 150, 1.0, "wilson", 1.0)
    assert th.qualifies(0, 600, 1.0, "wilson", 1.96)
    assert th.false_upper_pct(0, 600, "wilson", 1.96) == pytest.approx(0.636, abs=0.01)


def test_pick_objectives_and_fallback():
    rows = [{"threshold": t, "within": w} for t, w in ((0.5, 90), (0.9, 80), (0.99, 80))]
    assert th.pick(rows, [True, True, True], "most_within") == (0, True)
    # ties on the objective go to the higher, safer threshold
    assert th.pick(rows, [False, True, True], "most_within") == (2, True)
    assert th.pick(rows, [False, True, True], "lowest") == (1, True)
    # nothing qualifies: the highest threshold, flagged
    assert th.pick(rows, [False, False, False]) == (2, False)


def test_bad_bounds_are_one_clear_error():
    with pytest.raises(ConfigError, match="unknown"):
        th.qualifies(0, 10, 1.0, "nope")
    with pytest.raises(ConfigError, match=r"\[0, 100\]"):
        th.qualifies(0, 10, 120.0)
    with pytest.raises(ConfigError, match="z > 0"):
        th.qualifies(0, 10, 1.0, "wilson", 0.0)


def test_every_evaluation_uses_the_exact_rule():
    """The three evaluations' threshold choosers agree with the rule on a known run: 2 false
    of 600 tuning routes at the lowest threshold, none above it."""
    from bsdpipe.evaluate.cityscale import RunArrays, choose_threshold
    from bsdpipe.localise.beyond.confidence import choose_threshold as conf_choose

    R = 600
    conf = np.full((R, 2), 0.995)
    conf[:2, 0] = 0.6  # two routes localise early at 0.6 on a wrong location
    correct = np.ones((R, 2), bool)
    correct[:2, 0] = False
    run = RunArrays("x", conf, np.zeros((R, 2), int), correct, np.ones((R, 2), int),
                    np.zeros((R, 2)), None, None, 0)
    assert choose_threshold(run, 0.33)["threshold"] > 0.6
    assert choose_threshold(run, 0.34)["threshold"] == 0.5
    # most correct within 1 capture: 0.5 localises 598 routes at the first capture (2 wrong),
    # 0.9 none until the second
    conf[2:, 0] = 0.7
    conf[:2, 1] = 0.6
    lengths = np.full(R, 2)
    assert conf_choose(conf, correct, lengths, 0.33, at=1, grid=(0.5, 0.9), z=0)["threshold"] == 0.9
    assert conf_choose(conf, correct, lengths, 0.34, at=1, grid=(0.5, 0.9), z=0)["threshold"] == 0.5
