"""Ground-truth binary semantic descriptors (BSDs): JUNC front/back and BGAP left/right.

A BSD is 4 bits named ``FBLR``: bit 3 = junction front, bit 2 = junction back, bit 1 = gap
left, bit 0 = gap right (``docs/DESIGN.md``, "Definitions"). Everything here works in the
metric CRS of the map: ``x``, ``y`` in metres, headings are *grid* bearings (clockwise from
grid north; direction vector ``(sin h, cos h)``). Left of heading ``h`` is ``h - 90``, right
is ``h + 90``.

Definitions as implemented (choices that DESIGN.md leaves open are marked *choice*):

JUNC(direction)
    Some junction point ``j`` with ``min_junction_m <= |j - p| <= radius_m`` (both ends
    inclusive) whose bearing from the location ``p`` is within ``junction_sector_deg / 2``
    of the direction (inclusive), and whose line of sight is not blocked. Layers: with
    ``same_layer_junctions`` (default) a junction counts only for a road on the ``layer`` of
    one of the ways that meet there, so a viaduct (layer 1) does not see the crossing it
    passes over and the street below does not see a junction on the viaduct; a bridge's
    landing, where its own way meets the street, counts for both.
    *choice* -- blocked means the closed segment ``p -> j`` meets the **interior** of a
    building (DE-9IM ``T********``). A segment that only touches a building (grazes a corner,
    runs along a wall, or ends on a wall) is *not* blocked; a segment that starts or ends
    inside a building, or crosses one, is blocked. So a location inside a building footprint
    (a road under an arcade) sees no junction except along the boundary.

BGAP(direction)
    ``n = gap_sector_deg / gap_ray_step_deg + 1`` rays (19 with the defaults) at
    ``direction + step * (k - (n - 1) / 2)``, ``k = 0..n-1`` (sector edges included), each a
    closed segment of length ``radius_m`` from ``p``. For each ray the first hit is the
    building whose intersection with the ray is nearest to ``p`` (distance 0 when ``p`` lies
    in or on the building), or none.
    *choice* -- a ray that only grazes a building's boundary (a corner) counts as a hit; ties
    at the nearest distance (within ``1e-7`` m, e.g. a shared wall) go to the lowest building
    index. A gap is present iff at least one ray hits a building and either some run of
    ``>= gap_min_open_rays`` consecutive rays hits nothing (a run touching the sector's edge
    counts) or two adjacent rays first hit different buildings that do not touch.
    *choice* -- two buildings touch when their distance is ``<= touch_tolerance_m``
    (default 0.05 m; OSM terraces share nodes, but some are drawn with centimetre slivers).
    Touching is pairwise, not transitive: A touches B and B touches C does not make A and C
    touch.
    *note* -- taken literally, building A, then 1 or 2 open rays, then a different building B
    is *not* a gap (the open run is too short and the two hit rays are not adjacent), although
    the same pair seen through adjacent rays is. Kept as DESIGN.md says; on London (car +
    service roads) bridging such runs would turn on 339 of 9,888 side sectors (3.4%).

How it is computed (no Python loop over nodes, rays or buildings):

- Distinct locations (``np.unique`` on x, y) and distinct sectors (location, centre bearing to
  1e-6 deg) are computed once and shared by the nodes that use them: the reversed node of a
  location reuses both sides (left of ``h`` is right of ``h + 180``).
- JUNC: an STRtree of junction points, ``query(predicate="dwithin")`` for (location, junction)
  pairs, one array of sight segments, an STRtree of buildings for (segment, building)
  candidates, then ``shapely.relate_pattern(..., "T********")`` on the arrays; the visible
  bearings are expanded to nodes and tested against each node's front/back sector in numpy.
- BGAP: the buildings' boundary edges (exterior and hole rings, MultiPolygon parts) go in an
  STRtree; (ray, edge) candidates come from its bounding-box query, the exact ray/edge
  intersection parameter is numpy (a grazed corner within 1e-9 of the ray counts as a hit,
  a ray running along a wall hits at the nearest overlap point), and the per-ray minimum is a
  ``np.minimum.reduceat``. Origins in or on a building are found with one point query
  (distance 0). Touching pairs come from ``STRtree.query(predicate="dwithin")``.
- ``tests/test_descriptors.py`` checks all of this against a slow per-ray / per-building
  reference built on shapely's scalar ``intersects`` / ``intersection`` / ``distance``.

Measured (2-core shared machine, medians of 5): real London, car + service roads, 4,944
locations / 9,888 nodes / 2,004 buildings / 703 junctions: ~0.5 s;
``bsdpipe.benchmarks.descriptors.benchmark()`` on the synthetic grid city (9,600 nodes,
3,903 buildings): ~0.4 s; peak RSS of the whole London run ~230 MB.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import numpy as np
import shapely
from shapely import STRtree

from bsdpipe.core.config import DescriptorConfig
from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.stages.raygrid import EdgeGrid

log = logging.getLogger(__name__)

_TIE_M = 1e-7  # first-hit distances this close count as a tie (lowest building index wins)

# -- bit helpers ---------------------------------------------------------------------------
BIT_F, BIT_B, BIT_L, BIT_R = 8, 4, 2, 1


def bsd_str(b: int) -> str:
    """4-bit BSD as the paper prints it, ``FBLR``: ``bsd_str(5) == "0101"``."""
    b = int(b)
    if not 0 <= b <= 15:
        raise InputError(f"BSD value {b!r} is out of range: a BSD is an integer in 0..15.")
    return format(b, "04b")


def parse_bsd(s: str) -> int:
    """``"0101" -> 5`` (``FBLR``); anything but exactly 4 characters of 0/1 is an InputError."""
    if not isinstance(s, str) or len(s) != 4 or any(c not in "01" for c in s):
        raise InputError(f"BSD string {s!r} is not valid: write exactly 4 characters of 0/1 "
                         "in the order FBLR (front junction, back junction, left gap, right gap), "
                         "e.g. '0101'.")
    return int(s, 2)


def reverse_bsd(b: Any) -> Any:
    """BSD of the same location travelled the other way: swap F<->B and L<->R.

    Works on an int or a numpy integer array."""
    b_arr = np.asarray(b)
    out = (((b_arr & BIT_F) >> 1) | ((b_arr & BIT_B) << 1)
           | ((b_arr & BIT_L) >> 1) | ((b_arr & BIT_R) << 1))
    if np.ndim(b) == 0 and not isinstance(b, np.ndarray):
        return int(out)
    return out.astype(b_arr.dtype, copy=False)


def pack_bits(junc: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """(N, 2) front/back and (N, 2) left/right bools -> uint8 BSDs."""
    junc = np.asarray(junc, dtype=bool)
    gap = np.asarray(gap, dtype=bool)
    return (junc[:, 0].astype(np.uint8) << 3 | junc[:, 1].astype(np.uint8) << 2
            | gap[:, 0].astype(np.uint8) << 1 | gap[:, 1].astype(np.uint8))


# -- input checks --------------------------------------------------------------------------
def _nodes(x: Any, y: Any, heading: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64).ravel()
    y = np.asarray(y, dtype=np.float64).ravel()
    h = np.asarray(heading, dtype=np.float64).ravel()
    problems = []
    if not (len(x) == len(y) == len(h)):
        problems.append(f"x, y and grid_heading_deg must have one value per node, got lengths "
                        f"{len(x)}, {len(y)}, {len(h)}")
    else:
        for name, a in (("x", x), ("y", y), ("grid_heading_deg", h)):
            bad = ~np.isfinite(a)
            if bad.any():
                problems.append(f"{name} has {int(bad.sum())} non-finite value(s) (first at node "
                                f"index {int(np.flatnonzero(bad)[0])}); descriptors need metric "
                                "positions and headings for every node (drop capture nodes "
                                "without positions first)")
    if problems:
        raise InputError("compute_bsd: " + "; ".join(problems) + ".")
    return x, y, np.mod(h, 360.0)


def _junctions(junctions_xy: Any) -> np.ndarray:
    j = np.asarray(junctions_xy, dtype=np.float64)
    if j.size == 0:
        return np.zeros((0, 2))
    if j.ndim != 2 or j.shape[1] != 2 or not np.isfinite(j).all():
        raise InputError(f"compute_bsd: junctions_xy must be a finite (J, 2) array of metric x, y, "
                         f"got shape {j.shape}.")
    return j


def _buildings(buildings: Any, offset: int = 0) -> np.ndarray:
    b = np.asarray(buildings, dtype=object).ravel()
    if len(b) == 0:
        return b
    ok = shapely.is_geometry(b)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0]) + offset
        raise InputError(f"compute_bsd: buildings[{i}] is {type(b[i]).__name__}, not a shapely "
                         "geometry; pass an array of metric shapely polygons.")
    tid = shapely.get_type_id(b)
    poly = (tid == 3) | (tid == 6)  # Polygon, MultiPolygon
    if not poly.all():
        i = int(np.flatnonzero(~poly)[0])
        raise InputError(f"compute_bsd: buildings[{i + offset}] is a {b[i].geom_type}, not a "
                         "Polygon/MultiPolygon; pass building footprints in the metric CRS.")
    return b


def unique_locations(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct (x, y) -> (L, 2) coordinates and the per-node location index."""
    xy = np.column_stack([x, y])
    uxy, inv = np.unique(xy, axis=0, return_inverse=True)
    return uxy, inv.ravel()


