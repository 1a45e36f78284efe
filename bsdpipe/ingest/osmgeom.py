"""Geometry of the map stage's tables from what the OSM reader collected (``osm.Collector``
or a block of it): road segments split at junctions and clipped to the box, building
footprints. Each road way and each building is made from its own data only (plus the
junction flags of its vertices), so a block of ways or buildings gives the rows the whole
file would give for them, in the same order: the in-memory reader (``osm.read_osm``) and the
streamed map stage (``mapstream``) both call these."""

from __future__ import annotations

import logging

import numpy as np
import polars as pl
import shapely

from bsdpipe.core.geo import LocalProjection
from bsdpipe.ingest.mapdata import BUILDING_SCHEMA, ROAD_SCHEMA

log = logging.getLogger(__name__)

#: buildings assembled at once (the map stage's working set for buildings per block)
BUILDING_BLOCK = 65536


def liang_barsky(x0, y0, x1, y1, box):
    """Parameter interval [t0, t1] of each edge p0->p1 inside the box (t0 >= t1: outside)."""
    w, s, e, n = box
    dx, dy = x1 - x0, y1 - y0
    t0 = np.zeros_like(x0)
    t1 = np.ones_like(x0)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, q in ((-dx, x0 - w), (dx, e - x0), (-dy, y0 - s), (dy, n - y0)):
            r = q / p
            par = p == 0
            out = par & (q < 0)
            t0 = np.where(out, 1.0, t0)
            t1 = np.where(out, 0.0, t1)
            enter = (p < 0) & ~par
            leave = (p > 0) & ~par
            t0 = np.where(enter, np.maximum(t0, r), t0)
            t1 = np.where(leave, np.minimum(t1, r), t1)
    return t0, t1



