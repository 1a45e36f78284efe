"""Error models for classifier errors correlated along a route: the per-bit error chain that
knows the previous true bit (``calibration.BitChainErrors``) and the mixture of such chains
over classes of routes (``errormix``), on hand-made street grids whose answers are enumerated."""

from __future__ import annotations

import numpy as np
import pytest
from extended_helpers import random_walk, street_grid, walk_likelihood

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import errormix
from bsdpipe.localise.beyond import fastcalibrated as fc
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.fastfilter import Capture
from bsdpipe.localise.beyond.hmm import FilterConfig
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel

# one worker compiles the fast filter kernels both modules use (conftest: groups under xdist)
pytestmark = pytest.mark.xdist_group("kernels-filter")

CONF = ObservationModel(BitConfusion(0.15, 0.25), BitConfusion(0.1, 0.2))


def _chain(seed: int, lo: float = 0.05, hi: float = 0.7) -> cal.BitChainErrors:
    p = np.random.default_rng(seed).uniform(lo, hi, (4, 2, 2, 2))
    return cal.BitChainErrors(tuple(tuple(tuple(tuple(float(x) for x in r) for r in m)
                                          for m in b) for b in p))


def _walks(ga, n_routes, n, seed):
    rng = np.random.default_rng(seed)
    return np.stack([ga.bsd[random_walk(ga, n, rng, simple=False)] for _ in range(n_routes)])


def _brute_force(ga, em, est):
    """Unnormalised P(estimates, last node) by enumerating every walk (advance 1, no
    immediate reversal, uniform choice among the allowed successors, uniform start)."""
    conf = em.confusion.likelihood_table()  # [true, est]
    mk = em.markov

    def p_est(e, t, e_prev, t_prev):
        p = 1.0
        for bit in range(4):
            pe = mk.bit_table(bit)[(t >> bit) & 1, (t_prev >> bit) & 1,
                                   ((e_prev ^ t_prev) >> bit) & 1]
            p *= pe if ((e ^ t) >> bit) & 1 else 1 - pe
        return p

    return walk_likelihood(ga, est, lambda t, e: conf[t, e], p_est)


FC = FilterConfig(advance=(0.0, 1.0, 0.0), motion="none")


def _enumerated(ga, codes, est, first, p_est, by_step=True):
    """The node posterior after the walk by enumerating every walk, the nodes scored by their
    wide ``codes`` (``walk_likelihood``'s ``first`` and ``p_est``)."""
    import copy

    wide = copy.copy(ga)
    object.__setattr__(wide, "bsd", codes)
    bf = walk_likelihood(wide, est, first, p_est, by_step=by_step)
    return bf / bf.sum()


def test_bit_chain_filter_equals_brute_force():
    """The pair table of the per-bit chain (previous true bit included) scores every move
    exactly: the node posterior after the walk is the enumerated one."""
    ga = street_grid(2, 3, seed=7)
    em = cal.ErrorModel(CONF, _chain(1))
    ff = fc.likelihood_filter(ga, em, FC, prune_mass=0.0)
    route = random_walk(ga, 5, np.random.default_rng(2))
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([5]), CONF, em.markov, 3)[0]
    b = ff.initial(Capture(bsd=int(est[0])))
    for j in range(1, est.size):
        b, _ = ff.step(b, Capture(bsd=int(est[j])), Capture(bsd=int(est[j - 1])))
    bf = _brute_force(ga, em, est)
    np.testing.assert_allclose(ff.node_posterior(b), bf / bf.sum(), atol=1e-10)


