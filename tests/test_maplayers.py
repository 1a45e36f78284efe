"""Map layers from street furniture, lanes and building heights (hand-made map with known
answers and the real London clip), the factorised emission and the configuration names."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from osm_maps import X0, Y0, box_building, write_osm

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.evaluate import information as inf
from bsdpipe.evaluate.cityscale import (
    LASTFIX_ELAPSED_S,
    LASTFIX_SPEED_MPS,
    Assumptions,
    Simulation,
    config_spec,
    make_filter,
    prior_centres,
    run_config,
    simulate,
)
from bsdpipe.evaluate.longroutes import draw_long_routes
from bsdpipe.ingest.features import read_features
from bsdpipe.localise.beyond.fastfilter import CodeEmission, FactorEmission
from bsdpipe.localise.beyond.hmm import Observation
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.stages import maplayers
from bsdpipe.stages.layers import LAYERS, bit_table, layer_share, load_layers
from bsdpipe.store.graph_io import load_graph_arrays
from bsdpipe.store.layout import graph_file


@pytest.fixture(scope="module")
def furniture(tmp_path_factory):
    """Road A (lanes=3) west-east 400 m through J; road B (untagged) from J 150 m north; a
    signal at J, a tree 5 m off A at x = 100, a shop node 8 m off A at x = -120, a 30 m
    building 20 m north of A between x = 40 and 80, a 6 m building south of A, a park north
    of A (x 120..180, y 5..60) and a pitch tagged as a building south of A (not open ground).
    """
    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset

    tmp = tmp_path_factory.mktemp("furn")
    nodes = {1: (-200, 0), 2: (0, 0), 3: (200, 0), 4: (0, 150), 5: (100, 5), 6: (-120, 8)}
    bn, bw = box_building(100, 900, 40, 20, 80, 50, {"building": "yes", "height": "30"})
    bn2, bw2 = box_building(200, 901, -80, -40, -40, -20, {"building": "yes",
                                                            "building:levels": "2"})
    pn, pw = box_building(300, 902, 120, 5, 180, 60, {"leisure": "park"})
    sn, sw = box_building(400, 903, 120, -60, 180, -5, {"leisure": "pitch", "building": "yes"})
    ways = [(10, [1, 2, 3], {"highway": "secondary", "lanes": "3"}),
            (11, [2, 4], {"highway": "residential"}), bw, bw2, pw, sw]
    tags = {2: {"highway": "traffic_signals"}, 5: {"natural": "tree"}, 6: {"shop": "bakery"}}
    path = write_osm(tmp / "furniture.osm", {**nodes, **bn, **bn2, **pn, **sn}, ways,
                     node_tags=tags)
    root = tmp / "wh"
    build_city(root, "furn", path, preset("paper"))
    from bsdpipe.store.warehouse import Warehouse

    return Warehouse(root).current("furn"), path


def _loc_xy(version):
    locs = pl.read_parquet(graph_file(version.stage_path("graph"), "locations")).sort(
        "location_id")
    return locs["x_m"].to_numpy(), locs["y_m"].to_numpy(), locs["way_id"].to_numpy()


def test_features_read_from_the_osm_file(furniture):
    _, path = furniture
    f = read_features(path)
    c = f.counts()
    assert c["node:signals"] == 1 and c["node:tree"] == 1 and c["node:shop"] == 1
    assert f.lanes == {10: 3}
    assert c["area:open"] == 1  # the park; the pitch is a building
    with pytest.raises(InputError):
        read_features(path.parent / "missing.osm")


def test_layers_follow_their_stated_rules(furniture):
    version, _ = furniture
    ga = load_graph_arrays(version)
    layers = {n: v for n, v, _ in load_layers(version, ga, list(maplayers.MAP_LAYERS))
              if n not in maplayers.DIRECTED_LAYERS}
    x, y, way = _loc_xy(version)
    per_loc = {n: np.zeros(x.size, np.int64) for n in layers}
    for n, v in layers.items():
        per_loc[n][ga.node_location] = v
        # both directed nodes of a location carry the same value
        assert (per_loc[n][ga.node_location] == v).all()
    # the map is drawn on the map stage's own grid (UTM 30, origin X0, Y0)
    def agrees(layer, fx, fy, radius):
        d = np.hypot(x - (X0 + fx), y - (Y0 + fy))
        clear = np.abs(d - radius) > 0.01  # leave out locations exactly at the radius
        assert (d <= radius).any()
        return np.array_equal((per_loc[layer] == 1)[clear], (d <= radius)[clear])

    on_a = way == 10
    assert agrees("signals", 0, 0, maplayers.SIGNALS_M)
    assert agrees("tree", 100, 5, maplayers.TREE_M)
    assert agrees("shop", -120, 8, maplayers.SHOP_M)
    assert per_loc["crossing"].sum() == 0
    # lanes: A tagged 3 -> band 2; B untagged two-way -> 2 lanes -> band 1
    assert (per_loc["lanes"][on_a] == 2).all() and (per_loc["lanes"][way == 11] == 1).all()
    # height: the 30 m building (20 m north of A, x 40..80) -> band 2 within 25 m; the 6 m one
    # (levels 2 x 3 m) -> band 0
    dx = np.maximum(np.maximum((X0 + 40) - x, x - (X0 + 80)), 0)
    dy = np.maximum(np.maximum((Y0 + 20) - y, y - (Y0 + 50)), 0)
    d = np.hypot(dx, dy)
    clear = np.abs(d - maplayers.HEIGHT_M) > 0.01
    near = d <= maplayers.HEIGHT_M
    assert np.array_equal((per_loc["height"] == 2)[clear], near[clear]) and near.sum() >= 5
    assert set(np.unique(per_loc["height"])) <= {0, 2}
    cov = maplayers.height_coverage(version)
    assert cov["with_height"] == 2 and cov["buildings"] == 3  # the pitch has no height


def test_open_ground_is_seen_left_or_right_of_travel(furniture):
    version, _ = furniture
    ga = load_graph_arrays(version)
    (_, v, bits), = load_layers(version, ga, ["open"])
    assert bits == 2
    x, y, way = _loc_xy(version)
    nx = x[ga.node_location] - X0
    east = np.cos(np.radians(ga.heading - 90.0)) > 0.99  # bearing 90: travelling east
    west = np.cos(np.radians(ga.heading - 270.0)) > 0.99
    on_a = way[ga.node_location] == 10
    beside = on_a & (nx > 120.01) & (nx < 179.99)  # the park lies 5..60 m north of A
    assert beside.sum() >= 8
    # travelling east the park is on the left (bit 0), travelling west on the right (bit 1);
    # the building-tagged pitch south of A is not open ground
    assert (v[beside & east] == 1).all() and (v[beside & west] == 2).all()
    far = on_a & ((nx < 119.99) | (nx > 180.01))
    assert (v[far] == 0).all()
    # road B runs north from J at x = 0: 12 m either side is no park
    assert (v[way[ga.node_location] == 11] == 0).all()


def test_london_clip_layers_have_stated_shares(london_small):
    ga = load_graph_arrays(london_small)
    layers = load_layers(london_small, ga, list(maplayers.MAP_LAYERS))
    for _name, v, bits in layers:
        assert v.shape == (ga.n_nodes,) and v.max() < 1 << bits
        share = layer_share(v, bits)
        assert sum(share.values()) == pytest.approx(1.0, abs=1e-3)
    # central London: traffic signals, shop fronts and tagged heights all present
    got = {n: float(np.mean(v != 0)) for n, v, _ in layers}
    assert got["signals"] > 0.02 and got["shop"] > 0.1 and got["height"] > 0.2


def test_factor_emission_equals_the_kronecker_table():
    rng = np.random.default_rng(3)
    tb = ObservationModel.symmetric(0.75).likelihood_table()
    tabs = [tb, bit_table(2, 0.8), bit_table(1, 0.95)]
    full = np.kron(tabs[2], np.kron(tabs[1], tabs[0]))
    codes = rng.integers(0, 128, 500)
    fe, ce = FactorEmission(codes, tabs), CodeEmission(codes, full)
    assert fe.n_codes == ce.n_codes == 128
    for b in (0, 5, 77, 127):
        np.testing.assert_allclose(fe.lik(Observation(bsd=b)), ce.lik(Observation(bsd=b)))
    with pytest.raises(InputError):
        fe.lik(Observation(bsd=128))
    with pytest.raises(InputError):
        FactorEmission(codes, [np.ones((3, 3))])
    # the factorised channel information equals the dense one
    assert inf.channel_bits_factored(codes, tabs) == pytest.approx(
        inf.channel_bits(codes, full), abs=1e-9)


def test_configuration_names_parse():
    s = config_spec("bsd+signals+shop+heading+compass+lastfix")
    assert s == {"layers": ["signals", "shop"], "motion": ["heading", "compass"],
                 "prior": "lastfix"}
    assert config_spec("bsd+heading") == {"layers": [], "motion": ["heading"]}
    # one method grammar: the extended methods' spelling of a filter names the same one
    assert config_spec("hmm+heading") == config_spec("bsd+heading")
    for bad in ("bsd+width", "hmm+edge", "bsd+district+lastfix", "bsd+road+road"):
        with pytest.raises(ConfigError):
            config_spec(bad)
    assert set(maplayers.MAP_LAYERS) <= set(LAYERS)
    # every named configuration is what its name spells
    from bsdpipe.evaluate.cityscale import CONFIGS

    for name, spec in CONFIGS.items():
        toks = name.split("+")[1:]
        assert spec["layers"] == [t for t in toks if t in LAYERS], name
        assert spec["motion"] == [t for t in toks if t not in LAYERS and t not in
                                  ("district", "lastfix")], name
        assert spec.get("prior") == next((t for t in toks if t in ("district", "lastfix")),
                                         None), name
        assert config_spec(name) == spec


def test_lastfix_prior_contains_the_start_and_runs(london_small):
    ga = load_graph_arrays(london_small)
    routes, info = draw_long_routes(ga, 20, 30, seed=5)
    layers = load_layers(london_small, ga, ["signals", "shop"])
    sim = Simulation(q_layers={"signals": 0.9})
    assert sim.layer_q("signals") == 0.9 and sim.layer_q("shop") == 0.75
    rs = simulate(ga, routes.nodes, sim, 5, layers, info)
    c, r = prior_centres(ga, rs, "lastfix")
    assert r == pytest.approx(LASTFIX_ELAPSED_S * LASTFIX_SPEED_MPS)
    start = ga.loc_xy[ga.node_location[routes.nodes[:, 0]]]
    assert (np.hypot(*(c - start).T) <= r).all()
    name = "bsd+signals+shop+heading+lastfix"
    run = run_config(make_filter(ga, ObservationModel.symmetric(0.75), name, Assumptions(),
                                 layers, sim), rs, name, layers)
    assert run.confidence.shape == (20, 30) and run.correct[:, -1].mean() > 0.5


def test_captures_do_not_depend_on_the_other_layers_loaded(london_small):
    ga = load_graph_arrays(london_small)
    routes, info = draw_long_routes(ga, 5, 20, seed=8)
    one = load_layers(london_small, ga, ["road"])
    many = load_layers(london_small, ga, ["road", "shop", "tree"])
    a = simulate(ga, routes.nodes, Simulation(), 8, one, info)
    b = simulate(ga, routes.nodes, Simulation(), 8, many, info)
    assert np.array_equal(a.layer_est["road"], b.layer_est["road"])
    assert np.array_equal(a.heads, b.heads) and np.array_equal(a.compass, b.compass)
    assert np.array_equal(a.est, b.est)


def test_bsd_junction_and_gap_accuracy_apart(london_small):
    ga = load_graph_arrays(london_small)
    routes, info = draw_long_routes(ga, 40, 30, seed=9)
    true = ga.bsd[routes.nodes]
    # junction bits (F = bit 3, B = bit 2) always right, gap bits (L, R) flipped at 1 - 0.6
    rs = simulate(ga, routes.nodes, Simulation(q_junction=1.0, q_gap=0.6), 9, [], info)
    assert ((rs.est ^ true) & 0b1100 == 0).all()
    wrong_gap = ((rs.est ^ true) & 0b0011 != 0).mean()
    assert 0.58 < wrong_gap < 0.70  # 1 - 0.6^2 = 0.64 of captures have a gap bit wrong
    # unset: both at q, the same draws as before
    plain = simulate(ga, routes.nodes, Simulation(), 9, [], info)
    same = simulate(ga, routes.nodes, Simulation(q_junction=0.75, q_gap=0.75), 9, [], info)
    assert np.array_equal(plain.est, same.est)


def test_hold_rule_and_wilson_bound_on_known_arrays():
    from bsdpipe.evaluate.cityscale import RunArrays, choose_threshold

    conf = np.array([[0.99, 0.2, 0.99, 0.99, 0.99],   # a lone spike, then held
                     [0.2, 0.99, 0.99, 0.2, 0.2],
                     [0.2, 0.2, 0.2, 0.2, 0.99]])    # never held twice
    correct = np.array([[False, False, True, True, True],
                        [True, True, True, True, True],
                        [True, True, True, True, True]])
    z = np.zeros(conf.shape)
    run = RunArrays("x", conf, z.astype(int), correct, z.astype(int), z, None, None, 0)
    f1, ok1 = run.first(0.98)
    assert f1.tolist() == [1, 2, 5] and ok1.tolist() == [False, True, True]
    f2, ok2 = run.first(0.98, hold=2)
    assert f2.tolist() == [4, 3, 0] and ok2.tolist() == [True, True, False]
    # 1 false of 3 routes: its Wilson upper bound is far above 1 %: nothing qualifies
    ch = choose_threshold(run, 50.0, hold=1, bound="wilson95")
    assert not ch["qualified"] and ch["table"][0]["false_upper95_pct"] > 50
    assert choose_threshold(run, 50.0, hold=2)["qualified"]
    with pytest.raises(ConfigError):
        choose_threshold(run, 1.0, bound="nope")
