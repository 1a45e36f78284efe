"""Calibrated forward filters, motion kept apart from the simulator, threshold rule, ECE:
hand-made cases with known answers (brute-force enumeration on a street grid)."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import random_walk, street_grid, walk_likelihood

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.evaluate.robust import outcome
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import confidence as cf
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.calibrated import LikelihoodFilter
from bsdpipe.localise.beyond.hmm import FilterConfig, ForwardFilter, Observation
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel
from bsdpipe.store.graph_io import GraphArrays


def _obs_seq(ga, route, rng):
    ch = np.array([(ga.heading[b] - ga.heading[a] + 180) % 360 - 180
                   for a, b in zip(route[:-1], route[1:])])
    ch = ch + rng.normal(0, 4, ch.size)
    d = np.hypot(*(ga.loc_xy[ga.node_location[route[1:]]] - ga.loc_xy[ga.node_location[route[:-1]]]).T)
    return ch, d + rng.normal(0, 0.3, d.size)


def _steps_like_reference(ga, model, ref, lf, n, rng, no_reset=True):
    """Run ``lf`` (tables) and ``ref`` (the filter it mirrors) over one random walk of ``n``
    captures with noisy headings and odometry; their posteriors agree at every step."""
    em = cal.ErrorModel(model)
    route = random_walk(ga, n, rng)
    ch, d = _obs_seq(ga, route, rng)
    est = model.sample(ga.bsd[route], rng)
    a_ref = ref.initial(Observation(bsd=int(est[0])))
    a = lf.first(em.node_loglik(est[0]))
    np.testing.assert_allclose(a, a_ref, atol=1e-12)
    for j in range(1, route.size):
        o = Observation(bsd=int(est[j]), heading_change=float(ch[j - 1]),
                        distance_m=float(d[j - 1]))
        a_ref, _ = ref.step(a_ref, o)
        a, reset = lf.advance(a, o, em.node_loglik(est[j]))
        assert not (no_reset and reset)
        np.testing.assert_allclose(a, a_ref, atol=2e-4)
    return em


@pytest.mark.parametrize("odometry", [False, True])
def test_marginal_model_equals_forward_filter(odometry):
    """With the marginal confusion, LikelihoodFilter.advance is ForwardFilter.step (the
    heading / odometry tables are the filter's Gaussians, quantised)."""
    ga = street_grid(3, 3, seed=4)
    rng = np.random.default_rng(1)
    model = ObservationModel(BitConfusion(0.2, 0.3), BitConfusion(0.1, 0.2))
    cfg = FilterConfig(advance=(0.05, 0.9, 0.05), motion="heading", heading_sigma_deg=10,
                       motion_floor=0.02, distance_sigma_m=2.0 if odometry else 0.0)
    _steps_like_reference(ga, model, ForwardFilter(ga, model, cfg), LikelihoodFilter(ga, cfg),
                          8, rng)


def _brute_force_markov(ga: GraphArrays, em: cal.ErrorModel, est: np.ndarray) -> np.ndarray:
    """Node posterior after the last capture by enumerating every walk (advance 1, no
    immediate reversal, uniform choice among the allowed successors, uniform start)."""
    conf = em.confusion.likelihood_table()  # [true, est]
    mk = em.markov

    def p_est(e, t, e_prev, t_prev):
        p = 1.0
        for bit in range(4):
            bt = "junction" if bit >= 2 else "gap"
            err_prev = ((e_prev ^ t_prev) >> bit) & 1
            tb = (t >> bit) & 1
            pe = mk.table(bt)[tb, err_prev]
            p *= pe if ((e ^ t) >> bit) & 1 else 1 - pe
        return p

    post = walk_likelihood(ga, est, lambda t, e: conf[t, e], p_est)
    return post / post.sum()


def test_markov_filter_equals_brute_force():
    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(2)
    mk = cal.MarkovErrors(junction=((0.15, 0.5), (0.25, 0.6)), gap=((0.1, 0.45), (0.2, 0.5)))
    em = cal.ErrorModel(ObservationModel(BitConfusion(0.15, 0.25), BitConfusion(0.1, 0.2)), mk)
    lf = LikelihoodFilter(ga, FilterConfig(advance=(0.0, 1.0, 0.0), motion="none"))
    route = random_walk(ga, 5, rng)
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([5]), em.confusion, mk, 3)[0]
    a = lf.first(em.node_loglik(est[0]))
    for j in range(1, est.size):
        a, _ = lf.advance(a, Observation(), em.node_loglik(est[j]),
                          em.pair_loglik(est[j - 1], est[j]))
    np.testing.assert_allclose(lf.node_posterior(a), _brute_force_markov(ga, em, est),
                               atol=1e-10)


