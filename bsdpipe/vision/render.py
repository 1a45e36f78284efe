"""Street-view panoramas rendered from the map (no street-view service is reachable here).

The world is built once per city (``prepare_scene``): building footprints extruded to their
height (``height``, else ``building:levels`` x level height + 1 m, else a seeded lognormal
number of levels), the road surface and pavements rasterised from the road centrelines
(half-width by highway class), parked cars and street trees along the kerbs, and a small
share of map errors (map buildings left out of the world, unmapped buildings added).

A panorama (``render_panorama``) is ray cast per image column: one horizontal ray per column
against every front-facing wall segment within range (a (columns x segments) numpy
intersection), the nearest ``layers`` hits kept and painted far to near; per pixel row the
elevation decides wall (between the hit's bottom and top elevation), ground (intersected
with the road raster) or sky. Facades get a per-building colour, window grid and a sun-
dependent shade; the panorama gets exposure / colour cast, noise and blur. Everything is
seeded: ``(render.seed, node_id)`` fixes one panorama.

``render_city`` writes JPEGs + ``manifest.csv`` (the ingest format), so rendered panoramas go
through exactly the same ingest as real ones. The manifest reports the node's position and
heading (what a capture system would record); the image is taken from the noisy pose.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import polars as pl
import shapely

from bsdpipe.core.errors import InputError, SchemaError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import RenderConfig, to_dict
from bsdpipe.vision.panorama import _cv_threads

log = logging.getLogger(__name__)

# Road half-widths (m) by highway class; pavement width beyond the kerb.
ROAD_HALF_WIDTH = {
    "motorway": 9.0, "trunk": 8.0, "primary": 7.0, "secondary": 6.0, "tertiary": 5.0,
    "motorway_link": 4.0, "trunk_link": 4.0, "primary_link": 4.0, "secondary_link": 4.0,
    "tertiary_link": 4.0, "residential": 4.0, "unclassified": 4.0, "living_street": 3.0,
    "service": 2.5, "pedestrian": 3.0,
}
DEFAULT_HALF_WIDTH = 4.0
PAVEMENT_M = 2.5

KIND_BUILDING, KIND_CAR, KIND_CROWN, KIND_TRUNK = 0, 1, 2, 3
# facade palette (RGB 0..1): stone, brick, cream, grey concrete, white render, sandstone,
# dark brick, ochre, pale blue, glass grey
FACADE_PALETTE = np.array([
    [0.72, 0.69, 0.62], [0.60, 0.33, 0.25], [0.88, 0.83, 0.70], [0.55, 0.55, 0.55],
    [0.90, 0.90, 0.88], [0.78, 0.66, 0.48], [0.42, 0.25, 0.20], [0.80, 0.62, 0.35],
    [0.66, 0.73, 0.80], [0.45, 0.50, 0.55],
], np.float32)
CAR_PALETTE = np.array([
    [0.1, 0.1, 0.1], [0.85, 0.85, 0.85], [0.55, 0.55, 0.58], [0.6, 0.1, 0.1],
    [0.1, 0.2, 0.5], [0.15, 0.3, 0.2], [0.8, 0.7, 0.2],
], np.float32)
GROUND_COLOUR = np.array([
    [0.50, 0.49, 0.46],  # 0: other ground (plaza / yard)
    [0.64, 0.62, 0.58],  # 1: pavement
    [0.30, 0.30, 0.32],  # 2: road surface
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
    raster: np.ndarray  # (ny, nx) uint8 ground class (row 0 = north edge)
    raster_origin: tuple[float, float]  # (x_min, y_max) of the raster
    raster_res: float
    counts: dict[str, int]

    def __post_init__(self) -> None:
        e = self.seg_b - self.seg_a
        self.seg_len = np.hypot(e[:, 0], e[:, 1]).astype(np.float32)
        self.seg_mid = 0.5 * (self.seg_a + self.seg_b)
        # outward normal of a CCW ring edge (ex, ey) is (ey, -ex): bearing of that vector
        self.seg_normal_bearing = np.degrees(np.arctan2(e[:, 1], -e[:, 0])).astype(np.float32)


# ---------------------------------------------------------------------------------------
# scene construction
# ---------------------------------------------------------------------------------------

def _heights(b: pl.DataFrame, cfg: RenderConfig, rng: np.random.Generator) -> np.ndarray:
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


def _rect(cx: np.ndarray, cy: np.ndarray, ux: np.ndarray, uy: np.ndarray,
          half_len: np.ndarray, half_wid: np.ndarray) -> np.ndarray:
    """Counter-clockwise rectangles (N, 4, 2) centred at (cx, cy), long axis (ux, uy)."""
    vx, vy = -uy, ux  # left normal
    corners = []
    for sl, sw in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        corners.append(np.stack([cx + sl * half_len * ux + sw * half_wid * vx,
                                 cy + sl * half_len * uy + sw * half_wid * vy], axis=-1))
    return np.stack(corners, axis=1)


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


def _sample_along(lines: np.ndarray, per_100m: float, margin_m: float,
                  rng: np.random.Generator, min_gap_m: float = 0.0) -> tuple[np.ndarray, ...]:
    """Random points along lines (Poisson per line): index, point xy, unit tangent, side."""
    ln = shapely.length(lines)
    usable = np.maximum(ln - 2 * margin_m, 0.0)
    k = rng.poisson(usable / 100.0 * per_100m * 2.0)  # both sides
    li = np.repeat(np.arange(len(lines)), k)
    if len(li) == 0:
        z = np.zeros(0)
        return li, np.zeros((0, 2)), np.zeros((0, 2)), z
    d = margin_m + rng.random(len(li)) * usable[li]
    side = np.where(rng.random(len(li)) < 0.5, -1.0, 1.0)
    if min_gap_m > 0:  # no two objects on the same kerb closer than min_gap_m
        o = np.lexsort((d, side, li))
        li, d, side = li[o], d[o], side[o]
        keep = np.ones(len(li), bool)
        same = (li[1:] == li[:-1]) & (side[1:] == side[:-1])
        keep[1:] = ~same | (np.diff(d) >= min_gap_m)
        li, d, side = li[keep], d[keep], side[keep]
    g = lines[li]
    p0 = shapely.get_coordinates(shapely.line_interpolate_point(g, d))
    p1 = shapely.get_coordinates(shapely.line_interpolate_point(g, np.minimum(d + 0.5, ln[li])))
    p_1 = shapely.get_coordinates(shapely.line_interpolate_point(g, np.maximum(d - 0.5, 0)))
    t = p1 - p_1
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    return li, p0, t, side


def _rasterise(polys: np.ndarray, value: int, raster: np.ndarray, x0: float, y1: float,
               res: float) -> None:
    shift = 2
    scale = (1 << shift) / res
    for poly in shapely.get_parts(polys):
        if poly.is_empty:
            continue
        rings = [poly.exterior, *poly.interiors]
        pts = []
        for r in rings:
            c = np.asarray(r.coords)
            pts.append(np.stack([(c[:, 0] - x0) * scale, (y1 - c[:, 1]) * scale], -1)
                       .round().astype(np.int32))
        cv2.fillPoly(raster, pts, int(value), lineType=cv2.LINE_8, shift=shift)


def _wkb_geoms(df: pl.DataFrame, what: str) -> np.ndarray:
    if "geometry" not in df.columns:
        raise SchemaError(f"{what}: no 'geometry' column (WKB) in the map table.")
    g = shapely.from_wkb(np.asarray(df["geometry"].to_list(), dtype=object))
    return g


def prepare_scene(mapdata: Any, cfg: RenderConfig | None = None) -> Scene:
    """Build the renderable world of a city from ``MapData`` (roads, buildings)."""
    cfg = cfg or RenderConfig()
    t0 = time.perf_counter()
    rng = np.random.default_rng([cfg.seed, 7919])
    roads = mapdata.roads
    blds = mapdata.buildings
    if roads.height == 0:
        raise InputError("render: the map has no roads; nothing to render along.")
    road_g = _wkb_geoms(roads, "roads")
    hw_cls = roads["highway"].to_list() if "highway" in roads.columns else [None] * roads.height
    half_w = np.array([ROAD_HALF_WIDTH.get(h, DEFAULT_HALF_WIDTH) for h in hw_cls], np.float64)

    # --- road raster
    road_poly = shapely.buffer(road_g, half_w, quad_segs=4)
    pave_poly = shapely.buffer(road_g, half_w + PAVEMENT_M, quad_segs=4)
    road_u = shapely.union_all(road_poly)
    pave_u = shapely.union_all(pave_poly)
    minx, miny, maxx, maxy = shapely.bounds(pave_u)
    margin = cfg.max_distance_m
    x0, y1 = minx - margin, maxy + margin
    res = cfg.raster_res_m
    nx = math.ceil((maxx + margin - x0) / res)
    ny = math.ceil((y1 - (miny - margin)) / res)
    if nx * ny > 400_000_000:
        raise InputError(f"render: the road network spans {nx * res:.0f} x {ny * res:.0f} m; "
                         "too large for one raster at raster_res_m={res}: clip the city smaller.")
    raster = np.zeros((ny, nx), np.uint8)
    _rasterise(np.asarray([pave_u]), 1, raster, x0, y1, res)
    _rasterise(np.asarray([road_u]), 2, raster, x0, y1, res)

    # --- buildings (+ map errors)
    bg = _wkb_geoms(blds, "buildings") if blds.height else np.zeros(0, object)
    heights = _heights(blds, cfg, rng) if blds.height else np.zeros(0)
    nb = len(bg)
    drop = rng.random(nb) < cfg.missing_building_share
    bg_keep, h_keep = bg[~drop], heights[~drop]
    n_extra = round(cfg.extra_building_share * nb)
    extra = np.zeros(0, object)
    if n_extra:
        li, p, t, side = _sample_along(road_g, 200.0, 5.0, rng)
        if len(li):
            pick = rng.choice(len(li), size=min(len(li), n_extra * 20), replace=False)
            li, p, t, side = li[pick], p[pick], t[pick], side[pick]
            hl = rng.uniform(4, 10, len(li))
            hd = rng.uniform(4, 7, len(li))
            off = side * (half_w[li] + PAVEMENT_M + 0.5 + hd)
            cx = p[:, 0] + off * -t[:, 1]
            cy = p[:, 1] + off * t[:, 0]
            rect = _rect(cx, cy, t[:, 0], t[:, 1], hl, hd)
            cand = shapely.polygons(rect)
            tree = shapely.STRtree(np.concatenate([bg, np.asarray([pave_u])]))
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
    pal = FACADE_PALETTE[rng.integers(0, len(FACADE_PALETTE), n_bobj)]
    if cfg.facade_variation == 0:
        pal = np.repeat(FACADE_PALETTE[:1], n_bobj, 0)
    jitter = 1.0 + cfg.facade_variation * 0.25 * rng.standard_normal((n_bobj, 3)).astype(np.float32)
    b_col = np.clip(pal * jitter, 0.05, 1.0)
    b_floor = rng.uniform(2.9, 3.8, n_bobj).astype(np.float32)
    b_bay = rng.uniform(2.2, 4.0, n_bobj).astype(np.float32)

    # --- occluders: parked cars (on the road at the kerb), trees (on the pavement)
    btree = shapely.STRtree(all_b) if len(all_b) else None
    objs_rect, kinds, z0s, z1s, cols = [], [], [], [], []
    li, p, t, side = _sample_along(road_g, cfg.cars_per_100m, 8.0, rng, min_gap_m=5.2)
    if len(li):
        off = side * (half_w[li] - 1.1)
        cx, cy = p[:, 0] + off * -t[:, 1], p[:, 1] + off * t[:, 0]
        objs_rect.append(_rect(cx, cy, t[:, 0], t[:, 1], np.full(len(li), 2.2), np.full(len(li), 0.9)))
        kinds.append(np.full(len(li), KIND_CAR))
        z0s.append(np.full(len(li), 0.15))
        z1s.append(rng.uniform(1.4, 1.9, len(li)))
        cols.append(CAR_PALETTE[rng.integers(0, len(CAR_PALETTE), len(li))])
    li, p, t, side = _sample_along(road_g, cfg.trees_per_100m, 6.0, rng, min_gap_m=4.5)
    if len(li):
        off = side * (half_w[li] + 1.3)
        cx, cy = p[:, 0] + off * -t[:, 1], p[:, 1] + off * t[:, 0]
        if btree is not None:
            inside = btree.query(shapely.points(cx, cy), predicate="within")[0]
            keep = np.ones(len(li), bool)
            keep[inside] = False
            cx, cy, t = cx[keep], cy[keep], t[keep]
        m = len(cx)
        crown = rng.uniform(1.5, 2.6, m)
        z_c0 = rng.uniform(2.5, 3.5, m)
        objs_rect.append(_rect(cx, cy, t[:, 0], t[:, 1], crown, crown))
        kinds.append(np.full(m, KIND_CROWN))
        z0s.append(z_c0)
        z1s.append(z_c0 + rng.uniform(3.0, 6.0, m))
        g = rng.uniform(0.6, 1.0, (m, 1)).astype(np.float32)
        cols.append(np.clip(np.array([[0.22, 0.38, 0.16]], np.float32) * g * 1.2, 0, 1))
        objs_rect.append(_rect(cx, cy, t[:, 0], t[:, 1], np.full(m, 0.18), np.full(m, 0.18)))
        kinds.append(np.full(m, KIND_TRUNK))
        z0s.append(np.zeros(m))
        z1s.append(z_c0 + 0.3)
        cols.append(np.repeat(np.array([[0.30, 0.22, 0.14]], np.float32), m, 0))

    seg_a, seg_b, seg_obj, seg_s0 = [a], [b], [b_obj.astype(np.int32)], [s0]
    obj_kind = [np.full(n_bobj, KIND_BUILDING, np.int8)]
    obj_z0 = [np.zeros(n_bobj, np.float32)]
    obj_z1 = [all_h.astype(np.float32)]
    obj_col = [b_col.astype(np.float32)]
    obj_floor, obj_bay = [b_floor], [b_bay]
    n_obj = n_bobj
    for rect, kind, z0, z1, col in zip(objs_rect, kinds, z0s, z1s, cols):
        m = len(rect)
        if m == 0:
            continue
        ra = rect.reshape(-1, 2)
        rb = np.roll(rect, -1, axis=1).reshape(-1, 2)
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
        n_obj += m
    counts = {
        "map_buildings": nb, "buildings_left_out": int(drop.sum()), "extra_buildings": len(extra),
        "cars": int(sum(len(r) for r, k in zip(objs_rect, kinds) if len(k) and k[0] == KIND_CAR)),
        "trees": int(sum(len(r) for r, k in zip(objs_rect, kinds) if len(k) and k[0] == KIND_CROWN)),
        "segments": int(sum(len(s) for s in seg_a)),
    }
    scene = Scene(
        seg_a=np.concatenate(seg_a), seg_b=np.concatenate(seg_b),
        seg_obj=np.concatenate(seg_obj), seg_s0=np.concatenate(seg_s0).astype(np.float32),
        obj_kind=np.concatenate(obj_kind), obj_z0=np.concatenate(obj_z0),
        obj_z1=np.concatenate(obj_z1), obj_colour=np.concatenate(obj_col),
        obj_floor_m=np.concatenate(obj_floor), obj_bay_m=np.concatenate(obj_bay),
        raster=raster, raster_origin=(x0, y1), raster_res=res, counts=counts,
    )
    log.info("scene prepared in %.1fs: %s", time.perf_counter() - t0, counts)
    return scene


# ---------------------------------------------------------------------------------------
# rendering
# ---------------------------------------------------------------------------------------

def _hash_noise(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Cheap deterministic per-cell noise in [0, 1) from integer grids a, b."""
    h = (a.astype(np.uint32) * np.uint32(73856093)) ^ (b.astype(np.uint32) * np.uint32(19349663)) \
        ^ np.uint32(seed * 83492791 & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h & np.uint32(0xFFFF)).astype(np.float32) / 65536.0


