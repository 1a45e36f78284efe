"""The compiled decoder of route keys into node paths and end locations
(``search.result.decode_ends``), apart so that a process decoding by numpy calls never
imports numba."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def decode_ends_kernel(indptr, dst, node_location, loc_lon, loc_lat, start, path, n, node_ids, end,
                 lon, lat, code):
    """Decode route keys (start, path) of n nodes into node_ids (B, n), their end node and its
    location's lon/lat. Returns -1, or the first row whose key is not a route of this graph
    (start outside 0..N-1, a dead end before n nodes, or a path code not used up).

    The routes advance one step at a time together (steps outer, routes inner): each route is
    a chain of dependent loads (indptr, then dst) through a graph that need not be in cache, so
    the B chains' loads overlap instead of running one after another."""
    n_nodes = indptr.shape[0] - 1
    b = start.shape[0]
    bad = b
    for r in range(b):
        node = np.int64(start[r])
        if node < 0 or node >= n_nodes:
            bad = min(bad, r)
            node = 0
        node_ids[r, 0] = node
        code[r] = path[r]
    for i in range(1, n):
        for r in range(b):
            node = np.int64(node_ids[r, i - 1])
            lo = indptr[node]
            deg = indptr[node + 1] - lo
            if deg <= 0:
                bad = min(bad, r)
                node_ids[r, i] = node
                continue
            d = np.uint64(deg)
            c = code[r] % d
            code[r] = code[r] // d
            node_ids[r, i] = dst[lo + np.int64(c)]
    for r in range(b):
        if code[r] != 0:
            bad = min(bad, r)
        node = node_ids[r, n - 1]
        end[r] = node
        loc = node_location[node]
        lon[r] = loc_lon[loc]
        lat[r] = loc_lat[loc]
    return bad if bad < b else -1
