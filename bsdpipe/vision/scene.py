"""The scene a street-view renderer draws: building footprints extruded to their heights
(facade colour, windows, shop fronts, materials, roofs), the ground raster (``ground``,
``roads``) and the street props (``props``), from the map and its OSM features; wall
segments indexed on a ``GRID_M`` grid."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import polars as pl
import shapely

from bsdpipe.core.errors import InputError, SchemaError
from bsdpipe.core.vision_config import RenderConfig
from bsdpipe.vision import roads as rd
from bsdpipe.vision.ground import TILE, Ground
from bsdpipe.vision.props import (
    KIND_BUILDING,
    KIND_CAR,
    KIND_CROWN,
    KIND_PERSON,
    KIND_POLE,
    rect,
    sample_along,
    street_props,
)

log = logging.getLogger(__name__)



# facade palette (RGB 0..1): stone, brick, cream, grey concrete, white render, sandstone,
# dark brick, ochre, pale blue, glass grey
FACADE_PALETTE = np.array([
    [0.72, 0.69, 0.62], [0.60, 0.33, 0.25], [0.88, 0.83, 0.70], [0.55, 0.55, 0.55],
    [0.90, 0.90, 0.88], [0.78, 0.66, 0.48], [0.42, 0.25, 0.20], [0.80, 0.62, 0.35],
    [0.66, 0.73, 0.80], [0.45, 0.50, 0.55],
], np.float32)
#: the held-out appearance family's facades: saturated and dark tones absent from the above
#: (teal, plum, ink blue, mustard, charcoal, mint, terracotta, lilac)
HELDOUT_PALETTE = np.array([
    [0.20, 0.52, 0.52], [0.45, 0.22, 0.40], [0.15, 0.20, 0.38], [0.80, 0.64, 0.12],
    [0.22, 0.22, 0.24], [0.62, 0.86, 0.72], [0.72, 0.38, 0.26], [0.70, 0.62, 0.86],
], np.float32)
# window patterns (fractions of the bay / floor): punched, ribbon, glass front
WINDOW_STYLES = np.array([[0.28, 0.72, 0.30, 0.78], [0.0, 1.01, 0.35, 0.72],
                          [0.04, 0.96, 0.08, 0.94]], np.float32)
ROOF_PALETTE = np.array([[0.30, 0.31, 0.34], [0.55, 0.27, 0.18], [0.36, 0.26, 0.20],
                         [0.22, 0.30, 0.28]], np.float32)  # slate, terracotta, brown, copper
GRID_M = 32.0  # cell of the wall segments' spatial index
GROUND_COLOUR = np.array([  # by ground class (roads.G_*)
    [0.50, 0.49, 0.46],  # 0: other ground (plaza / yard)
    [0.64, 0.62, 0.58],  # 1: pavement
    [0.30, 0.30, 0.32],  # 2: road surface
    [0.74, 0.73, 0.70],  # 3: kerb stones
    [0.86, 0.86, 0.84],  # 4: white marking
    [0.86, 0.70, 0.22],  # 5: yellow marking
    [0.30, 0.42, 0.20],  # 6: grass / open ground
    [0.86, 0.86, 0.84],  # 7: give-way / stop line (white)
], np.float32)


@dataclass
class Scene:
    """A city's renderable world in the metric CRS."""

    seg_a: np.ndarray  # (E, 2) float64 segment start
    seg_b: np.ndarray  # (E, 2) segment end (outer rings counter-clockwise)
    seg_obj: np.ndarray  # (E,) int32 object of the segment
    seg_s0: np.ndarray  # (E,) float32 facade coordinate (m along the ring) at seg_a
    obj_kind: np.ndarray  # (O,) int8
    obj_z0: np.ndarray  # (O,) float32 bottom (m above ground)
    obj_z1: np.ndarray  # (O,) float32 top
    obj_colour: np.ndarray  # (O, 3) float32
    obj_floor_m: np.ndarray  # (O,) float32 floor height (windows)
    obj_bay_m: np.ndarray  # (O,) float32 window bay width
    obj_win: np.ndarray  # (O, 4) float32 window span: bay fraction lo, hi; floor fraction lo, hi
    obj_shop: np.ndarray  # (O,) bool: a shop front (glazed ground floor)
    obj_roof: np.ndarray  # (O,) float32 rise of a pitched roof above the eaves (0: flat)
    obj_roof_col: np.ndarray  # (O, 3) float32 roof colour
    obj_mat: np.ndarray  # (O,) int8 facade material: 0 plain, 1 brick / panels, 2 stone
    obj_block: np.ndarray  # (O, 2) float32 block width, height (m) of the material
    ground: Ground  # ground classes (tiled raster)
    counts: dict[str, int]
    lanes: dict[int, int] | None = None  # way id -> lanes tag (when the features were read)
    footprints: np.ndarray | None = None  # (B,) the drawn buildings' polygons (shadows)
    footprint_h: np.ndarray | None = None  # (B,) their heights (m)

    def __post_init__(self) -> None:
        e = self.seg_b - self.seg_a
        self.seg_len = np.hypot(e[:, 0], e[:, 1]).astype(np.float32)
        # contiguous coordinate columns (what the compiled kernel reads)
        self.ax, self.ay = self.seg_a[:, 0].copy(), self.seg_a[:, 1].copy()
        self.footprint_tree = (shapely.STRtree(self.footprints)
                               if self.footprints is not None and len(self.footprints) else None)
        self.bx, self.by = self.seg_b[:, 0].copy(), self.seg_b[:, 1].copy()
        self.seg_mid = 0.5 * (self.seg_a + self.seg_b)
        # outward normal of a CCW ring edge (ex, ey) is (ey, -ex): bearing of that vector
        self.seg_normal_bearing = np.degrees(np.arctan2(e[:, 1], -e[:, 0])).astype(np.float32)
        # spatial index: every grid cell a segment's bounding box touches -> the segment
        lo = np.floor(np.minimum(self.seg_a, self.seg_b) / GRID_M).astype(np.int64)
        hi = np.floor(np.maximum(self.seg_a, self.seg_b) / GRID_M).astype(np.int64)
        self.grid_lo = lo.min(axis=0) if len(lo) else np.zeros(2, np.int64)
        lo -= self.grid_lo
        hi -= self.grid_lo
        self.grid_n = (hi.max(axis=0) + 1) if len(hi) else np.ones(2, np.int64)
        nx_, ny_ = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
        cnt = nx_ * ny_
        sid = np.repeat(np.arange(len(lo)), cnt)
        k = np.arange(len(sid)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        cell = (lo[sid, 1] + k // nx_[sid]) * self.grid_n[0] + lo[sid, 0] + k % nx_[sid]
        order = np.lexsort((sid, cell))
        self.grid_seg = sid[order].astype(np.int64)
        self.grid_ptr = np.searchsorted(cell[order], np.arange(int(self.grid_n.prod()) + 1))

    def segments_near(self, cx: float, cy: float, max_d: float) -> np.ndarray:
        """Indices (sorted, unique) of the segments in the grid cells within ``max_d`` of
        (cx, cy): a superset of the segments that come that near."""
        c0 = np.floor((np.array([cx, cy]) - max_d) / GRID_M).astype(np.int64) - self.grid_lo
        c1 = np.floor((np.array([cx, cy]) + max_d) / GRID_M).astype(np.int64) - self.grid_lo
        c0 = np.maximum(c0, 0)
        c1 = np.minimum(c1, self.grid_n - 1)
        if (c1 < c0).any():
            return np.zeros(0, np.int64)
        parts = [self.grid_seg[self.grid_ptr[row * self.grid_n[0] + c0[0]]:
                               self.grid_ptr[row * self.grid_n[0] + c1[0] + 1]]
                 for row in range(c0[1], c1[1] + 1)]
        return np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)


# ---------------------------------------------------------------------------------------
# scene construction
# ---------------------------------------------------------------------------------------

def heights_of(b: pl.DataFrame, cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
    n = b.height
    h = b["height_m"].cast(pl.Float64).fill_null(float("nan")).to_numpy() if "height_m" in b.columns \
        else np.full(n, np.nan)
    lv = b["levels"].cast(pl.Float64).fill_null(float("nan")).to_numpy() if "levels" in b.columns \
        else np.full(n, np.nan)
    guess_levels = np.clip(np.round(cfg.median_levels * np.exp(cfg.levels_sigma * rng.standard_normal(n))),
                           1, 20)
    out = np.where(np.isfinite(h) & (h > 1.5), h,
                   np.where(np.isfinite(lv) & (lv >= 1), lv * cfg.level_height_m + 1.0,
                            guess_levels * cfg.level_height_m + 1.0))
    return np.clip(out, 2.5, 250.0)


def _ring_segments(rings: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed rings -> segments (a, b, ring index, facade coordinate at a)."""
    coords, idx = shapely.get_coordinates(rings, return_index=True)
    same = idx[1:] == idx[:-1]
    a, b, ri = coords[:-1][same], coords[1:][same], idx[:-1][same]
    ln = np.hypot(*(b - a).T)
    cum = np.cumsum(ln) - ln
    first = np.searchsorted(ri, ri, "left")  # segments of a ring are contiguous
    s0 = cum - cum[first]
    keep = ln > 1e-6
    return a[keep], b[keep], ri[keep], s0[keep]


def _wkb_geoms(df: pl.DataFrame, what: str) -> np.ndarray:
    if "geometry" not in df.columns:
        raise SchemaError(f"{what}: no 'geometry' column (WKB) in the map table.")
    g = shapely.from_wkb(np.asarray(df["geometry"].to_list(), dtype=object))
    return g


@lru_cache(maxsize=4)
def _read_features(path: str) -> Any:
    from bsdpipe.ingest.features import read_features

    return read_features(path)


def map_features(mapdata: Any) -> Any:
    """The ``Features`` (lanes, signals, crossings, trees, shops, open ground) of the OSM
    file the map was built from (``map.json`` ``info.source``), or None when that file is
    gone (the scene then draws class widths, no map trees, signals, crossings or parks)."""
    from pathlib import Path

    src = (getattr(mapdata, "info", None) or {}).get("source")
    if not src or not Path(src).is_file():
        log.warning("render: the map's OSM file %s is not there; rendering without its "
                    "features (lanes, signals, crossings, trees, shops, open ground)", src)
        return None
    return _read_features(str(src))


def metric_features(features: Any, mapdata: Any) -> dict[str, Any]:
    """Signals, crossings, trees, shops, open ground and lanes of ``features`` (an
    ``ingest.features.Features`` or None) in the map's metric CRS."""
    out: dict[str, Any] = {k: np.zeros((0, 2)) for k in ("signals", "crossing", "tree", "shop")}
    out["open"] = np.zeros(0, object)
    out["lanes"] = {}
    if features is None:
        return out
    from bsdpipe.core.geo import LocalProjection

    proj = LocalProjection(mapdata.crs)
    kinds = np.asarray(features.point_kind)
    if kinds.size:
        x, y = proj.to_metric(np.asarray(features.point_lon), np.asarray(features.point_lat))
        for k in ("signals", "crossing", "tree", "shop"):
            m = kinds == k
            out[k] = np.column_stack([x[m], y[m]])
    if features.open_areas:
        g = shapely.from_wkb(np.asarray(features.open_areas, dtype=object))
        out["open"] = shapely.transform(g, lambda c: np.column_stack(proj.to_metric(c[:, 0], c[:, 1])))
    out["lanes"] = dict(features.lanes)
    return out


def road_layout(mapdata: Any, cfg: RenderConfig, feats: dict[str, Any]) -> dict[str, Any]:
    """Road geometry, widths and lanes of the map (what the ground and occluders use)."""
    roads = mapdata.roads
    road_g = _wkb_geoms(roads, "roads")
    n = roads.height
    hw = roads["highway"].to_list() if "highway" in roads.columns else [None] * n
    wid = roads["way_id"].to_numpy() if "way_id" in roads.columns else None
    ow = roads["oneway"].to_numpy().astype(np.int8) if "oneway" in roads.columns else np.zeros(n, np.int8)
    lanes = feats["lanes"] if cfg.lanes_from_tags else {}
    return {"geom": road_g, "highway": hw, "half": rd.half_widths(hw, wid, lanes),
            "pave": rd.pavement_widths(hw), "oneway": ow,
            "lanes": rd.lane_counts(hw, ow, wid, lanes),
            "u": roads["u"].to_numpy().astype(np.int64) if "u" in roads.columns else np.full(n, -1),
            "v": roads["v"].to_numpy().astype(np.int64) if "v" in roads.columns else np.full(n, -1)}


def build_ground(mapdata: Any, cfg: RenderConfig, lay: dict[str, Any], feats: dict[str, Any]) -> Ground:
    """The ground raster (tiled) of the map's roads, pavements, markings and open ground."""
    road_g = lay["geom"]
    minx, miny, maxx, maxy = shapely.total_bounds(road_g)
    margin = cfg.max_distance_m
    bounds = (minx - margin, miny - margin, maxx + margin, maxy + margin)
    j = getattr(mapdata, "junctions", None)
    if j is not None and j.height:
        jid = j["osm_node_id"].to_numpy().astype(np.int64)
        jxy = np.column_stack([j["x_m"].to_numpy(), j["y_m"].to_numpy()])
    else:
        jid, jxy = np.zeros(0, np.int64), np.zeros((0, 2))
    lon, lat = (0.5 * (mapdata.bbox[0] + mapdata.bbox[2]), 0.5 * (mapdata.bbox[1] + mapdata.bbox[3])) \
        if getattr(mapdata, "bbox", None) else (0.0, 0.0)
    colour = {"white": rd.G_WHITE, "yellow": rd.G_YELLOW}.get(cfg.centre_line)
    if colour is None:  # auto: yellow centre lines in the Americas
        colour = rd.G_YELLOW if lon < -30 else rd.G_WHITE
    op = feats["open"]
    if len(op):
        box = shapely.box(*bounds)
        op = op[shapely.intersects(op, box)]
    layers = rd.ground_shapes(
        road_g, lay["highway"], lay["half"], lay["pave"], lay["oneway"], lay["lanes"],
        lay["u"], lay["v"], jid, jxy, feats["signals"], feats["crossing"] if cfg.markings else np.zeros((0, 2)),
        op if cfg.open_ground else np.zeros(0, object), rd.drives_left(lon, lat), colour, cfg.markings, 1.5 * cfg.raster_res_m)
    span = TILE * cfg.raster_res_m
    need = (math.ceil(2 * (cfg.ground_range_m + 1.0) / span) + 2) ** 2  # tiles one camera needs
    return Ground(layers, cfg.raster_res_m, bounds, capacity=max(64, need + 16))


def _materials(n: int, cfg: RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """Facade material per building (``material_variation``: the share with a block
    pattern): brick courses (0.9 x 0.3 m: a pixel of 227 px / 90 deg is 0.1 m at 15 m),
    panels (1.5-3 m) or rough stone blocks (0.8-1.4 x 0.4-0.7 m); the held-out family
    leans to panels and stone."""
    r = np.random.default_rng([cfg.seed, 7949])
    mat = np.zeros(n, np.int8)
    block = np.ones((n, 2), np.float32)
    has = r.random(n) < cfg.material_variation
    p_stone = 0.6 if cfg.appearance == "heldout" else 0.3
    stone = r.random(n) < p_stone
    panel = ~stone & (r.random(n) < (0.6 if cfg.appearance == "heldout" else 0.3))
    mat[has] = np.where(stone[has], 2, 1)
    bw = np.where(stone, r.uniform(0.8, 1.4, n), np.where(panel, r.uniform(1.5, 3.0, n), 0.9))
    bh = np.where(stone, r.uniform(0.4, 0.7, n), np.where(panel, r.uniform(1.0, 3.0, n), 0.3))
    block[:, 0], block[:, 1] = bw, bh
    return mat, block


def _facades(all_b: np.ndarray, n_bobj: int, blds: pl.DataFrame, nb: int, drop: np.ndarray,
             feats: dict[str, Any], cfg: RenderConfig) -> tuple[np.ndarray, np.ndarray]:
    """Window pattern per building (``window_variation``) and shop fronts: a building with a
    map shop inside or within 3 m of it, or tagged retail / commercial / supermarket / kiosk."""
    r = np.random.default_rng([cfg.seed, 7933])
    v = cfg.window_variation
    style = r.choice(3, size=n_bobj, p=[1 - 0.5 * v, 0.3 * v, 0.2 * v])
    win = WINDOW_STYLES[style].copy()
    win[:, :2] += (v * 0.08 * r.uniform(-1, 1, (n_bobj, 1))) * np.array([1, -1], np.float32)
    win[:, 2:] += (v * 0.06 * r.uniform(-1, 1, (n_bobj, 1))) * np.array([1, -1], np.float32)
    shop = np.zeros(n_bobj, bool)
    if not cfg.shop_fronts or n_bobj == 0:
        return win.astype(np.float32), shop
    if "building" in blds.columns and nb:
        kept = np.flatnonzero(~drop)
        tag = np.isin(np.asarray(blds["building"].fill_null("").to_list(), object)[kept],
                      ["retail", "commercial", "supermarket", "kiosk"])
        shop[:len(kept)] |= tag
    if len(feats["shop"]):
        hit = shapely.STRtree(all_b).query(shapely.points(feats["shop"]), predicate="dwithin",
                                           distance=3.0)[1]
        shop[np.unique(hit)] = True
    return win.astype(np.float32), shop


def prepare_scene(mapdata: Any, cfg: RenderConfig | None = None, features: Any = None) -> Scene:
    """Build the renderable world of a city from ``MapData`` (roads, buildings) and, when
    given, the map's ``Features`` (lanes, signals, crossings, trees, open ground)."""
    cfg = cfg or RenderConfig()
    t0 = time.perf_counter()
    rng = np.random.default_rng([cfg.seed, 7919])
    roads = mapdata.roads
    blds = mapdata.buildings
    if roads.height == 0:
        raise InputError("render: the map has no roads; nothing to render along.")
    feats = metric_features(features, mapdata)
    lay = road_layout(mapdata, cfg, feats)
    road_g = lay["geom"]
    half_w = lay["half"]
    pave_w = lay["pave"]
    ground = build_ground(mapdata, cfg, lay, feats)
    road = rd.Lines(road_g)

    # --- buildings (+ map errors)
    bg = _wkb_geoms(blds, "buildings") if blds.height else np.zeros(0, object)
    heights = heights_of(blds, cfg, rng) if blds.height else np.zeros(0)
    nb = len(bg)
    drop = rng.random(nb) < cfg.missing_building_share
    bg_keep, h_keep = bg[~drop], heights[~drop]
    n_extra = round(cfg.extra_building_share * nb)
    extra = np.zeros(0, object)
    if n_extra:
        li, p, t, side = sample_along(road, 200.0, 5.0, rng)
        if len(li):
            pick = rng.choice(len(li), size=min(len(li), n_extra * 20), replace=False)
            li, p, t, side = li[pick], p[pick], t[pick], side[pick]
            hl = rng.uniform(4, 10, len(li))
            hd = rng.uniform(4, 7, len(li))
            off = side * (half_w[li] + pave_w[li] + 0.5 + hd)
            cx = p[:, 0] + off * -t[:, 1]
            cy = p[:, 1] + off * t[:, 0]
            cand = shapely.polygons(rect(cx, cy, t[:, 0], t[:, 1], hl, hd))
            pave_poly = shapely.buffer(road_g, half_w + pave_w, quad_segs=2)
            tree = shapely.STRtree(np.concatenate([bg, pave_poly]))
            hit = tree.query(cand, predicate="intersects")
            bad = np.zeros(len(cand), bool)
            bad[hit[0]] = True
            ok = np.flatnonzero(~bad)
            # extras must not overlap each other either: greedy in random order
            chosen: list[int] = []
            if len(ok):
                tr2 = shapely.STRtree(cand[ok])
                pairs = tr2.query(cand[ok], predicate="intersects")
                taken = np.zeros(len(ok), bool)
                nbrs: dict[int, list[int]] = {}
                for a, b in zip(*pairs):
                    if a != b:
                        nbrs.setdefault(int(a), []).append(int(b))
                for a in range(len(ok)):
                    if len(chosen) >= n_extra:
                        break
                    if taken[a]:
                        continue
                    chosen.append(a)
                    taken[a] = True
                    for b in nbrs.get(a, []):
                        taken[b] = True
            extra = cand[ok[chosen]] if chosen else np.zeros(0, object)
    h_extra = (np.clip(np.round(cfg.median_levels * np.exp(cfg.levels_sigma
                                                           * rng.standard_normal(len(extra)))), 1, 20)
               * cfg.level_height_m + 1.0)

    all_b = np.concatenate([bg_keep, extra]) if len(extra) else bg_keep
    all_h = np.concatenate([h_keep, h_extra]) if len(extra) else h_keep
    parts, pidx = shapely.get_parts(all_b, return_index=True)
    parts = shapely.orient_polygons(parts, exterior_cw=False)
    rings = shapely.get_exterior_ring(parts)
    a, b, ri, s0 = _ring_segments(rings)
    b_obj = pidx[ri]  # building (object) index of each segment
    n_bobj = len(all_b)
    palette = HELDOUT_PALETTE if cfg.appearance == "heldout" else FACADE_PALETTE
    pal = palette[rng.integers(0, len(palette), n_bobj)]
    if cfg.facade_variation == 0:
        pal = np.repeat(palette[:1], n_bobj, 0)
    jitter = 1.0 + cfg.facade_variation * 0.25 * rng.standard_normal((n_bobj, 3)).astype(np.float32)
    b_col = np.clip(pal * jitter, 0.05, 1.0)
    b_floor = rng.uniform(2.9, 3.8, n_bobj).astype(np.float32)
    b_bay = rng.uniform(2.2, 4.0, n_bobj).astype(np.float32)
    b_win, b_shop = _facades(all_b, n_bobj, blds, nb, drop, feats, cfg)
    r3 = np.random.default_rng([cfg.seed, 7937])
    pitched = r3.random(n_bobj) < cfg.roof_variation
    b_roof = np.where(pitched, r3.uniform(1.5, 4.5, n_bobj), 0.0).astype(np.float32)
    b_roof_col = ROOF_PALETTE[r3.integers(0, len(ROOF_PALETTE), n_bobj)]
    b_mat, b_block = _materials(n_bobj, cfg)

    # --- street props: parked cars and vans, trees, signal poles, pedestrians
    btree = shapely.STRtree(all_b) if len(all_b) else None
    groups = street_props(road, road_g, half_w, pave_w, btree, feats, cfg, rng)
    objs_rect = [g[0] for g in groups]
    kinds = [g[1] for g in groups]
    z0s = [g[2] for g in groups]
    z1s = [g[3] for g in groups]
    cols = [g[4] for g in groups]

    seg_a, seg_b, seg_obj, seg_s0 = [a], [b], [b_obj.astype(np.int32)], [s0]
    obj_kind = [np.full(n_bobj, KIND_BUILDING, np.int8)]
    obj_z0 = [np.zeros(n_bobj, np.float32)]
    obj_z1 = [all_h.astype(np.float32)]
    obj_col = [b_col.astype(np.float32)]
    obj_floor, obj_bay = [b_floor], [b_bay]
    obj_win, obj_shop = [b_win], [b_shop]
    obj_roof, obj_roof_col = [b_roof], [b_roof_col]
    obj_mat, obj_block = [b_mat], [b_block]
    n_obj = n_bobj
    for rc, kind, z0, z1, col in zip(objs_rect, kinds, z0s, z1s, cols):
        m = len(rc)
        if m == 0:
            continue
        ra = rc.reshape(-1, 2)
        rb = np.roll(rc, -1, axis=1).reshape(-1, 2)
        seg_a.append(ra)
        seg_b.append(rb)
        seg_obj.append((n_obj + np.repeat(np.arange(m), 4)).astype(np.int32))
        edge_len = np.hypot(*(rb - ra).T)
        seg_s0.append((np.cumsum(edge_len.reshape(m, 4), axis=1) - edge_len.reshape(m, 4)).ravel())
        obj_kind.append(kind.astype(np.int8))
        obj_z0.append(np.asarray(z0, np.float32))
        obj_z1.append(np.asarray(z1, np.float32))
        obj_col.append(np.asarray(col, np.float32))
        obj_floor.append(np.full(m, 3.0, np.float32))
        obj_bay.append(np.full(m, 3.0, np.float32))
        obj_win.append(np.repeat(WINDOW_STYLES[:1], m, 0))
        obj_roof.append(np.zeros(m, np.float32))
        obj_roof_col.append(np.repeat(ROOF_PALETTE[:1], m, 0))
        obj_mat.append(np.zeros(m, np.int8))
        obj_block.append(np.ones((m, 2), np.float32))
        obj_shop.append(np.zeros(m, bool))
        n_obj += m
    def n_kind(kind: int) -> int:
        return int(sum(len(r) for r, k in zip(objs_rect, kinds) if len(k) and k[0] == kind))

    counts = {
        "map_buildings": nb, "buildings_left_out": int(drop.sum()), "extra_buildings": len(extra),
        "shop_fronts": int(b_shop.sum()), "cars": n_kind(KIND_CAR), "trees": n_kind(KIND_CROWN),
        "signal_poles": n_kind(KIND_POLE) // 2, "pedestrians": n_kind(KIND_PERSON),
        "segments": int(sum(len(s) for s in seg_a)), "ground_shapes": len(ground.cls),
    }
    scene = Scene(
        seg_a=np.concatenate(seg_a), seg_b=np.concatenate(seg_b),
        seg_obj=np.concatenate(seg_obj), seg_s0=np.concatenate(seg_s0).astype(np.float32),
        obj_kind=np.concatenate(obj_kind), obj_z0=np.concatenate(obj_z0),
        obj_z1=np.concatenate(obj_z1), obj_colour=np.concatenate(obj_col),
        obj_floor_m=np.concatenate(obj_floor), obj_bay_m=np.concatenate(obj_bay),
        obj_win=np.concatenate(obj_win).astype(np.float32), obj_shop=np.concatenate(obj_shop),
        obj_roof=np.concatenate(obj_roof), obj_roof_col=np.concatenate(obj_roof_col),
        obj_mat=np.concatenate(obj_mat), obj_block=np.concatenate(obj_block),
        ground=ground, counts=counts, lanes=feats["lanes"] or None,
        footprints=all_b, footprint_h=all_h.astype(np.float64),
    )
    log.info("scene prepared in %.1fs: %s", time.perf_counter() - t0, counts)
    return scene


# ---------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------

def hash_noise(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Cheap deterministic per-cell noise in [0, 1) from integer grids a, b."""
    h = (a.astype(np.uint32) * np.uint32(73856093)) ^ (b.astype(np.uint32) * np.uint32(19349663)) \
        ^ np.uint32(seed * 83492791 & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h & np.uint32(0xFFFF)).astype(np.float32) / 65536.0


GROUND: dict[float, np.ndarray] = {}


def ground_lut(texture: float) -> np.ndarray:
    """(classes * 65536, 3) ground colours: class x a 256 x 256 tile of grain (one raster
    cell fine, plus a 4-cell octave)."""
    key = round(float(texture), 3)
    if key not in GROUND:
        a, b = np.meshgrid(np.arange(256), np.arange(256))
        grain = 0.6 * (hash_noise(a, b, 99) - 0.5) + 0.4 * (hash_noise(a >> 2, b >> 2, 98) - 0.5)
        amp = 0.08 + 0.12 * texture
        lut = GROUND_COLOUR[:, None, None, :] * (1.0 + amp * grain[None, ..., None])
        GROUND[key] = lut.reshape(-1, 3).astype(np.float32)
    return GROUND[key]