@pytest.mark.parametrize("layer_chained", [False, True])
def test_factor_chain_emission_equals_brute_force(layer_chained):
    """A code of the BSD and a 1-bit map layer (the city-scale filter's): the BSD's error
    chain scores it per move from the codes' low 4 bits; the layer by its own chain or its
    per-capture table; every factor tempered (T = 1.6). The node posterior after the walk is
    the enumerated one."""
    from bsdpipe.localise.beyond.factorchain import ChainFactorEmission, FactorChain
    from bsdpipe.localise.beyond.fastfilter import FastFilter, FastFilterConfig

    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(4)
    layer = rng.integers(0, 2, ga.n_nodes)
    lt = np.array([[0.8, 0.2], [0.3, 0.7]])
    bc, T = _chain(5), 1.6
    lc = FactorChain(1, ((((0.1, 0.6), (0.3, 0.5)), ((0.2, 0.7), (0.15, 0.4))),))
    codes = ga.bsd.astype(np.int64) | (layer << 4)
    chains = [FactorChain(4, bc.p), lc if layer_chained else None]
    em = ChainFactorEmission(codes, [CONF.likelihood_table(), lt], chains, T)
    ff = FastFilter(ga, None, FastFilterConfig.from_filter_config(FC, 0.0), emission=em)
    route = random_walk(ga, 5, np.random.default_rng(2))
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([5]), CONF, bc, 3)[0]
    est = est.astype(np.int64) | (rng.integers(0, 2, est.size) << 4)
    b = ff.initial(Capture(bsd=int(est[0])))
    for j in range(1, est.size):
        b, _ = ff.step(b, Capture(bsd=int(est[j])), Capture(bsd=int(est[j - 1])))
    conf = CONF.likelihood_table()

    def p_est(e, t, e_prev, t_prev):
        p = 1.0
        for bit in range(5):
            tab = bc.bit_table(bit) if bit < 4 else np.asarray(lc.p[0])
            pe = tab[(t >> bit) & 1, (t_prev >> bit) & 1, ((e_prev ^ t_prev) >> bit) & 1]
            p *= pe if ((e ^ t) >> bit) & 1 else 1 - pe
        if not layer_chained:
            p = p / (pe if ((e ^ t) >> 4) & 1 else 1 - pe) * lt[t >> 4, e >> 4]
        return p ** (1 / T)

    np.testing.assert_allclose(ff.node_posterior(b), _enumerated(
        ga, codes, est, lambda t, e: (conf[t & 15, e & 15] * lt[t >> 4, e >> 4]) ** (1 / T),
        p_est, by_step=False), atol=1e-10)


@pytest.mark.parametrize("layer_chained", [False, True])
def test_soft_bsd_likelihoods_replace_the_bsd_factor(layer_chained):
    """A capture's soft BSD likelihood (16,) takes the BSD factor's place (tempered like the
    tables, T = 1.6) beside a 1-bit layer scored by its table or its chain; the node
    posterior after the walk is the enumerated one. A chained BSD factor refuses it."""
    from bsdpipe.localise.beyond.factorchain import ChainFactorEmission, FactorChain
    from bsdpipe.localise.beyond.fastfilter import FactorEmission, FastFilter, FastFilterConfig

    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(4)
    layer = rng.integers(0, 2, ga.n_nodes)
    lt = np.array([[0.8, 0.2], [0.3, 0.7]])
    lc = FactorChain(1, ((((0.1, 0.6), (0.3, 0.5)), ((0.2, 0.7), (0.15, 0.4))),))
    T = 1.6
    codes = ga.bsd.astype(np.int64) | (layer << 4)
    tables = [CONF.likelihood_table(), lt]
    if layer_chained:
        em = ChainFactorEmission(codes, tables, [None, lc], T)
    else:
        em = FactorEmission(codes, [t ** (1 / T) for t in tables])
        em.soft_power = 1 / T
    ff = FastFilter(ga, None, FastFilterConfig.from_filter_config(FC, 0.0), emission=em)
    route = random_walk(ga, 5, np.random.default_rng(2))
    est = rng.integers(0, 32, route.size)
    soft = rng.uniform(0.05, 1.0, (route.size, 16))
    caps = [Capture(bsd=int(e), bsd_lik=v) for e, v in zip(est, soft, strict=True)]
    b = ff.initial(caps[0])
    for j in range(1, est.size):
        b, _ = ff.step(b, caps[j], caps[j - 1])

    def first(t, e):
        return (soft[0, t & 15] * lt[t >> 4, e >> 4]) ** (1 / T)

    def p_est(k, e, t, e_prev, t_prev):
        pl = np.asarray(lc.p[0])[t >> 4, t_prev >> 4, (e_prev ^ t_prev) >> 4]
        lay = (pl if (e ^ t) >> 4 else 1 - pl) if layer_chained else lt[t >> 4, e >> 4]
        return (soft[k, t & 15] * lay) ** (1 / T)

    np.testing.assert_allclose(ff.node_posterior(b), _enumerated(ga, codes, est, first, p_est),
                               atol=1e-10)
    with pytest.raises(InputError, match="soft BSD"):
        ChainFactorEmission(codes, tables, [FactorChain(4, _chain(5).p), None], T).pair_rest(
            caps[1])


