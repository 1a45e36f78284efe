"""OSM ingest: hand-made .osm files with known answers, real extracts, bad inputs."""

from __future__ import annotations

import bz2
import json

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import shapely
from conftest import extract
from osm_maps import CRS, PROJ, SMALL, X0, Y0, box_building, lonlat, t_junction_map, write_osm

from bsdpipe.core.config import Config, MapConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import angle_diff_deg, utm_crs
from bsdpipe.ingest.mapdata import load_map, write_map
from bsdpipe.ingest.osm import read_osm

# -- geo ------------------------------------------------------------------------------------

def test_utm_zones():
    assert utm_crs(-0.1, 51.5) == "EPSG:32630"
    assert utm_crs(11.57, 48.14) == "EPSG:32632"
    assert utm_crs(-74.0, 40.7) == "EPSG:32618"
    assert utm_crs(151.2, -33.9) == "EPSG:32756"
    with pytest.raises(InputError, match="not a lon/lat"):
        utm_crs(200.0, 10.0)


def test_grid_convergence_matches_geodesic_bearing():
    """A line drawn due grid-north has the true bearing gamma (London: about +2.27 deg)."""
    from pyproj import Geod

    lon0, lat0 = lonlat(0, 0)
    lon1, lat1 = lonlat(0, 1000)
    az, _, _ = Geod(ellps="WGS84").inv(lon0, lat0, lon1, lat1)
    gamma = PROJ.grid_convergence_deg(lon0, lat0)[0]
    assert 2.0 < gamma < 2.5
    assert abs(((az + 360) % 360) - gamma) < 0.01
    true = PROJ.grid_to_true(0.0, lon0, lat0)[0]
    assert abs(true - gamma) < 1e-9
    back = PROJ.true_to_grid(true, lon0, lat0)[0]
    assert abs(angle_diff_deg(back, 0.0)) < 1e-9
    # wrap: grid 359.0 + gamma -> [0, 360)
    assert 0 <= PROJ.grid_to_true(359.0, lon0, lat0)[0] < 360


# -- hand-made maps --------------------------------------------------------------------------

def test_straight_road(tmp_path):
    bn, bw = box_building(100, 900, 10, 10, 30, 30)
    p = write_osm(tmp_path / "s.osm", {1: (-50, 0), 2: (50, 0), **bn},
                  [(10, [1, 2], {"highway": "residential", "name": "High St"}), bw])
    md = read_osm(p)
    assert md.crs == CRS
    assert md.roads.height == 1
    r = md.roads.row(0, named=True)
    assert (r["u"], r["v"], r["oneway"], r["name"]) == (1, 2, 0, "High St")
    assert abs(r["length_m"] - 100.0) < 0.05
    assert md.junctions.height == 0
    assert md.buildings.height == 1
    g = shapely.from_wkb(md.buildings["geometry"][0])
    assert abs(g.area - 400.0) < 0.5


def test_t_junction_detected_and_split(tmp_path):
    md = read_osm(t_junction_map(tmp_path))
    assert md.junctions.height == 1
    j = md.junctions.row(0, named=True)
    assert j["osm_node_id"] == 2 and j["degree"] == 3
    assert abs(j["x_m"] - X0) < 0.01 and abs(j["y_m"] - Y0) < 0.01
    # A split at J into two 100 m segments, B one segment
    assert md.roads.height == 3
    lens = sorted(md.roads["length_m"].round(1).to_list())
    assert lens == [100.0, 100.0, 100.0]
    a = md.roads.filter(pl.col("way_id") == 10).sort("segment_id")
    assert a.select("u", "v").rows() == [(1, 2), (2, 3)]


