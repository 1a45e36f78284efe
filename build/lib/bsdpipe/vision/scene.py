"""The scene a street-view renderer draws: building footprints extruded to heights, roads,
pavements and occluders rasterised from the map, ground and facade textures."""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import polars as pl
import shapely

from bsdpipe.core.errors import InputError, SchemaError
from bsdpipe.core.vision_config import RenderConfig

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


def sample_along(lines: np.ndarray, per_100m: float, margin_m: float,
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


def rasterise(polys: np.ndarray, value: int, raster: np.ndarray, x0: float, y1: float,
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
    rasterise(np.asarray([pave_u]), 1, raster, x0, y1, res)
    rasterise(np.asarray([road_u]), 2, raster, x0, y1, res)

    # --- buildings (+ map errors)
    bg = _wkb_geoms(blds, "buildings") if blds.height else np.zeros(0, object)
    heights = heights_of(blds, cfg, rng) if blds.height else np.zeros(0)
    nb = len(bg)
    drop = rng.random(nb) < cfg.missing_building_share
    bg_keep, h_keep = bg[~drop], heights[~drop]
    n_extra = round(cfg.extra_building_share * nb)
    extra = np.zeros(0, object)
    if n_extra:
        li, p, t, side = sample_along(road_g, 200.0, 5.0, rng)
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
    li, p, t, side = sample_along(road_g, cfg.cars_per_100m, 8.0, rng, min_gap_m=5.2)
    if len(li):
        off = side * (half_w[li] - 1.1)
        cx, cy = p[:, 0] + off * -t[:, 1], p[:, 1] + off * t[:, 0]
        objs_rect.append(_rect(cx, cy, t[:, 0], t[:, 1], np.full(len(li), 2.2), np.full(len(li), 0.9)))
        kinds.append(np.full(len(li), KIND_CAR))
        z0s.append(np.full(len(li), 0.15))
        z1s.append(rng.uniform(1.4, 1.9, len(li)))
        cols.append(CAR_PALETTE[rng.integers(0, len(CAR_PALETTE), len(li))])
    li, p, t, side = sample_along(road_g, cfg.trees_per_100m, 6.0, rng, min_gap_m=4.5)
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

def hash_noise(a: np.ndarray, b: np.ndarray, seed: int) -> np.ndarray:
    """Cheap deterministic per-cell noise in [0, 1) from integer grids a, b."""
    h = (a.astype(np.uint32) * np.uint32(73856093)) ^ (b.astype(np.uint32) * np.uint32(19349663)) \
        ^ np.uint32(seed * 83492791 & 0xFFFFFFFF)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h & np.uint32(0xFFFF)).astype(np.float32) / 65536.0


NOISE: dict[tuple[int, int, float], np.ndarray] = {}
GROUND: dict[float, np.ndarray] = {}


def ground_lut(texture: float) -> np.ndarray:
    """(3 * 65536, 3) ground colours: class x a 256 x 256 tile of 1 m grain (2 raster cells)."""
    key = round(float(texture), 3)
    if key not in GROUND:
        a, b = np.meshgrid(np.arange(256), np.arange(256))
        grain = hash_noise(a, b, 99) - 0.5  # [b, a] = [row, col]
        amp = 0.08 + 0.12 * texture
        lut = GROUND_COLOUR[:, None, None, :] * (1.0 + amp * grain[None, ..., None])
        GROUND[key] = lut.reshape(-1, 3).astype(np.float32)
    return GROUND[key]


def noise_texture(h: int, w: int, scale: float) -> np.ndarray:
    """A fixed (h, 2w, 3) normal texture of std ``scale``; panoramas take a random w-wide
    window (cached per size and scale: drawing 3 M normals per panorama costs more than
    rendering it)."""
    key = (h, w, round(float(scale), 6))
    if key not in NOISE:
        if len(NOISE) > 4:
            NOISE.clear()
        NOISE[key] = (np.random.default_rng(12345).standard_normal((h, 2 * w, 3))
                       * scale).astype(np.float32)
    return NOISE[key]
