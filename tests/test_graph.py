"""Location graph: hand-made maps with known locations/edges/turns, invariants on real
extracts, capture-graph import and schema checks."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
import shapely
from conftest import extract
from graphs import capture_tables
from osm_maps import SMALL, box_building, t_junction_map, write_osm
from pyproj import Geod

from bsdpipe.core.config import Config, GraphConfig, MapConfig
from bsdpipe.core.errors import ConfigError, SchemaError
from bsdpipe.core.geo import angle_diff_deg
from bsdpipe.ingest.mapstream import ingest_stage
from bsdpipe.ingest.osm import read_osm
from bsdpipe.stages.graph import (
    Graph,
    build_graph,
    graph_stage,
    import_capture_graph,
    load_graph,
    write_graph,
)
from bsdpipe.store.warehouse import Warehouse

GEOD = Geod(ellps="WGS84")


def straight(tmp_path, length, tags=None, name="s.osm"):
    bn, bw = box_building(100, 900, 10, 10, 30, 30)
    return write_osm(tmp_path / name, {1: (0, 0), 2: (length, 0), **bn},
                     [(10, [1, 2], {"highway": "residential", **(tags or {})}), bw])


def graph_of(path, gcfg=None, mcfg=None, bbox=None) -> Graph:
    return build_graph(read_osm(path, mcfg or MapConfig(), bbox), gcfg or GraphConfig())


def edge_set(g: Graph) -> set[tuple[int, int]]:
    return set(g.edges.select("src", "dst").iter_rows())


def loc_of(g: Graph) -> np.ndarray:
    return g.nodes["location_id"].to_numpy()


def check_invariants(g: Graph, spacing: float, two_way: bool = True) -> None:
    """The graph contract, checked independently of Graph.validate()."""
    L, N, E = g.locations, g.nodes, g.edges
    assert L["location_id"].to_list() == list(range(L.height))
    assert N["node_id"].to_list() == list(range(N.height))
    h = N["heading_deg"].to_numpy()
    assert ((h >= 0) & (h < 360)).all()
    loc = loc_of(g)
    assert ((loc >= 0) & (loc < L.height)).all()  # no node without a location
    assert np.bincount(loc, minlength=L.height).min() >= 1  # no location without a node
    s, d = E["src"].to_numpy(), E["dst"].to_numpy()
    assert ((s >= 0) & (s < N.height) & (d >= 0) & (d < N.height)).all()
    assert (loc[s] != loc[d]).all()
    key = s.astype(np.int64) * N.height + d
    assert (np.diff(key) > 0).all()  # sorted, unique
    # every edge joins locations <= 1.5 x spacing apart (straight-line <= along-road)
    x, y = L["x_m"].to_numpy(), L["y_m"].to_numpy()
    dist = np.hypot(x[loc[s]] - x[loc[d]], y[loc[s]] - y[loc[d]])
    assert dist.max() <= 1.5 * spacing + 1e-6
    # along a segment, consecutive locations are L/k apart with k = max(1, round(L/s))
    # an edge moves in its source node's direction of travel (within 90 deg)
    hs = N["grid_heading_deg"].to_numpy()[s]
    mv = np.degrees(np.arctan2(x[loc[d]] - x[loc[s]], y[loc[d]] - y[loc[s]])) % 360
    assert (angle_diff_deg(hs, mv) < 90).mean() > 0.95
    # turn flag = heading change >= tau
    t = angle_diff_deg(h[s], h[d]) >= g.meta["turn_threshold_deg"] - 1e-9
    assert np.array_equal(t, E["turn"].to_numpy())
    if two_way:
        # reversal symmetry: a -> b implies rev(b) -> rev(a), where rev = the other node of
        # the same location (two-way roads only)
        assert (np.bincount(loc) == 2).all()
        other = np.empty(N.height, np.int64)
        order = np.argsort(loc, kind="stable")
        other[order[0::2]] = order[1::2]
        other[order[1::2]] = order[0::2]
        rev = set(zip(other[d].tolist(), other[s].tolist()))
        assert rev == edge_set(g)
    indptr, dst, _turn = g.csr()
    assert indptr[-1] == E.height and np.array_equal(dst, d)
    for i in range(0, N.height, max(1, N.height // 50)):
        row = dst[indptr[i]:indptr[i + 1]]
        assert (np.diff(row) > 0).all()
        assert set(row.tolist()) == set(d[s == i].tolist())


# -- hand-made maps ----------------------------------------------------------------------------

def test_straight_road_locations_nodes_edges(tmp_path):
    g = graph_of(straight(tmp_path, 100))
    assert g.counts() == {"locations": 10, "nodes": 20, "edges": 18, "turn_edges": 0}
    x = g.locations["x_m"].to_numpy()
    # OSM stores coordinates to 1e-7 deg (~1 cm): compare to 2 cm
    assert np.allclose(np.diff(x), 10.0, rtol=0, atol=0.02)
    # first and last location half a spacing from the road's ends
    x_road = shapely.get_coordinates(shapely.from_wkb(read_osm(straight(tmp_path, 100, name="t.osm"))
                                                      .roads["geometry"][0]))[:, 0]
    assert x[0] - x_road[0] == pytest.approx(5.0, abs=0.02)
    assert x_road[-1] - x[-1] == pytest.approx(5.0, abs=0.02)
    # true bearings: east along the grid is 90 + gamma (~92.27 deg) in London; check against
    # the geodesic azimuth between the first and last location
    lon, lat = g.locations["lon"].to_numpy(), g.locations["lat"].to_numpy()
    az = GEOD.inv(lon[0], lat[0], lon[-1], lat[-1])[0] % 360
    h = g.locations["heading_deg"].to_numpy()
    assert np.abs(h - az).max() < 0.01
    assert 92.0 < h[0] < 92.5
    nh = g.nodes["heading_deg"].to_numpy()
    hl = h[loc_of(g)]
    fwd = angle_diff_deg(nh, hl) < 1e-9
    bwd = angle_diff_deg(nh, hl + 180) < 1e-9
    assert fwd.sum() == 10 and bwd.sum() == 10
    check_invariants(g, 10.0)


@pytest.mark.parametrize("length,k", [(104, 10), (96, 10), (14, 1), (16, 2), (4, 1), (150, 15)])
def test_location_count_rule(tmp_path, length, k):
    g = graph_of(straight(tmp_path, length))
    assert g.locations.height == k
    x = np.sort(g.locations["x_m"].to_numpy())
    if k > 1:
        assert np.allclose(np.diff(x), length / k, rtol=0, atol=0.01)  # OSM stores 1e-7 deg


def test_spacing_config(tmp_path):
    g = graph_of(straight(tmp_path, 100), GraphConfig(spacing_m=5))
    assert g.locations.height == 20
    with pytest.raises(ConfigError, match="spacing_m must be > 0"):
        GraphConfig(spacing_m=-5)


def test_t_junction_edges_and_turns(tmp_path):
    g = graph_of(t_junction_map(tmp_path))
    # 3 segments x 10 locations x 2 directions; along: 3 x 9 x 2; across J: 3 x 2 ordered pairs
    assert g.counts() == {"locations": 30, "nodes": 60, "edges": 60, "turn_edges": 4}
    check_invariants(g, 10.0)
    L = g.locations
    x, y = L["x_m"].to_numpy(), L["y_m"].to_numpy()
    # the nearest locations to J are 5 m from it, on all three arms
    xj, yj = x.min() + 95.0, y.min()
    d = np.hypot(x - xj, y - yj)
    assert np.sort(d)[:3] == pytest.approx([5.0, 5.0, 5.0], abs=0.02)
    # every across-J edge joins two of those three locations
    loc = loc_of(g)
    near = set(np.argsort(d)[:3].tolist())
    s, dd = g.edges["src"].to_numpy(), g.edges["dst"].to_numpy()
    across = [(a, b) for a, b in zip(loc[s], loc[dd]) if a in near and b in near]
    assert len(across) == 6
    # straight through A: no turn; into or out of B: turn
    e = g.edges.to_numpy()
    for src, dst, turn in e:
        la, lb = loc[src], loc[dst]
        if la in near and lb in near:
            onA = abs(y[la] - yj) < 0.01 and abs(y[lb] - yj) < 0.01
            assert bool(turn) == (not onA)


def test_turn_threshold(tmp_path):
    """An L-shaped way (a 90 deg corner inside one way): turn with tau 60, none with tau 100."""
    bn, bw = box_building(100, 900, 10, 10, 30, 30)
    p = write_osm(tmp_path / "l.osm", {1: (0, 0), 2: (50, 0), 3: (50, 50), **bn},
                  [(10, [1, 2, 3], {"highway": "residential"}), bw])
    g60 = graph_of(p, GraphConfig(turn_threshold_deg=60))
    g100 = graph_of(p, GraphConfig(turn_threshold_deg=100))
    assert g60.locations.height == 10
    assert g60.counts()["turn_edges"] == 2  # one each way round the corner
    assert g100.counts()["turn_edges"] == 0
    check_invariants(g60, 10.0)


def test_oneway(tmp_path):
    p = straight(tmp_path, 100, {"oneway": "yes"})
    g = graph_of(p, GraphConfig(respect_oneway=True))
    assert g.counts() == {"locations": 10, "nodes": 10, "edges": 9, "turn_edges": 0}
    h = g.nodes["heading_deg"].to_numpy()
    assert np.all(np.abs(h - 92.27) < 0.3)  # eastward only
    check_invariants(g, 10.0, two_way=False)
    # oneway=-1 reverses the legal direction
    g_rev = graph_of(straight(tmp_path, 100, {"oneway": "-1"}, "r.osm"), GraphConfig(respect_oneway=True))
    assert np.all(np.abs(g_rev.nodes["heading_deg"].to_numpy() - 272.27) < 0.3)
    # not respected: both directions
    g2 = graph_of(p, GraphConfig(respect_oneway=False))
    assert g2.counts()["nodes"] == 20 and g2.counts()["edges"] == 18


def test_oneway_into_t_junction(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (0, 100)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3], {"highway": "primary", "oneway": "yes"}),
            (11, [2, 4], {"highway": "residential"}), bw]
    g = graph_of(write_osm(tmp_path / "ot.osm", {**nodes, **bn}, ways), GraphConfig(respect_oneway=True))
    # A: 20 forward nodes; B: 20. along 9+9+18; across: A1->A2, A1->B, B->A2 (never B->A1)
    assert g.counts()["nodes"] == 40 and g.counts()["edges"] == 39
    check_invariants(g, 10.0, two_way=False)


def test_tunnel_dropped_from_graph(tmp_path):
    g = graph_of(t_junction_map(tmp_path, {"tunnel": "yes"}))
    assert g.counts() == {"locations": 20, "nodes": 40, "edges": 38, "turn_edges": 0}
    assert g.locations["way_id"].unique().to_list() == [10]


def test_bridge_does_not_join_road_below(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (0, -100), 6: (0, 100),
             7: (-100, 100), 8: (100, 100)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3], {"highway": "primary"}),
            (11, [4, 2, 6], {"highway": "primary", "bridge": "yes", "layer": "1"}),
            (12, [7, 6, 8], {"highway": "primary"}), bw]
    g = graph_of(write_osm(tmp_path / "b.osm", {**nodes, **bn}, ways))
    assert g.locations.height == 60
    way = g.locations["way_id"].to_numpy()[loc_of(g)]
    s, d = g.edges["src"].to_numpy(), g.edges["dst"].to_numpy()
    pairs = {tuple(sorted((int(a), int(b)))) for a, b in zip(way[s], way[d]) if a != b}
    assert pairs == {(11, 12)}  # the bridge joins C at its end, never A
    check_invariants(g, 10.0)


def test_loop_way_closes(tmp_path):
    """A closed way (a block round) with a spur: the ring's two ends join at the spur node."""
    nodes = {1: (0, 0), 2: (100, 0), 3: (100, 100), 4: (0, 100), 5: (-50, 0)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3, 4, 1], {"highway": "residential"}),
            (11, [5, 1], {"highway": "residential"}), bw]
    g = graph_of(write_osm(tmp_path / "loop.osm", {**nodes, **bn}, ways))
    assert g.locations.height == 45
    # along: 39 x 2 + 4 x 2; across node 1: 3 ends -> 6
    assert g.edges.height == 78 + 8 + 6
    check_invariants(g, 10.0)