# -- JUNC ----------------------------------------------------------------------------------
def layer_keys(junction_layers: Any) -> np.ndarray:
    """Sorted keys ``junction * 512 + layer + 256`` of the layers each junction's ways are on
    (``junction_layers``: one sequence of ints per junction)."""
    lens = np.fromiter((len(x) for x in junction_layers), np.int64, count=len(junction_layers))
    flat = (np.concatenate([np.asarray(x, np.int64) for x in junction_layers])
            if lens.sum() else np.zeros(0, np.int64))
    return np.unique(np.repeat(np.arange(len(lens), dtype=np.int64), lens) * 512 + flat + 256)


def visible_junctions(loc_xy: np.ndarray, junctions_xy: np.ndarray, buildings: np.ndarray,
                      cfg: DescriptorConfig,
                      btree: STRtree | None = None, loc_layer: np.ndarray | None = None,
                      junction_keys: np.ndarray | None = None, with_distance: bool = False
                      ) -> tuple[np.ndarray, ...]:
    """(location index, bearing deg) pairs: junctions in [min, radius] with a clear sight line
    (and, given ``loc_layer`` per location and ``junction_keys`` from :func:`layer_keys`,
    on the location's layer); ``with_distance``: and each pair's distance in metres."""
    if len(junctions_xy) == 0 or len(loc_xy) == 0:
        return (np.zeros(0, np.int64), np.zeros(0)) + ((np.zeros(0),) if with_distance else ())
    jtree = STRtree(shapely.points(junctions_xy))
    pts = shapely.points(loc_xy)
    li, ji = jtree.query(pts, predicate="dwithin", distance=cfg.radius_m)
    dx = junctions_xy[ji, 0] - loc_xy[li, 0]
    dy = junctions_xy[ji, 1] - loc_xy[li, 1]
    d = np.hypot(dx, dy)
    keep = (d >= cfg.min_junction_m) & (d <= cfg.radius_m)
    if loc_layer is not None and junction_keys is not None:
        want = ji.astype(np.int64) * 512 + np.asarray(loc_layer, np.int64)[li] + 256
        pos = np.minimum(np.searchsorted(junction_keys, want), max(len(junction_keys) - 1, 0))
        keep &= (junction_keys[pos] == want) if len(junction_keys) else False
    li, ji, dx, dy = li[keep], ji[keep], dx[keep], dy[keep]
    if len(buildings) and len(li):
        seg = shapely.linestrings(np.stack([loc_xy[li], junctions_xy[ji]], axis=1))
        btree = btree if btree is not None else STRtree(buildings)
        si, bi = btree.query(seg, predicate="intersects")
        if len(si):
            inner = shapely.relate_pattern(seg[si], buildings[bi], "T********")
            blocked = np.zeros(len(seg), bool)
            blocked[si[inner]] = True
            li, dx, dy = li[~blocked], dx[~blocked], dy[~blocked]
    bearing = np.mod(np.degrees(np.arctan2(dx, dy)), 360.0)
    return (li, bearing, np.hypot(dx, dy)) if with_distance else (li, bearing)


