"""Map rules a city exposes, on hand-made maps with known answers: a covered arcade under a
building carries no locations; a junction on another layer does not set a road's F/B bits
(a viaduct over a street crossing, and a junction on the viaduct above a street)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from osm_maps import X0, box_building, write_osm

from bsdpipe.core.config import Config
from bsdpipe.ingest.mapstream import ingest_stage
from bsdpipe.ingest.osm import read_osm
from bsdpipe.stages.graph import graph_stage, load_graph
from bsdpipe.store.warehouse import Warehouse


def _arcade_map(tmp_path, covered: str):
    """Street A (x -150..150, y 0); street C north from A's middle node 2 to y 100, running
    under a building (x -10..10, y 30..70) with covered=<covered>."""
    nodes = {1: (-150, 0), 2: (0, 0), 3: (150, 0), 4: (0, 30), 5: (0, 70), 6: (0, 100)}
    bn, bw = box_building(100, 900, -10, 30, 10, 70)
    ways = [(10, [1, 2, 3], {"highway": "residential"}),
            (11, [2, 4], {"highway": "residential"}),
            (12, [4, 5], {"highway": "residential", "covered": covered, "layer": "0"}),
            (13, [5, 6], {"highway": "residential"}), bw]
    return write_osm(tmp_path / f"arcade-{covered}.osm", {**nodes, **bn}, ways)


@pytest.mark.parametrize("covered", ["arcade", "colonnade", "yes"])
def test_covered_way_carries_no_locations(tmp_path, covered):
    md = read_osm(_arcade_map(tmp_path, covered))
    assert 12 not in md.roads["way_id"].to_list()
    assert sorted(md.roads["way_id"].unique().to_list()) == [10, 11, 13]
    # the arcade still joins the network: its ends are where C's visible parts stop
    assert abs(md.road_km - (0.300 + 0.030 + 0.030)) < 1e-3


def test_covered_no_and_the_earlier_rule(tmp_path):
    assert 12 in read_osm(_arcade_map(tmp_path, "no")).roads["way_id"].to_list()
    from bsdpipe.core.config import MapConfig

    md = read_osm(_arcade_map(tmp_path, "arcade"), MapConfig(covered_any=False))
    assert 12 in md.roads["way_id"].to_list()  # only covered=yes was hidden before


def _viaduct_map(tmp_path):
    """Streets A (y 0, x -200..200) and B (x 0, y -200..200) cross at node X (0, 0), layer 0.
    Viaduct V (layer 1, bridge) runs over them at y 6 from x -200 to 200 with no shared node;
    ramp R (layer 1) leaves V at node Y (60, 6) northwards: a junction on the viaduct."""
    nodes = {1: (-200, 0), 2: (0, 0), 3: (200, 0), 4: (0, -200), 5: (0, 200),
             6: (-200, 6), 7: (60, 6), 8: (200, 6), 9: (60, 200)}
    bn, bw = box_building(100, 900, 150, -150, 190, -110)  # far away: no sight-line effects
    via = {"highway": "primary", "bridge": "viaduct", "layer": "1"}
    ways = [(10, [1, 2, 3], {"highway": "residential"}),
            (11, [4, 2, 5], {"highway": "residential"}),
            (12, [6, 7, 8], via), (13, [7, 9], via), bw]
    return write_osm(tmp_path / "viaduct.osm", {**nodes, **bn}, ways,
                     bounds=(-250, -250, 250, 250))


def _graph(tmp_path, cfg):
    v = Warehouse(tmp_path / f"wh{cfg.digest()}").city("t").build_dir("d")
    ingest_stage(v, _viaduct_map(tmp_path), cfg)
    graph_stage(v, cfg)
    g = load_graph(v.stage_path("graph"))
    from bsdpipe.ingest.mapdata import load_map

    return g, load_map(v.stage_path("map"))


def _node(g, md, way, x, heading):
    """The node of ``way`` nearest to metric (x, way's y) travelling at ``heading`` (true)."""
    L = g.locations.with_row_index("li")
    on = L.filter(pl.col("way_id") == way)
    xs = on["x_m"].to_numpy() - X0
    li = int(on["li"][int(np.argmin(np.abs(xs - x)))])
    nd = g.nodes.filter(pl.col("location_id") == li)
    diff = np.abs((nd["heading_deg"].to_numpy() - heading + 180) % 360 - 180)
    return nd.row(int(np.argmin(diff)), named=True), float(xs[np.argmin(np.abs(xs - x))])


def test_viaduct_does_not_see_the_crossing_below_and_vice_versa(tmp_path):
    g, md = _graph(tmp_path, Config())
    j = {int(r["osm_node_id"]): r for r in md.junctions.iter_rows(named=True)}
    assert sorted(j) == [2, 7]
    assert j[2]["layers"] == [0] and j[7]["layers"] == [1]
    # on the viaduct, 15 m west of the crossing below, heading east: X is 15 m ahead, but on
    # layer 0: no junction in front. Y (layer 1, 75 m on) is out of range.
    v_east, x = _node(g, md, 12, -15, 90.0)
    assert -25 < x < -5
    assert v_east["bsd"] & 0b1000 == 0
    # on street A, 15 m west of the ramp's junction Y above, heading east: Y is ~16 m ahead
    # but on the viaduct: no junction in front; X is 45 m behind (out of range).
    a_east, x = _node(g, md, 10, 45, 90.0)
    assert 40 < x < 50
    assert a_east["bsd"] & 0b1000 == 0
    # the same places see their own layer's junctions: street A heading for X, the viaduct
    # heading for Y
    a_x, _ = _node(g, md, 10, -10, 90.0)
    assert a_x["bsd"] & 0b1000
    v_y, _ = _node(g, md, 12, 50, 90.0)
    assert v_y["bsd"] & 0b1000


def test_viaduct_under_the_earlier_rule_sees_everything(tmp_path):
    cfg = Config().replace(descriptors={"same_layer_junctions": False})
    g, md = _graph(tmp_path, cfg)
    v_east, _ = _node(g, md, 12, -15, 90.0)
    assert v_east["bsd"] & 0b1000  # X below counted as in front of the viaduct
    a_east, _ = _node(g, md, 10, 45, 90.0)
    assert a_east["bsd"] & 0b1000  # Y above counted as in front of the street


def test_bridge_landing_counts_for_both_layers(tmp_path):
    """A bridge (layer 1) ending inside street C (layer 0): the landing junction's ways are on
    layers 0 and 1, so both the bridge and the street see it."""
    from bsdpipe.stages.descriptors import compute_bsd

    nodes = {1: (-100, 50), 2: (0, 50), 3: (100, 50), 4: (0, -100)}
    bn, bw = box_building(100, 900, 60, -90, 90, -60)
    ways = [(10, [1, 2, 3], {"highway": "residential"}),
            (11, [4, 2], {"highway": "primary", "bridge": "yes", "layer": "1"}), bw]
    md = read_osm(write_osm(tmp_path / "landing.osm", {**nodes, **bn}, ways))
    assert md.junctions["layers"].to_list() == [[0, 1]]
    jx, jy = md.junctions["x_m"][0], md.junctions["y_m"][0]
    # a node on the bridge 10 m before the landing, heading north (grid 0), layer 1, and a
    # node on the street 10 m west heading east, layer 0: both see it in front
    x = np.array([jx, jx - 10.0])
    y = np.array([jy - 10.0, jy])
    b = compute_bsd(x, y, np.array([0.0, 90.0]), md.junctions_xy(), md.building_geoms(),
                    Config().descriptors, node_layer=[1, 0],
                    junction_layers=md.junctions["layers"].to_list())
    assert (b & 0b1000).tolist() == [8, 8]
    b2 = compute_bsd(x, y, np.array([0.0, 90.0]), md.junctions_xy(), md.building_geoms(),
                     Config().descriptors, node_layer=[2, 2],
                     junction_layers=md.junctions["layers"].to_list())
    assert (b2 & 0b1000).tolist() == [0, 0]
