"""Broad phase of the BGAP ray cast (``descriptors.first_hits``): the (ray, building edge)
pairs whose bounding boxes intersect, from a uniform grid of the edges' boxes in numba.

The same pair set as ``shapely.STRtree(edges).query(rays)`` (no predicate: extents that
intersect, boundaries included), without building one GEOS line per ray (that cost ~1 us a
ray, a third of the graph stage of a city). Each pair is reported once: in the grid cell of
the lower-left corner of the two boxes' overlap. Pairs come out ordered by ray."""

from __future__ import annotations

import numpy as np
from numba import njit

from bsdpipe.core.threads import over_ranges

#: rays a thread takes at a time (their work differs with the buildings near them)
RAY_GRAIN = 4096


@njit(cache=True)
def _cell(v, v0, inv, n):
    c = int(np.floor((v - v0) * inv))
    return min(max(c, 0), n - 1)


@njit(cache=True)
def _build(lo, hi, x0, y0, inv, nx, ny):
    ne = lo.shape[0]
    counts = np.zeros(nx * ny + 1, np.int64)
    for e in range(ne):
        for cy in range(_cell(lo[e, 1], y0, inv, ny), _cell(hi[e, 1], y0, inv, ny) + 1):
            for cx in range(_cell(lo[e, 0], x0, inv, nx), _cell(hi[e, 0], x0, inv, nx) + 1):
                counts[cy * nx + cx + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for e in range(ne):
        for cy in range(_cell(lo[e, 1], y0, inv, ny), _cell(hi[e, 1], y0, inv, ny) + 1):
            for cx in range(_cell(lo[e, 0], x0, inv, nx), _cell(hi[e, 0], x0, inv, nx) + 1):
                k = cy * nx + cx
                items[fill[k]] = e
                fill[k] += 1
    return start, items


@njit(cache=True, nogil=True)
def _query(o, dd, lo, hi, start, items, x0, y0, inv, nx, ny, count_only, offs, ri, ei, i0, i1):
    """Rays i0..i1: with ``count_only`` their pair counts into offs[i + 1], else their pairs
    into (ri, ei) from offs[i]."""
    for i in range(i0, i1):
        ax, ay = o[i, 0], o[i, 1]
        bx, by = ax + dd[i, 0], ay + dd[i, 1]
        rx0, rx1 = min(ax, bx), max(ax, bx)
        ry0, ry1 = min(ay, by), max(ay, by)
        k = 0
        p = offs[i]
        cx0, cx1 = _cell(rx0, x0, inv, nx), _cell(rx1, x0, inv, nx)
        for cy in range(_cell(ry0, y0, inv, ny), _cell(ry1, y0, inv, ny) + 1):
            for cx in range(cx0, cx1 + 1):
                c = cy * nx + cx
                for j in range(start[c], start[c + 1]):
                    e = items[j]
                    if (lo[e, 0] > rx1 or hi[e, 0] < rx0 or lo[e, 1] > ry1
                            or hi[e, 1] < ry0):
                        continue
                    # once per pair: in the cell of the overlap's lower-left corner
                    if (_cell(max(rx0, lo[e, 0]), x0, inv, nx) != cx
                            or _cell(max(ry0, lo[e, 1]), y0, inv, ny) != cy):
                        continue
                    if not count_only:
                        ri[p + k] = i
                        ei[p + k] = e
                    k += 1
        if count_only:
            offs[i + 1] = k


class EdgeGrid:
    """Uniform grid of segment boxes (``a``, ``b``: (E, 2) end points)."""

    def __init__(self, a: np.ndarray, b: np.ndarray, cell_m: float = 8.0):
        a = np.ascontiguousarray(a, np.float64)
        b = np.ascontiguousarray(b, np.float64)
        self.lo = np.minimum(a, b)
        self.hi = np.maximum(a, b)
        if len(a):
            self.x0, self.y0 = float(self.lo[:, 0].min()), float(self.lo[:, 1].min())
            span = self.hi.max(axis=0) - self.lo.min(axis=0)
        else:
            self.x0 = self.y0 = 0.0
            span = np.zeros(2)
        cell_m = max(cell_m, float(np.sqrt(max(span[0] * span[1], 0.0) / (1 << 24))))
        self.inv = 1.0 / cell_m  # at most ~16 M cells
        self.nx = max(1, min(1 << 14, int(span[0] * self.inv) + 1))
        self.ny = max(1, min(1 << 14, int(span[1] * self.inv) + 1))
        self.start, self.items = _build(self.lo, self.hi, self.x0, self.y0, self.inv,
                                        self.nx, self.ny)

    def query(self, o: np.ndarray, dd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ray index, edge index) of every pair of intersecting boxes; ray i is the segment
        o[i] -> o[i] + dd[i]. Ordered by ray."""
        o = np.ascontiguousarray(o, np.float64)
        dd = np.ascontiguousarray(dd, np.float64)
        n = len(o)
        offs = np.zeros(n + 1, np.int64)
        none = np.zeros(0, np.int64)
        if n == 0 or len(self.lo) == 0:
            return none, none
        args = (self.lo, self.hi, self.start, self.items, self.x0, self.y0, self.inv,
                self.nx, self.ny)
        threads = _threads()
        over_ranges(lambda i0, i1: _query(o, dd, *args, True, offs, none, none, i0, i1), n,
                    threads, RAY_GRAIN)
        np.cumsum(offs, out=offs)
        ri = np.empty(offs[-1], np.int64)
        ei = np.empty(offs[-1], np.int64)
        over_ranges(lambda i0, i1: _query(o, dd, *args, False, offs, ri, ei, i0, i1), n,
                    threads, RAY_GRAIN)
        return ri, ei


def _threads() -> int:
    """numba's thread count of the calling thread (``NUMBA_NUM_THREADS``, or what
    ``numba.set_num_threads`` set), the threads a ray query runs on."""
    import numba

    return numba.get_num_threads()