def junc_bits(x: Any, y: Any, grid_heading_deg: Any, junctions_xy: Any, buildings: Any,
              cfg: DescriptorConfig | None = None, node_layer: Any = None,
              junction_layers: Any = None) -> np.ndarray:
    """(N, 2) bool: [:, 0] junction front, [:, 1] junction back."""
    cfg = cfg or DescriptorConfig()
    x, y, h = _nodes(x, y, grid_heading_deg)
    return _junc_bits(x, y, h, _junctions(junctions_xy), _buildings(buildings), cfg,
                      layers=_layers(node_layer, junction_layers, len(x), len(junctions_xy),
                                     cfg))


def _layers(node_layer: Any, junction_layers: Any, n: int, j: int, cfg: DescriptorConfig):
    """(node layer array, junction keys) when the layer rule applies, else None."""
    if not cfg.same_layer_junctions or node_layer is None or junction_layers is None:
        return None
    nl = np.asarray(node_layer, dtype=np.int64).ravel()
    if nl.shape != (n,) or len(junction_layers) != j:
        raise InputError(f"compute_bsd: node_layer needs one value per node ({n}) and "
                         f"junction_layers one list per junction ({j}), got {nl.shape[0]} "
                         f"and {len(junction_layers)}.")
    return nl, layer_keys(junction_layers)


