"""The ground raster: road classes painted from shapes, in tiles built on demand.

The ground a panorama shows is a class per raster cell (``bsdpipe.vision.roads`` ``G_*``:
other, pavement, carriageway, kerb, white / yellow marking, grass) painted from the shapes
of ``roads.ground_shapes`` in their order (a later shape covers an earlier one): a cell takes
a shape's class when its centre lies inside the shape (``kernels.fill_shapes``).

A city does not fit one raster (Vancouver's road network spans 17.7 x 14.1 km: 5 G cells at
0.25 m), so the raster is cut into square tiles of ``TILE`` cells on one global grid and a
tile is painted only when a camera within ``range_m`` needs it. Each thread keeps its own
least-recently-used pool of ``capacity`` tiles (``TILE``^2 bytes each), so memory is bounded
whatever the city's size. Shapes are converted once to cell coordinates on the global grid
and every crossing of a cell row with a shape's edges is computed from those alone, so a
cell has the same class whichever tile, or single whole-map raster (``full_raster``), paints
it: a tiled render equals the untiled one bit for bit. (OpenCV's ``fillPoly`` clips edges at
the image border with rounding that depends on where the border is: tiles painted with it
differed from one raster in ~1 % of the cells of a London clip.)
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import numpy as np

TILE = 256  # cells per tile side (64 m at 0.25 m)


class Ground:
    """Ground classes of a city on a global cell grid (origin ``x0, y1``: the north-west
    corner; row 0 is the north edge)."""

    def __init__(self, layers: list[tuple[int, list[list[np.ndarray]]]], res: float,
                 bounds: tuple[float, float, float, float], capacity: int = 96):
        self.res = float(res)
        minx, miny, maxx, maxy = bounds
        span = TILE * self.res
        self.x0 = math.floor(minx / span) * span
        self.y1 = math.ceil(maxy / span) * span
        self.ntx = max(1, math.ceil((maxx - self.x0) / span))
        self.nty = max(1, math.ceil((self.y1 - miny) / span))
        self.nx, self.ny = self.ntx * TILE, self.nty * TILE
        self.capacity = int(capacity)
        # every ring's points in cell units in one array: shape -> rings -> points (CSR)
        ring_pts, ring_of_shape, cls = [], [0], []
        for c, shapes in layers:
            for shp in shapes:
                rs = [r for r in shp if len(r) >= 3]
                ring_pts += rs
                ring_of_shape.append(ring_of_shape[-1] + len(rs))
                cls.append(c)
        sizes = np.array([len(r) for r in ring_pts], np.int64)
        allp = np.concatenate(ring_pts) if ring_pts else np.zeros((0, 2))
        self.px = np.ascontiguousarray((allp[:, 0] - self.x0) / self.res)
        self.py = np.ascontiguousarray((self.y1 - allp[:, 1]) / self.res)
        self.ring_ptr = np.r_[0, np.cumsum(sizes)]
        self.shape_ptr = np.asarray(ring_of_shape, np.int64)
        self.cls = np.asarray(cls, np.uint8)
        n_shapes = len(self.cls)
        if len(self.px):
            pts = np.column_stack([np.floor(self.px), np.floor(self.py)])
            first = self.ring_ptr[self.shape_ptr[:-1]]  # a shape's points are contiguous
            has = np.diff(self.shape_ptr) > 0
            lo = np.ones((n_shapes, 2), np.int64)
            hi = np.zeros((n_shapes, 2), np.int64)
            starts = first[has]
            lo[has] = np.minimum.reduceat(pts, starts, axis=0).astype(np.int64)
            hi[has] = np.maximum.reduceat(pts, starts, axis=0).astype(np.int64)
        else:
            lo = hi = np.zeros((n_shapes, 2), np.int64)
        b = np.concatenate([lo, hi], axis=1).reshape(-1, 4)
        b[np.diff(self.shape_ptr) == 0] = [1, 1, 0, 0]  # a shape without rings: no tiles
        b[:, :2] = np.maximum(b[:, :2], 0)
        b[:, 2] = np.minimum(b[:, 2], self.nx - 1)
        b[:, 3] = np.minimum(b[:, 3], self.ny - 1)
        b[(b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])] = [1, 1, 0, 0]
        # CSR tile -> shapes (in paint order)
        t0 = b[:, :2] // TILE
        t1 = b[:, 2:] // TILE
        nxs, nys = np.maximum(t1[:, 0] - t0[:, 0] + 1, 0), np.maximum(t1[:, 1] - t0[:, 1] + 1, 0)
        cnt = nxs * nys
        sid = np.repeat(np.arange(len(b)), cnt)
        k = np.arange(len(sid)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        tx = t0[sid, 0] + k % nxs[sid]
        ty = t0[sid, 1] + k // nxs[sid]
        tile = ty * self.ntx + tx
        order = np.lexsort((sid, tile))
        self.tile_shapes = sid[order]
        self.tile_ptr = np.searchsorted(tile[order], np.arange(self.ntx * self.nty + 1))
        self.occupied = np.diff(self.tile_ptr) > 0
        self.local = threading.local()

    # -- painting --------------------------------------------------------------------------
    def paint(self, out: np.ndarray, cx0: int, cy0: int, shapes: np.ndarray) -> None:
        """Paint ``shapes`` into ``out`` whose top-left cell is (cx0, cy0) of the grid."""
        from bsdpipe.vision.kernels import fill_shapes

        fill_shapes(out, int(cx0), int(cy0), np.ascontiguousarray(shapes, np.int64), self.cls,
                    self.shape_ptr, self.ring_ptr, self.px, self.py)

    def tile(self, t: int) -> np.ndarray:
        arr = np.zeros((TILE, TILE), np.uint8)
        ty, tx = divmod(int(t), self.ntx)
        self.paint(arr, tx * TILE, ty * TILE, self.tile_shapes[self.tile_ptr[t]:self.tile_ptr[t + 1]])
        return arr

    def full_raster(self) -> np.ndarray:
        """The whole grid painted as one raster (small maps, and the tiles' reference)."""
        arr = np.zeros((self.ny, self.nx), np.uint8)
        self.paint(arr, 0, 0, np.arange(len(self.cls)))
        return arr

    # -- lookup ----------------------------------------------------------------------------
    def _state(self):
        st = self.local
        if not hasattr(st, "slot"):
            st.slot = np.zeros((self.nty, self.ntx), np.int32)  # 0: the empty tile
            st.pool = np.zeros((self.capacity + 1, TILE, TILE), np.uint8)
            st.lru = OrderedDict()
            st.free = list(range(self.capacity, 0, -1))
        return st

    def ensure(self, cx: float, cy: float, range_m: float) -> None:
        """Make the tiles within ``range_m`` of (cx, cy) resident in this thread's pool."""
        st = self._state()
        span = TILE * self.res
        tx0 = max(0, math.floor((cx - range_m - self.x0) / span))
        tx1 = min(self.ntx - 1, math.floor((cx + range_m - self.x0) / span))
        ty0 = max(0, math.floor((self.y1 - cy - range_m) / span))
        ty1 = min(self.nty - 1, math.floor((self.y1 - cy + range_m) / span))
        need = [ty * self.ntx + tx for ty in range(ty0, ty1 + 1) for tx in range(tx0, tx1 + 1)
                if self.occupied[ty * self.ntx + tx]]
        if len(need) > self.capacity:
            raise RuntimeError(f"ground: {len(need)} tiles needed, pool holds {self.capacity}")
        keep = set(need)
        for t in need:
            if t in st.lru:
                st.lru.move_to_end(t)
                continue
            if not st.free:
                old = next(o for o in st.lru if o not in keep)
                slot = st.lru.pop(old)
                st.slot[divmod(old, self.ntx)] = 0
                st.free.append(slot)
            slot = st.free.pop()
            st.pool[slot] = self.tile(t)
            st.lru[t] = slot
            st.slot[divmod(t, self.ntx)] = slot

    def lookup(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        """Classes at global cells (ix, iy) (int32 arrays; outside the grid: 0). The tiles
        must have been made resident with ``ensure``."""
        st = self._state()
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        ixc = np.clip(ix, 0, self.nx - 1)
        iyc = np.clip(iy, 0, self.ny - 1)
        slot = st.slot[iyc // TILE, ixc // TILE]
        out = st.pool[slot, iyc % TILE, ixc % TILE]
        out[~inside] = 0
        return out

    def resident(self) -> tuple[np.ndarray, np.ndarray]:
        """This thread's (slot (nty, ntx) int32, pool (capacity + 1, TILE, TILE) uint8)."""
        st = self._state()
        return st.slot, st.pool

    def as_pool(self, raster: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whole-map ``raster`` as a (slot, pool) pair: every tile resident."""
        key = id(raster)
        if getattr(self, "_full_key", None) != key:
            t = raster.reshape(self.nty, TILE, self.ntx, TILE).transpose(0, 2, 1, 3)
            pool = np.concatenate([np.zeros((1, TILE, TILE), np.uint8),
                                   t.reshape(-1, TILE, TILE)])
            slot = np.arange(1, self.nty * self.ntx + 1, dtype=np.int32).reshape(self.nty, self.ntx)
            self._full = (slot, pool)
            self._full_key = key
        return self._full

    def lookup_full(self, raster: np.ndarray, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        inside = (ix >= 0) & (ix < self.nx) & (iy >= 0) & (iy < self.ny)
        out = raster[np.clip(iy, 0, self.ny - 1), np.clip(ix, 0, self.nx - 1)]
        out[~inside] = 0
        return out

    def tiles_in_use(self) -> int:
        """Tiles resident in this thread's pool (at most ``capacity``)."""
        return len(self._state().lru)


def spatial_order(x: np.ndarray, y: np.ndarray, cell_m: float = 32.0) -> np.ndarray:
    """An order of the points along a Morton (Z) curve of ``cell_m`` cells: neighbouring
    captures come one after the other, so the ground tiles one paints serve the next."""
    if len(x) == 0:
        return np.zeros(0, np.int64)
    ix = ((x - x.min()) / cell_m).astype(np.uint64)
    iy = ((y - y.min()) / cell_m).astype(np.uint64)
    code = np.zeros(len(x), np.uint64)
    for b in range(16):
        code |= ((ix >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b)
        code |= ((iy >> np.uint64(b)) & np.uint64(1)) << np.uint64(2 * b + 1)
    return np.argsort(code, kind="stable")