# -- real extracts -----------------------------------------------------------------------------

@pytest.mark.parametrize("city", sorted(SMALL))
@pytest.mark.parametrize("service", [False, True])
def test_real_extract_invariants(city, service):
    mcfg = MapConfig(road_classes=("car", "service") if service else ("car",))
    g = graph_of(extract(city), mcfg=mcfg, bbox=SMALL[city])
    assert g.locations.height > 100
    check_invariants(g, 10.0)
    # along-road spacing within each segment is L/k <= 1.5 x spacing
    L = g.locations
    same = L["segment_id"].to_numpy()[1:] == L["segment_id"].to_numpy()[:-1]
    step = np.hypot(np.diff(L["x_m"].to_numpy()), np.diff(L["y_m"].to_numpy()))[same]
    assert step.max() <= 15.0 + 1e-6


def test_real_extract_respect_oneway():
    g = graph_of(extract("london"), GraphConfig(respect_oneway=True), bbox=SMALL["london"])
    g2 = graph_of(extract("london"), GraphConfig(respect_oneway=False), bbox=SMALL["london"])
    assert g.locations.height == g2.locations.height
    assert g.nodes.height < g2.nodes.height  # London's City streets have one-way roads
    check_invariants(g, 10.0, two_way=False)


def test_london_whole_extract_location_count():
    """42.4 km of car road in the bbox (SOURCES.md), less ~2.6 km in tunnels, at 10 m."""
    g = graph_of(extract("london"))
    assert 4000 <= g.locations.height <= 4300
    assert g.nodes.height == 2 * g.locations.height


