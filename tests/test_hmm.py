"""Forward filter: posterior equals brute-force enumeration of all paths on a hand-made grid."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import random_walk, street_grid

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.hmm import (
    FilterConfig,
    ForwardFilter,
    Observation,
    observations_from_route,
)
from bsdpipe.localise.beyond.observation import ObservationModel, turn_class
from bsdpipe.localise.criterion import Criterion, path_shares


def brute_force(ga, model, cfg, obs):
    """Enumerate every (predecessor, node) walk hypothesis with its full path weight and
    return the normalised node posterior after each step, and the best path weight."""
    lik = model.likelihood_table()
    esign = ga.edge_sign()
    ech = ga.edge_change()

    def dist(a, b):
        return float(np.hypot(*(ga.loc_xy[ga.node_location[a]] - ga.loc_xy[ga.node_location[b]])))

    def out(v):
        return [(int(ga.dst[e]), float(ech[e]), int(esign[e]))
                for e in range(ga.indptr[v], ga.indptr[v + 1])]

    def options(pred, v):
        opts = {0: [(pred, v, 0.0, 0, 0.0)], 1: [], 2: []}
        for w, c1, s1 in out(v):
            if pred is not None and ga.node_location[w] == ga.node_location[pred]:
                continue
            opts[1].append((v, w, c1, s1, dist(v, w)))
            for x, c2, _ in out(w):
                if ga.node_location[x] == ga.node_location[v]:
                    continue
                c = c1 + c2
                opts[2].append((w, x, c, int(turn_class(c, ga.turn_threshold_deg)),
                                dist(v, w) + dist(w, x)))
        return opts

    hyps = [((None, v), [v], 1.0 / ga.n_nodes * lik[ga.bsd[v], obs[0].bsd])
            for v in range(ga.n_nodes)]
    posts = []

    def post(hs):
        p = np.zeros(ga.n_nodes)
        for (_, v), _, w in hs:
            p[v] += w
        return p / p.sum()

    posts.append(post(hyps))
    for o in obs[1:]:
        new = []
        for (pred, v), path, w in hyps:
            opts = options(pred, v)
            for a in (0, 1, 2):
                pa = cfg.advance[a]
                if pa == 0 or not opts[a]:
                    continue
                tw = pa / len(opts[a]) if cfg.transition == "uniform" else pa
                for p2, x, c, s, length in opts[a]:
                    if cfg.motion == "signed":
                        mw = 1.0 if s == o.sign else cfg.motion_floor
                    elif cfg.motion == "heading":
                        d = float(wrap_signed_deg(o.heading_change - c)) / cfg.heading_sigma_deg
                        mw = np.exp(-0.5 * d * d)
                    else:
                        mw = 1.0
                    if cfg.distance_sigma_m > 0 and o.distance_m is not None:
                        mw *= (np.exp(-0.5 * ((o.distance_m - length) / cfg.distance_sigma_m) ** 2)
                               + cfg.distance_floor)
                    ww = w * tw * mw * lik[ga.bsd[x], o.bsd]
                    if ww > 0:
                        new.append(((p2, x), path + [x], ww))
        hyps = new
        posts.append(post(hyps))
    best = max(hyps, key=lambda h: h[2])
    return posts, best[2], hyps


def _run(ga, model, cfg, obs):
    ff = ForwardFilter(ga, model, cfg)
    alpha = ff.initial(obs[0])
    posts = [ff.node_posterior(alpha)]
    for o in obs[1:]:
        alpha, _ = ff.step(alpha, o)
        posts.append(ff.node_posterior(alpha))
    return ff, posts


def _obs(ga, model, n, seed, noise=0.0):
    rng = np.random.default_rng(seed)
    route = random_walk(ga, n, rng)
    est = model.sample(ga.bsd[route], rng)
    obs = observations_from_route(ga, route, est, heading_noise_deg=noise, rng=rng)
    for i, o in enumerate(obs[1:], start=1):  # odometry: the travelled distance, noisy
        o.distance_m = float(np.hypot(*(ga.loc_xy[ga.node_location[route[i]]]
                                        - ga.loc_xy[ga.node_location[route[i - 1]]]))
                             + rng.normal(0, 2.0))
    return route, obs


@pytest.mark.parametrize("cfg", [
    FilterConfig(motion="signed"),
    FilterConfig(motion="none", transition="paths"),
    FilterConfig(motion="heading", heading_sigma_deg=20.0),
    FilterConfig(motion="signed", advance=(0.2, 0.5, 0.3), motion_floor=0.05),
    FilterConfig(motion="heading", advance=(0.1, 0.6, 0.3), transition="paths"),
    FilterConfig(motion="heading", advance=(0.1, 0.6, 0.3), distance_sigma_m=4.0),
    FilterConfig(motion="signed", advance=(0.2, 0.5, 0.3), distance_sigma_m=3.0),
    FilterConfig(motion="heading", advance=(0.1, 0.6, 0.3), distance_sigma_m=0.5,
                 distance_floor=0.05),
], ids=["signed", "none-paths", "heading", "signed-adv012", "heading-adv012-paths",
        "heading-adv012-odometry", "signed-adv012-odometry", "heading-odometry-floor"])
def test_posterior_equals_brute_force(cfg):
    ga = street_grid(3, 3, seed=1, drop_segments=2)
    model = ObservationModel.symmetric(0.8, q_gap=0.7)
    _, obs = _obs(ga, model, 5 if cfg.advance == (0.0, 1.0, 0.0) else 4, seed=3, noise=10.0)
    _, posts = _run(ga, model, cfg, obs)
    bf, _, _ = brute_force(ga, model, cfg, obs)
    assert len(posts) == len(bf)
    for p, b in zip(posts, bf):
        np.testing.assert_allclose(p, b, rtol=1e-9, atol=1e-12)


def test_no_immediate_reversal_and_no_mass_loss():
    """With q=1 and the true route, the true node always keeps positive posterior mass, and no
    move ever returns to the location just left."""
    ga = street_grid(3, 3, seed=2)
    ff = ForwardFilter(ga, ObservationModel.symmetric(1.0), FilterConfig())
    mv = ff.moves
    E = ga.n_edges
    ee = (mv.frm < E) & (mv.adv == 1)
    assert np.all(ga.node_location[ga.dst[mv.to[ee]]] != ga.node_location[ga.src[mv.frm[ee]]])
    rng = np.random.default_rng(0)
    for _ in range(10):
        route = random_walk(ga, 8, rng)
        obs = observations_from_route(ga, route, ga.bsd[route])
        alpha = ff.initial(obs[0])
        for i, o in enumerate(obs[1:], start=1):
            alpha, lz = ff.step(alpha, o)
            assert np.isfinite(lz)
            assert ff.node_posterior(alpha)[route[i]] > 0


def test_viterbi_path_is_a_best_path():
    ga = street_grid(3, 3, seed=4, drop_segments=1)
    model = ObservationModel.symmetric(0.75)
    cfg = FilterConfig(motion="signed")
    _, obs = _obs(ga, model, 5, seed=7)
    ff = ForwardFilter(ga, model, cfg)
    paths = ff.viterbi_paths(obs)
    _, best_w, hyps = brute_force(ga, model, cfg, obs)
    # the Viterbi path of the last step is one of the maximum-weight paths
    weights = {tuple(h[1]): h[2] for h in hyps}
    assert tuple(paths[-1].tolist()) in weights
    assert weights[tuple(paths[-1].tolist())] == pytest.approx(best_w, rel=1e-9)
    assert [len(p) for p in paths] == list(range(1, 6))


def test_q1_localises_true_route_on_grid():
    """q = 1, signed turns, on-location: every sufficiently long route ends localised on the
    true location (the grid's random BSDs make long routes unique)."""
    ga = street_grid(4, 4, seed=5)
    ff = ForwardFilter(ga, ObservationModel.symmetric(1.0), FilterConfig(localise_threshold=0.99))
    rng = np.random.default_rng(11)
    for _ in range(20):
        route = random_walk(ga, 12, rng)
        tr = ff.run(observations_from_route(ga, route, ga.bsd[route]), viterbi=True)
        k = tr.first_localised
        assert k is not None
        assert tr.location[k] == ga.node_location[route[k]]
        assert tr.location[-1] == ga.node_location[route[-1]]
        np.testing.assert_array_equal(tr.paths[-1], route)


def consistency(paths, loc):
    """The paper's criterion (the one rule in bsdpipe.localise.criterion) on a path sequence."""
    crit = Criterion()
    share = path_shares(paths, loc)
    return crit.holds(crit.good(share, np.ones(share.size, bool), np.zeros(share.size)))


def test_consistency_rule():
    loc = np.arange(20)
    same = [np.arange(max(0, k - 3), k + 1) for k in range(8)]
    ok = consistency(same, loc)
    # overlaps: steps grow 1,2,3,4 then slide by one (3 of 4 kept = 75% < 80%)
    assert not ok.any()
    growing = [np.arange(k + 1) for k in range(8)]
    ok = consistency(growing, loc)
    # 5 successive steps each sharing >= 80% with the previous one: steps 2..6
    assert ok.tolist() == [False] * 5 + [True] * 3
    growing = [np.arange(k + 1) for k in range(10)]
    jump = growing[:3] + [np.arange(10, 14)] + growing[4:]
    # the jump and the step after it both share nothing with their predecessor: the run of
    # consistent steps restarts at step 6 and reaches 5 at step 10
    assert consistency(jump, loc).tolist() == [False] * 9 + [True]


def test_bad_config_and_input():
    with pytest.raises(ConfigError, match="advance"):
        FilterConfig(advance=(0.5, 0.6, 0.0))
    with pytest.raises(ConfigError, match="motion"):
        FilterConfig(motion="compass")
    ga = street_grid(2, 2)
    ff = ForwardFilter(ga, ObservationModel.symmetric(0.75), FilterConfig(motion="heading"))
    with pytest.raises(InputError, match="heading change"):
        ff.run([Observation(bsd=1), Observation(bsd=2, sign=0)])
    with pytest.raises(InputError, match="outside 0..15"):
        ff.run([Observation(bsd=17)])