def test_two_ways_meeting_end_to_end_is_not_a_junction(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    p = write_osm(tmp_path / "j.osm", {**nodes, **bn},
                  [(10, [1, 2], {"highway": "primary"}), (11, [2, 3], {"highway": "primary"}), bw])
    md = read_osm(p)
    assert md.junctions.height == 0
    assert md.roads.height == 2


def test_oneway_tags(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (200, 0), 5: (300, 0)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2], {"highway": "primary", "oneway": "yes"}),
            (11, [3, 2], {"highway": "primary", "oneway": "-1"}),  # reversed: runs 2 -> 3
            (12, [3, 4], {"highway": "primary", "junction": "roundabout"}),
            (13, [4, 5], {"highway": "primary", "oneway": "no"}), bw]
    md = read_osm(write_osm(tmp_path / "o.osm", {**nodes, **bn}, ways, bounds=(-500, -500, 500, 500)))
    r = {row["way_id"]: row for row in md.roads.iter_rows(named=True)}
    assert [r[w]["oneway"] for w in (10, 11, 12, 13)] == [1, 1, 1, 0]
    assert (r[11]["u"], r[11]["v"]) == (2, 3)  # geometry reversed for oneway=-1
    xs = shapely.get_coordinates(shapely.from_wkb(r[11]["geometry"]))[:, 0]
    assert xs[0] < xs[-1]


def test_tunnel_and_covered_dropped_but_tunnel_mouth_is_junction(tmp_path):
    md = read_osm(t_junction_map(tmp_path, {"tunnel": "yes", "layer": "-1"}))
    assert md.roads["way_id"].unique().to_list() == [10]
    assert abs(md.road_km - 0.2) < 1e-3
    # the tunnel mouth at J is a visible junction of three road ends
    assert md.junctions["osm_node_id"].to_list() == [2]
    md2 = read_osm(t_junction_map(tmp_path, {"covered": "yes"}, name="c.osm"))
    assert md2.roads["way_id"].unique().to_list() == [10]
    md3 = read_osm(t_junction_map(tmp_path, {"tunnel": "no"}, name="n.osm"))
    assert sorted(md3.roads["way_id"].unique().to_list()) == [10, 11]
    # exclude_tunnels=False keeps the tunnel as a road
    md4 = read_osm(t_junction_map(tmp_path, {"tunnel": "yes"}, name="k.osm"),
                   MapConfig(exclude_tunnels=False))
    assert sorted(md4.roads["way_id"].unique().to_list()) == [10, 11]


def test_junction_inside_tunnel_does_not_count(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (0, 100), 5: (0, -300), 6: (100, -300)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    t = {"highway": "primary", "tunnel": "yes"}
    ways = [(10, [1, 2, 3], t), (11, [2, 4], t), (12, [5, 6], {"highway": "primary"}), bw]
    md = read_osm(write_osm(tmp_path / "u.osm", {**nodes, **bn}, ways))
    assert md.junctions.height == 0
    assert md.roads["way_id"].to_list() == [12]


def test_bridge_on_other_layer_does_not_join(tmp_path):
    """A (layer 0) and bridge B (layer 1) share node X inside both ways: no junction there.
    The bridge's end Y lies inside road C on layer 0: that end joins (a T junction)."""
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0),  # A through X=2
             4: (0, -100), 6: (0, 100),  # B: 4 -> X -> 6 (6 = Y)
             7: (-100, 100), 8: (100, 100)}  # C through Y
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3], {"highway": "primary"}),
            (11, [4, 2, 6], {"highway": "primary", "bridge": "yes", "layer": "1"}),
            (12, [7, 6, 8], {"highway": "primary"}), bw]
    md = read_osm(write_osm(tmp_path / "b.osm", {**nodes, **bn}, ways))
    assert md.junctions["osm_node_id"].to_list() == [6]
    assert md.junctions["degree"].to_list() == [3]
    a = md.roads.filter(pl.col("way_id") == 10)
    assert a.height == 1 and a.select("u", "v").row(0) == (1, 3)  # not split at X
    b = md.roads.filter(pl.col("way_id") == 11)
    assert b.height == 1 and b["layer"].to_list() == [1]
    # the bridge's end meets C on C's layer
    assert b.select("v", "v_layer").row(0) == (6, 0)