# -- I/O, schema checks -------------------------------------------------------------------------

def test_write_load_roundtrip(tmp_path):
    g = graph_of(t_junction_map(tmp_path))
    with pytest.raises(SchemaError, match="without a BSD"):
        write_graph(g, tmp_path / "g0")
    g = g.with_bsd(np.arange(g.n_nodes) % 16)
    write_graph(g, tmp_path / "g")
    back = load_graph(tmp_path / "g")
    assert back.locations.equals(g.locations) and back.nodes.equals(g.nodes)
    assert back.edges.equals(g.edges) and back.crs == "EPSG:32630"
    assert sum(back.bsd_histogram().values()) == g.n_nodes


def test_validate_catches_violations(tmp_path):
    g = graph_of(t_junction_map(tmp_path)).with_bsd(np.zeros(60, np.uint8))
    bad = [
        (g.nodes.with_columns(pl.lit(360.0).alias("heading_deg")), None, "outside \\[0, 360\\)"),
        (g.nodes.with_columns(pl.lit(16, pl.UInt8).alias("bsd")), None, "value\\(s\\) > 15"),
        (g.nodes.with_columns(pl.Series("node_id", [0] + list(range(59)), dtype=pl.Int32)), None,
         "duplicate id"),
        (None, pl.concat([g.edges, pl.DataFrame({"src": [0], "dst": [999], "turn": [False]},
                                                 schema=g.edges.schema)]), "dangling"),
        (None, g.edges.reverse(), "not sorted"),
        (g.nodes.with_columns(pl.col("node_id").cast(pl.Int64)), None, "expected Int32"),
    ]
    for nodes, edges, msg in bad:
        gg = Graph(g.locations, nodes if nodes is not None else g.nodes,
                   edges if edges is not None else g.edges)
        with pytest.raises(SchemaError, match=msg):
            gg.validate()


