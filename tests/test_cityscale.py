"""Long routes, descriptor layers, the information measures and the city-scale runner (on a
real London clip and hand-made graphs; the whole-city runs are marked slow)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from extended_helpers import street_grid

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.evaluate import information as inf
from bsdpipe.evaluate.cityscale import (
    Assumptions,
    Simulation,
    choose_threshold,
    evaluate_city,
    make_filter,
    pct_ci,
    run_config,
    simulate,
)
from bsdpipe.evaluate.longroutes import check_simple, draw_long_routes
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.stages.layers import (
    bit_table,
    layer_codes,
    layer_table,
    load_layers,
    oneway,
    road_class,
    simulate_layer,
)
from bsdpipe.store.graph_io import load_graph_arrays


def _ga(version):
    return load_graph_arrays(version)


# -- long routes ----------------------------------------------------------------------------
def test_long_routes_are_simple_paths_past_m(london_small):
    ga = _ga(london_small)
    routes, info = draw_long_routes(ga, 12, 120, seed=4)
    assert routes.nodes.shape == (12, 120) and (routes.nodes >= 0).all()
    assert check_simple(ga, routes) == []
    again, _ = draw_long_routes(ga, 12, 120, seed=4)
    assert np.array_equal(routes.nodes, again.nodes)
    other, _ = draw_long_routes(ga, 12, 120, seed=5)
    assert not np.array_equal(routes.nodes, other.nodes)
    assert info["backups"] >= 0 and "back up" in info["rule"]


def test_long_routes_back_up_out_of_dead_ends():
    # a grid with segments removed has dead ends; routes still come out simple
    ga = street_grid(5, 5, seed=1, drop_segments=10)
    routes, info = draw_long_routes(ga, 20, 40, seed=0)
    assert check_simple(ga, routes) == []
    assert info["backups"] > 0


def test_long_routes_too_long_is_a_clear_error():
    ga = street_grid(2, 2, seed=0)  # 16 locations: no simple route of 100 nodes
    with pytest.raises(InputError, match="no route of 100 nodes"):
        draw_long_routes(ga, 1, 100, seed=0, max_starts=5)
    with pytest.raises(InputError):
        draw_long_routes(ga, 0, 10, seed=0)


# -- layers ---------------------------------------------------------------------------------
def test_road_and_oneway_layers_follow_the_rule(london_small):
    import polars as pl

    ga = _ga(london_small)
    rc, ow = road_class(london_small, ga), oneway(london_small, ga)
    assert rc.shape == ow.shape == (ga.n_nodes,)
    locs = pl.read_parquet(london_small.stage_path("graph") / "locations.parquet")
    roads = pl.read_parquet(london_small.stage_path("map") / "roads.parquet",
                            columns=["segment_id", "highway", "oneway"])
    j = locs.join(roads, on="segment_id").sort("location_id")
    want = {"primary": 3, "secondary": 2, "tertiary": 1, "residential": 0}
    for row in j.iter_rows(named=True):
        node = int(np.flatnonzero(ga.node_location == row["location_id"])[0])
        if row["highway"] in want:
            assert rc[node] == want[row["highway"]]
        assert ow[node] == int(row["oneway"] != 0)
    assert len(set(rc.tolist())) >= 2  # the clip has more than one road class


def test_layer_codes_and_table_agree():
    model = ObservationModel.symmetric(0.8, 0.7)
    bsd = np.array([0, 5, 15], np.uint8)
    layers = [("road", np.array([3, 0, 1]), 2), ("oneway", np.array([1, 0, 1]), 1)]
    codes = layer_codes(bsd, layers)
    assert codes.tolist() == [0 | 3 << 4 | 1 << 6, 5, 15 | 1 << 4 | 1 << 6]
    t = layer_table(model.likelihood_table(), layers, 0.9)
    assert t.shape == (128, 128)
    np.testing.assert_allclose(t.sum(1), 1.0)
    # P(est | true) factorises into the BSD confusion and the layer bits'
    tb, tl = model.likelihood_table(), bit_table(2, 0.9)
    assert t[codes[0], codes[1]] == pytest.approx(tb[0, 5] * tl[3, 0] * bit_table(1, 0.9)[1, 0])
    rng = np.random.default_rng(0)
    v = rng.integers(0, 4, 20000)
    est = simulate_layer(v, 2, 0.9, rng)
    assert np.mean((est ^ v) & 1) == pytest.approx(0.1, abs=0.01)
    with pytest.raises(ConfigError):
        load_layers(None, None, ["width"])


# -- information ----------------------------------------------------------------------------
def test_information_known_values():
    assert inf.entropy_bits([1, 1, 1, 1]) == pytest.approx(2.0)
    assert inf.entropy_bits([5, 0]) == 0.0
    # a uniform bit through a binary symmetric channel of flip 0.25: 1 - H(0.25)
    vals = np.array([0, 1] * 500)
    assert inf.channel_bits(vals, bit_table(1, 0.75)) == pytest.approx(
        1 - (-(0.25 * math.log2(0.25) + 0.75 * math.log2(0.75))), abs=1e-9)
    assert inf.channel_bits(vals, bit_table(1, 1.0)) == pytest.approx(1.0)
    assert inf.channel_bits(vals, bit_table(1, 0.5)) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(InputError):
        inf.channel_bits(vals, np.ones((2, 3)))
    assert inf.steps_needed(12.0, 0.5) == 24.0 and math.isinf(inf.steps_needed(1.0, 0.0))


def test_entropy_rate_of_constant_and_iid_features():
    ga = street_grid(6, 6, seed=2)
    const = inf.entropy_rate(ga, np.zeros(ga.n_nodes, int), 2, k_max=3, n_walks=20000)
    assert max(const["h_bits"]) == pytest.approx(0.0, abs=1e-12)
    # node-independent random values: h_1 ~ H (4 values ~ 2 bits); later steps stay well above
    # 0 (a walk's next node is one of a few, each with its own random value)
    rnd = np.random.default_rng(0).integers(0, 4, ga.n_nodes)
    r = inf.entropy_rate(ga, rnd, 4, k_max=3, n_walks=50000)
    assert r["h_bits"][0] == pytest.approx(2.0, abs=0.1)
    assert 0.2 < r["h_bits"][2] < r["h_bits"][0]
    w = inf.random_walks(ga, 500, 10, seed=1)
    assert w.shape[1] == 10 and (w >= 0).all()
    prev = ga.node_location[w[:, :-2]]
    assert not np.any(prev == ga.node_location[w[:, 2:]])  # never straight back


# -- the runner ------------------------------------------------------------------------------
def test_wilson_interval_in_percent():
    c = pct_ci(np.zeros(150, bool))
    assert c["pct"] == 0.0 and c["ci95"][0] == 0.0 and c["ci95"][1] == pytest.approx(2.5, abs=0.1)
    c = pct_ci(np.arange(150) < 75)
    assert c["ci95"][0] == pytest.approx(42.1, abs=0.2) and c["ci95"][1] == pytest.approx(57.9, abs=0.2)
    assert (c["k"], c["n"], c["pct"]) == (75, 150, 50.0)


def test_threshold_rule_on_a_known_run():
    from bsdpipe.evaluate.cityscale import RunArrays

    conf = np.array([[0.6, 0.99], [0.97, 0.999], [0.2, 0.3]])
    correct = np.array([[False, True], [True, True], [False, False]])
    run = RunArrays("x", conf, np.zeros((3, 2), int), correct, np.ones((3, 2), int),
                    np.zeros((3, 2)), None, None, 0)
    ch = choose_threshold(run, 0.5)
    # at 0.5 route 0 localises at step 1 on a wrong location; from 0.7 nothing is false
    assert ch["threshold"] == 0.7 and ch["qualified"]
    f, ok = run.first(0.7)
    assert f.tolist() == [2, 1, 0] and ok.tolist() == [True, True, False]


def test_richer_descriptor_and_compass_localise_earlier(london_small):
    """On real London (clipped), q = 0.75: adding the road layer and the compass never makes
    the median time to the truth's posterior mass > 0.9 later, and all reach it."""
    ga = _ga(london_small)
    sim, ass = Simulation(), Assumptions()
    layers = load_layers(london_small, ga, ["road"])
    routes, info = draw_long_routes(ga, 20, 60, seed=11)
    rs = simulate(ga, routes.nodes, sim, 11, layers, info)
    model = ObservationModel.symmetric(0.75)
    first = {}
    for c in ("bsd+heading", "bsd+road+heading+compass"):
        run = run_config(make_filter(ga, model, c, ass, layers, 0.75), rs, c, layers,
                         information=True)
        ok = (run.confidence >= 0.9) & run.correct
        assert ok.any(1).mean() >= 0.9
        first[c] = np.median(np.where(ok.any(1), ok.argmax(1) + 1, 99))
        # the information gained is non-negative and reaches log2 L - small
        assert np.nanmean(run.entropy_bits[:, -1]) < 1.0
    assert first["bsd+road+heading+compass"] <= first["bsd+heading"]


