"""Renderer: seeded bytes, tiled ground = one raster, direct views = crops of a panorama,
road markings from the map, the label-visibility oracle on a hand-made junction with known
answers."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import polars as pl
import pytest
import shapely
from test_vision import CRS, E0, N0, _flat_cfg, synth_city

from bsdpipe.core.config import DescriptorConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.vision_config import CROP_GEOMETRIES, CropConfig, render_preset
from bsdpipe.vision import oracle as O
from bsdpipe.vision import render as R
from bsdpipe.vision import roads as rd
from bsdpipe.vision.ground import TILE
from bsdpipe.vision.panorama import extract_crops, pinhole_rays

# one worker compiles the render kernels (conftest: groups under xdist)
pytestmark = pytest.mark.xdist_group("kernels-vision")


def synth_map():
    """The + junction of ``synth_city`` with OSM-like vertex ids (junction id 100) and a
    junction table, as the map stage writes them."""
    m, g = synth_city()
    roads = m.roads.with_columns(
        pl.Series("u", [1, 100, 100, 4], dtype=pl.Int64),
        pl.Series("v", [100, 2, 3, 100], dtype=pl.Int64),
        pl.Series("way_id", [11, 11, 12, 12], dtype=pl.Int64),
        pl.Series("oneway", [0, 0, 0, 0], dtype=pl.Int8))
    junctions = pl.DataFrame({"osm_node_id": [100], "x_m": [E0], "y_m": [N0], "degree": [4]})
    m = SimpleNamespace(roads=roads, buildings=m.buildings, junctions=junctions, crs=CRS,
                        bbox=(-3.0, 51.5, -2.99, 51.51), info={})
    return m, g


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    m, g = synth_map()
    cfg = render_preset("train", width=256, height=128, seed=4)
    nid = [3, 40, 77]
    a = R.render_city(m, g, tmp_path / "a", cfg, node_ids=nid, workers=2)
    R.render_city(m, g, tmp_path / "b", cfg, node_ids=nid, workers=1)
    R.render_city(m, g, tmp_path / "c", render_preset("train", width=256, height=128, seed=5),
                      node_ids=nid)
    assert a["panoramas"] == 3
    for f in ("n0000003.jpg", "n0000040.jpg", "n0000077.jpg"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes()
        assert (tmp_path / "a" / f).read_bytes() != (tmp_path / "c" / f).read_bytes()
    scene = R.prepare_scene(m, cfg)
    crop = CropConfig(size=64)
    v1 = R.render_views(scene, E0 - 30, N0, 90.0, cfg, crop, seed=9)
    v2 = R.render_views(R.prepare_scene(m, cfg), E0 - 30, N0, 90.0, cfg, crop, seed=9)
    assert v1.shape == (4, 64, 64, 3) and np.array_equal(v1, v2)
    assert not np.array_equal(v1, R.render_views(scene, E0 - 30, N0, 90.0, cfg, crop, seed=10))


def test_tiled_ground_equals_one_raster():
    m, _ = synth_map()
    cfg = _flat_cfg(width=512, height=256)
    scene = R.prepare_scene(m, cfg)
    gd = scene.ground
    full = gd.full_raster()
    assert full.shape == (gd.nty * TILE, gd.ntx * TILE) and gd.ntx * gd.nty > 4
    for t in np.flatnonzero(gd.occupied):
        ty, tx = divmod(int(t), gd.ntx)
        assert np.array_equal(gd.tile(t), full[ty * TILE:(ty + 1) * TILE, tx * TILE:(tx + 1) * TILE])
    classes = set(np.unique(full).tolist())
    assert {rd.G_PAVE, rd.G_ROAD, rd.G_KERB, rd.G_WHITE} <= classes
    gd.capacity = 40  # a small pool: tiles are evicted and painted again between cameras
    for x, y, h in ((E0 - 25, N0, 90.0), (E0 + 60, N0, 270.0), (E0, N0 - 120, 0.0), (E0 - 25, N0, 45.0)):
        a = R.render_panorama(scene, x, y, h, cfg, seed=2)
        b = R.render_panorama(scene, x, y, h, cfg, seed=2, full_ground=full)
        assert np.array_equal(a, b)
    assert 0 < gd.tiles_in_use() <= gd.capacity  # the pool stays bounded


def test_direct_views_match_crops_of_the_panorama():
    m, _ = synth_map()
    cfg = _flat_cfg(width=2048, height=1024, markings=False)
    scene = R.prepare_scene(m, cfg)
    for geom in ("square", "horizon"):
        crop = CropConfig(size=96, **CROP_GEOMETRIES[geom])
        pano = R.render_panorama(scene, E0 - 25, N0, 90.0, cfg, seed=3)
        cut = extract_crops(pano, 90.0, 90.0, crop).astype(float)
        direct = R.render_views(scene, E0 - 25, N0, 90.0, cfg, crop, seed=3).astype(float)
        assert np.abs(cut - direct).mean() < 6.0, geom


def test_crop_geometry_round_trip_and_checks():
    crop = CropConfig(size=101, **CROP_GEOMETRIES["horizon"])
    az, el = pinhole_rays(crop.size, crop.hfov_deg, crop.vfov_deg, crop.centre_el_deg)
    u, v, front = O.crop_pixel(az, el, crop)
    cols, rows = np.meshgrid(np.arange(101) + 0.5, np.arange(101) + 0.5)
    assert front.all() and np.allclose(u, cols, atol=1e-6) and np.allclose(v, rows, atol=1e-6)
    assert el[50, 50] == pytest.approx(-2.0, abs=1e-9)
    assert el[0, 50] == pytest.approx(-2 + 20, abs=1.2) and el[-1, 50] == pytest.approx(-2 - 20, abs=1.2)
    with pytest.raises(ConfigError, match="vfov_deg"):
        CropConfig(vfov_deg=5.0)
    with pytest.raises(ConfigError, match="appearance"):
        render_preset("default", appearance="sepia")
    assert render_preset("heldout").appearance == "heldout"
    assert render_preset("train").appearance == "standard"


def test_markings_from_the_map():
    m, _ = synth_map()
    road_g = shapely.from_wkb(np.asarray(m.roads["geometry"].to_list(), dtype=object))
    hw = m.roads["highway"].to_list()
    half = rd.half_widths(hw, [11, 11, 12, 12], {12: 4})
    assert half[0] == 4.0 and half[2] == pytest.approx(4 * rd.DEFAULT_LANE_M / 2)
    jid, jxy = np.array([100]), np.array([[E0, N0]])
    layers = rd.ground_shapes(road_g, hw, half, rd.pavement_widths(hw), np.zeros(4, np.int8),
                              np.array([2, 2, 4, 4]), np.array([1, 100, 100, 4]),
                              np.array([100, 2, 3, 100]), jid, jxy, np.zeros((0, 2)),
                              np.array([[E0 - 60.0, N0]]), np.zeros(0, object), False)
    assert [c for c, _ in layers] == [rd.G_PAVE, rd.G_KERB, rd.G_ROAD, rd.G_WHITE, rd.G_WHITE]
    white = shapely.union_all([shapely.Polygon(s[0]) for c, shp in layers if c == rd.G_WHITE
                               for s in shp])
    # centre dashes stop short of the junction box (the crossing road's half-width + 1 m)
    assert not white.intersects(shapely.Point(E0 - 3, N0).buffer(0.5))
    assert white.intersects(shapely.LineString([(E0 - 100, N0), (E0 - 70, N0)]))
    # the zebra at the crossing node spans the carriageway
    assert white.intersects(shapely.Point(E0 - 60, N0 + 3.0).buffer(0.3))
    # the 4-lane arms get lane lines (two-way: one per direction at half the half-width)
    assert white.intersects(shapely.LineString([(E0 - half[2] / 2, N0 + 30),
                                                 (E0 - half[2] / 2, N0 + 60)]))


def _oracle_inputs():
    m, _ = synth_map()
    cfg = _flat_cfg()
    scene = R.prepare_scene(m, cfg)
    return O.oracle_inputs(m, scene, cfg, DescriptorConfig()), cfg


def test_oracle_junction_ahead_known_answers():
    inp, cfg = _oracle_inputs()
    crop = CropConfig()
    near = O.node_views(inp, cfg, crop, E0 - 20, N0, 90.0, 0b1000, 0, (48, 224))
    f = near[0]
    assert f["view"] == "F" and f["label"]
    (j,) = f["junctions"]
    assert j["distance_m"] == pytest.approx(20.0) and j["labelled"] and j["inside"]
    assert not j["hidden"] and j["opening_px"][224] > j["opening_px"][48] > 0
    # 20 m ahead: its ground point lies below the 30 m line, by hc / d differences
    f_y = crop.focal_y_px
    want = f_y * (2.5 / 20 - 2.5 / 30)
    assert j["rows_from_30m"] == pytest.approx(want, rel=0.02)
    far = O.node_views(inp, cfg, crop, E0 - 40, N0, 90.0, 0, 0, (48, 224))
    (j,) = far[0]["junctions"]
    assert not j["labelled"] and j["rows_from_30m"] < 0
    # the back view of the near camera sees no junction
    assert near[1]["junctions"] == []
    s = O.summarise([near, far], (48, 224), crop)
    assert s["F"]["48"]["visible_pct"] == 100.0
    assert s["F"]["48"]["negatives_with_visible_junction_30_45m_pct"] == 100.0
    assert s["F"]["48"]["observer_balanced_accuracy"] == 1.0
    line = O.line_30m(crop, 2.5, (48,))
    assert line["rows_below_centre"] == pytest.approx(crop.focal_y_px * 2.5 / 30, rel=1e-3)
    tall = O.line_30m(CropConfig(**CROP_GEOMETRIES["horizon"]), 2.5, (48,))
    assert tall["rows_per_m"]["48"] > 2.5 * line["rows_per_m"]["48"]


def test_oracle_gap_known_answers():
    inp, cfg = _oracle_inputs()
    crop = CropConfig()
    # north of (E0 - 45, N0): the 10 m gap between the blocks x in [-50, -40], 8 m away
    gap = O.node_views(inp, cfg, crop, E0 - 45, N0, 90.0, 0b0010, 0, (48,))[2]
    assert gap["view"] == "L" and gap["label"]
    # rays leave the 22 m deep gap (blocks y in [8, 30]) where it is 10 m wide at 30 m
    assert gap["see_through_deg"] == pytest.approx(2 * math.degrees(math.atan(5 / 30)), abs=0.5)
    wall = O.node_views(inp, cfg, crop, E0 - 100, N0, 90.0, 0, 0, (48,))[2]
    assert wall["see_through_deg"] == 0.0
    # the label's 19 rays: the middle one leaves through the gap (no wall within 60 m); the
    # 45 deg one meets the block's front (y = 8 m) 8 sqrt(2) m away, its foot well below
    # the 30 m line
    rays = gap["rays"]
    assert len(rays["depth_m"]) == 19 and rays["depth_m"][9] is None
    assert rays["depth_m"][18] == pytest.approx(8 * math.sqrt(2), abs=0.05)
    assert rays["rows_from_30m"][18] > 5 and not any(rays["foot_hidden"])
    assert rays["building"][9] == -1 and rays["building"][18] >= 0
    dcfg = DescriptorConfig()
    for k in (0.5, 1.0):
        assert O.depth_reader(rays, k, dcfg) and not O.depth_reader(wall["rays"], k, dcfg)
        assert O.depth_reader(rays, k, dcfg, inp.touch, len(inp.buildings))
        assert not O.depth_reader(wall["rays"], k, dcfg, inp.touch, len(inp.buildings))


def _rays(depth, rows, building, hidden=None):
    n = len(depth)
    return {"depth_m": depth, "rows_from_30m": rows, "building": building,
            "foot_hidden": hidden if hidden is not None else [False] * n}


def test_depth_reader_rule_known_answers():
    """The wall-foot reader on hand-made rays: what counts as near, open and a split."""
    dcfg = DescriptorConfig()
    no_touch = np.zeros(0, np.int64)
    one = _rays([10.0] * 19, [8.0] * 19, [0] * 19)
    assert not O.depth_reader(one, 1.0, dcfg) and not O.depth_reader(one, 1.0, dcfg, no_touch, 2)
    # two coplanar facades, 10 m away, that do not touch: the map's identity sees the gap,
    # the wall distances show no step
    two = _rays([10.0] * 19, [8.0] * 19, [0] * 9 + [1] * 10)
    assert not O.depth_reader(two, 1.0, dcfg) and O.depth_reader(two, 1.0, dcfg, no_touch, 2)
    # the same two buildings touching: no gap for either reader
    assert not O.depth_reader(two, 1.0, dcfg, np.array([0 * 2 + 1]), 2)
    # a facade set back 6 m between rays 9 and 10: a step in distance
    step = _rays([10.0] * 10 + [16.0] * 9, [8.0] * 10 + [3.0] * 9, [0] * 19)
    assert O.depth_reader(step, 1.0, dcfg)
    # three rays whose walls stand 40 m away (feet 2 rows above the line): open, a gap; at a
    # fifth of the size the feet lie within half a row of the line and read as near (one
    # building: only the map's identity reader, which sees no step, says no gap)
    far = [10.0] * 8 + [40.0] * 3 + [10.0] * 8
    rows = [8.0] * 8 + [-2.0] * 3 + [8.0] * 8
    assert O.depth_reader(_rays(far, rows, [0] * 19), 1.0, dcfg)
    assert O.depth_reader(_rays(far, rows, [0] * 19), 1.0, dcfg, no_touch, 1)
    assert not O.depth_reader(_rays(far, rows, [0] * 19), 0.2, dcfg, no_touch, 1)
    # feet hidden by parked cars: the far walls cannot be placed and count as near
    hid = [False] * 8 + [True] * 3 + [False] * 8
    assert not O.depth_reader(_rays(far, rows, [0] * 19, hid), 1.0, dcfg, no_touch, 1)
    # no wall at all: open ground, not a gap between buildings
    assert not O.depth_reader(_rays([None] * 19, [0.0] * 19, [-1] * 19), 1.0, dcfg)


def test_view_set_is_a_panorama_set(tmp_path):
    from test_vision import _real_city

    from bsdpipe.vision.panorama import decode_crops, read_crops, read_index
    from bsdpipe.vision.viewsets import render_view_set

    v = _real_city(tmp_path / "wh", "lon-v", (-0.1040, 51.5170, -0.1000, 51.5195))
    cfg = render_preset("train", seed=2)
    crop = CropConfig(size=48, **CROP_GEOMETRIES["horizon"])
    info = render_view_set(v, cfg, crop, "tv", n=6)
    assert info["ingested"] == 6 and info["crops"] == 24 and info["crop"]["vfov_deg"] == 40.0
    idx = read_index(v, "tv")
    crops = read_crops(v, "tv")
    assert idx.height == 6 and crops.num_rows == 24
    assert sorted(set(crops["view"].to_pylist())) == [0, 1, 2, 3]
    x = decode_crops(crops["image"].to_pylist())
    assert x.shape == (24, 48, 48, 3) and x.std() > 5
    # the real clip's ground: tiles (a small pool, evicting) = one raster
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.vision.scene import map_features

    md = load_map(v.stage_path("map"))
    small = render_preset("default", width=256, height=128)
    scene = R.prepare_scene(md, small, map_features(md))
    scene.ground.capacity = max(scene.ground.capacity // 2, 40)
    full = scene.ground.full_raster()
    xy = idx.select("lon", "lat").to_numpy()
    for lon, lat in xy[:4]:
        x, y = md.projection.to_metric(np.array([lon]), np.array([lat]))
        a = R.render_panorama(scene, float(x[0]), float(y[0]), 30.0, small, seed=1)
        b = R.render_panorama(scene, float(x[0]), float(y[0]), 30.0, small, seed=1, full_ground=full)
        assert np.array_equal(a, b)
    again = render_view_set(v, cfg, crop, "tv2", n=6)
    assert again["crops"] == 24
    assert read_crops(v, "tv2")["image"].to_pylist() == crops["image"].to_pylist()


def test_lines_interpolate_as_shapely():
    rng = np.random.default_rng(0)
    geoms = np.array([shapely.LineString(rng.uniform(0, 100, (int(k), 2))) for k in
                      rng.integers(2, 9, 40)] + [shapely.LineString([(0, 0), (0, 0), (3, 4)])])
    lines = rd.Lines(geoms)
    li = rng.integers(0, len(geoms), 500)
    d = rng.uniform(-5, 1.1, 500) * shapely.length(geoms)[li]
    want = shapely.get_coordinates(shapely.line_interpolate_point(
        geoms[li], np.clip(d, 0, shapely.length(geoms)[li])))
    assert np.allclose(lines.point(li, d), want, atol=1e-9)


def test_compiled_kernel_matches_the_numpy_reference():
    from bsdpipe.vision import shade as S
    from bsdpipe.vision.look import draw_look

    m, _ = synth_map()
    cfg = render_preset("default", width=512, height=256, trees_per_100m=6.0, cars_per_100m=8.0)
    scene = R.prepare_scene(m, cfg)
    look = draw_look(cfg, 4)
    az = np.radians(90.0 + (np.arange(512) + 0.5) / 512 * 360.0 - 180.0)
    row = np.tan(np.radians(90.0 - (np.arange(256) + 0.5) / 256 * 180.0))
    ref = S.shade_rays(scene, E0 - 25, N0 + 1, az, row.astype(np.float32)[:, None], look, cfg, 4)
    fast = S.shade_fast(scene, E0 - 25, N0 + 1, az, row, np.ones(512), look, cfg, 4)
    diff = np.abs(ref - fast).max(axis=-1)
    # float32 (reference) and float64 (kernel) ground lookups round to another cell at a few
    # pixels (the grain, or a class edge: measured 0.8 % of pixels > 0.1 here)
    assert (diff > 0.1).mean() < 0.02 and np.abs(ref - fast).mean() < 0.01
    assert (diff[:128] > 0.02).mean() < 0.005  # above the horizon: walls and sky agree


def test_locate_cuts_the_geometry_the_model_was_trained_on():
    from pathlib import Path

    from bsdpipe.vision.locate import LocateConfig, capture_views
    from bsdpipe.vision.manifests import Capture

    m, _ = synth_map()
    cfg = _flat_cfg(width=1024, height=512)
    pano = R.render_panorama(R.prepare_scene(m, cfg), E0 - 25, N0, 90.0, cfg, seed=3)
    geom = CROP_GEOMETRIES["horizon"]
    lc = LocateConfig(crop_size=64, crop_vfov_deg=geom["vfov_deg"],
                      crop_centre_el_deg=geom["centre_el_deg"])
    cap = Capture("c0", Path("x.jpg"), yaw_deg=30.0, travel_deg=30.0)
    got, seen = capture_views(pano, cap, lc)
    want = extract_crops(pano, 30.0, 30.0, CropConfig(size=64, **geom))
    assert seen.all() and np.array_equal(got, want)
    square, _ = capture_views(pano, cap, LocateConfig(crop_size=64))
    assert not np.array_equal(square, want)


def test_render_captures_same_pixels_any_workers():
    from bsdpipe.vision.viewsets import render_captures

    m, _ = synth_map()
    cfg = render_preset("train", seed=1)
    scene = R.prepare_scene(m, cfg)
    crop = CropConfig(size=32)
    x = E0 + np.array([-60.0, -20.0, 30.0, -5.0])
    y = N0 + np.array([0.0, 0.0, 0.0, 40.0])
    h = np.array([90.0, 90.0, 270.0, 0.0])
    a = render_captures(scene, x, y, h, cfg, crop, np.arange(4), workers=2)
    b = render_captures(scene, x, y, h, cfg, crop, np.arange(4), workers=1)
    assert a.shape == (4, 4, 32, 32, 3) and np.array_equal(a, b)
    assert np.array_equal(a[1], R.render_views(scene, x[1], y[1], h[1], cfg, crop, seed=1))


def test_tilted_panorama_is_undone_by_locate_pitch_and_roll():
    import cv2

    from bsdpipe.vision.locate import panorama_view_maps
    from bsdpipe.vision.look import tilt_maps
    from bsdpipe.vision.panorama import crop_maps

    rng = np.random.default_rng(0)
    level = cv2.resize(rng.integers(0, 255, (32, 64, 3)).astype(np.uint8), (1024, 512),
                       interpolation=cv2.INTER_CUBIC)
    mx, my = tilt_maps(1024, 512, 0.0, 0.0)
    assert np.abs(mx - (np.arange(1024) + 0.0)[None, :]).max() < 1e-3
    pitch, roll = 5.0, -3.0
    mx, my = tilt_maps(1024, 512, pitch, roll)
    tilted = cv2.remap(level, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    for off in (0.0, 90.0, 180.0, -90.0):
        want = cv2.remap(level, *crop_maps(1024, 512, 64, 90.0, off), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_WRAP).astype(float)
        got = cv2.remap(tilted, *panorama_view_maps(1024, 512, 64, 90.0, off, pitch, roll),
                        cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP).astype(float)
        level_view = cv2.remap(tilted, *crop_maps(1024, 512, 64, 90.0, off), cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_WRAP).astype(float)
        assert np.abs(got - want).mean() < 2.0 < np.abs(level_view - want).mean()


def test_give_way_line_on_the_minor_approach_right_hand_traffic():
    m, _ = synth_map()
    road_g = shapely.from_wkb(np.asarray(m.roads["geometry"].to_list(), dtype=object))
    hw = ["residential", "residential", "residential", "service"]
    half = rd.half_widths(hw)
    layers = rd.ground_shapes(road_g, hw, half, rd.pavement_widths(hw), np.zeros(4, np.int8),
                              np.array([2, 2, 2, 1]), np.array([1, 100, 100, 4]),
                              np.array([100, 2, 3, 100]), np.array([100]), np.array([[E0, N0]]),
                              np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, object), False)
    stop = [shapely.Polygon(s[0]) for c, shp in layers if c == rd.G_STOP for s in shp]
    assert stop
    u = shapely.union_all(stop)
    # the service road (south arm, northbound into the junction): across its right half,
    # the wider road's half-width + 1 m short of the junction
    y = N0 - (half[0] + 1.0)
    assert u.intersects(shapely.Point(E0 + 1.2, y).buffer(0.4))
    assert not u.intersects(shapely.Point(E0 - 1.2, y).buffer(0.4))
    assert u.bounds[3] < N0 - half[0]  # nothing inside the junction box


def test_give_way_on_the_stem_of_a_t_of_equal_roads():
    road_g = np.array([shapely.LineString([(E0 - 100, N0), (E0, N0)]),
                       shapely.LineString([(E0, N0), (E0 + 100, N0)]),
                       shapely.LineString([(E0, N0), (E0, N0 - 100)])])
    hw = ["residential"] * 3
    half = rd.half_widths(hw)
    layers = rd.ground_shapes(road_g, hw, half, rd.pavement_widths(hw), np.zeros(3, np.int8),
                              np.array([2, 2, 2]), np.array([1, 100, 100]), np.array([100, 2, 3]),
                              np.array([100]), np.array([[E0, N0]]), np.zeros((0, 2)),
                              np.zeros((0, 2)), np.zeros(0, object), False)
    stop = shapely.union_all([shapely.Polygon(s[0]) for c, shp in layers if c == rd.G_STOP
                              for s in shp])
    assert not stop.is_empty
    # on the stem (the south arm) only
    assert stop.bounds[3] < N0 - half[0] and stop.bounds[1] > N0 - 10


def test_the_maps_trees_signals_shops_and_open_ground_enter_the_scene():
    from bsdpipe.ingest.features import Features

    m, _ = synth_map()
    to_ll = __import__("pyproj").Transformer.from_crs(CRS, "EPSG:4326", always_xy=True)
    pts = {"tree": (E0 - 70, N0 + 5.5), "signals": (E0, N0 + 0.5), "shop": (E0 - 60, N0 + 9.0)}
    f = Features()
    for kind, (x, y) in pts.items():
        lon, lat = to_ll.transform(x, y)
        f.point_lon.append(lon)
        f.point_lat.append(lat)
        f.point_kind.append(kind)
    park = shapely.box(E0 + 60, N0 - 60, E0 + 120, N0 - 10)
    f.open_areas.append(shapely.to_wkb(shapely.transform(
        park, lambda c: np.column_stack(to_ll.transform(c[:, 0], c[:, 1])))))
    cfg = render_preset("default", trees_per_100m=0.0, cars_per_100m=0.0,
                        missing_building_share=0.0, extra_building_share=0.0)
    bare = R.prepare_scene(m, cfg)
    full = R.prepare_scene(m, cfg, f)
    assert bare.counts["trees"] == 0 and full.counts["trees"] == 1
    # a signal node: a pole (with its head) at each kerb
    assert bare.counts["signal_poles"] == 0 and full.counts["signal_poles"] == 2
    assert bare.counts["shop_fronts"] == 0 and full.counts["shop_fronts"] == 1
    grass = [c for c in full.ground.cls if c == rd.G_GRASS]
    assert len(grass) == 1 and rd.G_GRASS not in set(bare.ground.cls.tolist())
    off = R.prepare_scene(m, render_preset("default", map_trees=False, signals=False,
                                           shop_fronts=False, open_ground=False), f)
    assert off.counts["signal_poles"] == 0 and off.counts["shop_fronts"] == 0


def test_shadows_fall_away_from_the_sun():
    from bsdpipe.vision import shade as S
    from bsdpipe.vision.look import draw_look

    m, _ = synth_map()
    cfg = _flat_cfg(shadows=0.5)
    scene = R.prepare_scene(m, cfg)
    look = draw_look(cfg, 1)
    look.sun_az, look.sun_el = 180.0, 45.0  # sun in the south: shadows to the north
    sh, sx0, sy0 = S.shadow_raster(scene, E0 - 25, N0, look, cfg)
    cell = S.SHADOW_CELLS * scene.ground.res

    def at(x, y):
        return sh[int((scene.ground.y1 - y) // cell) - sy0, int((x - scene.ground.x0) // cell) - sx0]
    # the block x in [-40, -8], y in [-30, -8] (12 m tall): its shadow reaches 12 m north of
    # its north wall (y = -8): over the road at y = -4, not at y = +5 (the far kerb)
    assert at(E0 - 25, N0 - 4) == 1 and at(E0 - 25, N0 + 5) == 0
    # the north blocks shade their own back yards (north), not the road
    assert at(E0 - 25, N0 + 36) == 1 and at(E0 - 25, N0 + 6) == 0
    off = S.shadow_raster(scene, E0 - 25, N0, look, _flat_cfg())[0]
    assert off.shape == (1, 1)


def test_layer_visibility_of_a_signal_pole_and_a_zebra():
    m, _ = synth_map()
    cfg = _flat_cfg()
    feats = {"signals": np.array([[E0 - 20.0, N0 - 5.0]]), "crossing": np.array([[E0 - 70.0, N0]]),
             "tree": np.zeros((0, 2)), "shop": np.zeros((0, 2))}
    inp = O.oracle_inputs(m, R.prepare_scene(m, cfg), cfg, DescriptorConfig())
    xs, ys, hs = np.array([E0 - 30.0, E0 - 130.0]), np.array([N0, N0]), np.array([90.0, 90.0])
    sq = O.layer_visibility(inp, cfg, CropConfig(), feats, xs, ys, hs)
    assert sq["signals"] == {"set": 1, "shown_pct": 100.0}
    assert sq["crossing"]["set"] == 0
    near = O.layer_visibility(inp, cfg, CropConfig(), feats, np.array([E0 - 74.0]),
                              np.array([N0]), np.array([90.0]))
    # a zebra 4 m ahead lies 32 deg below the horizon: in the 90 x 90 crop, not the 90 x 40 one
    assert near["crossing"]["shown_pct"] == 100.0
    tall = O.layer_visibility(inp, cfg, CropConfig(**CROP_GEOMETRIES["horizon"]), feats,
                              np.array([E0 - 74.0]), np.array([N0]), np.array([90.0]))
    assert tall["crossing"]["shown_pct"] == 0.0