def test_markov_without_persistence_equals_marginal_for_every_advance():
    ga = street_grid(3, 3, seed=1)
    rng = np.random.default_rng(4)
    marg = ObservationModel(BitConfusion(0.2, 0.3), BitConfusion(0.1, 0.25))
    flat = cal.MarkovErrors(junction=((0.2, 0.2), (0.3, 0.3)), gap=((0.1, 0.1), (0.25, 0.25)))
    em = cal.ErrorModel(marg, flat)
    lf = LikelihoodFilter(ga, FilterConfig(advance=(0.1, 0.7, 0.2), motion="heading",
                                           motion_floor=0.01))
    route = random_walk(ga, 7, rng)
    ch, _ = _obs_seq(ga, route, rng)
    est = marg.sample(ga.bsd[route], rng)
    a = b = lf.first(em.node_loglik(est[0]))
    for j in range(1, est.size):
        o = Observation(heading_change=float(ch[j - 1]))
        a, _ = lf.advance(a, o, em.node_loglik(est[j]), em.pair_loglik(est[j - 1], est[j]))
        b, _ = lf.advance(b, o, em.node_loglik(est[j]))
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_choose_threshold_rule_and_reliability():
    # 10 routes x 3 steps; route i reaches confidence c_i at step 2, correct unless i = 9
    c = np.array([0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.97, 0.99, 0.995, 0.96])
    conf = np.stack([np.full(10, 0.1), c, c], axis=1)
    ok = np.ones((10, 3), bool)
    ok[9] = False
    lengths = np.full(10, 3)
    grid = (0.5, 0.9, 0.96, 0.97)
    ch = cf.choose_threshold(conf, ok, lengths, max_false_pct=0.0, at=2, grid=grid, z=0)
    # 0.5 and 0.9 localise route 9 wrongly; 0.96 too (0.96 >= 0.96); 0.97 does not
    assert ch["threshold"] == 0.97 and ch["met"]
    # 1 false in 10 (10 %) is within a 10 % bound taken as it is (z = 0) ...
    assert cf.choose_threshold(conf, ok, lengths, 10.0, 2, grid, z=0)["threshold"] == 0.5
    # ... but not with 84 % confidence (Wilson upper bound 23.4 %); 0 of 10: 9.1 % is
    ch = cf.choose_threshold(conf, ok, lengths, 10.0, 2, grid, z=1.0)
    assert ch["threshold"] == 0.97 and ch["met"]
    assert ch["table"][0]["false_upper"] == pytest.approx(23.39, abs=0.01)
    assert ch["table"][-1]["false_upper"] == pytest.approx(9.09, abs=0.01)
    first, corr = cf.first_localised(conf, ok, lengths, 0.97)
    assert first.tolist() == [0] * 6 + [2, 2, 2, 0] and corr.sum() == 3
    o = outcome(first, corr, bounds=(2,))
    assert o["within"]["2"]["pct"] == 30.0 and o["false"]["pct"] == 0.0
    # perfectly calibrated: confidence 0.8 and 80 % of steps right -> ECE 0
    conf = np.full((10, 1), 0.8)
    ok = np.array([True] * 8 + [False] * 2)[:, None]
    rel = cf.reliability(conf, ok, np.ones(10, int))
    assert rel["ece"] == pytest.approx(0.0)
    rel = cf.reliability(np.full((10, 1), 0.95), ok, np.ones(10, int))
    assert rel["ece"] == pytest.approx(0.15)


def test_simulated_motion_known_values():
    ga = street_grid(3, 3, seed=0)
    rng = np.random.default_rng(0)
    route = random_walk(ga, 12, rng)
    exact = mot.SimMotion(heading_noise_deg=0.0, odometry_noise_m=0.0)
    c = mot.simulate(ga, route[None, :], np.array([12]), exact, 12, seed=0)
    assert c.nodes[0].tolist() == route.tolist() and c.length[0] == 12
    d = np.hypot(*(ga.loc_xy[ga.node_location[route[1:]]] - ga.loc_xy[ga.node_location[route[:-1]]]).T)
    np.testing.assert_allclose(c.distance[0], d)
    ch = (ga.heading[route[1:]] - ga.heading[route[:-1]] + 180) % 360 - 180
    np.testing.assert_allclose(np.abs(c.heading_change[0]), np.abs(ch))
    skip = mot.SimMotion(advance=(0.0, 0.0, 1.0), heading_noise_deg=0.0, odometry_noise_m=0.0)
    c = mot.simulate(ga, route[None, :], np.array([12]), skip, 10, seed=0)
    assert c.length[0] == 6 and c.nodes[0, :6].tolist() == route[::2].tolist()
    assert (c.nodes[0, 6:] == -1).all() and np.isnan(c.distance[0, 5:]).all()
    np.testing.assert_allclose(c.distance[0, :5], d[0:10:2] + d[1:10:2])
    with pytest.raises(ConfigError, match="advance"):
        mot.SimMotion(advance=(0.5, 0.6, 0.0))
    with pytest.raises(ConfigError, match="unknown"):
        mot.preset_pair("nope")


def test_standard_presets_differ_in_every_motion_parameter():
    sim, filt = mot.preset_pair("standard")
    assert sim.advance != filt.advance
    assert sim.heading_noise_deg != filt.heading_sigma_deg and sim.heading_outlier_p > 0
    assert sim.odometry_noise_m != filt.distance_sigma_m and sim.odometry_scale_sd > 0


