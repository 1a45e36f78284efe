"""Street props the renderer extrudes beside the buildings: parked cars and vans at the kerb,
street trees (seeded along the kerbs and at the map's ``natural=tree`` nodes), signal poles
at the map's traffic signals, pedestrians on the footways.

Each prop is a box (a rectangle in plan, extruded from ``z0`` to ``z1``), returned as groups
``(rects (N, 4, 2), kind (N,), z0 (N,), z1 (N,), colour (N, 3))``. The cars and the seeded
trees come first from the scene's stream (``rng``); the props added later (vans, map trees,
signals, pedestrians) draw from their own stream, so switching them on or off leaves the
cars and trees where they were.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import shapely

from bsdpipe.vision.roads import Lines

KIND_BUILDING, KIND_CAR, KIND_CROWN, KIND_TRUNK, KIND_POLE, KIND_PERSON = 0, 1, 2, 3, 4, 5

CAR_PALETTE = np.array([
    [0.1, 0.1, 0.1], [0.85, 0.85, 0.85], [0.55, 0.55, 0.58], [0.6, 0.1, 0.1],
    [0.1, 0.2, 0.5], [0.15, 0.3, 0.2], [0.8, 0.7, 0.2],
], np.float32)
CLOTHES = np.array([
    [0.12, 0.12, 0.14], [0.25, 0.28, 0.40], [0.55, 0.15, 0.15], [0.70, 0.68, 0.62],
    [0.20, 0.35, 0.25], [0.45, 0.38, 0.30], [0.85, 0.85, 0.85],
], np.float32)

Group = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def rect(cx: np.ndarray, cy: np.ndarray, ux: np.ndarray, uy: np.ndarray,
         half_len: np.ndarray, half_wid: np.ndarray) -> np.ndarray:
    """Counter-clockwise rectangles (N, 4, 2) centred at (cx, cy), long axis (ux, uy)."""
    vx, vy = -uy, ux  # left normal
    corners = []
    for sl, sw in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
        corners.append(np.stack([cx + sl * half_len * ux + sw * half_wid * vx,
                                 cy + sl * half_len * uy + sw * half_wid * vy], axis=-1))
    return np.stack(corners, axis=1)


def sample_along(lines: Lines, per_100m: float, margin_m: float,
                 rng: np.random.Generator, min_gap_m: float = 0.0) -> tuple[np.ndarray, ...]:
    """Random points along lines (Poisson per line): index, point xy, unit tangent, side."""
    ln = lines.length
    usable = np.maximum(ln - 2 * margin_m, 0.0)
    k = rng.poisson(usable / 100.0 * per_100m * 2.0)  # both sides
    li = np.repeat(np.arange(lines.n), k)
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
    p0, t = lines.frame(li, d)
    return li, p0, t, side


def _outside(btree: Any, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    keep = np.ones(len(x), bool)
    if btree is not None and len(x):
        keep[btree.query(shapely.points(x, y), predicate="within")[0]] = False
    return keep


def _trees(x: np.ndarray, y: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> list[Group]:
    m = len(x)
    crown = rng.uniform(1.5, 2.6, m)
    z_c0 = rng.uniform(2.5, 3.5, m)
    z_c1 = z_c0 + rng.uniform(3.0, 6.0, m)
    g = rng.uniform(0.6, 1.0, (m, 1)).astype(np.float32)
    leaf = np.clip(np.array([[0.22, 0.38, 0.16]], np.float32) * g * 1.2, 0, 1)
    return [(rect(x, y, t[:, 0], t[:, 1], crown, crown), np.full(m, KIND_CROWN), z_c0, z_c1, leaf),
            (rect(x, y, t[:, 0], t[:, 1], np.full(m, 0.18), np.full(m, 0.18)),
             np.full(m, KIND_TRUNK), np.zeros(m), z_c0 + 0.3,
             np.repeat(np.array([[0.30, 0.22, 0.14]], np.float32), m, 0))]


def street_props(road: Lines, road_g: np.ndarray, half_w: np.ndarray, pave_w: np.ndarray, btree: Any,
                 feats: dict[str, Any], cfg: Any, rng: np.random.Generator) -> list[Group]:
    """Every prop group of the module docstring (``cfg``: a ``RenderConfig``)."""
    out: list[Group] = []
    li, p, t, side = sample_along(road, cfg.cars_per_100m, 8.0, rng, min_gap_m=5.2)
    r2 = np.random.default_rng([cfg.seed, 7927])
    van = r2.random(len(li)) < cfg.vans_share
    if len(li):
        off = side * (half_w[li] - 1.1)
        cx, cy = p[:, 0] + off * -t[:, 1], p[:, 1] + off * t[:, 0]
        hl = np.where(van, r2.uniform(2.5, 2.9, len(li)), 2.2)
        hw = np.where(van, 1.0, 0.9)
        out.append((rect(cx, cy, t[:, 0], t[:, 1], hl, hw), np.full(len(li), KIND_CAR),
                    np.full(len(li), 0.15), rng.uniform(1.4, 1.9, len(li)),
                    CAR_PALETTE[rng.integers(0, len(CAR_PALETTE), len(li))]))
        z1 = out[-1][3]
        z1[van] = r2.uniform(2.2, 2.7, int(van.sum()))
    li, p, t, side = sample_along(road, cfg.trees_per_100m, 6.0, rng, min_gap_m=4.5)
    if len(li):
        off = side * (half_w[li] + 1.3)
        cx, cy = p[:, 0] + off * -t[:, 1], p[:, 1] + off * t[:, 0]
        keep = _outside(btree, cx, cy)
        out += _trees(cx[keep], cy[keep], t[keep], rng)
    if cfg.map_trees and len(feats["tree"]):
        x, y = feats["tree"][:, 0], feats["tree"][:, 1]
        keep = _outside(btree, x, y)
        x, y = x[keep], y[keep]
        a = r2.uniform(0, np.pi, len(x))
        out += _trees(x, y, np.column_stack([np.cos(a), np.sin(a)]), r2)
    if cfg.signals and len(feats["signals"]):
        # a pole at each kerb beside the signal node
        rt = shapely.STRtree(road_g)
        pts = shapely.points(feats["signals"])
        ci, si = rt.query_nearest(pts, max_distance=8.0, all_matches=False)
        if len(ci):
            d = shapely.line_locate_point(road_g[si], pts[ci])
            q0, tt = road.frame(si, d)
            for sd in (-1.0, 1.0):
                off = sd * (half_w[si] + 0.4)
                x, y = q0[:, 0] + off * -tt[:, 1], q0[:, 1] + off * tt[:, 0]
                m = len(x)
                out.append((rect(x, y, tt[:, 0], tt[:, 1], np.full(m, 0.08), np.full(m, 0.08)),
                            np.full(m, KIND_POLE), np.zeros(m), np.full(m, 3.4),
                            np.repeat(np.array([[0.25, 0.26, 0.27]], np.float32), m, 0)))
                hx, hy = x - sd * 0.25 * -tt[:, 1], y - sd * 0.25 * tt[:, 0]
                out.append((rect(hx, hy, tt[:, 0], tt[:, 1], np.full(m, 0.18), np.full(m, 0.16)),
                            np.full(m, KIND_POLE), np.full(m, 2.4), np.full(m, 3.3),
                            np.repeat(np.array([[0.08, 0.08, 0.09]], np.float32), m, 0)))
    if cfg.pedestrians_per_100m > 0:
        li, p, t, side = sample_along(road, cfg.pedestrians_per_100m, 2.0, r2, min_gap_m=1.0)
        ok = pave_w[li] > 0
        li, p, t, side = li[ok], p[ok], t[ok], side[ok]
        off = side * (half_w[li] + pave_w[li] * r2.uniform(0.3, 0.9, len(li)))
        cx, cy = p[:, 0] + off * -t[:, 1], p[:, 1] + off * t[:, 0]
        keep = _outside(btree, cx, cy)
        m = int(keep.sum())
        out.append((rect(cx[keep], cy[keep], t[keep, 0], t[keep, 1], np.full(m, 0.22),
                         np.full(m, 0.17)), np.full(m, KIND_PERSON), np.zeros(m),
                    r2.uniform(1.55, 1.9, m), CLOTHES[r2.integers(0, len(CLOTHES), m)]))
    return out