@pytest.mark.parametrize("layer_chained", [False, True])
def test_confidence_binned_layer_equals_brute_force(layer_chained):
    """A 1-bit layer scored with each capture's confidence bin (3 bins) beside the BSD's
    confusion: per capture by its table P(estimate | true, bin), or by its chain counted per
    bin; every factor tempered (T = 1.6). The node posterior after the
    walk is the enumerated one; a binned table without the capture's bins is refused."""
    from bsdpipe.localise.beyond.factorchain import ChainFactorEmission, FactorChain
    from bsdpipe.localise.beyond.fastfilter import FactorEmission, FastFilter, FastFilterConfig

    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(6)
    layer = rng.integers(0, 2, ga.n_nodes)
    lt = rng.uniform(0.1, 1.0, (3, 2, 2))
    lt /= lt.sum(2, keepdims=True)  # [bin, true, estimate]: P(estimate | true, bin)
    pb = rng.uniform(0.1, 0.9, (3, 1, 2, 2, 2))
    lc = FactorChain(1, tuple(tuple(tuple(tuple(tuple(float(x) for x in r) for r in m)
                                          for m in bit) for bit in b) for b in pb), bins=3)
    T = 1.6
    codes = ga.bsd.astype(np.int64) | (layer << 4)
    conf = CONF.likelihood_table()
    if layer_chained:
        em = ChainFactorEmission(codes, [conf, lt], [None, lc], T)
    else:
        em = FactorEmission(codes, [conf ** (1 / T), lt ** (1 / T)])
    ff = FastFilter(ga, None, FastFilterConfig.from_filter_config(FC, 0.0), emission=em)
    route = random_walk(ga, 5, np.random.default_rng(2))
    est = rng.integers(0, 32, route.size)
    cb = rng.integers(0, 3, route.size)
    caps = [Capture(bsd=int(e), factor_bins=(0, int(c))) for e, c in zip(est, cb, strict=True)]
    b = ff.initial(caps[0])
    for j in range(1, est.size):
        b, _ = ff.step(b, caps[j], caps[j - 1])

    def first(t, e):
        return (conf[t & 15, e & 15] * lt[cb[0], t >> 4, e >> 4]) ** (1 / T)

    def p_est(k, e, t, e_prev, t_prev):
        if layer_chained:
            pl = pb[cb[k], 0, t >> 4, t_prev >> 4, (e_prev ^ t_prev) >> 4]
            lay = pl if (e ^ t) >> 4 else 1 - pl
        else:
            lay = lt[cb[k], t >> 4, e >> 4]
        return (conf[t & 15, e & 15] * lay) ** (1 / T)

    np.testing.assert_allclose(ff.node_posterior(b), _enumerated(ga, codes, est, first, p_est),
                               atol=1e-10)
    with pytest.raises(InputError, match="confidence bin"):
        ff.initial(Capture(bsd=int(est[0])))


def test_confidence_bins_are_counted_per_bin():
    """The per-bin chain and the binned table from hand-counted captures; the bins cut the
    tuning captures' confidence into equal counts."""
    import polars as pl

    from bsdpipe.evaluate.estimated_routes import binned_confusion, confidence_bins
    from bsdpipe.localise.beyond.factorchain import fit_factor_chain

    true = np.array([[0, 0, 1, 1]])
    est = np.array([[1, 1, 1, 0]])  # errors 1 1 0 1
    cbin = np.array([[0, 1, 1, 0]])
    ch = fit_factor_chain(true, est, 1, smoothing=0.5, conf_bin=cbin, bins=2)
    assert ch.bins == 2 and np.asarray(ch.p).shape == (2, 1, 2, 2, 2)
    # bin 1 at t: (true 0, prev true 0, prev err 1) -> err 1; (1, 0, 1) -> err 0
    assert ch.p[1][0][0][0][1] == pytest.approx(0.75)
    assert ch.p[1][0][1][0][1] == pytest.approx(0.25)
    # bin 0 at t: (1, 1, 0) -> err 1; unseen cells stay at 1/2
    assert ch.p[0][0][1][1][0] == pytest.approx(0.75)
    assert ch.p[0][0][0][0][0] == pytest.approx(0.5)
    one = fit_factor_chain(true, est, 1, smoothing=0.5)
    np.testing.assert_allclose(fit_factor_chain(true, est, 1, smoothing=0.5, conf_bin=0 * cbin,
                                                bins=1).log_pair_table(), one.log_pair_table())
    tab = binned_confusion(true, est, cbin, 1, 2, smoothing=0.0)
    np.testing.assert_allclose(tab.sum(2), np.ones((2, 2)))
    # (true 0, bin 0): estimate 1; (true 1, bin 0): estimate 0; (true 1, bin 1): estimate 1
    np.testing.assert_array_equal(tab[0], [[0, 1], [1, 0]])
    np.testing.assert_array_equal(tab[1], [[0, 1], [0, 1]])
    df = pl.DataFrame({"route_set": ["tune"] * 4 + ["test"] * 2, "route": [0, 0, 0, 0, 0, 0],
                       "step": [0, 1, 2, 3, 0, 1], "tree_p": [0.6, 0.9, 0.7, 0.95, 0.5, 0.99]})
    bins, edges = confidence_bins(df, [("tree", None, 1), ("open", None, 2)],
                                  {"tune": (1, 4), "test": (1, 2)}, 2)
    assert list(edges) == ["tree"] and edges["tree"] == [0.8]
    np.testing.assert_array_equal(bins["tune"]["tree"], [[0, 1, 0, 1]])
    np.testing.assert_array_equal(bins["test"]["tree"], [[0, 1]])


