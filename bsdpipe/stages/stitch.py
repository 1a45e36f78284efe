"""Synthetic large cities stitched from real extracts, to measure build and search cost at
sizes no shared extract has (10x, 100x, 500x the London extract).

A stitched city is a grid of tiles. Each tile is the whole location graph of a real city
(its published ``graph`` stage, BSDs and turn flags as built) under one of the 8 symmetries
of the square: rotated by 0/90/180/270 degrees, and mirrored or not. Tiles are assigned
(source, symmetry) pairs in turn, so neighbouring tiles never share both. Mirroring swaps
the L and R bits of every BSD (left becomes right); rotation changes positions and headings
only. Turn flags are unchanged by both (angles between consecutive headings are kept).

Borders are joined by the extracts' own road ends: a segment cut by the extract's bbox
(``u`` or ``v`` = -1 in ``map/roads``) ends in a clip point; after the tile's symmetry each
clip end belongs to the side of the tile it is nearest to, and the clip ends on facing sides
of two neighbouring tiles are paired in order along the border (rank matching, no
crossings). A pair adds the two edges a road continuing across the border would have
(arriving node of one tile -> departing node of the other, both ways), with the turn flag
from their headings.

What this is for, and what not: costs (rows, bytes, build wall time, peak RSS, search
latency) grow with it as with a real city of that size, but tiles with the same source and
mirror flag have identical descriptor sequences (rotation does not change BSDs), so search
*accuracy* on it means nothing; localisation results are reported on real cities only.
Positions are on an abstract plane (metres), written as lon/lat through one UTM zone.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.credit import OSM_ATTRIBUTION
from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import LocalProjection
from bsdpipe.stages.graph import EDGE_SCHEMA, LOCATION_SCHEMA, NODE_SCHEMA, Graph, load_graph
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

CRS = "EPSG:32630"  # the plane is written as lon/lat through this zone (fake positions)
TURN_THRESHOLD_DEG = 60.0


@dataclass
class Tile:
    """One source graph in its own metric frame, centred on its bbox centre."""

    name: str
    x: np.ndarray         # location x, y (m), centred
    y: np.ndarray
    heading: np.ndarray   # location grid heading (deg) of the road direction
    node_loc: np.ndarray  # int64
    node_heading: np.ndarray  # grid heading (deg)
    bsd: np.ndarray       # uint8
    src: np.ndarray
    dst: np.ndarray
    turn: np.ndarray
    ends: dict[str, np.ndarray]  # clip ends: loc, arrive node, depart node
    half: tuple[float, float]    # half width, half height of the bbox (m)


def load_tile(version: Version, name: str) -> Tile:
    """A tile from a version with ``map`` and ``graph`` stages."""
    from bsdpipe.ingest.mapdata import load_map

    version.require("map", "graph")
    md = load_map(version.stage_path("map"))
    g = load_graph(version.stage_path("graph"))
    proj = LocalProjection(md.crs)
    w, s, e, n = md.bbox
    bx, by = proj.to_metric(np.array([w, e, w, e]), np.array([s, s, n, n]))
    cx, cy = (bx.min() + bx.max()) / 2, (by.min() + by.max()) / 2
    half = ((bx.max() - bx.min()) / 2, (by.max() - by.min()) / 2)
    L, N, E = g.locations, g.nodes, g.edges
    node_loc = N["location_id"].to_numpy().astype(np.int64)
    gh = N["grid_heading_deg"].to_numpy()
    # clip ends: first / last location of segments cut by the bbox
    roads = md.roads.select("segment_id", "u", "v")
    seg = L["segment_id"].to_numpy()
    lid = L["location_id"].to_numpy().astype(np.int64)
    first = pl.DataFrame({"seg": seg, "loc": lid}).group_by("seg").agg(
        pl.col("loc").min().alias("first"), pl.col("loc").max().alias("last"))
    first = first.join(roads, left_on="seg", right_on="segment_id")
    # forward node of a location: heading = road heading; backward: +180
    n_loc = L.height
    fwd = np.full(n_loc, -1, np.int64)
    bwd = np.full(n_loc, -1, np.int64)
    loc_gh = np.zeros(n_loc)
    node_ids = np.arange(N.height, dtype=np.int64)
    # the first node of each location is its forward node (graph.build_graph numbering)
    order = np.argsort(node_loc, kind="stable")
    starts = np.searchsorted(node_loc[order], np.arange(n_loc))
    fwd[:] = node_ids[order][starts]
    loc_gh[:] = gh[fwd]
    cnt = np.bincount(node_loc, minlength=n_loc)
    two = cnt == 2
    bwd[two] = node_ids[order][starts[two] + 1]
    u_clip = first.filter(pl.col("u") == -1)["first"].to_numpy().astype(np.int64)
    v_clip = first.filter(pl.col("v") == -1)["last"].to_numpy().astype(np.int64)
    # at a u clip you arrive travelling backward and leave forward; at a v clip the reverse
    ends = {"loc": np.r_[u_clip, v_clip], "arrive": np.r_[bwd[u_clip], fwd[v_clip]],
            "depart": np.r_[fwd[u_clip], bwd[v_clip]]}
    ok = (ends["arrive"] >= 0) & (ends["depart"] >= 0)
    ends = {k: a[ok] for k, a in ends.items()}
    return Tile(name, L["x_m"].to_numpy() - cx, L["y_m"].to_numpy() - cy, loc_gh, node_loc, gh,
                N["bsd"].to_numpy().astype(np.uint8), E["src"].to_numpy().astype(np.int64),
                E["dst"].to_numpy().astype(np.int64), E["turn"].to_numpy().astype(bool), ends,
                half)


def _transform(t: Tile, rot: int, mirror: bool):
    """(x, y, node heading, bsd) of a tile under the symmetry (mirror x first, then rotate
    clockwise by 90 * rot degrees)."""
    x, y, h, b = t.x.copy(), t.y.copy(), t.node_heading.copy(), t.bsd.copy()
    if mirror:
        x = -x
        h = (360.0 - h) % 360.0
        b = (b & 0b1100) | ((b & 0b10) >> 1) | ((b & 0b01) << 1)  # L <-> R
    for _ in range(rot % 4):  # clockwise 90: (x, y) -> (y, -x), bearing + 90
        x, y = y, -x
        h = (h + 90.0) % 360.0
    return x, y, h, b


def _sides(x: np.ndarray, y: np.ndarray, hw: float, hh: float) -> np.ndarray:
    """0 east, 1 north, 2 west, 3 south: the bbox side nearest to each point."""
    d = np.stack([hw - x, hh - y, x + hw, y + hh], axis=1)
    return np.argmin(d, axis=1)


def _pair(a_pos: np.ndarray, b_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rank matching of two sets of points along a border (indices into a and b)."""
    ia, ib = np.argsort(a_pos), np.argsort(b_pos)
    k = min(len(ia), len(ib))
    if k == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    pick_a = ia[np.round(np.linspace(0, len(ia) - 1, k)).astype(np.int64)]
    pick_b = ib[np.round(np.linspace(0, len(ib) - 1, k)).astype(np.int64)]
    return pick_a, pick_b


