"""Ground-truth BSDs: hand-made maps with known answers, and a slow per-ray reference."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest
import shapely
from shapely.affinity import rotate
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box

from bsdpipe.benchmarks.descriptors import synthetic_city
from bsdpipe.core.config import DescriptorConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.stages.descriptors import (
    bsd_str,
    compute_bsd,
    first_hits,
    gap_bits,
    junc_bits,
    parse_bsd,
    reverse_bsd,
)

CFG = DescriptorConfig()
NOJ = np.zeros((0, 2))


def arr(*geoms):
    return np.array(list(geoms), dtype=object)


def one_junc(jx, jy, buildings=(), heading=0.0, x=0.0, y=0.0):
    """(front, back) for one node at (x, y) with the given heading and one junction."""
    fb = junc_bits([x], [y], [heading], [[jx, jy]], arr(*buildings), CFG)
    return bool(fb[0, 0]), bool(fb[0, 1])


def one_gap(buildings, heading=0.0, x=0.0, y=0.0, cfg=CFG):
    lr = gap_bits([x], [y], [heading], arr(*buildings), cfg)
    return bool(lr[0, 0]), bool(lr[0, 1])


# -- helpers ------------------------------------------------------------------------------
def test_bsd_str_parse_roundtrip():
    assert bsd_str(5) == "0101"
    assert bsd_str(8) == "1000"
    assert parse_bsd("0101") == 5
    assert parse_bsd("1111") == 15
    assert all(parse_bsd(bsd_str(b)) == b for b in range(16))


@pytest.mark.parametrize("bad", ["010", "01010", "0102", " 101", "abcd", "", 5, None])
def test_parse_bsd_rejects(bad):
    with pytest.raises(InputError, match=rf"BSD string {re.escape(repr(bad))} is not valid"):
        parse_bsd(bad)


def test_bsd_str_out_of_range():
    with pytest.raises(InputError, match="16 is out of range"):
        bsd_str(16)


def test_reverse_bsd():
    assert reverse_bsd(parse_bsd("1000")) == parse_bsd("0100")
    assert reverse_bsd(parse_bsd("0010")) == parse_bsd("0001")
    assert reverse_bsd(parse_bsd("1011")) == parse_bsd("0111")
    a = np.arange(16, dtype=np.uint8)
    r = reverse_bsd(a)
    assert r.dtype == np.uint8
    assert (reverse_bsd(r) == a).all()
    assert bsd_str(int(r[parse_bsd("1010")])) == "0101"


def test_touch_tolerance_config_checked():
    with pytest.raises(ConfigError, match="touch_tolerance_m must be >= 0"):
        DescriptorConfig(touch_tolerance_m=-1)


# -- JUNC ----------------------------------------------------------------------------------
def test_t_junction_25m_ahead_seen_35m_not():
    assert one_junc(0, 25) == (True, False)
    assert one_junc(0, 35) == (False, False)
    assert one_junc(0, 30) == (True, False)  # radius inclusive


def test_junction_behind_sets_back_bit():
    assert one_junc(0, -20) == (False, True)
    # heading east: a junction to the west is behind
    assert one_junc(-20, 0, heading=90) == (False, True)
    assert one_junc(20, 0, heading=90) == (True, False)


def test_junction_below_min_distance_ignored():
    assert one_junc(0, 0.5) == (False, False)
    assert one_junc(0.3, -0.3) == (False, False)
    assert one_junc(0, 1.5) == (True, False)


def test_junction_sector_width():
    # 90 deg sector: up to 45 deg off the heading is in front, beyond is neither
    d = 20.0
    for deg, want in [(40, True), (44.5, True), (45.5, False), (50, False), (-44.5, True),
                      (-45.5, False), (134.5, False), (135.5, None)]:
        fb = one_junc(d * math.sin(math.radians(deg)), d * math.cos(math.radians(deg)))
        assert fb == ((want, False) if want is not None else (False, True)), deg
    wide = DescriptorConfig(junction_sector_deg=180)
    j80 = [[d * math.sin(math.radians(80)), d * math.cos(math.radians(80))]]
    fb = junc_bits([0], [0], [0], j80, arr(), wide)
    assert fb.tolist() == [[True, False]]


def test_junction_hidden_behind_building_vs_visible():
    hidden = box(-5, 10, 5, 15)  # straddles the line of sight to (0, 25)
    aside = box(8, 10, 15, 15)
    assert one_junc(0, 25, [hidden]) == (False, False)
    assert one_junc(0, 25, [aside]) == (True, False)
    assert one_junc(0, 25, [aside, hidden]) == (False, False)
    # a building behind the junction does not hide it
    assert one_junc(0, 25, [box(-5, 27, 5, 40)]) == (True, False)


def test_junction_line_of_sight_touching_wall_not_blocked():
    # documented choice: only a building's interior blocks; running along a wall does not
    assert one_junc(0, 25, [box(0, 10, 5, 15)]) == (True, False)
    # a junction inside a building footprint is hidden (the line enters the interior)
    assert one_junc(0, 25, [box(-3, 22, 3, 28)]) == (False, False)


def test_junction_heading_grid_convention():
    # heading h has direction (sin h, cos h): heading 90 looks along +x
    assert one_junc(0, 25, heading=90) == (False, False)
    assert one_junc(25, 0, heading=90) == (True, False)
    assert one_junc(-25, 0, heading=270) == (True, False)


# -- BGAP ----------------------------------------------------------------------------------
def street_row():
    """Road along y = 0; on its north side a row of touching 20 m buildings (8-20 m from the
    centreline) from x = -160 to 180 with one 20 m gap between x = 0 and x = 20."""
    xs = [x for x in range(-160, 180, 20) if x != 0]
    assert len(xs) == 16
    return arr(*[box(x, 8, x + 20, 20) for x in xs])


def test_street_with_one_gap():
    b = street_row()
    px = np.arange(-95.0, 125.0, 10.0)
    # heading east: left = north (the row), right = south (empty)
    lr = gap_bits(px, np.zeros_like(px), np.full(len(px), 90.0), b, CFG)
    # Locations facing the gap (rays through it); -5 and 25 see it with the 3 rays at the
    # sector's edge (35, 40, 45 deg off the centre line), which counts.
    assert sorted(px[lr[:, 0]].tolist()) == [-5.0, 5.0, 15.0, 25.0]
    assert not lr[:, 1].any()
    # travelling west the row is on the right
    lr_w = gap_bits(px, np.zeros_like(px), np.full(len(px), 270.0), b, CFG)
    assert (lr_w[:, 1] == lr[:, 0]).all() and not lr_w[:, 0].any()
    # and the full BSD, with no junctions, is 0010 at the gap, 0000 elsewhere
    bsd = compute_bsd(px, np.zeros_like(px), np.full(len(px), 90.0), NOJ, b, CFG)
    assert {bsd_str(v) for v in bsd[lr[:, 0]]} == {"0010"}
    assert {bsd_str(v) for v in bsd[~lr[:, 0]]} == {"0000"}


def test_street_without_gap_has_none():
    b = arr(*[box(x, 8, x + 20, 20) for x in range(-160, 180, 20)])
    px = np.arange(-95.0, 125.0, 10.0)
    lr = gap_bits(px, np.zeros_like(px), np.full(len(px), 90.0), b, CFG)
    assert not lr.any()


def test_touching_buildings_no_gap_separate_gap():
    # heading north: left sector looks west, rays at 225..315 deg meet x = -8 at y in [-8, 8]
    b1 = box(-15, -20, -8, 0.2)
    touching = box(-15, 0.2, -8, 20)
    near = box(-15, 0.23, -8, 20)  # 3 cm apart: within the 5 cm tolerance, counts as touching
    separate = box(-15, 0.4, -8, 20)  # 20 cm apart: rays 270 and 275 hit different buildings
    assert one_gap([b1, touching]) == (False, False)
    assert one_gap([b1, near]) == (False, False)
    assert one_gap([b1, separate]) == (True, False)
    assert one_gap([b1, near], cfg=DescriptorConfig(touch_tolerance_m=0.0)) == (True, False)


def test_open_ground_no_gap():
    assert one_gap([]) == (False, False)
    # buildings only on the right: the left sector is open ground, not a gap
    # (the right sector is closed by one wall: no gap there either)
    assert one_gap([box(8, -20, 15, 20)]) == (False, False)
    # one short building on the right, open around it: gaps on the right only
    assert one_gap([box(8, -2, 15, 2)]) == (False, True)
    # far away (beyond 30 m) buildings do not count
    assert one_gap([box(-40, -40, -35, 40)]) == (False, False)


def test_open_run_at_sector_edge():
    # Left sector (west) rays at bearing 270 + 5k, k = -9..9, meet x = -8 at y = 8 tan(5k).
    # A wall up to y1 hides the rays with 8 tan(5k) <= y1; the rest (at the edge) are open.
    assert one_gap([box(-20, -20, -8, 4.5)]) == (True, False)   # k = 6..9 open: 4 rays
    assert one_gap([box(-20, -20, -8, 5.0)]) == (True, False)   # k = 7..9 open: 3 rays
    assert one_gap([box(-20, -20, -8, 6.0)]) == (False, False)  # k = 8..9 open: 2 rays
    # needing 2 open rays makes the last one a gap
    two = DescriptorConfig(gap_min_open_rays=2)
    assert one_gap([box(-20, -20, -8, 6.0)], cfg=two) == (True, False)


def test_narrow_gap_with_one_open_ray_is_not_a_gap():
    # Pins the literal DESIGN.md rule: buildings A | one open ray | B is neither 3 open rays
    # nor two *adjacent* rays on different buildings.
    a = box(-15, -20, -8, -0.5)
    b = box(-15, 0.5, -8, 20)
    hits, _ = first_hits(np.zeros((3, 2)), np.array([265.0, 270.0, 275.0]), arr(a, b), 30.0)
    assert hits.tolist() == [0, -1, 1]
    assert one_gap([a, b]) == (False, False)


def test_first_hits_distances():
    b = arr(box(-15, -20, -8, 20), box(5, -1, 6, 1))
    hit, dist = first_hits(np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [-10.0, 0.0]]),
                           np.array([270.0, 90.0, 0.0, 0.0]), b, 30.0)
    assert hit.tolist() == [0, 1, -1, 0]
    assert dist[:2] == pytest.approx([8.0, 5.0])
    assert math.isinf(dist[2]) and dist[3] == 0.0  # origin inside a building: distance 0


def test_polygon_with_hole_and_multipolygon():
    # a location in a courtyard sees the inner walls; a multipolygon's parts are one building
    court = Polygon([(-20, -20), (20, -20), (20, 20), (-20, 20)],
                    [[(-10, -10), (10, -10), (10, 10), (-10, 10)]])
    hit, dist = first_hits(np.zeros((1, 2)), np.array([270.0]), arr(court), 30.0)
    assert hit.tolist() == [0] and dist[0] == pytest.approx(10.0)
    mp = MultiPolygon([box(-15, -20, -8, -0.5), box(-15, 0.5, -8, 20)])
    hits, _ = first_hits(np.zeros((3, 2)), np.array([265.0, 270.0, 275.0]), arr(mp), 30.0)
    assert hits.tolist() == [0, -1, 0]


# -- reversal ------------------------------------------------------------------------------
def random_map(rng, n_bld=40, n_junc=25, size=80.0):
    bl = []
    for _ in range(n_bld):
        cx, cy = rng.uniform(-size, size, 2)
        w, h = rng.uniform(3, 15, 2)
        bl.append(rotate(box(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2),
                         rng.uniform(0, 90), origin=(cx, cy)))
    # a few touching pairs (shared wall) and a building with a hole
    for _ in range(4):
        cx, cy = rng.uniform(-size, size, 2)
        bl += [box(cx, cy, cx + 8, cy + 10), box(cx + 8, cy + 2, cx + 16, cy + 9)]
    cx, cy = rng.uniform(-size, size, 2)
    bl.append(Polygon(box(cx, cy, cx + 20, cy + 20).exterior.coords,
                      [box(cx + 5, cy + 5, cx + 15, cy + 15).exterior.coords]))
    cx, cy = rng.uniform(-size, size, 2)
    bl.append(MultiPolygon([box(cx, cy, cx + 6, cy + 12), box(cx + 9, cy, cx + 15, cy + 12)]))
    junc = rng.uniform(-size, size, (n_junc, 2))
    return np.array(bl, dtype=object), junc


def test_reversing_travel_swaps_fb_and_lr():
    rng = np.random.default_rng(7)
    bld, junc = random_map(rng)
    n = 300
    x, y = rng.uniform(-70, 70, n), rng.uniform(-70, 70, n)
    h = rng.uniform(0, 360, n)
    fwd = compute_bsd(x, y, h, junc, bld, CFG)
    rev = compute_bsd(x, y, np.mod(h + 180, 360), junc, bld, CFG)
    assert (rev == reverse_bsd(fwd)).all()
    # the map is rich enough that every bit is exercised both ways
    for bit in (8, 4, 2, 1):
        assert 0 < int(((fwd & bit) > 0).sum()) < n


# -- slow, obviously-correct reference -----------------------------------------------------
def ref_bsd(x, y, h, junc, bld, cfg):
    out = []
    touching = {(i, j) for i in range(len(bld)) for j in range(len(bld))
                if i != j and bld[i].distance(bld[j]) <= cfg.touch_tolerance_m}
    nr = round(cfg.gap_sector_deg / cfg.gap_ray_step_deg) + 1
    for px, py, hh in zip(x, y, h):
        p = Point(px, py)
        bits = []
        for direction in (hh, hh + 180):
            seen = False
            for jx, jy in junc:
                d = math.hypot(jx - px, jy - py)
                if not cfg.min_junction_m <= d <= cfg.radius_m:
                    continue
                bearing = math.degrees(math.atan2(jx - px, jy - py))
                diff = (bearing - direction + 180) % 360 - 180
                if abs(diff) > cfg.junction_sector_deg / 2:
                    continue
                sight = LineString([(px, py), (jx, jy)])
                if any(sight.relate_pattern(b, "T********") for b in bld):
                    continue
                seen = True
            bits.append(seen)
        for centre in (hh - 90, hh + 90):
            hits = []
            for k in range(nr):
                a = math.radians(centre + cfg.gap_ray_step_deg * (k - (nr - 1) / 2))
                ray = LineString([(px, py), (px + cfg.radius_m * math.sin(a),
                                             py + cfg.radius_m * math.cos(a))])
                best, best_id = math.inf, -1
                for i, b in enumerate(bld):
                    if ray.intersects(b):
                        d = p.distance(ray.intersection(b))
                        if d < best - 1e-7:
                            best, best_id = d, i
                hits.append(best_id)
            any_hit = any(hh_ >= 0 for hh_ in hits)
            run, longest = 0, 0
            for hh_ in hits:
                run = run + 1 if hh_ < 0 else 0
                longest = max(longest, run)
            split = any(a >= 0 and b >= 0 and a != b and (a, b) not in touching
                        for a, b in itertools.pairwise(hits))
            bits.append(any_hit and (longest >= cfg.gap_min_open_rays or split))
        f, bk, left, right = bits
        out.append(f * 8 + bk * 4 + left * 2 + right)
    return np.array(out, dtype=np.uint8)


@pytest.mark.parametrize("seed", [1, 2])
def test_matches_slow_reference(seed):
    rng = np.random.default_rng(seed)
    bld, junc = random_map(rng, n_bld=30, n_junc=20, size=60)
    n = 300
    x, y = rng.uniform(-50, 50, n), rng.uniform(-50, 50, n)
    h = rng.uniform(0, 360, n)
    # some nodes share a location with the opposite heading, as on a two-way road
    x[n // 2:], y[n // 2:], h[n // 2:] = x[: n // 2], y[: n // 2], np.mod(h[: n // 2] + 180, 360)
    got = compute_bsd(x, y, h, junc, bld, CFG)
    want = ref_bsd(x, y, h, junc, bld, CFG)
    bad = np.flatnonzero(got != want)
    assert len(bad) == 0, [(int(i), bsd_str(got[i]), bsd_str(want[i])) for i in bad[:10]]
    assert len(set(got.tolist())) >= 5  # a varied map, not all zeros


def test_first_hits_match_shapely_intersection():
    rng = np.random.default_rng(3)
    bld, _ = random_map(rng, n_bld=30, size=40)
    org = rng.uniform(-40, 40, (400, 2))
    ang = rng.uniform(0, 360, 400)
    hit, dist = first_hits(org, ang, bld, 30.0)
    for (px, py), a, hi, d in zip(org, ang, hit, dist):
        r = math.radians(a)
        ray = LineString([(px, py), (px + 30 * math.sin(r), py + 30 * math.cos(r))])
        ds = [Point(px, py).distance(ray.intersection(b)) if ray.intersects(b) else math.inf
              for b in bld]
        assert d == pytest.approx(min(ds), abs=1e-6)
        if hi >= 0:
            assert ds[hi] == pytest.approx(d, abs=1e-6)
    assert (hit >= 0).sum() > 100 and (hit < 0).sum() > 20


# -- bad input -----------------------------------------------------------------------------
def test_bad_inputs():
    with pytest.raises(InputError, match="one value per node"):
        compute_bsd([0, 1], [0], [0, 0], NOJ, arr(), CFG)
    with pytest.raises(InputError, match="x has 1 non-finite"):
        compute_bsd([np.nan], [0], [0], NOJ, arr(), CFG)
    with pytest.raises(InputError, match=r"junctions_xy must be a finite \(J, 2\)"):
        compute_bsd([0], [0], [0], np.zeros((3, 3)), arr(), CFG)
    with pytest.raises(InputError, match=r"buildings\[0\] is .*LineString.*not a Polygon"):
        compute_bsd([0], [0], [0], NOJ, arr(LineString([(0, 0), (1, 1)])), CFG)
    with pytest.raises(InputError, match=r"buildings\[0\] is str, not a shapely geometry"):
        compute_bsd([0], [0], [0], NOJ, np.array(["box"], dtype=object), CFG)


def test_empty_inputs():
    assert compute_bsd([], [], [], NOJ, arr(), CFG).shape == (0,)
    assert compute_bsd([0.0], [0.0], [0.0], NOJ, arr(), CFG).tolist() == [0]


def test_synthetic_city_is_consistent():
    c = synthetic_city(blocks=3)
    b = compute_bsd(c["x"], c["y"], c["heading"], c["junctions"], c["buildings"], CFG)
    n = len(b) // 2  # the second half is the first half reversed
    assert (b[n:] == reverse_bsd(b[:n])).all()
    # locations within 30 m of a junction along the road see it ahead or behind
    assert ((b & 12) > 0).mean() > 0.4
    assert b.dtype == np.uint8 and b.max() <= 15


# -- real data -----------------------------------------------------------------------------
def road_nodes(roads, spacing=10.0):
    """Locations every ~spacing m along each road (as graph.py places them), both directions."""
    length = shapely.length(roads)
    k = np.maximum(1, np.round(length / spacing)).astype(int)
    seg = np.repeat(np.arange(len(roads)), k)
    off = np.arange(len(seg)) - np.repeat(np.cumsum(k) - k, k)
    s = (off + 0.5) * (length[seg] / k[seg])
    p = shapely.get_coordinates(shapely.line_interpolate_point(roads[seg], s))
    a = shapely.get_coordinates(shapely.line_interpolate_point(roads[seg], np.maximum(s - 0.5, 0)))
    b = shapely.get_coordinates(shapely.line_interpolate_point(roads[seg], s + 0.5))
    h = np.mod(np.degrees(np.arctan2(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1])), 360)
    return (np.r_[p[:, 0], p[:, 0]], np.r_[p[:, 1], p[:, 1]], np.r_[h, np.mod(h + 180, 360)])


def test_real_london_clip_matches_reference():
    from conftest import LONDON_SMALL_BBOX, extract

    from bsdpipe.core.config import MapConfig
    from bsdpipe.ingest import osm

    md = osm.read_osm(extract("london"), MapConfig(), bbox=LONDON_SMALL_BBOX)
    bld, junc = md.building_geoms(), md.junctions_xy()
    x, y, h = road_nodes(md.road_geoms())
    got = compute_bsd(x, y, h, junc, bld, CFG)
    n = len(x) // 2
    assert n > 100 and len(bld) > 50
    assert (got[n:] == reverse_bsd(got[:n])).all()
    for bit in (8, 4, 2, 1):  # real streets: every bit is sometimes on, sometimes off
        assert 0.05 < ((got & bit) > 0).mean() < 0.95
    # the slow reference on a random sample of nodes (buildings pre-filtered to 31 m)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(x), 100, replace=False):
        p = Point(x[i], y[i])
        near = np.array([b for b in bld if p.distance(b) <= CFG.radius_m + 1], dtype=object)
        want = ref_bsd([x[i]], [y[i]], [h[i]], junc, near, CFG)[0]
        assert got[i] == want, (int(i), bsd_str(got[i]), bsd_str(want))


@pytest.mark.parametrize(("tile_m", "min_tiles"), [(60.0, 30), (250.0, 4)])
def test_tiled_equals_untiled_on_real_london(tile_m, min_tiles):
    """Tiles whose seams cut through every block (60 m: a tile holds a few locations) give
    the BSDs of one tile, bit for bit, with the layer rule on (junction subsets re-keyed)."""
    from conftest import LONDON_SMALL_BBOX, extract

    from bsdpipe.core.config import GraphConfig, MapConfig
    from bsdpipe.ingest import osm
    from bsdpipe.stages.descriptors import WkbBuildings, node_tiles
    from bsdpipe.stages.graph import build_graph

    md = osm.read_osm(extract("london"), MapConfig(), bbox=LONDON_SMALL_BBOX)
    g = build_graph(md, GraphConfig())
    x, y = g.node_xy()
    h = g.nodes["grid_heading_deg"].to_numpy()
    seg = g.locations["segment_id"].to_numpy()[g.nodes["location_id"].to_numpy()]
    layer = md.roads["layer"].to_numpy()[seg]
    args = (x, y, h, md.junctions_xy(), md.building_geoms(), CFG)
    kw = {"node_layer": layer, "junction_layers": md.junctions["layers"].to_list()}
    one = compute_bsd(*args, **kw, tile_m=None)
    tiled = compute_bsd(*args, **kw, tile_m=tile_m)
    assert len(node_tiles(x, y, tile_m)) >= min_tiles
    assert np.array_equal(one, tiled)
    wkb = WkbBuildings(shapely.to_wkb(md.building_geoms()), block=100)  # decoded per tile
    assert np.array_equal(one, compute_bsd(x, y, h, md.junctions_xy(), wkb, CFG, **kw,
                                           tile_m=tile_m))
    assert np.array_equal(one, compute_bsd(x, y, h, md.junctions_xy(), wkb, CFG, **kw,
                                           tile_m=None))
    with pytest.raises(InputError, match=r"buildings\[150\] is a LineString"):
        WkbBuildings(shapely.to_wkb(np.r_[md.building_geoms()[:150],
                                          [LineString([(0, 0), (1, 1)])]]), block=100)
    assert (one & 8).any() and (one & 2).any()  # junction and gap bits both occur
    with pytest.raises(InputError, match="tile_m must be > 0"):
        compute_bsd(*args, tile_m=0.0)
    # the graded BSDs: the same in tiles (their halo reaches the near misses), and their
    # high bits are the BSDs; every grade occurs
    from bsdpipe.stages.grades import bsd_of_grades, grade_bsd

    graded = grade_bsd(*args, **kw, tile_m=None)
    assert np.array_equal(graded, grade_bsd(*args, **kw, tile_m=tile_m))
    assert np.array_equal(bsd_of_grades(graded), one)
    for shift in (6, 4, 2, 0):
        assert set(((graded >> shift) & 3).tolist()) == {0, 1, 2, 3}


def test_graded_bsd_known_answers():
    """Junction grades by distance bands of the radius (20 / 30 / 45 m); gap grades: a wide
    opening 3, a passage between two buildings that do not touch 2, an opening too narrow
    (or no building at all) 1, a wall 0."""
    from bsdpipe.stages.grades import gap_grades_from_hits, grade_bsd, junction_grades

    d = np.array([0.5, 20.0, 20.1, 30.0, 30.1, 45.0, 45.1, np.inf])
    assert junction_grades(d, CFG).tolist() == [3, 3, 2, 2, 1, 1, 0, 0]
    hits = np.array([[0, 0, -1, -1, -1, 0],     # open run of 3
                     [0, 0, 1, 1, 1, 1],        # two buildings, adjacent rays
                     [0, -1, -1, 1, 1, 1],      # two open rays only
                     [-1] * 6,                  # open ground
                     [0] * 6])                  # one wall
    assert gap_grades_from_hits(hits, np.zeros(0, np.int64), 2, 3).tolist() == [3, 2, 1, 1, 0]
    # touching buildings are no passage: the split row becomes a wall
    assert gap_grades_from_hits(hits[1:2], np.array([1]), 2, 3).tolist() == [0]
    # one node heading north: junction 25 m ahead (grade 2) and 40 m behind (grade 1); a
    # wall on the left (0), a short building on the right with open rays around it (3)
    g = grade_bsd([0.0], [0.0], [0.0], [(0.0, 25.0), (0.0, -40.0)],
                  arr(box(-15, -20, -8, 20), box(8, -2, 15, 2)), CFG, tile_m=None)
    assert [(int(g[0]) >> s) & 3 for s in (6, 4, 2, 0)] == [2, 1, 0, 3]


def test_junction_distances_grade_the_bits():
    """A junction 25 m ahead is at 25 m (bit F), one 35 m ahead at 35 m (no bit), one hidden
    behind a wall or beyond max_m is at inf; on the real London clip ``distance <= 30`` is the
    F / B bit of every node, with the layer rule on."""
    from conftest import LONDON_SMALL_BBOX, extract

    from bsdpipe.core.config import GraphConfig, MapConfig
    from bsdpipe.ingest import osm
    from bsdpipe.stages.descriptors import junction_distances
    from bsdpipe.stages.graph import build_graph

    d = junction_distances([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 180.0, 90.0],
                           [(0.0, 25.0), (0.0, -35.0)], arr(), CFG)
    assert d[0].tolist() == [25.0, 35.0] and d[1].tolist() == [35.0, 25.0]
    assert np.isinf(d[2]).all()  # heading east: both junctions outside the sectors
    wall = arr(Polygon([(-5, 10), (5, 10), (5, 12), (-5, 12)]))
    assert np.isinf(junction_distances([0.0], [0.0], [0.0], [(0.0, 25.0)], wall, CFG)[0, 0])
    assert np.isinf(junction_distances([0.0], [0.0], [0.0], [(0.0, 45.0)], arr(), CFG,
                                       max_m=40.0)[0, 0])
    with pytest.raises(InputError, match="max_m"):
        junction_distances([0.0], [0.0], [0.0], [(0.0, 25.0)], arr(), CFG, max_m=20.0)

    md = osm.read_osm(extract("london"), MapConfig(), bbox=LONDON_SMALL_BBOX)
    g = build_graph(md, GraphConfig())
    x, y = g.node_xy()
    h = g.nodes["grid_heading_deg"].to_numpy()
    seg = g.locations["segment_id"].to_numpy()[g.nodes["location_id"].to_numpy()]
    kw = {"node_layer": md.roads["layer"].to_numpy()[seg],
          "junction_layers": md.junctions["layers"].to_list()}
    bsd = compute_bsd(x, y, h, md.junctions_xy(), md.building_geoms(), CFG, **kw)
    dist = junction_distances(x, y, h, md.junctions_xy(), md.building_geoms(), CFG, **kw)
    assert np.array_equal(dist[:, 0] <= CFG.radius_m, (bsd & 8) > 0)
    assert np.array_equal(dist[:, 1] <= CFG.radius_m, (bsd & 4) > 0)
    near_miss = (dist > CFG.radius_m) & np.isfinite(dist)
    assert near_miss.any() and (dist[np.isfinite(dist)] >= CFG.min_junction_m).all()