def test_load_graph_missing(tmp_path):
    with pytest.raises(SchemaError, match="graph stage incomplete"):
        load_graph(tmp_path)


# -- capture graphs ---------------------------------------------------------------------------



def test_import_capture_graph():
    nodes, edges = capture_tables()
    g = import_capture_graph(nodes, edges, GraphConfig())
    assert g.counts() == {"locations": 3, "nodes": 6, "edges": 4, "turn_edges": 2}
    assert g.nodes["source_node_id"].to_list() == [100, 101, 102, 103, 104, 105]
    assert g.nodes["location_id"].to_list() == [0, 0, 1, 1, 2, 2]
    e = {(a, b): t for a, b, t in g.edges.iter_rows()}
    assert e == {(0, 2): False, (2, 4): True, (3, 1): False, (5, 3): True}
    assert g.nodes["grid_heading_deg"].null_count() == 6
    assert g.locations["x_m"].null_count() == 0 and g.crs == "EPSG:32630"
    assert g.bsd_histogram()["1111"] == 1
    # turn threshold from config: 100 deg -> the 90 deg turns no longer count
    assert import_capture_graph(nodes, edges, GraphConfig(turn_threshold_deg=100)).counts()["turn_edges"] == 0


def test_import_capture_without_positions_and_bsd_strings():
    nodes, edges = capture_tables()
    nodes = nodes.with_columns(pl.lit(None, pl.Float64).alias("lon"), pl.lit(None, pl.Float64).alias("lat"),
                               pl.Series("bsd", ["0000", "1111", "0101", "1010", "0010", "0011"]))
    g = import_capture_graph(nodes, edges)
    assert g.crs is None and g.locations["x_m"].null_count() == 3
    assert g.nodes["bsd"].to_list() == [0, 15, 5, 10, 2, 3]