def stitch(tiles: list[Tile], count: int, cols: int | None = None) -> tuple[Graph, dict]:
    """A Graph of ``count`` tiles on a grid (``cols`` wide, default square)."""
    if count < 1 or not tiles:
        raise InputError(f"stitch: need at least one tile and one source, got {count} tiles "
                         f"from {len(tiles)} sources.")
    cols = cols or int(math.ceil(math.sqrt(count)))
    cell = 2.0 * max(max(t.half) for t in tiles) + 50.0
    xs, ys, hs, bs, nls, srcs, dsts, turns = [], [], [], [], [], [], [], []
    placed = []
    loc_off = node_off = 0
    for k in range(count):
        src_i = k % len(tiles)
        sym = (k // len(tiles)) % 8
        rot, mirror = sym % 4, sym >= 4
        # neighbours differ: shift the symmetry along each row so (source, sym) repeats rarely
        t = tiles[src_i]
        x, y, h, b = _transform(t, rot, mirror)
        hw, hh = (t.half[1], t.half[0]) if rot % 2 else t.half
        gx, gy = (k % cols) * cell, (k // cols) * cell
        xs.append(x + gx)
        ys.append(y + gy)
        hs.append(h)
        bs.append(b)
        nls.append(t.node_loc + loc_off)
        srcs.append(t.src + node_off)
        dsts.append(t.dst + node_off)
        turns.append(t.turn)
        ex, ey = x[t.ends["loc"]], y[t.ends["loc"]]
        placed.append({"col": k % cols, "row": k // cols, "side": _sides(ex, ey, hw, hh),
                       "ex": ex, "ey": ey, "arrive": t.ends["arrive"] + node_off,
                       "depart": t.ends["depart"] + node_off, "source": t.name, "rot": rot,
                       "mirror": mirror})
        loc_off += len(t.x)
        node_off += len(t.node_loc)
    node_h = np.concatenate(hs)
    by_cell = {(p["col"], p["row"]): p for p in placed}
    links = 0
    for p in placed:
        for side, (dc, dr), opp, along in ((0, (1, 0), 2, "ey"), (1, (0, 1), 3, "ex")):
            q = by_cell.get((p["col"] + dc, p["row"] + dr))
            if q is None:
                continue
            a = np.flatnonzero(p["side"] == side)
            b = np.flatnonzero(q["side"] == opp)
            ia, ib = _pair(p[along][a], q[along][b])
            a, b = a[ia], b[ib]
            for s_, d_ in ((p["arrive"][a], q["depart"][b]), (q["arrive"][b], p["depart"][a])):
                srcs.append(s_)
                dsts.append(d_)
                diff = np.abs((node_h[d_] - node_h[s_] + 180.0) % 360.0 - 180.0)
                turns.append(diff >= TURN_THRESHOLD_DEG - 1e-9)
            links += len(a)
    x, y = np.concatenate(xs), np.concatenate(ys)
    node_loc = np.concatenate(nls)
    src, dst, turn = np.concatenate(srcs), np.concatenate(dsts), np.concatenate(turns)
    n_node = node_loc.size
    key = src * (n_node + 1) + dst
    key, first = np.unique(key, return_index=True)
    src, dst, turn = key // (n_node + 1), key % (n_node + 1), turn[first]
    proj = LocalProjection(CRS)
    x0, y0 = proj.to_metric(np.array([-0.1]), np.array([51.5]))
    lon, lat = proj.to_lonlat(x + x0[0], y + y0[0])
    loc_h = np.zeros(x.size)
    loc_h[node_loc[::-1]] = node_h[::-1]  # a location's heading: its first (forward) node's
    n_loc = x.size
    locations = pl.DataFrame({
        "location_id": np.arange(n_loc, dtype=np.int32), "lon": lon, "lat": lat, "x_m": x,
        "y_m": y, "heading_deg": loc_h,
        "segment_id": pl.Series([None] * n_loc, dtype=pl.Int64),
        "way_id": pl.Series([None] * n_loc, dtype=pl.Int64)}, schema=LOCATION_SCHEMA)
    nodes = pl.DataFrame({
        "node_id": np.arange(n_node, dtype=np.int32), "location_id": node_loc.astype(np.int32),
        "heading_deg": node_h, "grid_heading_deg": node_h,
        "bsd": np.concatenate(bs).astype(np.uint8)}, schema=NODE_SCHEMA)
    edges = pl.DataFrame({"src": src.astype(np.int32), "dst": dst.astype(np.int32),
                          "turn": turn}, schema=EDGE_SCHEMA)
    meta = {"source": "stitched", "tiles": count, "cols": cols, "cell_m": round(cell, 1),
            "border_links": links,
            "tile_list": [{"source": p["source"], "rot": p["rot"] * 90, "mirror": p["mirror"]}
                          for p in placed],
            "note": "synthetic: tiles of real graphs under square symmetries; costs only"}
    g = Graph(locations, nodes, edges, crs=CRS, meta=meta)
    g.validate()
    return g, meta


def stitch_stage(version: Version, sources: list[tuple[str, Version]], count: int,
                 cols: int | None = None) -> dict[str, Any]:
    """Write the stitched graph as ``graph/`` of ``version``; returns its counts."""
    from bsdpipe.stages.graph import write_graph

    tiles = [load_tile(v, name) for name, v in sources]
    g, meta = stitch(tiles, count, cols)
    info = {**g.counts(), "bsd_histogram": g.bsd_histogram(), "stitched": {
        k: v for k, v in meta.items() if k != "tile_list"},
        "sources": [name for name, _ in sources],
        "attribution": OSM_ATTRIBUTION}
    with version.write_stage("graph", info) as tmp:
        write_graph(g, tmp)
    log.info("stitched %d tiles: %d locations, %d nodes, %d edges, %d border links", count,
             g.locations.height, g.nodes.height, g.edges.height, meta["border_links"])
    return info