@pytest.mark.parametrize("layer_chained", [False, True])
def test_graded_likelihoods_score_the_nodes_graded_codes(layer_chained):
    """A soft-only first factor of 8 bits (the graded BSD: no table, every capture's
    likelihood over its 256 values) beside a 1-bit layer, the likelihood computed only at
    the codes the nodes have (compact): the node posterior after the walk is the enumerated
    one, and a capture without its likelihood is refused."""
    from bsdpipe.localise.beyond.factorchain import ChainFactorEmission, FactorChain
    from bsdpipe.localise.beyond.fastfilter import FactorEmission, FastFilter, FastFilterConfig

    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(8)
    graded = rng.integers(0, 256, ga.n_nodes)
    layer = rng.integers(0, 2, ga.n_nodes)
    lt = np.array([[0.8, 0.2], [0.3, 0.7]])
    lc = FactorChain(1, ((((0.1, 0.6), (0.3, 0.5)), ((0.2, 0.7), (0.15, 0.4))),))
    T = 1.6
    codes = graded.astype(np.int64) | (layer << 8)
    kw = {"soft_bits": 8, "compact": True}
    if layer_chained:
        em = ChainFactorEmission(codes, [None, lt], [None, lc], T, **kw)
    else:
        em = FactorEmission(codes, [None, lt ** (1 / T)], **kw)
        em.soft_power = 1 / T
    assert em.lik_index.max() < np.unique(codes).size
    ff = FastFilter(ga, None, FastFilterConfig.from_filter_config(FC, 0.0), emission=em)
    route = random_walk(ga, 5, np.random.default_rng(2))
    est = rng.integers(0, 2, route.size) << 8
    soft = rng.uniform(0.05, 1.0, (route.size, 256))
    caps = [Capture(bsd=int(e), bsd_lik=v) for e, v in zip(est, soft, strict=True)]
    b = ff.initial(caps[0])
    for j in range(1, est.size):
        b, _ = ff.step(b, caps[j], caps[j - 1])

    def first(t, e):
        return (soft[0, t & 255] * lt[t >> 8, e >> 8]) ** (1 / T)

    def p_est(k, e, t, e_prev, t_prev):
        pl = np.asarray(lc.p[0])[t >> 8, t_prev >> 8, (e_prev ^ t_prev) >> 8]
        lay = (pl if (e ^ t) >> 8 else 1 - pl) if layer_chained else lt[t >> 8, e >> 8]
        return (soft[k, t & 255] * lay) ** (1 / T)

    np.testing.assert_allclose(ff.node_posterior(b), _enumerated(ga, codes, est, first, p_est),
                               atol=1e-10)
    with pytest.raises(InputError, match="soft likelihood"):
        ff.initial(Capture(bsd=int(est[0])))