def test_same_layer_crossing_is_junction(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (0, -100), 6: (0, 100)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3], {"highway": "primary"}), (11, [4, 2, 6], {"highway": "primary"}), bw]
    md = read_osm(write_osm(tmp_path / "x.osm", {**nodes, **bn}, ways))
    assert md.junctions.select("osm_node_id", "degree").rows() == [(2, 4)]
    assert md.roads.height == 4


def test_highway_classes_and_service(tmp_path):
    nodes = {1: (-100, 0), 2: (0, 0), 3: (100, 0), 4: (0, 100), 5: (0, -100)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    ways = [(10, [1, 2, 3], {"highway": "residential"}), (11, [2, 4], {"highway": "service"}),
            (12, [2, 5], {"highway": "footway"}), bw]
    p = write_osm(tmp_path / "h.osm", {**nodes, **bn}, ways)
    car = read_osm(p)
    assert car.roads["way_id"].unique().to_list() == [10] and car.junctions.height == 0
    svc = read_osm(p, MapConfig(road_classes=("car", "service")))
    assert sorted(svc.roads["way_id"].unique().to_list()) == [10, 11]
    assert svc.junctions["degree"].to_list() == [3]
    ped = read_osm(p, MapConfig(road_classes=("car", "service", "pedestrian")))
    assert ped.junctions["degree"].to_list() == [4]


def test_clip_to_header_bbox_keeps_direction_and_marks_clip_points(tmp_path):
    # road from x=-300 to x=300 through a box [-100, 100]; a junction at x=130 lies outside the
    # box but within context_m (50 m) and must be kept; one at x=250 must not.
    nodes = {1: (-300, 0), 2: (130, 0), 3: (250, 0), 4: (300, 0), 5: (130, 50), 6: (250, 50)}
    bn, bw = box_building(100, 900, 20, 20, 60, 60)
    # buildings 25-35 m outside the box (kept: within context_m = 50 m) and 85-95 m (dropped)
    bn2, bw2 = box_building(110, 901, -40, -135, -20, -125)
    bn3, bw3 = box_building(120, 902, -40, -195, -20, -185)
    ways = [(10, [1, 2, 3, 4], {"highway": "primary"}), (11, [2, 5], {"highway": "primary"}),
            (12, [3, 6], {"highway": "primary"}), bw, bw2, bw3]
    md = read_osm(write_osm(tmp_path / "c.osm", {**nodes, **bn, **bn2, **bn3}, ways,
                            bounds=(-100, -100, 100, 100)))
    assert sorted(md.buildings["osm_id"].to_list()) == [900, 901]
    assert md.roads.height == 1
    r = md.roads.row(0, named=True)
    assert (r["u"], r["v"]) == (-1, -1)  # both ends are clip points
    xy = shapely.get_coordinates(shapely.from_wkb(r["geometry"]))
    assert xy[0, 0] < xy[-1, 0]  # direction of the way kept
    # the clip points lie on the box's west / east meridians (the UTM grid is rotated by the
    # meridian convergence, so the piece is a little longer than 200 m) and on the road
    lon, _lat = PROJ.to_lonlat(xy[[0, -1], 0], xy[[0, -1], 1])
    assert lon == pytest.approx([md.bbox[0], md.bbox[2]], abs=1e-9)
    assert np.abs(xy[[0, -1], 1] - Y0).max() < 0.01  # lon/lat interpolation: mm
    assert 200.0 < r["length_m"] < 200.0 * 1.05
    assert md.junctions["osm_node_id"].to_list() == [2]


def test_user_bbox(tmp_path):
    p = t_junction_map(tmp_path)
    w, s = lonlat(-50, -50)
    e, n = lonlat(50, 50)
    md = read_osm(p, bbox=(w, s, e, n))
    assert 0.15 < md.road_km < 0.155  # 100 m of A, 50 m of B (+ the box is rotated on the grid)
    assert md.bbox == pytest.approx((w, s, e, n))
    assert md.junctions.height == 1


def test_buildings_multipolygon_roof_part_heights(tmp_path):
    nodes = {1: (-100, 0), 2: (100, 0)}
    n1, w1 = box_building(100, 900, 10, 10, 30, 30, {"building": "yes", "height": "12 m"})
    n2, w2 = box_building(110, 901, 40, 10, 60, 30, {"building": "roof"})
    n3, w3 = box_building(120, 902, 70, 10, 90, 30, {"building:part": "yes"})
    n4, w4 = box_building(130, 903, -60, 10, -20, 50, {})  # outer of the relation
    n5, w5 = box_building(140, 904, -50, 20, -30, 40, {})  # hole
    n6, w6 = box_building(150, 905, 10, -40, 30, -20, {"building": "house", "building:levels": "4"})
    n7, w7 = box_building(160, 906, 400, 400, 420, 420)  # far outside bbox + context
    rel = (50, [("way", 903, "outer"), ("way", 904, "inner")],
           {"type": "multipolygon", "building": "yes", "height": "40ft"})
    p = write_osm(tmp_path / "b.osm", {**nodes, **n1, **n2, **n3, **n4, **n5, **n6, **n7},
                  [(10, [1, 2], {"highway": "residential"}), w1, w2, w3, w4, w5, w6, w7], [rel],
                  bounds=(-150, -150, 150, 150))
    md = read_osm(p)
    b = {(r["osm_type"], r["osm_id"]): r for r in md.buildings.iter_rows(named=True)}
    assert set(b) == {("way", 900), ("relation", 50), ("way", 905)}
    assert b[("way", 900)]["height_m"] == 12.0 and b[("way", 900)]["levels"] is None
    assert b[("way", 905)]["levels"] == 4.0 and b[("way", 905)]["height_m"] == 12.0
    assert abs(b[("relation", 50)]["height_m"] - 12.192) < 1e-6
    mp = shapely.from_wkb(b[("relation", 50)]["geometry"])
    assert abs(mp.area - (1600 - 400)) < 1.0  # hole subtracted
    assert sorted(md.buildings["building_id"].to_list()) == [0, 1, 2]
    assert shapely.from_wkb(b[("way", 900)]["geometry"]).geom_type == "Polygon"
    md2 = read_osm(p, MapConfig(building_roof=True, building_parts=True))
    kinds = sorted(md2.buildings["building"].to_list())
    assert kinds == ["house", "part:yes", "roof", "yes", "yes"]


def test_read_bz2_and_roundtrip(tmp_path):
    p = t_junction_map(tmp_path)
    pb = tmp_path / "t.osm.bz2"
    pb.write_bytes(bz2.compress(p.read_bytes()))
    md, mdb = read_osm(p), read_osm(pb)
    assert md.roads.drop("geometry").equals(mdb.roads.drop("geometry"))
    write_map(md, tmp_path / "map")
    back = load_map(tmp_path / "map")
    assert back.crs == md.crs and back.bbox == pytest.approx(md.bbox)
    assert back.roads.equals(md.roads) and back.buildings.equals(md.buildings)
    assert back.junctions.equals(md.junctions)
    geo = json.loads(pq.read_schema(tmp_path / "map" / "roads.parquet").metadata[b"geo"])
    col = geo["columns"]["geometry"]
    assert col["encoding"] == "WKB" and col["geometry_types"] == ["LineString"]
    assert col["crs"]["id"] == {"authority": "EPSG", "code": 32630}
    geo_b = json.loads(pq.read_schema(tmp_path / "map" / "buildings.parquet").metadata[b"geo"])
    assert geo_b["columns"]["geometry"]["geometry_types"] == ["Polygon"]


# -- bad input --------------------------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_osm(tmp_path / "nope.osm.pbf")


def test_truncated_and_corrupt_pbf(tmp_path):
    src = extract("nyc").read_bytes()
    t = tmp_path / "trunc.osm.pbf"
    t.write_bytes(src[: len(src) // 2])
    with pytest.raises(InputError, match="truncated or corrupt"):
        read_osm(t)
    g = tmp_path / "garbage.osm.pbf"
    g.write_bytes(b"\x00\x00\x00\x0fthis is not a pbf file at all" * 10)
    with pytest.raises(InputError, match="truncated or corrupt"):
        read_osm(g)
    e = tmp_path / "empty.osm.pbf"
    e.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        read_osm(e)


def test_truncated_xml(tmp_path):
    p = t_junction_map(tmp_path)
    t = tmp_path / "cut.osm"
    t.write_text(p.read_text()[:400])
    with pytest.raises(InputError, match="truncated or corrupt"):
        read_osm(t)


def test_unknown_suffix(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("hello")
    with pytest.raises(InputError, match="unknown format"):
        read_osm(p)


def test_no_roads(tmp_path):
    bn, bw = box_building(100, 900, 10, 10, 30, 30)
    p = write_osm(tmp_path / "nr.osm", {1: (0, 0), 2: (50, 0), **bn},
                  [(10, [1, 2], {"highway": "footway"}), bw])
    with pytest.raises(InputError, match="no roads of the selected classes"):
        read_osm(p)


def test_no_roads_in_bbox(tmp_path):
    p = t_junction_map(tmp_path)
    w, s = lonlat(200, 200)
    e, n = lonlat(400, 400)
    with pytest.raises(InputError, match="no roads of the selected classes .* inside the bbox"):
        read_osm(p, bbox=(w, s, e, n))


def test_no_buildings(tmp_path):
    p = write_osm(tmp_path / "nb.osm", {1: (0, 0), 2: (50, 0)},
                  [(10, [1, 2], {"highway": "residential"})])
    with pytest.raises(InputError, match="no buildings .*`allow_no_buildings`"):
        read_osm(p)
    md = read_osm(p, MapConfig(allow_no_buildings=True))
    assert md.buildings.height == 0 and md.roads.height == 1


def test_bbox_outside_data(tmp_path):
    p = t_junction_map(tmp_path)
    with pytest.raises(InputError, match="outside the data"):
        read_osm(p, bbox=(10.0, 10.0, 10.1, 10.1))
    with pytest.raises(InputError, match="W < E"):
        read_osm(p, bbox=(1.0, 10.0, 0.5, 10.1))
    with pytest.raises(InputError, match="four numbers"):
        read_osm(p, bbox="a,b,c")


def test_config_checks():
    with pytest.raises(ConfigError, match="context_m"):
        MapConfig(context_m=-1)
    with pytest.raises(ConfigError, match="unknown class"):
        MapConfig(road_classes=("cars",))


def test_ingest_stage_context_must_cover_radius(tmp_path):
    from bsdpipe.store.warehouse import Warehouse

    cfg = Config.from_dict({"map": {"context_m": 10.0}})
    v = Warehouse(tmp_path / "wh").city("t").build_dir("d")
    with pytest.raises(ConfigError, match=r"context_m.*radius_m"):
        from bsdpipe.ingest.mapstream import ingest_stage

        ingest_stage(v, t_junction_map(tmp_path), cfg)
    assert not v.has_stage("map")


# -- real extracts ------------------------------------------------------------------------------



@pytest.mark.parametrize("city", sorted(SMALL))
def test_real_extract_small_bbox(city):
    md = read_osm(extract(city), bbox=SMALL[city])
    assert md.roads.height > 10 and md.buildings.height > 50 and md.junctions.height > 3
    # every road segment lies inside the clip box (tolerance: 1 mm)
    proj = md.projection
    from bsdpipe.core.geo import bbox_polygon_metric

    clip = shapely.buffer(bbox_polygon_metric(proj, md.bbox), 0.001)
    assert shapely.covered_by(md.road_geoms(), clip).all()
    # dense ids, positive lengths, u/v are OSM nodes or -1
    assert md.roads["segment_id"].to_list() == list(range(md.roads.height))
    assert (md.roads["length_m"] > 0).all()
    assert md.buildings["building_id"].to_list() == list(range(md.buildings.height))
    assert shapely.is_valid(md.building_geoms()).all()
    assert ((md.roads["u"] > 0) | (md.roads["u"] == -1)).all()
    # junction degrees >= 3, inside bbox + context
    assert (md.junctions["degree"] >= 3).all()
    ctx = shapely.buffer(bbox_polygon_metric(proj, md.bbox), 50.0 + 0.01, join_style="mitre")
    assert shapely.contains_xy(ctx, md.junctions["x_m"].to_numpy(), md.junctions["y_m"].to_numpy()).all()


def test_london_counts_and_tunnels():
    """Whole London extract, car roads: 42.4 km inside the bbox (SOURCES.md) less tunnels."""
    md_all = read_osm(extract("london"), MapConfig(exclude_tunnels=False))
    assert 42.0 < md_all.road_km < 42.9
    md = read_osm(extract("london"))
    assert 39.0 < md.road_km < md_all.road_km - 1.0  # tunnels removed
    assert md.crs == "EPSG:32630"
    assert 1900 < md.buildings.height < 2200
    assert md.bbox == pytest.approx((-0.1141636, 51.5107253, -0.093166, 51.5232569))
    # london has multipolygon buildings
    assert (md.buildings["osm_type"] == "relation").sum() >= 20
    assert np.isfinite(md.roads["length_m"].to_numpy()).all()


def test_multipolygon_with_two_outers(tmp_path):
    n1, w1 = box_building(100, 900, 10, 10, 30, 30, {})
    n2, w2 = box_building(110, 901, 40, 10, 60, 30, {})
    rel = (50, [("way", 900, "outer"), ("way", 901, "outer")],
           {"type": "multipolygon", "building": "yes"})
    p = write_osm(tmp_path / "m.osm", {1: (-100, 0), 2: (100, 0), **n1, **n2},
                  [(10, [1, 2], {"highway": "residential"}), w1, w2], [rel])
    md = read_osm(p)
    assert md.buildings.select("osm_type", "osm_id").rows() == [("relation", 50)]
    g = shapely.from_wkb(md.buildings["geometry"][0])
    assert g.geom_type == "MultiPolygon" and len(g.geoms) == 2 and abs(g.area - 800) < 1


def test_no_header_bbox_clips_to_road_extent(tmp_path):
    from bsdpipe.ingest.osm import header_bbox

    bn, bw = box_building(100, 900, 10, 10, 30, 30)
    p = write_osm(tmp_path / "nb.osm", {1: (-50, 0), 2: (50, 5), **bn},
                  [(10, [1, 2], {"highway": "residential"}), bw], bounds=None)
    assert header_bbox(p) is None
    md = read_osm(p)
    w, s = lonlat(-50, 0)
    e, n = lonlat(50, 5)
    assert md.bbox == pytest.approx((w, s, e, n), abs=2e-7)
    assert abs(md.road_km - 0.1001) < 1e-3


def test_real_extract_same_result_from_xml_bz2(tmp_path):
    """NYC re-encoded by osmium as .osm.bz2 (header bbox carried over) reads identically."""
    import osmium

    src = extract("nyc")
    r = osmium.io.Reader(str(src))
    header = r.header()
    r.close()
    out = tmp_path / "nyc.osm.bz2"
    w = osmium.SimpleWriter(str(out), header=header)
    for obj in osmium.FileProcessor(str(src)):
        if obj.is_node():
            w.add_node(obj)
        elif obj.is_way():
            w.add_way(obj)
        elif obj.is_relation():
            w.add_relation(obj)
    w.close()
    a, b = read_osm(src), read_osm(out)
    assert a.bbox == pytest.approx(b.bbox)
    assert a.counts() == b.counts()
    assert a.roads.drop("geometry").equals(b.roads.drop("geometry"))
    assert a.buildings.drop("geometry").equals(b.buildings.drop("geometry"))
