"""The fast engine with a learned error model (``localise/beyond/fastcalibrated``) against its
test reference, the dense calibrated filters (``localise/beyond/calibrated``), and against
brute-force enumeration: hand-made street grids and a clip of real London."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import random_walk, street_grid
from test_robust import _brute_force_markov, _obs_seq

from bsdpipe.core.config import ExtendedConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond import calibrated as ref
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import fastcalibrated as fc
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.edge import EdgeFilterConfig
from bsdpipe.localise.beyond.fastfilter import Capture
from bsdpipe.localise.beyond.hmm import FilterConfig, Observation
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel
from bsdpipe.store.graph_io import load_graph_arrays

# one worker compiles the fast filter kernels both modules use (conftest: groups under xdist)
pytestmark = pytest.mark.xdist_group("kernels-filter")

MK = cal.MarkovErrors(junction=((0.15, 0.5), (0.25, 0.6)), gap=((0.1, 0.45), (0.2, 0.5)))
CONF = ObservationModel(BitConfusion(0.15, 0.25), BitConfusion(0.1, 0.2))


class FineLikelihoodFilter(ref.LikelihoodFilter):
    """The dense reference with its heading / distance tables finer than the default
    1/8 deg and 1 mm, so that it computes the unquantised model the fast engine computes."""

    _HQ = 1000
    _DQ = 100000


class FineEdgeLikelihoodFilter(ref.EdgeLikelihoodFilter):
    _HQ = 1000
    _DQ = 100000


def test_fast_markov_filter_equals_brute_force():
    """The pair emission: the node posterior after every walk is enumerated."""
    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(2)
    em = cal.ErrorModel(CONF, MK)
    ff = fc.likelihood_filter(ga, em, FilterConfig(advance=(0.0, 1.0, 0.0), motion="none"),
                              prune_mass=0.0)
    route = random_walk(ga, 5, rng)
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([5]), em.confusion, MK, 3)[0]
    b = ff.initial(Observation(bsd=int(est[0])))
    for j in range(1, est.size):
        b, _ = ff.step(b, Observation(bsd=int(est[j])), Observation(bsd=int(est[j - 1])))
    np.testing.assert_allclose(ff.node_posterior(b), _brute_force_markov(ga, em, est),
                               atol=1e-10)


@pytest.mark.parametrize("markov,odometry,compass,temperature", [
    (False, False, False, 1.0), (True, False, False, 1.0), (True, True, False, 1.4),
    (True, True, True, 2.0), (False, True, True, 0.7)])
def test_fast_steps_like_dense_reference(markov, odometry, compass, temperature):
    """Every step's posterior over the same states equals the dense reference's (advance
    0 / 1 / 2, heading and odometry floors, compass, tempered Markov pair table)."""
    ga = street_grid(3, 3, seed=4)
    rng = np.random.default_rng(5)
    em = cal.ErrorModel(CONF, MK if markov else None, temperature)
    cfg = FilterConfig(advance=(0.05, 0.9, 0.05), motion="heading", heading_sigma_deg=10,
                       motion_floor=0.02, distance_sigma_m=2.0 if odometry else 0.0,
                       distance_floor=0.01 if odometry else 0.0)
    csig = 20.0 if compass else 0.0
    dense = FineLikelihoodFilter(ga, cfg, compass_sigma_deg=csig)
    fast = fc.likelihood_filter(ga, em, cfg, csig, prune_mass=0.0)
    route = random_walk(ga, 9, rng)
    ch, d = _obs_seq(ga, route, rng)
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([9]), CONF, MK, 11)[0]
    cmp = ga.heading[route] + rng.normal(0, 15, route.size)
    c0 = float(cmp[0]) if compass else None
    a = dense.first(em.node_loglik(est[0]), c0)
    prev = Capture(bsd=int(est[0]), compass_deg=c0)
    b = fast.initial(prev)
    np.testing.assert_allclose(fast.dense(b), a, atol=1e-12)
    for j in range(1, route.size):
        cj = float(cmp[j]) if compass else None
        o = Capture(bsd=int(est[j]), heading_change=float(ch[j - 1]),
                    distance_m=float(d[j - 1]) if odometry else None, compass_deg=cj)
        pt = em.pair_loglik(est[j - 1], est[j]) if markov else None
        a, reset = dense.advance(a, o, em.node_loglik(est[j]), pt, cj)
        b, lz = fast.step(b, o, prev)
        assert not reset and np.isfinite(lz)
        np.testing.assert_allclose(fast.dense(b), a, rtol=1e-3, atol=1e-9)
        assert fast.best(b)[:2] == dense.best(a)[:2]
        prev = o


@pytest.mark.parametrize("field", [False, True])
def test_fast_edge_filter_with_pair_like_dense_reference(field):
    """Positions along the edges, scored against the nearest node's BSD or a per-position
    field, with the Markov pair table: the fast engine's posterior is the reference's."""
    ga = street_grid(3, 3, seed=2)
    rng = np.random.default_rng(8)
    em = cal.ErrorModel(CONF, MK, 1.4)
    ecfg = EdgeFilterConfig(bin_m=2.5, distance_sigma_m=1.2, heading_sigma_deg=10,
                            motion_floor=0.02)
    dense = FineEdgeLikelihoodFilter(ga, ecfg)
    bsd = rng.integers(0, 16, dense.S).astype(np.uint8) if field else None
    if field:
        dense = FineEdgeLikelihoodFilter(ga, ecfg, bsd)
    fast = fc.edge_likelihood_filter(ga, em, ecfg, bsd, prune_mass=0.0)
    route = random_walk(ga, 7, rng)
    ch, d = _obs_seq(ga, route, rng)
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([7]), CONF, MK, 4)[0]
    a = dense.first(em.node_loglik(est[0]))
    prev = Observation(bsd=int(est[0]))
    b = fast.initial(prev)
    np.testing.assert_allclose(fast.dense(b), a, atol=1e-12)
    for j in range(1, route.size):
        o = Observation(bsd=int(est[j]), heading_change=float(ch[j - 1]),
                        distance_m=float(d[j - 1]))
        a, _ = dense.advance(a, o, em.node_loglik(est[j]), em.pair_loglik(est[j - 1], est[j]))
        b, _ = fast.step(b, o, prev)
        np.testing.assert_allclose(fast.dense(b), a, rtol=1e-3, atol=1e-9)
        prev = o
    with pytest.raises(InputError, match="position codes"):
        fc.edge_likelihood_filter(ga, em, ecfg, np.zeros(3, np.uint8))


def test_fast_runs_like_dense_reference_on_real_london(london_small):
    """Simulated Markov-correlated estimates on routes of a real map, the robust driver's
    filter (``hmm+odometry``, standard filter motion): per step the same best location on
    every route and the same confidence (the dense reference's tables are quantised to 1/8
    deg and 1 mm; the fast engine prunes 1e-9 of the mass per step)."""
    from bsdpipe.evaluate.inputs import draw_test_routes

    ga = load_graph_arrays(london_small)
    sim, fm = mot.preset_pair("standard")
    routes = draw_test_routes(ga, 12, 32, 3)
    caps = mot.simulate(ga, routes.nodes, routes.length, sim, 20, 3)
    true = np.where(caps.nodes >= 0, ga.bsd[np.clip(caps.nodes, 0, None)], 0).astype(np.uint8)
    est = cal.simulate_markov(true, caps.length, CONF, MK, 9).astype(np.uint8)
    em = cal.ErrorModel(CONF, MK, 1.4)
    cfg = fm.filter_config("heading", True, 0.0)
    dense = ref.run_filter(ref.LikelihoodFilter(ga, cfg), em, caps, est, True)
    fast = fc.run_filter(fc.likelihood_filter(ga, em, cfg), caps, est, True)
    valid = caps.nodes >= 0
    assert (fast.location[valid] == dense.location[valid]).mean() >= 0.99
    np.testing.assert_allclose(fast.conf[valid], dense.conf[valid], atol=2e-2)
    ok_d = ref.correct_locations(ga, dense.location, caps, 0.0)
    ok_f = fc.correct_locations(ga, fast.location, caps, 0.0)
    assert abs(int(ok_d.sum()) - int(ok_f.sum())) <= 2


def test_viterbi_with_pair_emission_is_a_clear_error():
    ga = street_grid(2, 2, seed=1)
    ff = fc.likelihood_filter(ga, cal.ErrorModel(CONF, MK),
                              FilterConfig(advance=(0.0, 1.0, 0.0), motion="heading"))
    obs = [Observation(bsd=1), Observation(bsd=2, heading_change=0.0)]
    with pytest.raises(InputError, match="pair emission"):
        ff.viterbi_paths(obs)


def test_dense_filter_engine_is_the_reference_not_an_engine():
    with pytest.raises(ConfigError, match="test reference"):
        ExtendedConfig(filter_engine="dense")
    assert ExtendedConfig().filter_engine == "fast"
