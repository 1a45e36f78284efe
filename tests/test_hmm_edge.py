"""hmm+edge (bsdpipe.localise.beyond.hmm.EdgeFilter): the forward filter whose state is the position along a
directed edge at sub-node resolution. Checked against a brute-force enumeration of every
sub-step walk on a hand-made grid, and on a small clip of real London: with q = 1, exact
odometry and heading changes and on-location captures, every unique route is localised
correctly."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import random_walk, street_grid

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.methods import EXTENDED_METHODS
from bsdpipe.localise.beyond.edge import EdgeFilter, EdgeFilterConfig
from bsdpipe.localise.beyond.hmm import Observation
from bsdpipe.localise.beyond.likelihood import signed_pattern
from bsdpipe.localise.beyond.observation import ObservationModel, route_heading_changes, route_signs
from bsdpipe.localise.beyond.runner import (
    ExtendedContext,
    route_distances,
    route_motion,
    run_routes,
)
from bsdpipe.store.graph_io import load_graph_arrays

LEN = 20


def brute_force(ff: EdgeFilter, obs: list[Observation], viterbi: bool = False) -> list:
    """Posterior over sub-positions after each step by explicit enumeration of every walk
    of sub-steps (independent of the filter's move tables: built from the graph here); with
    ``viterbi`` the best path's nearest nodes after each step instead (max-product)."""
    ga, cfg = ff.ga, ff.ecfg
    lik = ff.model.likelihood_table()
    src = ga.src
    elen = np.hypot(*(ga.loc_xy[ga.node_location[ga.dst]] - ga.loc_xy[ga.node_location[src]]).T)
    m = np.maximum(1, np.rint(elen / cfg.bin_m)).astype(int)
    states = [(e, k) for e in range(ga.n_edges) for k in range(m[e])]
    index = {s: i for i, s in enumerate(states)}

    def node(s):
        e, k = s
        return int(src[e]) if 2 * k < m[e] else int(ga.dst[e])

    def succ(s):  # one sub-step: [(next state, probability, metres)]
        e, k = s
        step = elen[e] / m[e]
        if k < m[e] - 1:
            return [((e, k + 1), 1.0, step)]
        v = int(ga.dst[e])
        nxt = [f for f in range(ga.indptr[v], ga.indptr[v + 1])
               if ga.node_location[ga.dst[f]] != ga.node_location[src[e]]]
        return [((f, 0), 1.0 / len(nxt), step) for f in nxt]

    def walks(s, limit):  # every walk from s of length <= limit: (end, probability, metres)
        out, stack = [], [(s, 1.0, 0.0)]
        while stack:
            cur, p, d = stack.pop()
            out.append((cur, p, d))
            for nx, q, ln in succ(cur):
                if d + ln <= limit:
                    stack.append((nx, p * q, d + ln))
        return out

    alpha = np.array([lik[ga.bsd[node(s)], obs[0].bsd] for s in states], float)
    alpha /= alpha.sum()
    posts = [alpha]
    best = [[i] for i in range(len(states))]  # Viterbi: best state path ending at each state
    paths = [[[node(states[t])] for t in np.flatnonzero(alpha >= alpha.max() * (1 - 1e-9))]]
    for o in obs[1:]:
        new = np.zeros(len(states))
        nbest: list = [None] * len(states)
        for i, s in enumerate(states):
            if alpha[i] == 0:
                continue
            for end, p, d in walks(s, o.distance_m + 5 * cfg.distance_sigma_m):
                if abs(d - o.distance_m) > 5 * cfg.distance_sigma_m:
                    continue
                ch = float(wrap_signed_deg(ga.heading[node(end)] - ga.heading[node(s)]))
                hz = float(wrap_signed_deg(o.heading_change - ch)) / cfg.heading_sigma_deg
                dz = (d - o.distance_m) / cfg.distance_sigma_m
                w = (alpha[i] * p * np.exp(-0.5 * hz * hz - 0.5 * dz * dz)
                     * lik[ga.bsd[node(end)], o.bsd])
                j = index[end]
                if viterbi:
                    if w > new[j]:
                        new[j], nbest[j] = w, best[i] + [j]
                else:
                    new[j] += w
        alpha = new / new.sum()
        posts.append(alpha)
        if viterbi:
            best = [b if b is not None else [] for b in nbest]
            # every best path within rounding of the maximum (ties on a symmetric grid)
            top = np.flatnonzero(alpha >= alpha.max() * (1 - 1e-9))
            paths.append([[node(states[k]) for k in best[t]] for t in top])
    return paths if viterbi else posts


@pytest.mark.parametrize("seed", [0, 1])
def test_posterior_equals_brute_force_on_hand_made_grid(seed):
    ga = street_grid(3, 3, block_m=30.0, spacing_m=10.0, seed=seed)
    model = ObservationModel.symmetric(0.8)
    ff = EdgeFilter(ga, model, EdgeFilterConfig(bin_m=2.5, distance_sigma_m=1.5))
    rng = np.random.default_rng(seed)
    v = np.asarray(random_walk(ga, 6, rng))
    est = model.sample(ga.bsd[v], rng)
    ch = route_heading_changes(ga, v) + rng.normal(0, 5, v.size - 1)
    d = np.hypot(*np.diff(ga.loc_xy[ga.node_location[v]], axis=0).T) + rng.normal(0, 1.0, v.size - 1)
    obs = [Observation(bsd=int(est[0]))] + [
        Observation(bsd=int(est[i]), heading_change=float(ch[i - 1]), distance_m=float(d[i - 1]))
        for i in range(1, v.size)]
    ref = brute_force(ff, obs)
    alpha = ff.initial(obs[0])
    np.testing.assert_allclose(alpha, ref[0], rtol=1e-9, atol=1e-12)
    for i in range(1, v.size):
        alpha, lz = ff.step(alpha, obs[i])
        assert np.isfinite(lz)
        assert alpha.sum() == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(alpha, ref[i], rtol=1e-7, atol=1e-12)
    # max-product: the Viterbi path after every step is the brute-force best path
    vit = brute_force(ff, obs, viterbi=True)
    got = ff.viterbi_paths(obs)
    assert len(got) == len(vit)
    for i, (g, ok) in enumerate(zip(got, vit)):
        assert g.tolist() in ok, f"step {i}: Viterbi path {g.tolist()} not among {ok}"
    assert sum(len(ok) <= 2 for ok in vit) >= 3, [len(ok) for ok in vit]  # check has teeth


def test_q1_exact_odometry_unique_routes_localised_correctly(london_small):
    from bsdpipe.evaluate.inputs import draw_test_routes

    assert "hmm+edge" in EXTENDED_METHODS
    ctx = ExtendedContext.from_version(london_small, ObservationModel.symmetric(1.0))
    routes = draw_test_routes(load_graph_arrays(london_small), 40, LEN, seed=4)
    # routes whose (descriptor, signed turns) occurs once among all routes of length LEN
    tab = ctx.table(LEN)
    keys: dict = {}
    for i in range(tab.start.size):
        k = (int(tab.tp[i]), int(tab.signed.rt[i]), int(tab.words[0][i]), int(tab.words[1][i]))
        keys[k] = keys.get(k, 0) + 1
    uniq = []
    for r in range(routes.n):
        v = routes.nodes[r, :LEN]
        big = sum(int(ctx.ga.bsd[x]) << (4 * i) for i, x in enumerate(v))
        tp, rr = signed_pattern(route_signs(ctx.ga, v))
        uniq.append(keys.get((tp, rr, big & (2**64 - 1), big >> 64), 0) == 1)
    uniq = np.array(uniq)
    assert uniq.sum() >= 20  # the check has teeth
    nodes = routes.nodes[uniq, :LEN]
    lengths = np.full(nodes.shape[0], LEN)
    est = ctx.ga.bsd[nodes]
    signs, heads = route_motion(ctx.ga, nodes, lengths, noise_deg=0.0, seed=0)
    dists = route_distances(ctx.ga, nodes, lengths, noise_m=0.0, seed=0)
    run = run_routes("hmm+edge", ctx, nodes, lengths, est, signs, heads, show_progress=False,
                     dists=dists)
    assert (run.first > 0).all(), f"not localised: {np.flatnonzero(run.first == 0)}"
    assert run.correct.all(), f"wrong at first localisation: {np.flatnonzero(~run.correct)}"
    assert (run.location[:, -1] == ctx.ga.node_location[nodes[:, -1]]).all()
    assert run.top1_last5[:, -1].all()  # the Viterbi path's last 5 nodes are the true ones
    # the posterior over sub-positions is a distribution after every step
    ff = ctx.edge_filter()
    from bsdpipe.localise.beyond.runner import make_observations

    obs = make_observations(est[0], signs[0], heads[0], distances=dists[0])
    alpha = ff.initial(obs[0])
    for o in obs[1:]:
        alpha, lz = ff.step(alpha, o)
        a = ff.dense(alpha) if hasattr(ff, "dense") else alpha  # fast engine: sparse Belief
        assert np.isfinite(lz) and a.min() >= 0
        assert a.sum() == pytest.approx(1.0, abs=1e-12)


def test_bad_input_and_config():
    ga = street_grid(2, 2, seed=0)
    ff = EdgeFilter(ga, ObservationModel.symmetric(0.8))
    a = ff.initial(Observation(bsd=0))
    with pytest.raises(InputError, match="travelled distance"):
        ff.step(a, Observation(bsd=0, heading_change=0.0))
    with pytest.raises(InputError, match="heading change"):
        ff.step(a, Observation(bsd=0, distance_m=10.0))
    with pytest.raises(ConfigError, match="bin_m must be > 0"):
        EdgeFilterConfig(bin_m=0.0)
    # a distance beyond the precomputed moves extends them instead of losing the traveller
    ff2 = EdgeFilter(ga, ObservationModel.symmetric(0.8), EdgeFilterConfig(max_distance_m=5.0))
    b, lz = ff2.step(ff2.initial(Observation(bsd=0)),
                     Observation(bsd=0, heading_change=0.0, distance_m=20.0))
    assert np.isfinite(lz) and ff2._built_to >= 20.0
