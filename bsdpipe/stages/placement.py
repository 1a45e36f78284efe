"""What the graph's two builders share (:func:`bsdpipe.stages.graph.build_graph` in memory,
``bsdpipe.stages.graphstream`` a block of roads at a time): the three tables' schemas, the
placement of locations along the road segments and the turn rule."""

from __future__ import annotations

import numpy as np
import polars as pl
import shapely

from bsdpipe.core.geo import angle_diff_deg, grid_bearing, wrap_deg

LOCATION_SCHEMA = {
    "location_id": pl.Int32, "lon": pl.Float64, "lat": pl.Float64, "x_m": pl.Float64,
    "y_m": pl.Float64, "heading_deg": pl.Float64, "segment_id": pl.Int64, "way_id": pl.Int64,
}
NODE_SCHEMA = {
    "node_id": pl.Int32, "location_id": pl.Int32, "heading_deg": pl.Float64,
    "grid_heading_deg": pl.Float64, "bsd": pl.UInt8,
}
EDGE_SCHEMA = {"src": pl.Int32, "dst": pl.Int32, "turn": pl.Boolean}
BSD_PATTERNS = [format(i, "04b") for i in range(16)]


def turn_flags(h_src: np.ndarray, h_dst: np.ndarray, tau: float, rule: str = ">=") -> np.ndarray:
    d = angle_diff_deg(h_src, h_dst)
    return d > tau + 1e-9 if rule == ">" else d >= tau - 1e-9


#: locations placed at once by ``build_graph`` (its working set per block; the graph's own
#: arrays are all that grows with the city)
LOCATION_BLOCK = 65536


def place_locations(geoms, seg_len, k, loc_first, n_loc, proj, cum0: float = 0.0):
    """((x, y, grid heading, lon, lat, true heading) of every location, running length at
    the last vertex), placed in blocks of whole segments of about :data:`LOCATION_BLOCK`
    locations. The running length over the vertices is taken over all segments first
    (starting from ``cum0``: the running length a caller placing the roads a block of
    segments at a time carries from the previous block), so each location's arithmetic is
    the one of a single block, whatever the block size."""
    n_seg = seg_len.size
    coords, cidx = shapely.get_coordinates(geoms, return_index=True)
    dxy = np.diff(coords, axis=0)
    elen = np.hypot(dxy[:, 0], dxy[:, 1])
    valid_e = cidx[1:] == cidx[:-1]  # edges inside one geometry
    elen = np.where(valid_e, elen, 0.0)
    del valid_e
    cum = np.cumsum(np.concatenate([[cum0], elen]))  # running length over all vertices
    vstart = np.searchsorted(cidx, np.arange(n_seg))  # first vertex of each segment
    del cidx
    vlast = np.concatenate([vstart[1:], [coords.shape[0]]]) - 1
    nz = np.flatnonzero(elen > 0)
    step = seg_len / k
    out = [np.empty(n_loc) for _ in range(6)]
    ends = np.searchsorted(loc_first, np.arange(LOCATION_BLOCK, n_loc, LOCATION_BLOCK))
    bounds = np.unique(np.concatenate([[0], ends, [n_seg]]))
    for a, b in zip(bounds[:-1], bounds[1:]):
        lo = int(loc_first[a])
        hi = int(loc_first[b]) if b < n_seg else n_loc
        ls = np.repeat(np.arange(a, b), k[a:b])
        dist = (np.arange(lo, hi) - loc_first[ls] + 0.5) * step[ls]
        # position and tangent: find the polyline edge each location lies on
        target = cum[vstart[ls]] + dist
        e = np.searchsorted(cum, target, side="right") - 1
        e = np.clip(e, vstart[ls], vlast[ls] - 1)
        # skip zero-length edges (repeated points) for the tangent: move to the next real edge
        zero = elen[e] <= 0
        if zero.any():
            j = np.minimum(np.searchsorted(nz, e[zero]), nz.size - 1)
            past = nz[j] > vlast[ls[zero]] - 1  # no real edge after it in this segment
            j = np.where(past, np.maximum(j - 1, 0), j)
            e[zero] = nz[j]
        t = np.clip((target - cum[e]) / np.where(elen[e] > 0, elen[e], 1.0), 0.0, 1.0)
        bx = coords[e, 0] + t * dxy[e, 0]
        by = coords[e, 1] + t * dxy[e, 1]
        bgh = grid_bearing(dxy[e, 0], dxy[e, 1])
        blon, blat = proj.to_lonlat(bx, by)
        gamma = proj.grid_convergence_deg(blon, blat)
        for arr, val in zip(out, (bx, by, bgh, blon, blat, wrap_deg(bgh + gamma))):
            arr[lo:hi] = val
    return tuple(out), float(cum[-1])


def number_nodes(has_bwd: np.ndarray, th: np.ndarray, gh: np.ndarray):
    """Nodes of locations in order: one forward node per location and a backward one where
    ``has_bwd`` (a two-way road), numbered from 0. Returns (forward node id per location,
    backward node id per location or -1, node count, location of each node, true and grid
    heading of each node: the location's, reversed for a backward node)."""
    per_loc = 1 + has_bwd.astype(np.int64)
    fwd = np.concatenate([[0], np.cumsum(per_loc)[:-1]]).astype(np.int64)
    bwd = np.where(has_bwd, fwd + 1, -1)
    n_node = int(per_loc.sum())
    node_loc = np.repeat(np.arange(len(has_bwd)), per_loc)
    is_bwd = np.zeros(n_node, bool)
    is_bwd[bwd[has_bwd]] = True
    turn = np.where(is_bwd, 180.0, 0.0)
    return (fwd, bwd, n_node, node_loc, wrap_deg(th[node_loc] + turn),
            wrap_deg(gh[node_loc] + turn))
