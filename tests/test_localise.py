"""Localiser: consistency criterion on hand-made best-route sequences, confidence, ties, and
the online localiser on a small hand-made graph searched by brute force (tests only)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from graphs import brute_search, grid_graph

from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise import Candidates, Criterion, Localiser, location_share, summarise
from bsdpipe.store.graph_io import GraphArrays
from bsdpipe.store.graph_io import from_tables as graph_from_tables


# --------------------------------------------------------------------------------------------
# the consistency rule on hand-made sequences of best routes
# --------------------------------------------------------------------------------------------
def first_step(best_routes: list[list[int]], crit: Criterion, margins=None) -> int:
    """Feed a sequence of best routes (node ids = location ids) to the criterion."""
    node_location = np.arange(1000)
    t = len(best_routes)
    width = max(len(r) for r in best_routes)
    prev = np.full((1, 0), -1)
    share = np.full((1, t), np.nan)
    for j, r in enumerate(best_routes):
        cur = np.full((1, width), -1)
        cur[0, :len(r)] = r
        share[0, j] = location_share(prev, cur, node_location)[0]
        prev = cur
    margin = np.full((1, t), 99) if margins is None else np.asarray(margins)[None, :]
    good = crit.good(share, np.ones((1, t), bool), margin)
    return int(crit.first_localised(good, margin)[0])


def growing(n: int, offset: int = 0) -> list[int]:
    return list(range(offset, offset + n))


def test_growing_best_route_localises_after_five_comparisons():
    paper = Criterion.parse("paper")
    # r1 = [0], r2 = [0, 1], ...: every step shares 100% with the previous one
    seq = [growing(n) for n in range(1, 11)]
    assert first_step(seq, paper) == 6  # r1..r6: five successive consistent steps
    assert first_step(seq[:5], paper) == 0  # only four comparisons: not yet


def test_a_jump_restarts_the_count():
    paper = Criterion.parse("paper")
    seq = [growing(n) for n in range(1, 5)]  # r1..r4 consistent
    seq += [growing(n, 100) for n in range(5, 13)]  # r5 elsewhere, then r5..r12 extend it
    # step 5 is inconsistent (share 0), steps 6..10 are consistent -> localised at 10
    assert first_step(seq, paper) == 10


def test_share_threshold_is_inclusive_at_80_percent():
    paper = Criterion.parse("paper")
    # previous best has 5 locations; the next keeps 4 of them (share 0.8) -> consistent
    base = [[0], [0, 1], [0, 1, 2], [0, 1, 2, 3], [0, 1, 2, 3, 4]]
    keep4 = base + [[1, 2, 3, 4, 50, 51]]  # shares 4/5 = 0.8 with r5
    shares = []
    prev = np.array([[0, 1, 2, 3, 4]])
    shares.append(location_share(prev, np.array([[1, 2, 3, 4, 50, 51]]), np.arange(100))[0])
    assert shares[0] == pytest.approx(0.8)
    assert first_step(keep4, paper) == 6
    # share 3/4 = 0.75 at the last step: not consistent
    short = [[0], [0, 1], [0, 1, 2], [0, 1, 2, 3], [0, 1, 2, 3, 4], [2, 3, 4, 60, 61, 62]]
    assert first_step(short, paper) == 0
    # a stricter threshold rejects 0.8
    strict = Criterion.parse("paper", share=0.81)
    assert first_step(keep4, strict) == 0


def test_sliding_best_route_counts_and_other_step_counts():
    # a window that slides (tracking-like): share (n-1)/n >= 0.8 once n >= 5
    seq = [[0, 1, 2, 3, 4], [1, 2, 3, 4, 5], [2, 3, 4, 5, 6], [3, 4, 5, 6, 7], [4, 5, 6, 7, 8],
           [5, 6, 7, 8, 9]]
    assert first_step(seq, Criterion.parse("paper")) == 6
    assert first_step(seq, Criterion.parse("paper", steps=3)) == 4
    seq4 = [[0, 1, 2, 3], [1, 2, 3, 4], [2, 3, 4, 5], [3, 4, 5, 6], [4, 5, 6, 7], [5, 6, 7, 8]]
    assert first_step(seq4, Criterion.parse("paper")) == 0  # 3/4 = 0.75 < 0.8


def test_margin_criteria_reject_tied_steps():
    seq = [growing(n) for n in range(1, 12)]
    margins = [5, 5, 5, 0, 5, 5, 5, 5, 5, 1, 5]  # step 4 tied elsewhere, step 10 one bit
    assert first_step(seq, Criterion.parse("paper"), margins) == 6
    # untied: step 4 resets; steps 5..9 consistent -> 9
    assert first_step(seq, Criterion.parse("untied"), margins) == 9
    # margin:2: step 4 resets, step 10 resets too; 5..9 -> 9 still
    assert first_step(seq, Criterion.parse("margin:2"), margins) == 9
    assert first_step(seq, Criterion.parse("margin:6"), margins) == 0


def test_confident_needs_the_margin_at_the_declaring_step():
    seq = [growing(n) for n in range(1, 12)]
    margins = [5, 1, 1, 1, 1, 1, 2, 3, 1, 1, 1]
    assert first_step(seq, Criterion.parse("untied"), margins) == 6
    # streak of 5 reached at 6 but margin 1 < 3 there; 7 has 2, 8 has 3 -> declared at 8
    assert first_step(seq, Criterion.parse("confident:3"), margins) == 8
    assert first_step(seq, Criterion.parse("confident:2"), margins) == 7
    # a tie (margin 0) anywhere in the streak still resets it
    margins0 = [5, 1, 1, 1, 0, 1, 1, 3, 1, 1, 1]
    assert first_step(seq, Criterion.parse("confident:3"), margins0) == 0
    c = Criterion.parse("confident:3")
    assert (c.margin, c.final_margin) == (1, 3)


def test_criterion_spec_errors():
    assert Criterion.parse("untied").margin == 1
    assert Criterion.parse("margin:3").margin == 3
    for bad in ("strict", "margin", "margin:-1", "Paper"):
        with pytest.raises(ConfigError, match="criterion"):
            Criterion.parse(bad)
    with pytest.raises(ConfigError, match="criterion"):
        LocaliseConfig(criterion="nope")


# --------------------------------------------------------------------------------------------
# summaries: confidence, ties, margin
# --------------------------------------------------------------------------------------------
def hand_candidates(rows):
    """rows: [(hamming, start, nodes)] for one query."""
    n = len(rows[0][2])
    c = Candidates.empty(1, len(rows), n)
    for j, (h, s, nodes) in enumerate(rows):
        c.hamming[0, j], c.start[0, j], c.path[0, j] = h, s, 0
        c.nodes[0, j] = nodes
    return c


def test_confidence_is_the_papers_likelihood_ratio():
    # one node per location, all BSDs 0; query bits set so the two routes differ by 2 bits
    idx = graph_from_tables(np.arange(6), np.arange(6), np.zeros(6, int),
                                 [0, 1, 2, 3, 4], [1, 2, 3, 4, 5], [False] * 5)
    query = np.array([[0b0011, 0b0000]], np.uint8)  # 2 gap bits at the first step
    c = hand_candidates([(2, 0, [0, 1]), (4, 2, [2, 3])])
    # node bsd are 0, so both candidates are at 2 from the query by node bsd; patch bsd
    idx.bsd[2] = 0b1100  # route 2 has 2 more (junction) bits wrong
    s = summarise(c, idx, query, 0.75, 0.75)
    assert 10 ** s.log10_conf[0] == pytest.approx(9.0)  # (0.75 / 0.25) ^ 2
    # per type: junction bits at 0.9 -> (0.9 / 0.1) ^ 2 = 81
    s2 = summarise(c, idx, query, 0.9, 0.6)
    assert 10 ** s2.log10_conf[0] == pytest.approx(81.0)
    assert not s.tied[0] and not s.tied_elsewhere[0]
    assert s.margin[0] == 2


def test_ties_elsewhere_and_same_place():
    idx = graph_from_tables(np.arange(6), np.arange(6), np.zeros(6, int),
                                 [0, 1, 2, 3, 4, 0], [1, 2, 3, 4, 5, 2], [False] * 6)
    # second best ties and ends at the same location (node 2): not a tie "elsewhere"
    c = hand_candidates([(1, 0, [0, 1, 2]), (1, 1, [1, 0, 2]), (3, 3, [3, 4, 5])])
    s = summarise(c, idx, None, 0.75, 0.75)
    assert s.tied[0] and not s.tied_elsewhere[0] and s.margin[0] == 2
    c = hand_candidates([(1, 0, [0, 1, 2]), (1, 3, [3, 4, 5])])
    s = summarise(c, idx, None, 0.75, 0.75)
    assert s.tied_elsewhere[0] and s.margin[0] == 0
    # all k candidates end where the best ends: margin bounded by the k-th distance
    c = hand_candidates([(1, 0, [0, 1, 2]), (4, 1, [1, 0, 2])])
    s = summarise(c, idx, None, 0.75, 0.75)
    assert s.margin[0] == 3


# --------------------------------------------------------------------------------------------
# the online localiser on the tiny graph
# --------------------------------------------------------------------------------------------
def true_route(index: GraphArrays, fn, n: int, seed: int = 1) -> list[int]:
    rng = np.random.default_rng(seed)
    longs = [r for r in fn.routes if len(r["nodes"]) == n]
    return longs[int(rng.integers(len(longs)))]


def test_localiser_with_exact_bsds_finds_the_route():
    idx = grid_graph()
    fn = brute_search(idx, 9)
    r = true_route(idx, fn, 9)
    bsd = [int(idx.bsd[v]) for v in r["nodes"]]
    cfg = LocaliseConfig(q=1.0)
    loc = Localiser(fn, idx, config=cfg, max_len=9)
    steps = loc.run(bsd, r["turns"])
    last = steps[-1]
    assert [s.step for s in steps] == list(range(1, 10))
    assert all(s.hamming == 0 for s in steps)
    # the true route is at distance 0, so it is the best or tied with it
    assert last.hamming == 0
    if not last.tied_elsewhere:
        assert last.location_id == r["nodes"][-1]
    if last.localised:
        assert last.localised_at >= 6
        assert steps[last.localised_at - 1].localised
        assert not steps[last.localised_at - 2].localised


def test_localiser_tracks_with_a_fixed_window():
    idx = grid_graph(5, seed=3)
    fn = brute_search(idx, 12)
    r = true_route(idx, fn, 12, seed=4)
    bsd = [int(idx.bsd[v]) for v in r["nodes"]]
    loc = Localiser(fn, idx, config=LocaliseConfig(q=1.0, criterion="paper"), max_len=12)
    steps = loc.run(bsd, r["turns"])
    la = steps[-1].localised_at
    assert la is not None, "exact BSDs + turns on a 5x5 grid localise within 12 steps"
    for s in steps:
        if s.step <= la:
            assert s.phase == "bootstrap" and s.query_len == s.step
        else:
            assert s.phase == "tracking" and s.query_len == la and s.localised


def test_localiser_bad_inputs():
    idx = grid_graph()
    fn = brute_search(idx, 4)
    loc = Localiser(fn, idx, max_len=4)
    with pytest.raises(InputError, match="BSD"):
        loc.run("0000,01x1")
    with pytest.raises(InputError, match="n-1"):
        loc.run("0000,0101,0000", "1")
    with pytest.raises(ConfigError, match="method"):
        Localiser(fn, idx, method="magic")
    with pytest.raises(InputError, match="index"):
        Localiser(fn)
    first = Localiser(fn, idx, max_len=4).step("0101")
    assert first.found and first.query_len == 1 and first.share is None
    assert math.isfinite(first.confidence) or first.confidence == math.inf