_NOISE: dict[tuple[int, int, float], np.ndarray] = {}
_GROUND: dict[float, np.ndarray] = {}


def _ground_lut(texture: float) -> np.ndarray:
    """(3 * 65536, 3) ground colours: class x a 256 x 256 tile of 1 m grain (2 raster cells)."""
    key = round(float(texture), 3)
    if key not in _GROUND:
        a, b = np.meshgrid(np.arange(256), np.arange(256))
        grain = _hash_noise(a, b, 99) - 0.5  # [b, a] = [row, col]
        amp = 0.08 + 0.12 * texture
        lut = GROUND_COLOUR[:, None, None, :] * (1.0 + amp * grain[None, ..., None])
        _GROUND[key] = lut.reshape(-1, 3).astype(np.float32)
    return _GROUND[key]


def _noise_texture(h: int, w: int, scale: float) -> np.ndarray:
    """A fixed (h, 2w, 3) normal texture of std ``scale``; panoramas take a random w-wide
    window (cached per size and scale: drawing 3 M normals per panorama costs more than
    rendering it)."""
    key = (h, w, round(float(scale), 6))
    if key not in _NOISE:
        if len(_NOISE) > 4:
            _NOISE.clear()
        _NOISE[key] = (np.random.default_rng(12345).standard_normal((h, 2 * w, 3))
                       * scale).astype(np.float32)
    return _NOISE[key]