def test_graded_model_counts_the_logits_per_grade():
    """Near misses (grade 1) called "junction" as often as true junctions (grade 3): the
    fitted model scores a confident "junction" alike at both and below a clear "none" (grade
    0); each grade's table is its smoothed histogram over the equal-count bins."""
    from bsdpipe.localise.beyond.graded import fit_graded, grades_of

    gf = np.repeat([0, 1, 3], 40)  # the F grade; B, L, R graded 0 with p 0.2
    graded = gf << 6
    p = np.full((gf.size, 4), 0.2)
    p[:, 0] = np.where(gf == 0, 0.1, 0.9)
    gm = fit_graded(p, graded, bins=2)
    assert grades_of(graded)[:, 0].tolist() == gf.tolist()
    jt = gm.table[0]  # junction: F and B pooled, 2 bins
    assert gm.counts["junction"]["per_grade"] == [40 + 120, 40, 0, 40]
    np.testing.assert_allclose(jt[1], [1 / 42, 41 / 42])
    np.testing.assert_allclose(jt[2], [0.5, 0.5])  # no captures: uniform
    assert gm.counts["junction"]["p_est1_given_grade"] == [0.0, 1.0, None, 1.0]
    ll = gm.logliks(np.array([0.9, 0.2, 0.2, 0.2]))
    assert ll.shape == (256,)
    assert ll[1 << 6] == ll[3 << 6] > ll[0]
    with pytest.raises(InputError, match="graded model"):
        fit_graded(p[:, :3], graded)


