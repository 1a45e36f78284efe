"""Extended methods on a small clip of real London: with q = 1, on-location captures and
routes that are unique in the warehouse, every method localises every route correctly;
off-location captures computed from the map agree with the graph's BSDs on the locations."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import unique_on_routes

from bsdpipe.core.config import ExtendedConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.methods import EXTENDED_METHODS
from bsdpipe.evaluate.extended import MARGINS, choose_threshold, with_margin, with_threshold
from bsdpipe.localise.beyond.observation import ObservationModel, route_signs
from bsdpipe.localise.beyond.runner import (
    ExtendedContext,
    route_distances,
    route_motion,
    run_routes,
    streak_margin,
)
from bsdpipe.store.graph_io import load_graph_arrays

LEN = 20


@pytest.fixture(scope="module")
def setup(london_small):
    from bsdpipe.evaluate.inputs import draw_test_routes

    ctx = ExtendedContext.from_version(london_small, ObservationModel.symmetric(1.0))
    routes = draw_test_routes(load_graph_arrays(london_small), 40, LEN, seed=4)
    return ctx, routes




@pytest.mark.parametrize("method", ["ll+signed", "hmm", "hmm+heading", "hmm+odometry",
                                    "hmm+viterbi"])
def test_q1_unique_routes_localised_correctly(setup, method):
    ctx, routes = setup
    uniq = unique_on_routes(ctx, routes)
    assert uniq.sum() >= 20  # the check has teeth
    nodes = routes.nodes[uniq, :LEN]
    lengths = np.full(nodes.shape[0], LEN)
    est = ctx.ga.bsd[nodes]
    signs, heads = route_motion(ctx.ga, nodes, lengths, noise_deg=0.0, seed=0)
    dists = route_distances(ctx.ga, nodes, lengths, noise_m=0.0, seed=0)
    run = run_routes(method, ctx, nodes, lengths, est, signs, heads, show_progress=False,
                     dists=dists)
    assert (run.first > 0).all(), f"{method}: not localised: {np.flatnonzero(run.first == 0)}"
    assert run.correct.all(), f"{method}: wrong at first localisation: {np.flatnonzero(~run.correct)}"
    # and at the last step the best location is the true one
    assert (run.location[:, -1] == ctx.ga.node_location[nodes[:, -1]]).all()


def test_threshold_choice_and_noise(setup):
    ctx0, routes = setup
    ctx = ExtendedContext(ctx0.ga, ObservationModel.symmetric(0.75), ExtendedConfig(),
                          version=ctx0.version)
    nodes = routes.nodes[:, :LEN]
    lengths = np.full(routes.n, LEN)
    rng = np.random.default_rng(0)
    est = ObservationModel.symmetric(0.75).sample(ctx.ga.bsd[nodes], rng)
    signs, heads = route_motion(ctx.ga, nodes, lengths, 5.0, 0)
    run = run_routes("hmm", ctx, nodes, lengths, est, signs, heads, show_progress=False)
    lo, hi = with_threshold(run, 0.5), with_threshold(run, 0.999)
    # a lower threshold localises earlier or as early, for every route
    f_lo = np.where(lo.first > 0, lo.first, 99)
    f_hi = np.where(hi.first > 0, hi.first, 99)
    assert (f_lo <= f_hi).all()
    ch = choose_threshold(run, lengths, max_false_pct=100.0)
    assert ch["threshold"] in [r["threshold"] for r in ch["table"]]
    with pytest.raises(ConfigError, match="consistency criterion has no threshold"):
        with_threshold(run_routes("hmm+viterbi", ctx, nodes[:2], lengths[:2], est[:2],
                                  signs[:2], heads[:2], show_progress=False), 0.9)
    with pytest.raises(ConfigError, match="unknown"):
        run_routes("hmm+magic", ctx, nodes, lengths, est, signs, heads)
    assert set(EXTENDED_METHODS) >= {"ll+signed", "hmm"}


def test_streak_margin_is_the_consistency_rule_at_every_margin(setup):
    # hand-made: 3 good steps with margins 2, 5, 1, then a bad step, then good ones
    good = np.array([1, 1, 1, 0, 1, 1, 1, 1, 1, 1], bool)
    m = np.array([2, 5, 1, 9, 3, 4, 6, 2, 8, 7], float)
    sm = streak_margin(good, m, 5)
    assert np.isneginf(sm[:8]).all() and sm[8] == 2 and sm[9] == 2
    # on real routes: the run at the configured margin is the tuned rule at that margin
    ctx0, routes = setup
    ctx = ExtendedContext(ctx0.ga, ObservationModel.symmetric(0.75), ExtendedConfig(),
                          version=ctx0.version)
    nodes = routes.nodes[:12, :LEN]
    lengths = np.full(nodes.shape[0], LEN)
    est = ObservationModel.symmetric(0.75).sample(ctx.ga.bsd[nodes], np.random.default_rng(3))
    signs, heads = route_motion(ctx.ga, nodes, lengths, 5.0, 3)
    run = run_routes("hmm+viterbi", ctx, nodes, lengths, est, signs, heads,
                     show_progress=False)
    same = with_margin(run, ExtendedConfig().viterbi_margin)
    assert (same.localised == run.localised).all() and (same.first == run.first).all()
    lo, hi = with_margin(run, 0.0), with_margin(run, 20.0)
    assert (np.where(lo.first > 0, lo.first, 99) <= np.where(hi.first > 0, hi.first, 99)).all()
    ch = choose_threshold(run, lengths, max_false_pct=100.0, grid=MARGINS, apply=with_margin)
    assert ch["threshold"] in MARGINS
    with pytest.raises(ConfigError, match="no Viterbi margins"):
        with_margin(run_routes("hmm", ctx, nodes[:1], lengths[:1], est[:1], signs[:1],
                               heads[:1], show_progress=False), 1.0)


def test_offmap_captures_match_graph_on_locations(london_small, setup):
    from bsdpipe.localise.beyond.offmap import (
        OffMapConfig,
        advance_probabilities,
        load_map_inputs,
        simulate_captures,
    )

    ctx, routes = setup
    jxy, bld, gh, dcfg = load_map_inputs(london_small)
    cfg = OffMapConfig(position_noise_m=0.0, captures=12)
    caps = simulate_captures(ctx.ga, gh, routes.nodes, routes.length, cfg, 1, jxy, bld, dcfg)
    # the first capture of every route sits exactly on the route's first location
    np.testing.assert_array_equal(caps.true_bsd[:, 0], ctx.ga.bsd[routes.nodes[:, 0]])
    assert np.allclose(caps.offset_m[:, 0], 0.0)
    valid = caps.nearest_node >= 0
    # captures 6-14 m apart on ~10 m spacing: mostly 1 node per capture, some 0 and 2
    p0, p1, p2 = advance_probabilities(caps)
    assert p1 > 0.5 and p0 > 0 and p2 > 0
    # most (not all) captures see what their nearest location sees
    agree = np.mean(caps.true_bsd[valid] == ctx.ga.bsd[caps.nearest_node[valid]])
    assert 0.5 < agree < 1.0
    with pytest.raises(ConfigError, match="spacing"):
        OffMapConfig(spacing_min_m=10, spacing_max_m=5)


def test_method_run_plugs_into_evaluate(setup):
    """An extended method's run goes through the evaluation's metrics and results table."""
    from bsdpipe.evaluate.extended import method_run
    from bsdpipe.evaluate.inputs import Setting, TestRoutes
    from bsdpipe.evaluate.metrics import results_frame, run_metrics
    from bsdpipe.evaluate.results import EvalResult
    from bsdpipe.localise import Criterion

    ctx, routes = setup
    nodes = routes.nodes[:6, :LEN]
    lengths = np.full(6, LEN, np.int32)
    est = ctx.ga.bsd[nodes]
    signs, heads = route_motion(ctx.ga, nodes, lengths, 0.0, 0)
    run = run_routes("hmm", ctx, nodes, lengths, est, signs, heads, show_progress=False)
    crit = [Criterion.parse("paper"), Criterion.parse("untied")]
    setting = Setting("q=1.00", est, 1.0, 1.0, 1.0)
    tr = TestRoutes(np.arange(6, dtype=np.int64), nodes.astype(np.int32), lengths)
    mr = method_run(run, setting, crit)
    m = run_metrics(mr, tr, crit)
    assert m["method"] == "hmm" and m["criteria"]["paper"]["within"]["20"] == 100.0
    index = load_graph_arrays(ctx.version)
    frame = results_frame(EvalResult(tr, crit, [mr], 0.0), index)
    assert frame.height == 6 * LEN and frame["correct_location"].sum() > 0


def test_soft_probabilities_path(setup):
    """Per-bit probabilities: confident, mostly right probabilities localise like q = 1; an
    uncertain bit (p = 0.5) costs nothing either way."""
    from bsdpipe.localise.beyond.runner import run_method

    ctx, routes = setup
    uniq = np.flatnonzero(unique_on_routes(ctx, routes))[:5]
    rng = np.random.default_rng(3)
    for r in uniq:
        v = routes.nodes[r, :LEN]
        bits = (ctx.ga.bsd[v][:, None] >> np.array([3, 2, 1, 0])) & 1  # FBLR
        p = np.where(bits == 1, 0.9, 0.1)
        p[rng.random(p.shape) < 0.1] = 0.5  # some bits the classifier cannot call
        signs = route_signs(ctx.ga, v)
        for m in ("ll+signed", "hmm"):
            tr = run_method(m, ctx, np.zeros(LEN, np.uint8), signs, probs=p)
            assert tr.location[-1] == ctx.ga.node_location[v[-1]], (m, r)