def cast_columns(scene: Scene, cx: float, cy: float, az_rad: np.ndarray, max_d: float,
                 layers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest ``layers`` wall hits per column ray: (t (C, K) metres, inf if none;
    segment index (C, K), -1 if none; s (C, K) position along the segment in [0, 1])."""
    C = len(az_rad)
    wx_all = scene.seg_a[:, 0] - cx
    wy_all = scene.seg_a[:, 1] - cy
    near = np.hypot(scene.seg_mid[:, 0] - cx, scene.seg_mid[:, 1] - cy) - 0.5 * scene.seg_len < max_d
    e = scene.seg_b - scene.seg_a
    front = (wx_all * e[:, 1] - wy_all * e[:, 0]) < 0  # camera on the outward side of a CCW edge
    sel = np.flatnonzero(near & front)
    t_out = np.full((C, layers), np.inf, np.float32)
    i_out = np.full((C, layers), -1, np.int64)
    s_out = np.zeros((C, layers), np.float32)
    if len(sel) == 0:
        return t_out, i_out, s_out
    ex = e[sel, 0].astype(np.float32)[None, :]
    ey = e[sel, 1].astype(np.float32)[None, :]
    wx = wx_all[sel].astype(np.float32)[None, :]
    wy = wy_all[sel].astype(np.float32)[None, :]
    dx = np.sin(az_rad).astype(np.float32)[:, None]
    dy = np.cos(az_rad).astype(np.float32)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        den = dx * ey - dy * ex
        inv = 1.0 / den
        t = (wx * ey - wy * ex) * inv
        s = (wx * dy - wy * dx) * inv
    ok = (t > 0.2) & (t < max_d) & (s >= 0) & (s <= 1)
    t = np.where(ok, t, np.inf)
    k = min(layers, t.shape[1])
    if t.shape[1] > k:
        part = np.argpartition(t, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(t.shape[1]), (C, t.shape[1]))
    tk = np.take_along_axis(t, part, 1)
    order = np.argsort(tk, axis=1)
    part = np.take_along_axis(part, order, 1)
    tk = np.take_along_axis(tk, order, 1)
    sk = np.take_along_axis(s, part, 1)
    hit = np.isfinite(tk)
    t_out[:, :k] = tk
    i_out[:, :k] = np.where(hit, sel[part], -1)
    s_out[:, :k] = np.where(hit, sk, 0)
    return t_out, i_out, s_out


def render_panorama(scene: Scene, cx: float, cy: float, grid_yaw_deg: float,
                    cfg: RenderConfig | None = None, seed: int = 0) -> np.ndarray:
    """An equirectangular RGB panorama (H, W, 3) uint8 from camera position (cx, cy) whose
    centre column looks along grid bearing ``grid_yaw_deg``."""
    cfg = cfg or RenderConfig()
    rng = np.random.default_rng([cfg.seed, seed, 31])
    W, H = cfg.width, cfg.height
    hc = cfg.camera_height_m
    lv = cfg.lighting_variation
    az = np.radians(grid_yaw_deg + (np.arange(W) + 0.5) / W * 360.0 - 180.0)
    el = np.radians(90.0 - (np.arange(H) + 0.5) / H * 180.0)
    tan_el = np.tan(el).astype(np.float32)
    sun_az = rng.uniform(0, 360)
    rng.uniform(20, 60)  # sun elevation: drawn to keep the seeded stream (shade uses azimuth)
    exposure = float(np.exp(rng.normal(0, 0.18 * lv)))
    cast = (1.0 + rng.normal(0, 0.06 * lv, 3)).astype(np.float32)
    overcast = float(np.clip(rng.beta(2, 3) * (0.4 + lv), 0, 1))
    ambient = 0.55 + 0.25 * overcast
    diffuse = (1.0 - ambient)

    img = np.empty((H, W, 3), np.float32)
    # --- sky: gradient + low-frequency clouds
    hz = H // 2
    sky_rows = np.clip(el[:hz] / (math.pi / 2), 0, 1).astype(np.float32)[:, None, None]
    zenith = (1 - overcast) * np.array([0.35, 0.55, 0.85], np.float32) + overcast * np.array(
        [0.70, 0.72, 0.75], np.float32)
    horizon = (1 - overcast) * np.array([0.78, 0.85, 0.93], np.float32) + overcast * np.array(
        [0.85, 0.86, 0.87], np.float32)
    sky = horizon + (zenith - horizon) * np.sqrt(sky_rows)
    clouds = cv2.resize(rng.random((6, 24)).astype(np.float32), (W, hz), interpolation=cv2.INTER_CUBIC)
    img[:hz] = sky + (0.25 * overcast + 0.08) * np.clip(clouds - 0.5, 0, 1)[..., None]

    # --- ground: road raster lookup; colour + grain from a tiled lookup table
    tg = -tan_el[hz:]  # > 0 below the horizon
    g = np.minimum(hc / np.maximum(tg, 1e-4), 400.0).astype(np.float32)[:, None]
    x0, y1 = scene.raster_origin
    res = scene.raster_res
    ny, nx = scene.raster.shape
    ix = (np.float32((cx - x0) / res) + g * (np.sin(az) / res).astype(np.float32)[None, :]).astype(np.int32)
    iy = (np.float32((y1 - cy) / res) - g * (np.cos(az) / res).astype(np.float32)[None, :]).astype(np.int32)
    np.clip(ix, 0, nx - 1, out=ix)
    np.clip(iy, 0, ny - 1, out=iy)
    cls = scene.raster[iy, ix].astype(np.int32)
    lut = _ground_lut(cfg.texture)
    gcol = lut[(cls << 16) | ((iy >> 1 & 255) << 8) | (ix >> 1 & 255)]
    fog = np.clip(g / 250.0, 0, 1)[..., None]
    img[hz:] = gcol * (1 - fog) + (horizon * 0.9) * fog

    # --- walls, far to near, painted as ids into a per-panorama colour table
    t, si, sp = cast_columns(scene, cx, cy, az, cfg.max_distance_m, cfg.layers)
    rows = tan_el[:, None]
    id_buf = np.full((H, W), -1, np.int32)
    tables = []
    n_tab = 0
    glass = np.array([0.16, 0.19, 0.24], np.float32) + 0.25 * overcast
    a_win = 0.35 + 0.55 * cfg.texture
    for k in range(cfg.layers - 1, -1, -1):
        seg = si[:, k]
        cols = np.flatnonzero(seg >= 0)
        if len(cols) == 0:
            continue
        sg = seg[cols]
        ob = scene.seg_obj[sg]
        tk = t[cols, k]
        z0 = scene.obj_z0[ob]
        z1 = scene.obj_z1[ob]
        lo = (z0 - hc) / tk
        hi = (z1 - hc) / tk
        r0 = max(int(np.searchsorted(-tan_el, -hi.max(), "left")) - 1, 0)
        r1 = min(int(np.searchsorted(-tan_el, -lo.min(), "right")) + 1, H)
        sub = rows[r0:r1]
        mask = (sub >= lo[None, :]) & (sub <= hi[None, :])
        kind = scene.obj_kind[ob]
        isb = kind == KIND_BUILDING
        z = hc + tk[None, :] * sub  # height of each pixel on the wall
        mat = np.zeros(mask.shape, np.int32)
        if isb.any():
            s_m = scene.seg_s0[sg] + sp[cols, k] * scene.seg_len[sg]
            flo = scene.obj_floor_m[ob]
            fs = np.mod(s_m / scene.obj_bay_m[ob], 1.0)
            fz = np.mod(z / flo[None, :], 1.0)
            win = ((fs > 0.28) & (fs < 0.72) & isb)[None, :] & (fz > 0.30) & (fz < 0.78) \
                & (z > flo[None, :]) & (z < z1[None, :] - 0.6)
            mat[win] = 1
            mat[(z < flo[None, :] * 0.95) & isb[None, :]] = 2
            mat[(z > z1[None, :] - 0.35) & isb[None, :]] = 3
        ca = np.flatnonzero(kind == KIND_CAR)
        if len(ca):
            sub_m = mat[:, ca]
            sub_m[z[:, ca] > (z1[ca] - 0.55)[None, :]] = 4
            mat[:, ca] = sub_m
        cr = np.flatnonzero(kind == KIND_CROWN)
        if len(cr):
            leaf = _hash_noise(np.arange(r0, r1)[:, None] // 3, cols[cr][None, :] // 3, seed + 1)
            mat[:, cr] = 5 + (leaf * 3).astype(np.int32)
            # ragged crown edge: drop some crown pixels at the rim
            lc, hcr = lo[cr], hi[cr]
            rim = (np.abs(sub - 0.5 * (lc + hcr)[None, :]) > 0.38 * (hcr - lc)[None, :]) & (leaf < 0.5)
            mask[:, cr] &= ~rim
        base = scene.obj_colour[ob]  # (c, 3)
        nb = scene.seg_normal_bearing[sg]
        shade = ambient + diffuse * np.maximum(0.0, np.cos(np.radians(nb - sun_az)))
        shade = np.where(isb, shade, 0.75 + 0.25 * shade).astype(np.float32)
        wall = base * shade[:, None]
        tab = np.empty((len(cols), 8, 3), np.float32)
        tab[:, 0] = wall
        tab[:, 1] = wall * (1 - a_win) + glass * a_win
        tab[:, 2] = wall * 0.72
        tab[:, 3] = wall * 0.6
        tab[:, 4] = np.array([0.12, 0.14, 0.17], np.float32)
        for j, f in enumerate((0.65, 0.95, 1.25)):
            tab[:, 5 + j] = wall * f
        fogw = np.clip(tk / 300.0, 0, 0.5)[:, None, None]
        tab = tab * (1 - fogw) + horizon * fogw
        ids = n_tab + np.arange(len(cols), dtype=np.int32)[None, :] * 8 + mat
        region = id_buf[r0:r1, cols]
        id_buf[r0:r1, cols] = np.where(mask, ids, region)
        tables.append(tab.reshape(-1, 3))
        n_tab += len(cols) * 8
    if tables:
        table = np.concatenate(tables)
        painted = id_buf >= 0
        img = np.where(painted[..., None], table[id_buf], img)

    img *= (exposure * 255.0) * cast  # in place: this image is 1.5 M floats
    if cfg.image_noise > 0:
        nz = _noise_texture(H, W, cfg.image_noise * 255.0)
        off = int(rng.integers(0, W))
        img += nz[:, off:off + W]
    np.clip(img, 0, 255, out=img)
    out = img.astype(np.uint8)
    if cfg.blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), cfg.blur_px)
    return out


# ---------------------------------------------------------------------------------------
# city rendering -> JPEGs + manifest (the ingest format)
# ---------------------------------------------------------------------------------------

MANIFEST_COLUMNS = ("pano_id", "file", "lat", "lon", "yaw_deg", "heading_deg", "node_id",
                    "true_bsd")


def choose_nodes(graph: Any, n: int | None, seed: int, per_location: bool = True) -> np.ndarray:
    """Node ids to render: one node (random direction) per location, all or a seeded sample
    of ``n`` locations; ``per_location=False`` samples nodes instead."""
    nodes = graph.nodes
    rng = np.random.default_rng([seed, 104729])
    nid = nodes["node_id"].to_numpy().astype(np.int64)
    if per_location:
        loc = nodes["location_id"].to_numpy().astype(np.int64)
        perm = rng.permutation(len(nid))
        _, first = np.unique(loc[perm], return_index=True)  # a random node of each location
        cand = np.sort(nid[perm[first]])
    else:
        cand = np.sort(nid)
    if n is not None and n < len(cand):
        cand = np.sort(rng.choice(cand, size=n, replace=False))
    return cand


def render_city(mapdata: Any, graph: Any, out_dir: str | Path, cfg: RenderConfig | None = None,
                node_ids: Sequence[int] | None = None, n: int | None = None,
                workers: int = 2, scene: Scene | None = None, atomic: bool = True) -> dict[str, Any]:
    """Render panoramas at graph nodes into ``out_dir`` (JPEGs + manifest.csv + render.json).

    Returns counts and timing (panoramas/s of render + encode). With ``atomic`` the folder is
    written into a temporary sibling and renamed into place when complete; without, ``out_dir``
    is written directly (it is then already a temporary folder, e.g. a warehouse stage)."""
    cfg = cfg or RenderConfig()
    import os
    import shutil

    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    if scene is None:
        scene = prepare_scene(mapdata, cfg)
    t_scene = time.perf_counter() - t0
    nodes = graph.nodes
    locs = graph.locations
    for col in ("node_id", "location_id", "heading_deg", "grid_heading_deg"):
        if col not in nodes.columns:
            raise SchemaError(f"render: graph nodes lack column {col!r}.")
    if node_ids is None:
        node_ids = choose_nodes(graph, n, cfg.seed)
    node_ids = np.asarray(node_ids, np.int64)
    nd = nodes.join(pl.DataFrame({"node_id": node_ids}).with_columns(
        pl.col("node_id").cast(nodes["node_id"].dtype)), on="node_id", how="semi").sort("node_id")
    if nd.height != len(np.unique(node_ids)):
        raise InputError(f"render: {len(np.unique(node_ids)) - nd.height} requested node id(s) "
                         "are not in the graph.")
    nd = nd.join(locs.select("location_id", "lon", "lat", "x_m", "y_m"), on="location_id", how="left")
    if nd["x_m"].null_count():
        raise InputError("render: some nodes have no metric position (capture graph?); "
                         "rendering needs x_m / y_m.")
    nid = nd["node_id"].to_numpy().astype(np.int64)
    head = nd["heading_deg"].to_numpy().astype(np.float64)
    ghead = nd["grid_heading_deg"].to_numpy().astype(np.float64)
    x = nd["x_m"].to_numpy()
    y = nd["y_m"].to_numpy()
    lon = nd["lon"].to_numpy()
    lat = nd["lat"].to_numpy()
    bsd = nd["bsd"].to_numpy() if "bsd" in nd.columns else np.full(len(nid), -1)

    tmp = out_dir.parent / f".tmp-{out_dir.name}-{os.getpid()}" if atomic else out_dir
    if atomic and tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True, exist_ok=not atomic)

    def one(i: int) -> str:
        r = np.random.default_rng([cfg.seed, int(nid[i]), 17])
        px = x[i] + r.normal(0, cfg.position_noise_m)
        py = y[i] + r.normal(0, cfg.position_noise_m)
        yaw_noise = r.normal(0, cfg.heading_noise_deg)
        img = render_panorama(scene, px, py, ghead[i] + yaw_noise, cfg, seed=int(nid[i]))
        name = f"n{int(nid[i]):07d}.jpg"
        _, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        (tmp / name).write_bytes(buf.tobytes())
        return name

    prog = Progress(len(nid), "render panoramas")
    t1 = time.perf_counter()
    try:
        with _cv_threads(1), ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
            names = []
            for name in ex.map(one, range(len(nid))):
                names.append(name)
                prog.update()
    except BaseException:
        if atomic:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        prog.close()
    t_render = time.perf_counter() - t1
    with open(tmp / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(MANIFEST_COLUMNS)
        for i, name in enumerate(names):
            w.writerow([f"n{int(nid[i]):07d}", name, f"{lat[i]:.8f}", f"{lon[i]:.8f}",
                        f"{head[i]:.4f}", f"{head[i]:.4f}", int(nid[i]), int(bsd[i])])
    info = {
        "panoramas": len(names), "size": [cfg.width, cfg.height],
        "scene_seconds": round(t_scene, 3), "render_seconds": round(t_render, 3),
        "panoramas_per_s": round(len(names) / t_render, 2) if t_render > 0 else None,
        "scene": scene.counts, "config": to_dict(cfg),
        "credit": "map data (c) OpenStreetMap contributors, ODbL 1.0",
    }
    (tmp / "render.json").write_text(json.dumps(info, indent=2))
    if not atomic:
        info["out_dir"] = str(out_dir)
        return info
    old = None
    if out_dir.exists():
        old = out_dir.parent / f".old-{out_dir.name}-{os.getpid()}"
        os.rename(out_dir, old)
    os.rename(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    info["out_dir"] = str(out_dir)
    return info


def render_stage(version: Any, cfg: RenderConfig, name: str = "default", n: int | None = None,
                 workers: int = 2) -> dict[str, Any]:
    """Render panoramas of a city version into its stage ``renders/<name>`` (atomic)."""
    from bsdpipe.ingest.osm import load_map
    from bsdpipe.stages.graph import load_graph

    if not all(c.isalnum() or c in "-_" for c in name) or not name:
        raise InputError(f"render set name {name!r}: use letters, digits, '-' or '_'.")
    version.require("map", "graph")
    mapdata = load_map(version.stage_path("map"))
    graph = load_graph(version.stage_path("graph"))
    info: dict[str, Any] = {}
    with version.write_stage(f"renders/{name}", info) as tmp:
        res = render_city(mapdata, graph, tmp, cfg, n=n, workers=workers, atomic=False)
        info.update({k: v for k, v in res.items() if k not in ("out_dir", "config")})
        info["config"] = res["config"]
    out = dict(info)
    out["folder"] = str(version.stage_path(f"renders/{name}"))
    return out