@pytest.mark.parametrize("change,msg", [
    (lambda n, e: (n.with_columns(pl.Series("node_id", [100, 100, 102, 103, 104, 105])), e),
     "duplicate id"),
    (lambda n, e: (n.with_columns(pl.Series("heading_deg", [0.0, 360.0, 0, 180, 90, -1])), e),
     "2 value\\(s\\) outside \\[0, 360\\)"),
    (lambda n, e: (n.with_columns(pl.Series("bsd", [0, 16, 5, 10, 2, 3])), e), "outside 0..15"),
    (lambda n, e: (n, pl.DataFrame({"src": [100], "dst": [555]})), "dangling"),
    (lambda n, e: (n, pl.DataFrame({"src": [100], "dst": [100]})), "self loop"),
    (lambda n, e: (n, pl.DataFrame({"src": [100], "dst": [101]})), "same location"),
    (lambda n, e: (n.drop("heading_deg"), e), "missing column"),
    (lambda n, e: (n.with_columns(pl.Series("bsd", ["01", "1111", "0101", "1010", "0010", "0011"])), e),
     "FBLR bit strings"),
])
def test_import_capture_errors(change, msg):
    nodes, edges = change(*capture_tables())
    with pytest.raises(SchemaError, match=msg):
        import_capture_graph(nodes, edges)


# -- stage with descriptors -----------------------------------------------------------------

def test_graph_stage_writes_bsd(tmp_path):
    """T junction with a building: the stage fills BSDs (via bsdpipe.stages.descriptors) and records
    counts + histogram; the node 5 m before J heading for it sees the junction in front."""
    cfg = Config()
    v = Warehouse(tmp_path / "wh").city("t").build_dir("d")
    ingest_stage(v, t_junction_map(tmp_path), cfg)
    graph_stage(v, cfg)
    info = v.manifest()["stages"]["graph"]
    assert info["nodes"] == 60 and sum(info["bsd_histogram"].values()) == 60
    g = load_graph(v.stage_path("graph"))
    L = g.locations
    x, y = L["x_m"].to_numpy(), L["y_m"].to_numpy()
    loc = loc_of(g)
    h = g.nodes["heading_deg"].to_numpy()
    bsd = g.nodes["bsd"].to_numpy()
    xj = x.min() + 95.0
    # node on A, 5 m west of J, heading east: junction front; its reverse: junction back
    i_loc = int(np.argmin(np.hypot(x - (xj - 5), y - y.min())))
    east = np.flatnonzero((loc == i_loc) & (angle_diff_deg(h, 92.27) < 1))[0]
    west = np.flatnonzero((loc == i_loc) & (angle_diff_deg(h, 272.27) < 1))[0]
    assert bsd[east] & 0b1000 and not bsd[east] & 0b0100
    assert bsd[west] & 0b0100 and not bsd[west] & 0b1000
    # a node 45 m from J (more than the 30 m radius) sees no junction
    far = int(np.argmin(np.hypot(x - (xj - 45), y - y.min())))
    assert (bsd[loc == far] & 0b1100 == 0).all()