def test_information_per_capture_known_answer():
    """The graded-information bench's score: log2 of the likelihood at the true code over
    its mean over the nodes (two nodes of code 0, two of code 1)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "graded_information.py"
    spec = importlib.util.spec_from_file_location("bench_graded_information", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ll = np.log(np.array([[1.0, 0.5], [1.0, 0.5]]))
    bits = mod.information(ll, np.array([0, 0, 1, 1]), np.array([0, 1]))
    np.testing.assert_allclose(bits, [np.log2(1 / 0.75), np.log2(0.5 / 0.75)])


def test_factor_chain_is_counted_per_bit():
    """A 2-bit factor's chain: each bit's error counted given (true, previous true, previous
    error); the 4-bit factor chain's pair table equals the BSD bit chain's."""
    from bsdpipe.localise.beyond.factorchain import FactorChain, fit_factor_chain

    true = np.array([[0, 0, 1, 1, 1]])
    est = np.array([[1, 1, 0, 1, 3]])  # bit 0 errors 1 1 1 0 0; bit 1 errors 0 0 0 0 1
    ch = fit_factor_chain(true, est, 2, smoothing=0.5)
    # bit 0: (true 0, prev true 0, prev err 1) -> err 1 once: (1 + .5) / (1 + 1)
    assert ch.p[0][0][0][1] == pytest.approx(0.75)
    # bit 0: (true 1, prev true 0, prev err 1) -> err 1 once; (1, 1, 1) -> err 0 once
    assert ch.p[0][1][0][1] == pytest.approx(0.75)
    assert ch.p[0][1][1][1] == pytest.approx(0.25)
    # bit 1: true 0 then 1 with no error before; (1, 0, 0) once err 0, then (1, 1, 0): 0, 1
    assert ch.p[1][1][1][0] == pytest.approx(0.5)
    bc = _chain(3)
    np.testing.assert_allclose(FactorChain(4, bc.p).log_pair_table(), cal.pair_table(bc))


def test_type_chain_is_the_bit_chain_that_ignores_the_previous_truth():
    mk = cal.MarkovErrors(junction=((0.15, 0.5), (0.25, 0.6)), gap=((0.1, 0.45), (0.2, 0.5)))
    same = cal.BitChainErrors(tuple(tuple(tuple(tuple(float(x) for x in r) for r in m)
                                          for m in mk.bit_table(b)) for b in range(4)))
    np.testing.assert_array_equal(cal.pair_table(mk), cal.pair_table(same))
    assert cal.ErrorModel(CONF, same).kind == "chain"
    assert cal.ErrorModel(CONF, mk).kind == "markov"


def test_bit_chain_is_recovered_from_its_own_errors():
    """Errors drawn from a known chain along walks of a street grid: the counts give the
    chain back (every cell seen often)."""
    ga = street_grid(3, 3, seed=4)
    true = _walks(ga, 1500, 30, seed=5)
    mk = _chain(2, 0.1, 0.6)
    lengths = np.full(true.shape[0], true.shape[1])
    est = cal.simulate_markov(true, lengths, CONF, mk, 6)
    fit = cal.fit_bit_chain(cal.pairs_from_routes(true, est, lengths))
    np.testing.assert_allclose(np.asarray(fit.p), np.asarray(mk.p), atol=0.04)
    assert fit.to_dict()["index"].startswith("[bit name]")
    with pytest.raises(InputError, match="no consecutive pairs"):
        cal.fit_bit_chain(cal.pairs_from_routes(true[:, :1], est[:, :1], np.ones(1500, int)))
    with pytest.raises(ConfigError, match="4 x 2 x 2 x 2"):
        cal.BitChainErrors(((0.1, 0.2),))


def _captures(ga, true_routes):
    return mot.Captures(nodes=true_routes, length=np.full(true_routes.shape[0],
                                                          true_routes.shape[1]),
                        heading_change=np.zeros((true_routes.shape[0], true_routes.shape[1] - 1)),
                        signs=np.zeros((true_routes.shape[0], true_routes.shape[1] - 1), np.int8),
                        distance=None, advanced=None, xy=None, true_bsd=None, compass=None)


def test_mixture_filter_sums_the_class_out_exactly():
    """Two classes: the confidence and best location after every capture are those of
    sum_c pi_c P(captures, node | c), enumerated; one class is the plain filter."""
    ga = street_grid(2, 3, seed=7)
    rng = np.random.default_rng(3)
    a, b = cal.ErrorModel(CONF, _chain(1)), cal.ErrorModel(CONF, _chain(8, 0.2, 0.8))
    mix = errormix.ErrorMixture((a, b), (0.7, 0.3))
    ff = fc.likelihood_filter(ga, mix, FC, prune_mass=0.0)
    assert isinstance(ff, fc.MixtureFilter)
    route = random_walk(ga, 5, rng)
    est = cal.simulate_markov(ga.bsd[route][None, :], np.array([5]), CONF, b.markov, 4)[0]
    for n in range(1, 6):
        tr = ff.run([Capture(bsd=int(e)) for e in est[:n]])
        post = 0.7 * _brute_force(ga, a, est[:n]) + 0.3 * _brute_force(ga, b, est[:n])
        loc = np.bincount(ga.node_location, weights=post / post.sum())
        assert tr.location[-1] == int(np.argmax(loc))
        assert tr.confidence[-1] == pytest.approx(loc.max(), abs=1e-9)
    # one class, or two equal ones: the plain filter, step for step
    nodes = np.stack([random_walk(ga, 6, rng) for _ in range(5)])
    caps = _captures(ga, nodes)
    est = cal.simulate_markov(ga.bsd[nodes], caps.length, CONF, a.markov, 9)
    plain = fc.run_filter(fc.likelihood_filter(ga, a.tempered(1.4), FC), caps, est, False)
    for m in (errormix.ErrorMixture((a,), (1.0,)), errormix.ErrorMixture((a, a), (0.4, 0.6))):
        run = fc.run_filter(fc.with_model(ff, m.tempered(1.4)), caps, est, False)
        np.testing.assert_array_equal(run.location, plain.location)
        np.testing.assert_allclose(run.conf, plain.conf, atol=1e-12)


def test_em_finds_two_classes_of_routes():
    """Routes whose errors come from one of two chains (2 : 1): EM over whole routes finds
    the two weights and tells the rarer, error-prone class apart."""
    ga = street_grid(3, 3, seed=4)
    good, bad = _chain(3, 0.03, 0.15), _chain(4, 0.35, 0.7)
    t1, t2 = _walks(ga, 400, 30, seed=1), _walks(ga, 200, 30, seed=2)
    n = np.full(400, 30)
    e1 = cal.simulate_markov(t1, n, CONF, good, 1)
    e2 = cal.simulate_markov(t2, n[:200], CONF, bad, 2)
    mix = errormix.fit_mixture(np.concatenate([t1, t2]), np.concatenate([e1, e2]),
                               np.full(600, 30), 2)
    w = sorted(mix.weights)
    assert w == pytest.approx([1 / 3, 2 / 3], abs=0.03)
    low = int(np.argmax(mix.weights))
    np.testing.assert_allclose(np.asarray(mix.models[low].markov.p), np.asarray(good.p),
                               atol=0.05)
    assert mix.to_dict()["kind"] == "mixture of 2 chains"
    assert mix.tempered(2.0).models[1].temperature == 2.0
    with pytest.raises(InputError, match="at least 6 tuning routes"):
        errormix.fit_mixture(t1[:5], e1[:5], n[:5], 3)
    with pytest.raises(ConfigError, match="one positive weight per class"):
        errormix.ErrorMixture((mix.models[0],), (0.5,))