def test_odometry_without_positions_is_a_clear_error():
    ga = street_grid(2, 2)
    no_xy = GraphArrays(node_location=ga.node_location, bsd=ga.bsd, indptr=ga.indptr,
                        dst=ga.dst, turn=ga.turn, heading=ga.heading,
                        loc_xy=np.full(ga.loc_xy.shape, np.nan))
    with pytest.raises(InputError, match="hmm\\+odometry: uses odometry"):
        mot.check_odometry(no_xy, "hmm+odometry")
    mot.check_odometry(ga, "hmm+odometry")


def test_edge_filter_marginal_model_equals_edge_filter():
    """EdgeLikelihoodFilter (tables) steps like bsdpipe.hmm.EdgeFilter with the same model;
    with position BSDs given it scores against them."""
    from bsdpipe.localise.beyond.calibrated import EdgeLikelihoodFilter
    from bsdpipe.localise.beyond.edge import EdgeFilter, EdgeFilterConfig

    ga = street_grid(3, 3, seed=5)
    rng = np.random.default_rng(3)
    model = ObservationModel(BitConfusion(0.2, 0.25), BitConfusion(0.1, 0.2))
    cfg = EdgeFilterConfig(bin_m=2.5, distance_sigma_m=1.2, heading_sigma_deg=10,
                           motion_floor=0.02)
    lf = EdgeLikelihoodFilter(ga, cfg)
    em = _steps_like_reference(ga, model, EdgeFilter(ga, model, cfg), lf, 6, rng,
                               no_reset=False)
    # position BSDs: with every position scored as BSD 0, an estimate of 0 is likeliest
    # everywhere: the first posterior is uniform
    flat = EdgeLikelihoodFilter(ga, cfg, np.zeros(lf.S, np.uint8))
    np.testing.assert_allclose(flat.first(em.node_loglik(0)), 1.0 / lf.S)
    with pytest.raises(InputError, match="position BSDs"):
        EdgeLikelihoodFilter(ga, cfg, np.zeros(3, np.uint8))


def test_compass_readings_have_their_own_stream_and_stated_noise():
    ga = street_grid(4, 4, seed=1)
    rng = np.random.default_rng(2)
    routes = np.stack([random_walk(ga, 30, rng) for _ in range(200)])
    lens = np.full(200, 30)
    quiet = mot.SimMotion(compass_noise_deg=0.0, compass_bias_deg=0.0)
    noisy = mot.SimMotion(compass_noise_deg=15.0, compass_bias_deg=5.0)
    a = mot.simulate(ga, routes, lens, quiet, 30, seed=4)
    b = mot.simulate(ga, routes, lens, noisy, 30, seed=4)
    # the other sensors do not depend on the compass settings
    for f in ("nodes", "heading_change", "distance", "advanced", "signs"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    h = ga.heading[a.nodes]
    np.testing.assert_allclose(a.compass, h % 360.0, atol=1e-9)
    err = (b.compass - h + 180.0) % 360.0 - 180.0
    bias = err.mean(1, keepdims=True)
    # the per-route bias (sd 5) and the per-capture noise (sd 15), within sampling error
    assert 4.0 < bias.std() < 6.0
    assert 14.0 < (err - bias).std() < 16.0


def test_compass_scores_states_by_their_heading():
    ga = street_grid(3, 3, seed=0)
    cfg = mot.FILTER_PRESETS["standard"].filter_config("heading", odometry=False)
    lf = LikelihoodFilter(ga, cfg, compass_sigma_deg=10.0)
    plain = LikelihoodFilter(ga, cfg)
    ll = np.zeros(16)
    reading = float(ga.heading[0])
    a = lf.first(ll, reading)
    d = np.abs((ga.heading[lf.node_of_state] - reading + 180.0) % 360.0 - 180.0)
    fresh = np.arange(lf.S) >= lf.E
    w = np.exp(-0.5 * (d / 10.0) ** 2) * fresh
    np.testing.assert_allclose(a, w / w.sum(), atol=1e-12)
    # no reading: the filter without a compass
    np.testing.assert_allclose(lf.first(ll), plain.first(ll), atol=1e-15)
    # a street grid's headings are multiples of 90 deg: opposite directions get no mass
    assert a[fresh & (d > 150)].sum() < 1e-20
    # advance: the compass multiplies the compass-free step
    obs = Observation(heading_change=0.0)
    b_plain, _ = plain.advance(a, obs, ll)
    b, _ = lf.advance(a, obs, ll, None, reading)
    wb = b_plain * np.exp(-0.5 * (d / 10.0) ** 2)
    np.testing.assert_allclose(b, wb / wb.sum(), atol=1e-12)


def test_compass_method_off_location_is_a_clear_error():
    from bsdpipe.evaluate.robust import RobustConfig

    with pytest.raises(ConfigError, match="compass"):
        RobustConfig(capture="off", methods=("hmm+odometry+compass",))
    RobustConfig(capture="on", methods=("hmm+odometry+compass",))
