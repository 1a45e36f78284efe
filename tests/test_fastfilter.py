"""Fast (sparse, numba) forward filter against the dense filter of localise/beyond/hmm."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import random_walk, street_grid

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond.fastfilter import (
    Capture,
    CodeEmission,
    CompassModel,
    FastFilter,
    FastFilterConfig,
    HeadingChangeModel,
    OdometryModel,
    TurnClassModel,
    fast_filter_for,
)
from bsdpipe.localise.beyond.hmm import (
    FilterConfig,
    ForwardFilter,
    Observation,
    observations_from_route,
)
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.store.graph_io import load_graph_arrays

CASES = [  # (motion, advance, odometry sigma, motion floor, transition)
    ("signed", (0.0, 1.0, 0.0), 0.0, 0.0, "uniform"),
    ("heading", (0.0, 1.0, 0.0), 0.0, 0.0, "uniform"),
    ("turn", (0.1, 0.7, 0.2), 0.0, 0.0, "uniform"),
    ("signed", (0.1, 0.8, 0.1), 0.0, 0.02, "paths"),
    ("heading", (0.1, 0.6, 0.3), 4.0, 0.05, "uniform"),
    ("none", (0.0, 1.0, 0.0), 3.0, 0.0, "uniform"),
]


def _sequence(ga, model, rng, n=18):
    route = random_walk(ga, n, rng)
    est = model.sample(ga.bsd[route], rng)
    obs = observations_from_route(ga, route, est, 5.0, rng)
    for o in obs[1:]:
        o.distance_m = 10.0 + rng.normal(0, 1.0)
    return route, obs


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_unpruned_posterior_equals_dense(case, seed):
    motion, adv, sd, floor, trans = case
    ga = street_grid(4, 3, seed=seed)
    model = ObservationModel.symmetric(0.8, 0.7)
    fc = FilterConfig(advance=adv, motion=motion, distance_sigma_m=sd, motion_floor=floor,
                      transition=trans)
    dense = ForwardFilter(ga, model, fc)
    fast = FastFilter(ga, model, FastFilterConfig.from_filter_config(fc, prune_mass=0.0,
                                                                      viterbi_beam_nats=np.inf))
    rng = np.random.default_rng(seed)
    _, obs = _sequence(ga, model, rng)
    a, b = dense.initial(obs[0]), fast.initial(obs[0])
    np.testing.assert_allclose(fast.dense(b), a, atol=1e-12)
    for o in obs[1:]:
        a, la = dense.step(a, o)
        b, lb = fast.step(b, o)
        if not np.isfinite(la):
            assert not np.isfinite(lb)
            a, b = dense.initial(o), fast.initial(o)
            continue
        assert abs(la - lb) < 1e-9
        np.testing.assert_allclose(fast.dense(b), a, atol=1e-9)
        np.testing.assert_allclose(fast.node_posterior(b), dense.node_posterior(a), atol=1e-9)
        bd, bf = dense.best(a), fast.best(b)
        assert bd[:2] == bf[:2]
        assert abs(bd[2] - bf[2]) < 1e-9
    # the whole run (confidence, localised) and the Viterbi margins
    td, tf = dense.run(obs), fast.run(obs)
    np.testing.assert_allclose(tf.confidence, td.confidence, atol=1e-9)
    assert np.array_equal(tf.location, td.location)
    md, mf = [], []
    pd, pf = dense.viterbi_paths(obs, md), fast.viterbi_paths(obs, mf)
    np.testing.assert_allclose(mf, md, atol=1e-9)
    # the same paths, exactly tied ones (hard turn filters) included: same sums, same ties
    assert all(np.array_equal(x, y) for x, y in zip(pd, pf))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pruned_keeps_argmax_and_discards_at_most_eps(seed):
    ga = street_grid(5, 4, seed=seed)
    model = ObservationModel.symmetric(0.75)
    fc = FilterConfig(motion="heading", heading_sigma_deg=10.0)
    eps = 1e-6
    dense = ForwardFilter(ga, model, fc)
    fast = fast_filter_for(ga, model, fc, prune_mass=eps)
    rng = np.random.default_rng(10 + seed)
    _, obs = _sequence(ga, model, rng, n=25)
    a, b = dense.initial(obs[0]), fast.initial(obs[0])
    smaller = ties = 0
    for o in obs[1:]:
        a, _ = dense.step(a, o)
        b, _ = fast.step(b, o)
        assert b.pruned <= eps
        # same best location (a location tied with it within the pruning error may win)
        pl = dense.location_posterior(a)
        fl = fast.best(b)[1]
        top2 = np.sort(pl)[-2:]
        if top2[1] - top2[0] > 1e-5:
            assert fl == dense.best(a)[1]
        else:
            assert pl[fl] >= top2[1] - 1e-5
            ties += 1
        assert abs(dense.best(a)[2] - fast.best(b)[2]) < 1e-4
        # every dropped state is light, every kept one matches the dense mass closely
        kept = fast.dense(b)
        np.testing.assert_allclose(kept[b.idx], a[b.idx], rtol=1e-4, atol=1e-12)
        smaller += b.n_states < np.count_nonzero(a)
    assert smaller > 0  # pruning really dropped states
    assert ties < len(obs) // 2


def test_compass_model_weights_headings():
    ga = street_grid(3, 3, seed=4)
    model = ObservationModel.symmetric(0.75)
    ff = FastFilter(ga, model, FastFilterConfig(compass=CompassModel(10.0)))
    b = ff.initial(Capture(bsd=int(ga.bsd[0]), compass_deg=float(ga.heading[0])))
    post = ff.node_posterior(b)
    from bsdpipe.core.geo import wrap_signed_deg

    far = np.abs(wrap_signed_deg(ga.heading - ga.heading[0])) > 60
    assert post[far].sum() < 1e-6  # headings 90 deg away from the reading: ~exp(-40)
    # no reading: the compass model is ignored
    b2 = ff.initial(Capture(bsd=int(ga.bsd[0])))
    assert ff.node_posterior(b2)[far].sum() > 0.3
    assert HeadingChangeModel.from_compass(10.0).sigma_deg == pytest.approx(14.142, rel=1e-3)


def test_code_emission_extra_bit_sharpens_posterior():
    ga = street_grid(4, 4, seed=5)
    model = ObservationModel.symmetric(0.75)
    extra = (np.arange(ga.n_nodes) // 7 % 2).astype(np.int64)
    codes = ga.bsd.astype(np.int64) | extra << 4
    t2 = np.array([[0.9, 0.1], [0.1, 0.9]])
    em = CodeEmission(codes, np.kron(t2, model.likelihood_table()))
    cfg = FastFilterConfig(heading=HeadingChangeModel(10.0))
    base, rich = FastFilter(ga, model, cfg), FastFilter(ga, model, cfg, emission=em)
    rng = np.random.default_rng(3)
    route, obs = _sequence(ga, model, rng, n=12)
    robs = [Observation(bsd=int(o.bsd) | int(extra[v]) << 4, heading_change=o.heading_change)
            for o, v in zip(obs, route)]
    tb, tr = base.run(obs), rich.run(robs)
    true_loc = ga.node_location[route]
    # the extra (correctly observed) bit can only help: mean confidence in the truth grows
    pb = np.array([base.location_posterior(base.initial(obs[0]))[true_loc[0]]])
    pr = np.array([rich.location_posterior(rich.initial(robs[0]))[true_loc[0]]])
    assert pr[0] > pb[0]
    assert tr.confidence.mean() >= tb.confidence.mean() - 1e-9
    with pytest.raises(InputError, match="outside"):
        rich.initial(Observation(bsd=40))


def test_odometry_sigma_and_bad_config():
    assert OdometryModel(3.0, 0.1).sigma(40.0) == pytest.approx(5.0)
    with pytest.raises(ConfigError):
        FastFilterConfig(prune_mass=1.5)
    with pytest.raises(ConfigError):
        TurnClassModel("sideways")
    with pytest.raises(ConfigError):
        CompassModel(0.0)
    ga = street_grid(3, 3, seed=0)
    with pytest.raises(InputError, match="ObservationModel"):
        FastFilter(ga, None)
    ff = FastFilter(ga, ObservationModel.symmetric(0.75),
                    FastFilterConfig(heading=HeadingChangeModel(10.0)))
    b = ff.initial(Observation(bsd=0))
    with pytest.raises(InputError, match="heading change"):
        ff.step(b, Observation(bsd=0))
    # the odometry floor reaches the fast engine's odometry model (never ignored)
    fc = FastFilterConfig.from_filter_config(FilterConfig(distance_sigma_m=1.0,
                                                          distance_floor=0.01))
    assert fc.odometry.floor == 0.01
    with pytest.raises(ConfigError, match="odometry model: floor"):
        OdometryModel(1.0, floor=1.0)
    with pytest.raises(ConfigError, match="distance_floor"):
        FilterConfig(distance_sigma_m=1.0, distance_floor=1.0)


def test_q1_route_on_real_london_localises_and_matches_dense(london_small):
    """Real clipped London: exact observations localise the true node; fast == dense."""
    ga = load_graph_arrays(london_small)
    model = ObservationModel.symmetric(0.95)
    fc = FilterConfig(motion="heading", heading_sigma_deg=10.0)
    dense = ForwardFilter(ga, model, fc)
    fast = fast_filter_for(ga, model, fc, prune_mass=1e-9)
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(5):
        route = random_walk(ga, 30, rng)
        obs = observations_from_route(ga, route, ga.bsd[route], 2.0, rng)
        td, tf = dense.run(obs), fast.run(obs)
        assert np.array_equal(td.location, tf.location)
        np.testing.assert_allclose(tf.confidence, td.confidence, atol=1e-6)
        hits += int(tf.location[-1] == ga.node_location[route[-1]])
    assert hits >= 4


def test_disc_prior_starts_on_fewer_states():
    from bsdpipe.localise.beyond.fastfilter import disc_prior

    ga = street_grid(5, 5, seed=6)
    model = ObservationModel.symmetric(0.75)
    ff = FastFilter(ga, model, FastFilterConfig(heading=HeadingChangeModel(10.0)))
    c = ga.loc_xy[ga.node_location[0]]
    p = disc_prior(ga, c, 30.0)
    b = ff.initial(Observation(bsd=int(ga.bsd[0])), prior=p)
    assert b.n_states < ga.n_nodes // 4
    far = np.hypot(*(ga.loc_xy[ga.node_location] - c).T) > 30.0
    assert ff.node_posterior(b)[far].sum() == 0.0
    with pytest.raises(InputError, match="no node within"):
        disc_prior(ga, (1e6, 1e6), 10.0)