def _junc_bits(x, y, h, jxy, bld, cfg, loc=None, btree=None, layers=None) -> np.ndarray:
    n = len(x)
    out = np.zeros((n, 2), bool)
    if n == 0 or len(jxy) == 0:
        return out
    uxy, inv = loc if loc is not None else unique_locations(x, y)
    loc_layer = keys = None
    if layers is not None:
        loc_layer = np.zeros(len(uxy), np.int64)
        loc_layer[inv] = layers[0]
        keys = layers[1]
    li, bearing = visible_junctions(uxy, jxy, bld, cfg, btree, loc_layer, keys)
    if len(li) == 0:
        return out
    pair, node, front, back = _node_sectors(inv, len(uxy), li, bearing, h, cfg)
    out[:, 0] = np.bincount(node[front], minlength=n) > 0
    out[:, 1] = np.bincount(node[back], minlength=n) > 0
    return out


def _node_sectors(inv: np.ndarray, n_loc: int, li: np.ndarray, bearing: np.ndarray,
                  h: np.ndarray, cfg: DescriptorConfig):
    """(pair index, node, in front, behind) of every (location, junction) pair expanded to
    the nodes at that location (a CSR of nodes by location), against each node's heading."""
    order = np.argsort(inv, kind="stable")
    counts = np.bincount(inv, minlength=n_loc)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rep = counts[li]
    pair = np.repeat(np.arange(len(li)), rep)
    offs = np.arange(len(pair)) - np.repeat(np.cumsum(rep) - rep, rep)
    node = order[starts[li][pair] + offs]
    diff = wrap_signed_deg(bearing[pair] - h[node])
    half = cfg.junction_sector_deg / 2.0 + 1e-9
    return pair, node, np.abs(diff) <= half, np.abs(wrap_signed_deg(diff + 180.0)) <= half


def junction_distances(x: Any, y: Any, grid_heading_deg: Any, junctions_xy: Any,
                       buildings: Any, cfg: DescriptorConfig | None = None,
                       max_m: float = 60.0, node_layer: Any = None,
                       junction_layers: Any = None) -> np.ndarray:
    """(N, 2) float64: metres to the nearest junction ahead ([:, 0]) and behind ([:, 1]) of
    each node by the F / B rule (sector, clear sight, layer) with the radius widened to
    ``max_m``; ``inf`` where none lies within it. ``distance <= cfg.radius_m`` is the F / B
    bit: the distance grades a label (a junction 32 m ahead is a near miss, one 80 m ahead is
    not) without changing it."""
    cfg = cfg or DescriptorConfig()
    if max_m < cfg.radius_m:
        raise InputError(f"junction_distances: max_m ({max_m}) must be >= "
                         f"descriptors.radius_m ({cfg.radius_m}).")
    x, y, h = _nodes(x, y, grid_heading_deg)
    jxy = _junctions(junctions_xy)
    layers = _layers(node_layer, junction_layers, len(x), len(jxy), cfg)
    return junction_distances_from(x, y, h, jxy, _buildings(buildings), cfg, max_m, layers=layers)


def junction_distances_from(x, y, h, jxy, bld, cfg, max_m, loc=None, btree=None,
                            layers=None) -> np.ndarray:
    """:func:`junction_distances` of checked inputs (``loc``: :func:`unique_locations`,
    ``btree`` of ``bld``, ``layers`` of ``_layers``, when already at hand)."""
    out = np.full((len(x), 2), np.inf)
    if len(x) == 0 or len(jxy) == 0:
        return out
    uxy, inv = loc if loc is not None else unique_locations(x, y)
    loc_layer = keys = None
    if layers is not None:
        loc_layer = np.zeros(len(uxy), np.int64)
        loc_layer[inv] = layers[0]
        keys = layers[1]
    wide = dataclasses.replace(cfg, radius_m=float(max_m))
    li, bearing, dist = visible_junctions(uxy, jxy, bld, wide, btree, loc_layer, keys,
                                          with_distance=True)
    if len(li) == 0:
        return out
    pair, node, front, back = _node_sectors(inv, len(uxy), li, bearing, h, cfg)
    for k, sel in enumerate((front, back)):
        np.minimum.at(out[:, k], node[sel], dist[pair][sel])
    return out


# -- BGAP ----------------------------------------------------------------------------------
def ray_offsets_deg(cfg: DescriptorConfig) -> np.ndarray:
    """Ray angles relative to the sector centre, edges included (19 with the defaults)."""
    n = round(cfg.gap_sector_deg / cfg.gap_ray_step_deg) + 1
    return cfg.gap_ray_step_deg * (np.arange(n) - (n - 1) / 2.0)


class _Edges:
    """Boundary edges (exterior and hole rings) of every building, with an STRtree of them."""

    def __init__(self, buildings: np.ndarray):
        lines, bidx = shapely.get_parts(shapely.boundary(buildings), return_index=True)
        xy, lidx = shapely.get_coordinates(lines, return_index=True)
        same = lidx[:-1] == lidx[1:]
        self.a = xy[:-1][same]
        self.b = xy[1:][same]
        self.bld = bidx[lidx[:-1][same]].astype(np.int64)
        self.grid = EdgeGrid(self.a, self.b)


