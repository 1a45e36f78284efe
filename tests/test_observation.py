"""Observation model: calibration recovers known asymmetric rates, likelihood tables, soft
probabilities, signed turns."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from extended_helpers import random_walk, street_grid

from bsdpipe.core.errors import ConfigError, InputError, SchemaError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.observation import (
    WEIGHT_SCALE,
    BitConfusion,
    ObservationModel,
    calibrate,
    calibrate_from_tables,
    hard_decisions,
    probs_from_table,
    route_signs,
    soft_likelihood,
    soft_terms,
    turn_class,
)

TRUE = ObservationModel(BitConfusion(p_fp=0.10, p_fn=0.35), BitConfusion(p_fp=0.30, p_fn=0.15))


def test_calibration_recovers_rates():
    rng = np.random.default_rng(0)
    t = rng.integers(0, 16, 40_000).astype(np.uint8)
    e = TRUE.sample(t, rng)
    m = calibrate(t, e)
    # 40k nodes x 2 bits per type, ~40k true 0s: standard error ~0.002-0.003
    for bt in ("junction", "gap"):
        a, b = m.confusion(bt), TRUE.confusion(bt)
        assert abs(a.p_fp - b.p_fp) < 0.012 and abs(a.p_fn - b.p_fn) < 0.012
    assert m.counts["pairs"] == 40_000


def test_sample_flip_rate_symmetric():
    rng = np.random.default_rng(1)
    t = rng.integers(0, 16, 50_000).astype(np.uint8)
    e = ObservationModel.symmetric(0.75).sample(t, rng)
    flips = np.bitwise_count(t ^ e).sum() / (4 * t.size)
    assert abs(flips - 0.25) < 0.005


def test_likelihood_table_rows_sum_to_one_and_match_weights():
    lt = TRUE.likelihood_table()
    np.testing.assert_allclose(lt.sum(axis=1), 1.0)
    # log-likelihood ratio of two true BSDs against a fixed estimate equals the bit-count cost
    est = 0b0101
    terms = TRUE.terms()

    def cost(d):
        c = 0
        for t in terms:
            m = t.mask_words(1)[0]
            c += t.w_miss * bin(d & ~est & m).count("1") + t.w_false * bin(~d & est & m).count("1")
        return c

    for d1 in range(16):
        for d2 in range(16):
            llr = np.log(lt[d1, est]) - np.log(lt[d2, est])
            assert llr == pytest.approx(-(cost(d1) - cost(d2)) / WEIGHT_SCALE, abs=4e-3)


def test_calibrate_from_tables_excludes_test_nodes():
    nodes = pl.DataFrame({"node_id": np.arange(6, dtype=np.int32),
                          "bsd": np.array([0, 15, 0, 15, 0, 15], np.uint8)})
    est = pl.DataFrame({"node_id": np.arange(6, dtype=np.int32),
                        "bsd": np.array([0, 15, 15, 0, 0, 15], np.uint8)})
    clean = calibrate_from_tables(nodes, est, exclude_nodes=[2, 3], smoothing=0.0)
    assert clean.junction.p_fp == 0 and clean.gap.p_fn == 0
    dirty = calibrate_from_tables(nodes, est, smoothing=0.0)
    assert dirty.junction.p_fp == pytest.approx(1 / 3)
    with pytest.raises(InputError, match="not in the graph"):
        calibrate_from_tables(nodes, est.with_columns(pl.lit(99).alias("node_id")))
    with pytest.raises(SchemaError, match="lacks column"):
        calibrate_from_tables(nodes, est.drop("bsd"))


def test_bad_models():
    with pytest.raises(ConfigError, match="worse than chance"):
        BitConfusion(0.6, 0.5)
    flat = ObservationModel.symmetric(0.5)  # uninformative: zero weights, flat likelihood
    assert all(t.w_miss == 0 and t.w_false == 0 for t in flat.terms())
    np.testing.assert_allclose(flat.likelihood_table(), 1 / 16)
    with pytest.raises(ConfigError, match="probability"):
        BitConfusion(-0.1, 0.2)
    with pytest.raises(ConfigError, match=r"accuracy is in \[0.5, 1\]"):
        ObservationModel.symmetric(0.4)
    with pytest.raises(InputError, match="equal length"):
        calibrate(np.zeros(3), np.zeros(4))
    with pytest.raises(InputError, match="0..15"):
        calibrate(np.array([16]), np.array([0]))


def test_soft_probabilities():
    p = np.array([[0.9, 0.2, 0.5, 0.99], [0.1, 0.6, 0.7, 0.3]])
    hard = hard_decisions(p)
    assert hard.tolist() == [0b1011, 0b0110]
    lik = soft_likelihood(p)
    assert lik.shape == (2, 16)
    assert int(np.argmax(lik[0])) == 0b1011 or lik[0, 0b1011] == lik[0].max()
    q, terms = soft_terms(p, levels=2)
    assert q.tolist() == hard.tolist() and 1 <= len(terms) <= 2
    # the most uncertain bit (p = 0.5) falls into the lowest level
    low = min(terms, key=lambda t: t.w_miss)
    assert (low.mask[0] >> 1) & 1  # step 0, bit L
    df = pl.DataFrame({"p_f": [0.9], "p_b": [0.1], "p_l": [0.5], "p_r": [0.4]})
    assert probs_from_table(df).shape == (1, 4)
    assert probs_from_table(df.drop("p_r")) is None
    with pytest.raises(InputError, match="probabilities"):
        soft_likelihood(np.array([[1.2, 0, 0, 0]]))


def test_signed_turns():
    np.testing.assert_allclose(wrap_signed_deg([190, -190, 180, -180, 360]), [-170, 170, 180, 180, 0])
    assert turn_class(np.array([90.0, -90.0, 30.0, 270.0]), 60).tolist() == [1, -1, 0, -1]
    ga = street_grid(3, 3, seed=3)
    rng = np.random.default_rng(4)
    n_turns = 0
    for _ in range(20):
        r = random_walk(ga, 15, rng)
        s = route_signs(ga, r)
        e = ga.edge_index(r[:-1], r[1:])
        assert np.array_equal(s != 0, ga.turn[e])
        n_turns += int((s != 0).sum())
        # on the grid a right turn is +90 deg of heading
        ch = wrap_signed_deg(ga.heading[r[1:]] - ga.heading[r[:-1]])
        assert np.all(np.abs(ch[s != 0] - 90 * s[s != 0]) < 1e-6)
    assert n_turns > 0
    with pytest.raises(InputError, match="not joined by an edge"):
        ga.edge_index(np.array([0]), np.array([0]))