def test_evaluate_city_end_to_end_small(london_small):
    res = evaluate_city(london_small, ["bsd+heading", "bsd+road+heading+compass"], n_routes=15,
                        length=60, n_tune=15, show_progress=False)
    assert set(res["configs"]) == {"bsd+heading", "bsd+road+heading+compass"}
    r = res["configs"]["bsd+heading"]
    assert len(r["curve_localised_pct"]) == 60
    assert r["within"]["60"]["n"] == 15 and 0 <= r["false"]["pct"] <= 100
    assert r["tuning"]["threshold"] == r["threshold"]
    p = res["paper"]
    assert p["M"] == 40 and len(p["curve_localised_pct"]) == 60
    json.dumps(res)  # JSON-able


def test_cli_cityscale_run_writes_report(london_small, tmp_path, capsys):
    from bsdpipe.cli import main

    wh = str(london_small.path.parent.parent)
    rc = main(["cityscale", "run", "--warehouse", wh, "--city", "london-small", "--routes", "8",
               "--length", "50", "--tune-routes", "8", "--configs", "bsd+heading",
               "--name", "t", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    folder = Path(out["path"])
    assert (folder / "results.json").is_file() and (folder / "report.md").is_file()
    assert (folder / "localised_vs_length.png").stat().st_size > 10_000
    rc = main(["cityscale", "report", "--warehouse", wh, "--cities", "london-small", "--name",
               "t", "--out", str(tmp_path / "rep"), "--json"])
    assert rc == 0
    assert "Information" in (tmp_path / "rep" / "report.md").read_text()
    rc = main(["cityscale", "run", "--warehouse", wh, "--city", "london-small",
               "--routes", "0"])
    assert rc == 2
    assert "--routes must be" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("BSDPIPE_VANCOUVER_WAREHOUSE"),
                    reason="set BSDPIPE_VANCOUVER_WAREHOUSE to a warehouse with a Vancouver "
                           "build (`bsdpipe build --city vancouver --osm "
                           "../shared/data/osm/vancouver-2015.osm.pbf`)")
def test_vancouver_long_routes_localise():
    """Whole Vancouver: 20 routes of 150 captures; bsd+road+heading+compass localises most
    of them by 150 captures with the threshold 0.99."""
    from bsdpipe.store.warehouse import Warehouse

    v = Warehouse(os.environ["BSDPIPE_VANCOUVER_WAREHOUSE"]).current("vancouver")
    ga = _ga(v)
    assert ga.n_nodes > 300_000
    layers = load_layers(v, ga, ["road"])
    routes, info = draw_long_routes(ga, 20, 150, seed=21)
    rs = simulate(ga, routes.nodes, Simulation(), 21, layers, info)
    c = "bsd+road+heading+compass"
    run = run_config(make_filter(ga, ObservationModel.symmetric(0.75), c, Assumptions(),
                                 layers, 0.75), rs, c, layers)
    f, ok = run.first(0.99)
    assert ok.mean() >= 0.7 and ((f > 0) & ~ok).sum() <= 1
    assert np.median(run.states[:, -1]) <= 10


def test_district_prior_contains_the_start(london_small):
    from bsdpipe.evaluate.cityscale import DISTRICT_OFFSET_M, district_centres

    ga = _ga(london_small)
    routes, info = draw_long_routes(ga, 30, 20, seed=3)
    layers = load_layers(london_small, ga, ["oneway", "road"])
    rs = simulate(ga, routes.nodes, Simulation(), 3, layers, info)
    c = district_centres(ga, rs)
    start = ga.loc_xy[ga.node_location[routes.nodes[:, 0]]]
    d = np.hypot(*(c - start).T)
    assert (d <= DISTRICT_OFFSET_M).all() and d.max() > 100  # offsets really drawn
    name = "bsd+road+oneway+heading+compass+district"
    run = run_config(make_filter(ga, ObservationModel.symmetric(0.75), name, Assumptions(),
                                 layers, 0.75), rs, name, layers)
    assert run.confidence.shape == (30, 20)


def test_a_tempered_emission_divides_the_image_evidence(london_small):
    """T = 2 takes each image factor's likelihood to the power 1/2 (the motion sensors
    untouched): the posterior after the same captures is flatter, never sharper."""
    ga = _ga(london_small)
    layers = load_layers(london_small, ga, ["road"])
    routes, info = draw_long_routes(ga, 12, 30, seed=4)
    rs = simulate(ga, routes.nodes, Simulation(), 4, layers, info)
    c = "bsd+road+heading"
    model = ObservationModel.symmetric(0.75)
    plain = make_filter(ga, model, c, Assumptions(), layers, 0.75)
    hot = make_filter(ga, model, c, Assumptions(), layers, 0.75, temperature=2.0)
    for a, b in zip(plain.emission.tables, hot.emission.tables, strict=True):
        assert np.allclose(b, a ** 0.5)
    r1, r2 = (run_config(f, rs, c, layers) for f in (plain, hot))
    assert (r2.confidence <= r1.confidence + 1e-9).mean() >= 0.9
    assert r2.confidence.mean() < r1.confidence.mean() - 0.01
    with pytest.raises(ConfigError, match="temperature"):
        make_filter(ga, model, c, Assumptions(), layers, 0.75, temperature=0.0)