def first_hits(origin_xy: np.ndarray, angle_deg: np.ndarray, buildings: np.ndarray,
               radius_m: float, btree: STRtree | None = None,
               edges: _Edges | None = None,
               chunk_rays: int = 50_000) -> tuple[np.ndarray, np.ndarray]:
    """First building hit by each ray: (building index or -1, distance or inf).

    ``origin_xy`` (R, 2), ``angle_deg`` (R,) grid bearings; each ray is the closed segment of
    length ``radius_m``. Distance 0 when the origin is in or on the building. Candidate
    (ray, boundary edge) pairs come from an STRtree of building edges (bounding boxes); the
    exact intersection is numpy (an edge end within 1e-9 of the ray, i.e. a grazed corner,
    counts as a hit)."""
    origin_xy = np.asarray(origin_xy, dtype=np.float64).reshape(-1, 2)
    r = len(origin_xy)
    hit = np.full(r, -1, np.int64)
    dist = np.full(r, np.inf)
    if r == 0 or len(buildings) == 0:
        return hit, dist
    btree = btree if btree is not None else STRtree(buildings)
    edges = edges if edges is not None else _Edges(buildings)
    a = np.radians(np.asarray(angle_deg, dtype=np.float64))
    dxy = radius_m * np.column_stack([np.sin(a), np.cos(a)])
    best = np.full(r, np.inf)
    bid = np.full(r, np.iinfo(np.int64).max, np.int64)
    # Origins in or on a building: the ray meets it at distance 0 (lowest index if several).
    # (unique of the first of each run of equal origins: rays come in runs per origin)
    head = np.ones(r, bool)
    head[1:] = (origin_xy[1:] != origin_xy[:-1]).any(axis=1)
    uo, inv = np.unique(origin_xy[head], axis=0, return_inverse=True)
    inv = inv.ravel()[np.cumsum(head) - 1]
    pi, pb = btree.query(shapely.points(uo), predicate="intersects")
    if len(pi):
        inside = np.full(len(uo), np.iinfo(np.int64).max, np.int64)
        np.minimum.at(inside, pi, pb.astype(np.int64))
        ib = inside[inv.ravel()]
        at = ib != np.iinfo(np.int64).max
        best[at] = 0.0
        bid[at] = ib[at]
    pending = []
    for lo in range(0, r, chunk_rays):  # chunks bound memory; each chunk is vectorised
        hi = min(r, lo + chunk_rays)
        o, dd = origin_xy[lo:hi], dxy[lo:hi]
        ri, ei = edges.grid.query(o, dd)  # = STRtree(edges).query(rays): boxes intersect
        t = _ray_edge_t(o[ri], dd[ri], edges.a[ei], edges.b[ei])
        ok = np.isfinite(t)
        ri, t, eb = ri[ok] + lo, t[ok] * radius_m, edges.bld[ei[ok]]
        if len(ri):
            if (ri[1:] < ri[:-1]).any():  # STRtree.query groups pairs by input; make sure
                order = np.argsort(ri, kind="stable")
                ri, t, eb = ri[order], t[order], eb[order]
            starts = np.flatnonzero(np.r_[True, ri[1:] != ri[:-1]])
            rows = ri[starts]
            best[rows] = np.minimum(best[rows], np.minimum.reduceat(t, starts))
        pending.append((ri, t, eb))
    for ri, t, eb in pending:  # ties at the nearest distance: the lowest building index
        tied = t <= best[ri] + _TIE_M
        np.minimum.at(bid, ri[tied], eb[tied])
    ok = np.isfinite(best)
    hit[ok] = bid[ok]
    dist[ok] = best[ok]
    return hit, dist


