"""Observation models learned from data: Markov error chain, Platt scaling, pair tables."""

from __future__ import annotations

import numpy as np
import pytest

from bsdpipe.core.errors import InputError
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel


def _routes(n_r=4000, w=30, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 16, size=(n_r, w)).astype(np.uint8)


def test_markov_fit_recovers_simulated_chain():
    conf = ObservationModel(BitConfusion(0.2, 0.3), BitConfusion(0.1, 0.15))
    mk = cal.MarkovErrors(junction=((0.15, 0.40), (0.25, 0.55)), gap=((0.08, 0.45), (0.10, 0.5)))
    true = _routes()
    lengths = np.full(true.shape[0], true.shape[1])
    est = cal.simulate_markov(true, lengths, conf, mk, seed=1)
    fit = cal.fit_markov(cal.pairs_from_routes(true, est, lengths), smoothing=0.0)
    for bt in ("junction", "gap"):
        np.testing.assert_allclose(fit.table(bt), mk.table(bt), atol=0.01)
    assert fit.persistence()["gap"] == pytest.approx(np.mean([0.37, 0.40]), abs=0.02)


def test_independent_errors_give_no_persistence():
    true = _routes(seed=2)
    lengths = np.full(true.shape[0], true.shape[1])
    conf = ObservationModel.symmetric(0.75)
    rng = np.random.default_rng(3)
    est = conf.sample(true, rng)
    fit = cal.fit_markov(cal.pairs_from_routes(true, est, lengths))
    assert abs(fit.persistence()["junction"]) < 0.01 and abs(fit.persistence()["gap"]) < 0.01


def test_pair_table_normalised_and_reduces_to_marginal():
    mk = cal.MarkovErrors(junction=((0.2, 0.5), (0.3, 0.6)), gap=((0.1, 0.4), (0.2, 0.5)))
    em = cal.ErrorModel(ObservationModel.symmetric(0.8), mk)
    tab = cal.pair_table(mk)  # [est_prev, est, true_prev, true]
    np.testing.assert_allclose(np.exp(tab).sum(axis=1), 1.0, atol=1e-12)
    # no persistence: P(e | e_prev) = P(e | no e_prev) -> the pair table is the marginal
    flat = cal.MarkovErrors(junction=((0.2, 0.2), (0.3, 0.3)), gap=((0.1, 0.1), (0.25, 0.25)))
    marg = ObservationModel(BitConfusion(0.2, 0.3), BitConfusion(0.1, 0.25))
    em = cal.ErrorModel(marg, flat)
    for ep in (0, 5, 15):
        for e in (0, 9):
            pair = em.pair_loglik(ep, e)
            np.testing.assert_allclose(pair, np.broadcast_to(em.node_loglik(e), (16, 16)),
                                       atol=1e-9)
    # tempering divides every log-likelihood by T
    np.testing.assert_allclose(em.tempered(2.0).pair_loglik(3, 4), em.pair_loglik(3, 4) / 2)
    np.testing.assert_allclose(em.tempered(2.0).node_loglik(4), em.node_loglik(4) / 2)


def test_pairs_from_edges_excludes_nodes_and_missing():
    src = np.array([0, 1, 2, 3])
    dst = np.array([1, 2, 3, 0])
    true = np.array([1, 2, 3, 4], np.uint8)
    est = np.array([1, 2, -1, 4])
    p = cal.pairs_from_edges(src, dst, true, est, exclude_nodes=[0])
    # edges touching node 0 (excluded) or node 2 (no estimate) are dropped: none remain
    assert p.n == 0
    p = cal.pairs_from_edges(src, dst, true, est)
    assert p.n == 2 and p.true_prev.tolist() == [1, 4] and p.true.tolist() == [2, 1]
    with pytest.raises(InputError, match="no consecutive pairs"):
        cal.fit_markov(cal.pairs_from_edges(src, dst, true, est, exclude_nodes=[0]))


def test_platt_recovers_known_miscalibration():
    rng = np.random.default_rng(5)
    n = 40000
    true = rng.integers(0, 16, n)
    # an over-confident classifier: its logit is 2x the calibrated one (a = 0.5 undoes it)
    probs = np.zeros((n, 4))
    for col, bit in enumerate((3, 2, 1, 0)):
        z_cal = rng.normal(0, 1.5, n)
        p_cal = 1 / (1 + np.exp(-z_cal))
        y = rng.random(n) < p_cal  # the truth follows the calibrated probability
        true = np.where(y, true | (1 << bit), true & ~(1 << bit))
        probs[:, col] = 1 / (1 + np.exp(-2.0 * z_cal))
    pl = cal.fit_platt(probs, true)
    assert pl.junction[0] == pytest.approx(0.5, abs=0.03)
    assert pl.gap[0] == pytest.approx(0.5, abs=0.03)
    assert abs(pl.junction[1]) < 0.05
    ll = cal.ErrorModel(ObservationModel.symmetric(0.75), platt=pl).node_loglik(0, probs[0])
    assert ll.shape == (16,) and np.isfinite(ll).all()


def test_worse_than_chance_is_a_clear_error():
    true = np.zeros(100, np.uint8)
    est = np.full(100, 15, np.uint8)  # every bit wrong
    with pytest.raises(InputError, match="worse than chance"):
        cal.fit_confusion(true, est)