def incidences(w_n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(way index, way's first incidence, is the way's first or last node) of every
    (node, way) incidence of ways with ``w_n`` nodes each."""
    n_ways = w_n.size
    way_of = np.repeat(np.arange(n_ways), w_n)
    start = np.concatenate([[0], np.cumsum(w_n)[:-1]]) if n_ways else np.zeros(0, np.int64)
    pos = np.arange(way_of.size) - np.repeat(start, w_n)
    is_end = (pos == 0) | (pos == np.repeat(w_n, w_n) - 1)
    return way_of, start, is_end


def road_segments(col, vlayer: np.ndarray, is_junc: np.ndarray, box,
                  proj: LocalProjection) -> pl.DataFrame | None:
    """The road segments of the ways of ``col`` (``w_*`` per way, ``refs`` / ``lons`` /
    ``lats`` per incidence): visible ways split at their junction incidences (``is_junc``),
    clipped to ``box`` (lon/lat), projected; ``vlayer`` is each incidence's vertex layer.
    ``segment_id`` runs from 0; None when no edge lies inside the box."""
    w_n = np.asarray(col.w_n, np.int64)
    refs = np.asarray(col.refs, np.int64)
    lon = np.asarray(col.lons, np.float64)
    lat = np.asarray(col.lats, np.float64)
    way_of, start, is_end = incidences(w_n)
    w_layer = np.asarray(col.w_layer, np.int64)
    w_visible = np.asarray(col.w_visible, bool)

    # split visible ways at inside junction incidences: a split incidence is duplicated
    vis_inc = w_visible[way_of]
    split = is_junc & ~is_end & vis_inc
    keep = np.flatnonzero(vis_inc)
    rep = 1 + split[keep].astype(np.int64)
    exp = np.repeat(keep, rep)
    second = np.zeros(exp.size, bool)
    second[np.cumsum(rep)[rep == 2] - 1] = True  # the second copy starts the next segment
    # segment number within its way = splits strictly before this incidence (+1 for 2nd copy)
    csplit = np.cumsum(split)  # inclusive, over all incidences
    way_base = np.concatenate([[0], csplit])[start]  # splits before each way's first incidence
    before = csplit[exp] - split[exp] - way_base[way_of[exp]]
    seg_local = before + second
    seg_key = way_of[exp] * (refs.size + 1) + seg_local
    _, seg_of = np.unique(seg_key, return_inverse=True)  # seg_key is non-decreasing along exp
    n_seg = int(seg_of.max()) + 1 if seg_of.size else 0
    seg_way = np.zeros(n_seg, np.int64)
    seg_way[seg_of] = way_of[exp]

    # edges of each segment, clipped to the box (lon/lat, direction kept)
    same = seg_of[1:] == seg_of[:-1]
    e_idx = np.flatnonzero(same)  # edge from exp[e] to exp[e+1]
    a, b = exp[e_idx], exp[e_idx + 1]
    t0, t1 = liang_barsky(lon[a], lat[a], lon[b], lat[b], box)
    inside = t1 > t0
    e_seg = seg_of[e_idx]
    first_edge = np.zeros(e_idx.size, bool)
    last_edge = np.zeros(e_idx.size, bool)
    if e_idx.size:
        first_edge[0] = True
        first_edge[1:] = e_seg[1:] != e_seg[:-1]
        last_edge[-1] = True
        last_edge[:-1] = e_seg[1:] != e_seg[:-1]
    # keep inside edges; a piece starts where t0 > 0 or the previous edge was not continued
    ki = np.flatnonzero(inside)
    if ki.size == 0:
        return None
    kt0, kt1, kseg = t0[ki], t1[ki], e_seg[ki]
    cont = np.zeros(ki.size, bool)  # continues the previous kept edge
    cont[1:] = (ki[1:] == ki[:-1] + 1) & (kseg[1:] == kseg[:-1]) & (t1[ki[:-1]] >= 1.0) & (kt0[1:] <= 0.0)
    piece_start = ~cont
    piece_of = np.cumsum(piece_start) - 1
    ax, ay = lon[a[ki]], lat[a[ki]]
    bx, by = lon[b[ki]], lat[b[ki]]
    p0x, p0y = ax + kt0 * (bx - ax), ay + kt0 * (by - ay)
    p1x, p1y = ax + kt1 * (bx - ax), ay + kt1 * (by - ay)
    # emitted coordinates: start point for piece starts, then the end point of every edge
    nrep = 1 + piece_start.astype(np.int64)
    cx = np.empty(int(nrep.sum()))
    cy = np.empty_like(cx)
    end_pos = np.cumsum(nrep) - 1
    cx[end_pos], cy[end_pos] = p1x, p1y
    sp = end_pos[piece_start] - 1
    cx[sp], cy[sp] = p0x[piece_start], p0y[piece_start]
    c_piece = np.repeat(piece_of, nrep)

    n_piece = int(piece_of[-1]) + 1
    pstart_edge = ki[piece_start]
    pend_edge = ki[np.r_[piece_start[1:], True]]
    p_seg = e_seg[pstart_edge]
    p_way = seg_way[p_seg]
    u_is_node = first_edge[pstart_edge] & (t0[pstart_edge] <= 0.0)
    v_is_node = last_edge[pend_edge] & (t1[pend_edge] >= 1.0)
    u = np.where(u_is_node, refs[a[pstart_edge]], -1)
    v = np.where(v_is_node, refs[b[pend_edge]], -1)
    u_layer = np.where(u_is_node, vlayer[a[pstart_edge]], 0)
    v_layer = np.where(v_is_node, vlayer[b[pend_edge]], 0)

    mx, my = proj.to_metric(cx, cy)
    geoms = shapely.linestrings(np.column_stack([mx, my]), indices=c_piece)
    length = shapely.length(geoms)
    ok = length > 0
    w_id = np.asarray(col.w_id, np.int64)
    roads = pl.DataFrame({
        "segment_id": np.arange(n_piece, dtype=np.int64),
        "way_id": w_id[p_way],
        "highway": np.asarray(col.w_hw, dtype=object)[p_way].tolist(),
        "name": [col.w_name[i] for i in p_way],
        "oneway": np.asarray(col.w_oneway, np.int8)[p_way],
        "layer": w_layer[p_way].astype(np.int8),
        "u": u, "v": v,
        "u_layer": u_layer.astype(np.int8), "v_layer": v_layer.astype(np.int8),
        "length_m": length,
        "geometry": shapely.to_wkb(geoms),
    }, schema=ROAD_SCHEMA).filter(pl.Series(ok))
    roads = roads.with_columns(pl.int_range(pl.len(), dtype=pl.Int64).alias("segment_id"))
    return roads


def building_frame(col, proj: LocalProjection, keep_area, id0: int = 0) -> pl.DataFrame:
    """Building footprints (metric) of the buildings of ``col`` (``b_*`` per building,
    ``r_*`` per ring), repaired where invalid, kept if they meet ``keep_area``, numbered from
    ``id0``; assembled in blocks of :data:`BUILDING_BLOCK` buildings (each building's geometry is its
    own, so the blocks change nothing but the working set)."""
    n_b = len(col.b_osm_id)
    if not n_b:
        return pl.DataFrame(schema=BUILDING_SCHEMA)
    r_n = np.asarray(col.r_n, np.int64)
    r_area = np.asarray(col.r_area, np.int64)
    r_poly = np.asarray(col.r_poly, np.int64)
    r_lon, r_lat = np.asarray(col.r_lon), np.asarray(col.r_lat)
    roff = np.concatenate([[0], np.cumsum(r_n)])
    kept, wkb, n_bad = [], [], 0
    for b0 in range(0, n_b, BUILDING_BLOCK):
        b1 = min(n_b, b0 + BUILDING_BLOCK)
        q0, q1 = np.searchsorted(r_area, [b0, b1])  # rings of buildings b0..b1-1
        x, y = proj.to_metric(r_lon[roff[q0]:roff[q1]], r_lat[roff[q0]:roff[q1]])
        rings = shapely.linearrings(np.column_stack([x, y]),
                                    indices=np.repeat(np.arange(q1 - q0), r_n[q0:q1]))
        _, poly_idx = np.unique(r_poly[q0:q1], return_inverse=True)
        polys = shapely.polygons(rings, indices=poly_idx)
        poly_area = np.zeros(polys.size, np.int64)
        poly_area[poly_idx] = r_area[q0:q1] - b0
        single = np.bincount(poly_area, minlength=b1 - b0) == 1
        multi = shapely.multipolygons(polys, indices=poly_area)
        # a building with one polygon is stored as a Polygon, else a MultiPolygon
        first_poly = np.full(b1 - b0, -1)
        first_poly[poly_area[::-1]] = np.arange(polys.size)[::-1]
        geoms = np.where(single, polys[np.maximum(first_poly, 0)], multi)
        del rings, polys, multi
        bad = ~shapely.is_valid(geoms)
        if bad.any():
            geoms[bad] = shapely.make_valid(geoms[bad])
            n_bad += int(bad.sum())
        keep = shapely.intersects(geoms, keep_area) & ~shapely.is_empty(geoms)
        keep &= np.isin(shapely.get_type_id(geoms), (3, 6))  # Polygon / MultiPolygon
        kept.append(np.flatnonzero(keep) + b0)
        wkb.append(shapely.to_wkb(geoms[keep]))
        del geoms
    if n_bad:
        log.info("repaired %d invalid building polygons", n_bad)
    idx = np.concatenate(kept)
    return pl.DataFrame({
        "building_id": np.arange(id0, id0 + idx.size, dtype=np.int64),
        "osm_id": np.asarray(col.b_osm_id, np.int64)[idx],
        "osm_type": [col.b_type[i] for i in idx],
        "building": [col.b_building[i] for i in idx],
        "height_m": [col.b_height[i] for i in idx],
        "levels": [col.b_levels[i] for i in idx],
        "geometry": np.concatenate(wkb),
    }, schema=BUILDING_SCHEMA)