def _ray_edge_t(p: np.ndarray, d: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Ray parameter t in [0, 1] of the first point where segment p + t d meets segment a-b
    (nan if they do not meet). Parallel collinear overlaps give the nearest overlap point."""
    e = b - a
    w = a - p
    den = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    cw_e = w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]
    cw_d = w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cw_e / den
        u = cw_d / den
    eps = 1e-9
    t_out = np.where((den != 0) & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps),
                     np.clip(t, 0.0, 1.0), np.nan)
    # Parallel: only collinear overlaps meet (rare; a ray running along a wall).
    par = den == 0
    if par.any():
        dd = (d[par] ** 2).sum(axis=1)
        col = np.abs(cw_d[par]) <= eps * np.sqrt(dd) * np.maximum(1.0, np.hypot(*w[par].T))
        ta = (w[par] * d[par]).sum(axis=1) / dd
        tb = ((b[par] - p[par]) * d[par]).sum(axis=1) / dd
        tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
        meet = col & (tmax >= 0) & (tmin <= 1)
        t_out[par] = np.where(meet, np.maximum(tmin, 0.0), np.nan)
    return t_out


def touching_pairs(buildings: np.ndarray, tol_m: float,
                   btree: STRtree | None = None) -> np.ndarray:
    """Sorted int64 keys ``i * B + j`` (i < j) of building pairs within ``tol_m`` of each other."""
    nb = len(buildings)
    if nb < 2:
        return np.zeros(0, np.int64)
    btree = btree if btree is not None else STRtree(buildings)
    if tol_m > 0:
        i, j = btree.query(buildings, predicate="dwithin", distance=tol_m)
    else:
        i, j = btree.query(buildings, predicate="intersects")
    keep = i < j
    return np.unique(i[keep].astype(np.int64) * nb + j[keep])


def gap_from_hits(hits: np.ndarray, touch_keys: np.ndarray, n_buildings: int,
                  min_open: int) -> np.ndarray:
    """(S, n) first-hit ids (-1 = none) -> (S,) bool gap present, per DESIGN.md BGAP."""
    s, n = hits.shape
    if s == 0:
        return np.zeros(0, bool)
    open_ = hits < 0
    any_hit = ~open_.all(axis=1)
    # Longest run of open rays: a run of >= min_open consecutive Trues anywhere in the row.
    if min_open <= n:
        win = np.lib.stride_tricks.sliding_window_view(open_, min_open, axis=1)
        long_open = win.all(axis=2).any(axis=1)
    else:
        long_open = np.zeros(s, bool)
    split = ray_splits(hits, touch_keys, n_buildings).any(axis=1)
    return any_hit & (long_open | split)


def ray_splits(hits: np.ndarray, touch_keys: np.ndarray, n_buildings: int) -> np.ndarray:
    """(S, n) first-hit ids (-1 = none) -> (S, n - 1) bool: neighbouring rays whose first
    hits are two buildings that do not touch (``touching_pairs`` keys)."""
    a, b = hits[:, :-1], hits[:, 1:]
    both = (a >= 0) & (b >= 0) & (a != b)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    keys = lo.astype(np.int64) * n_buildings + hi
    touch = np.zeros_like(both)
    if len(touch_keys) and both.any():
        k = keys[both]
        pos = np.clip(np.searchsorted(touch_keys, k), 0, len(touch_keys) - 1)
        touch[both] = touch_keys[pos] == k
    return both & ~touch


def gap_bits(x: Any, y: Any, grid_heading_deg: Any, buildings: Any,
             cfg: DescriptorConfig | None = None) -> np.ndarray:
    """(N, 2) bool: [:, 0] gap left, [:, 1] gap right."""
    cfg = cfg or DescriptorConfig()
    x, y, h = _nodes(x, y, grid_heading_deg)
    return _gap_bits(x, y, h, _buildings(buildings), cfg)


def _gap_bits(x, y, h, bld, cfg, loc=None, btree=None) -> np.ndarray:
    n = len(x)
    out = np.zeros((n, 2), bool)
    if n == 0 or len(bld) == 0:
        return out
    hit, sidx, touch = gap_sector_hits(x, y, h, bld, cfg, loc, btree)
    gap = gap_from_hits(hit, touch, len(bld), cfg.gap_min_open_rays)
    out[:, 0] = gap[sidx[:n]]
    out[:, 1] = gap[sidx[n:]]
    return out


def gap_sector_hits(x, y, h, bld, cfg, loc=None, btree=None) -> tuple[np.ndarray, ...]:
    """(first hits (S, rays) of the distinct side sectors, sector of each node's left
    (``[:n]``) and right (``[n:]``) side, touching-pair keys)."""
    uxy, inv = loc if loc is not None else unique_locations(x, y)
    btree = btree if btree is not None else STRtree(bld)
    # Distinct sectors: (location, centre bearing rounded to 1e-6 deg). The reversed node of a
    # location has the same two sectors, swapped.
    centre = np.concatenate([np.mod(h - 90.0, 360.0), np.mod(h + 90.0, 360.0)])
    cq = np.round(centre * 1e6).astype(np.int64) % (360 * 10**6)
    key = np.column_stack([np.concatenate([inv, inv]).astype(np.int64), cq])
    ukey, sidx = np.unique(key, axis=0, return_inverse=True)
    sidx = sidx.ravel()
    # Exact centre of each distinct sector: the first one seen with that key.
    first = np.full(len(ukey), -1, np.int64)
    first[sidx[::-1]] = np.arange(len(sidx))[::-1]
    s_centre = centre[first]
    s_loc = ukey[:, 0]
    offs = ray_offsets_deg(cfg)
    nr = len(offs)
    ang = (s_centre[:, None] + offs[None, :]).ravel()
    org = np.repeat(uxy[s_loc], nr, axis=0)
    hit, _ = first_hits(org, ang, bld, cfg.radius_m, btree, _Edges(bld))
    return hit.reshape(-1, nr), sidx, touching_pairs(bld, cfg.touch_tolerance_m, btree)


# -- BSD -----------------------------------------------------------------------------------
#: side (m) of the square tiles the descriptors are computed in: a tile's rays, candidate
#: pairs and trees are all its working set holds, so the stage's peak does not grow with the
#: city's area (Vancouver: 1.2 GB in one tile, see docs/RESULTS.md)
TILE_M = 1000.0


def compute_bsd(x: Any, y: Any, grid_heading_deg: Any, junctions_xy: Any, buildings: Any,
                cfg: DescriptorConfig | None = None, node_layer: Any = None,
                junction_layers: Any = None, tile_m: float | None = TILE_M) -> np.ndarray:
    """Ground-truth BSD (uint8, ``FBLR``) of each node at metric ``(x, y)`` travelling at grid
    bearing ``grid_heading_deg``; ``junctions_xy`` (J, 2) metric, ``buildings`` an array of
    metric shapely polygons. With ``node_layer`` (the ``layer`` of each node's road) and
    ``junction_layers`` (per junction, the layers of its ways) and
    ``cfg.same_layer_junctions``, a junction sets F/B only for nodes on one of its layers.

    Computed in square tiles of ``tile_m`` metres (None: all nodes at once): each tile takes
    its nodes and the buildings and junctions whose boxes come within ``radius_m`` (+ 1 m)
    of them, in their input order. Every building a ray or sight line of a node can meet and
    every junction in its range is in its tile's set, and the tie rules read only the
    order of the buildings, so the BSDs equal the untiled ones bit for bit (tested)."""
    cfg = cfg or DescriptorConfig()
    return per_tile(x, y, grid_heading_deg, junctions_xy, buildings, cfg, node_layer,
                    junction_layers, tile_m, _bsd, cfg.radius_m + 1.0, "compute_bsd")


def per_tile(x: Any, y: Any, grid_heading_deg: Any, junctions_xy: Any, buildings: Any,
             cfg: DescriptorConfig, node_layer: Any, junction_layers: Any,
             tile_m: float | None, fn: Any, halo_m: float, what: str) -> np.ndarray:
    """(N,) uint8 ``fn(x, y, h, junctions_xy, buildings, cfg, layers)`` of the nodes (inputs
    as :func:`compute_bsd`), in tiles of ``tile_m`` whose buildings and junctions are those
    whose boxes come within ``halo_m`` of the tile's nodes (what ``fn`` can reach)."""
    x, y, h = _nodes(x, y, grid_heading_deg)
    jxy = _junctions(junctions_xy)
    wkb = buildings if isinstance(buildings, WkbBuildings) else None
    bld = _buildings(buildings) if wkb is None else None
    layers = _layers(node_layer, junction_layers, len(x), len(jxy), cfg)
    tiles = node_tiles(x, y, tile_m) if tile_m is not None and len(x) else None
    if tiles is None or len(tiles) == 1:
        if wkb is not None:
            bld = wkb.geoms(np.arange(len(wkb)))
        return fn(x, y, h, jxy, bld, cfg, layers)
    return _in_tiles(x, y, h, jxy, wkb, bld, layers, cfg, tiles, halo_m, fn, what, tile_m)


def _in_tiles(x, y, h, jxy, wkb, bld, layers, cfg, tiles, halo, fn, what, tile_m):
    """``fn`` of every tile's nodes, each tile with the
    buildings and junctions whose boxes come within ``halo`` metres of its nodes."""
    t0 = time.perf_counter()
    out = np.zeros(len(x), np.uint8)
    btree = STRtree(bld) if wkb is None and len(bld) else None
    jtree = STRtree(shapely.points(jxy)) if len(jxy) else None
    for idx in tiles:
        tx, ty = x[idx], y[idx]
        box = shapely.box(tx.min() - halo, ty.min() - halo, tx.max() + halo, ty.max() + halo)
        if wkb is not None:
            bi = wkb.near(box.bounds)
        else:
            bi = np.sort(btree.query(box)) if btree is not None else np.zeros(0, np.int64)
        out[idx] = tile_bsd(tx, ty, h[idx], None if layers is None else layers[0][idx], jxy,
                            jtree, None if layers is None else layers[1],
                            bld[bi] if wkb is None else wkb.geoms(bi), box.bounds, cfg, fn)
    log.debug("%s: %d nodes in %d tiles of %.0f m, %d junctions, %d buildings: %.2fs", what,
              len(x), len(tiles), tile_m, len(jxy), len(wkb if bld is None else bld),
              time.perf_counter() - t0)
    return out


def tile_bsd(x: np.ndarray, y: np.ndarray, h: np.ndarray, node_layer: np.ndarray | None,
             jxy: np.ndarray, jtree: STRtree | None, junction_keys: np.ndarray | None,
             buildings: np.ndarray, box: tuple[float, float, float, float],
             cfg: DescriptorConfig, fn: Any = None) -> np.ndarray:
    """BSDs of one tile's nodes (metric x, y, grid heading ``h`` in [0, 360)): ``box`` (x0,
    y0, x1, y1) holds the tile's nodes grown by ``radius_m`` + 1 m; the junctions of
    ``jxy`` (all of them, ``jtree`` their STRtree) whose points lie in it are the tile's,
    ``buildings`` (in input order) at least every building whose box meets it.
    ``junction_keys`` (:func:`layer_keys` of all junctions) with ``node_layer`` apply the
    layer rule; None: any layer. ``fn``: what is computed of them (default the BSDs,
    :func:`_bsd`; :func:`_grades` the graded ones)."""
    ji = (np.sort(jtree.query(shapely.box(*box))) if jtree is not None
          else np.zeros(0, np.int64))
    sub = None
    if junction_keys is not None:
        j_of = junction_keys // 512
        pos = np.minimum(np.searchsorted(ji, j_of), max(len(ji) - 1, 0))
        mine = (ji[pos] == j_of) if len(ji) else np.zeros(len(junction_keys), bool)
        sub = (node_layer, pos[mine] * 512 + junction_keys[mine] % 512)
    return (fn or _bsd)(x, y, h, jxy[ji], buildings, cfg, sub)


def checked_buildings(buildings: Any, offset: int = 0) -> np.ndarray:
    """``buildings`` as an object array of shapely polygons, or one InputError naming the
    first one (at index + ``offset``) that is not a Polygon / MultiPolygon."""
    return _buildings(buildings, offset)


class WkbBuildings:
    """Building footprints kept as WKB with their boxes, for :func:`compute_bsd`: a tile
    decodes only the buildings near it (a city's decoded polygons are several times their
    WKB). Checked like decoded ones (in blocks) when made."""

    def __init__(self, wkb: Any, block: int = 65536):
        self.wkb = np.asarray(wkb, dtype=object).ravel()
        self.bounds = np.empty((len(self.wkb), 4))
        for lo in range(0, len(self.wkb), block):
            g = _buildings(shapely.from_wkb(self.wkb[lo:lo + block]), offset=lo)
            self.bounds[lo:lo + len(g)] = shapely.bounds(g)

    def __len__(self) -> int:
        return len(self.wkb)

    def near(self, box: tuple[float, float, float, float]) -> np.ndarray:
        """Indices (ascending) of the buildings whose boxes meet ``box`` (x0, y0, x1, y1)."""
        b = self.bounds
        return np.flatnonzero((b[:, 0] <= box[2]) & (b[:, 2] >= box[0])
                              & (b[:, 1] <= box[3]) & (b[:, 3] >= box[1]))

    def geoms(self, idx: np.ndarray) -> np.ndarray:
        return shapely.from_wkb(self.wkb[idx])


def node_tiles(x: np.ndarray, y: np.ndarray, tile_m: float) -> list[np.ndarray]:
    """Node indices grouped by the ``tile_m`` square they lie in (ascending within a tile;
    tiles in column-major order of the grid from the nodes' lower-left corner)."""
    if not tile_m > 0:
        raise InputError(f"compute_bsd: tile_m must be > 0 metres (or None for one tile), "
                         f"got {tile_m!r}.")
    cx = np.floor((x - x.min()) / tile_m).astype(np.int64)
    cy = np.floor((y - y.min()) / tile_m).astype(np.int64)
    key = cx * (int(cy.max()) + 1) + cy
    order = np.argsort(key, kind="stable")
    cuts = np.flatnonzero(np.diff(key[order])) + 1
    return np.split(order, cuts)


def _bsd(x, y, h, jxy, bld, cfg, layers) -> np.ndarray:
    t0 = time.perf_counter()
    loc = unique_locations(x, y)
    btree = STRtree(bld) if len(bld) else None
    junc = _junc_bits(x, y, h, jxy, bld, cfg, loc, btree, layers)
    t1 = time.perf_counter()
    gap = _gap_bits(x, y, h, bld, cfg, loc, btree)
    t2 = time.perf_counter()
    log.debug("compute_bsd: %d nodes, %d locations, %d junctions, %d buildings: "
              "junc %.2fs, gap %.2fs", len(x), len(loc[0]), len(jxy), len(bld), t1 - t0, t2 - t1)
    return pack_bits(junc, gap)
