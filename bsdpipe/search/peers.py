"""Peer search structures over the same rows as ``search_index.LengthIndex``, for benchmarks.

- ``FaissFlat``: faiss ``IndexBinaryFlat`` over the descriptor bytes of a length (``4n`` bits
  rounded up to whole bytes). Exact. A turn-filtered query passes an ``IDSelectorRange`` of the
  pattern's run (the rows of one pattern are contiguous in the index's order).
- ``FaissHash`` / ``FaissMultiHash``: ``IndexBinaryHash(d, b)`` (one hash table on the first b
  bits, searched with ``nflip`` flipped bits) and ``IndexBinaryMultiHash(d, nhash, b)`` (nhash
  tables on disjoint b-bit substrings). Approximate: recall against the exact answer is
  reported. No turn filter (faiss's hash indexes take no selector).
- ``BKTreeForest``: one BK-tree per turn pattern (Burkhard & Keller; the paper's structure),
  built and searched by numba kernels over flat arrays (first child / next sibling / edge
  distance per row), so it measures the structure, not a Python callback. Exact top-k by the
  total order (hamming, start, path): a subtree is skipped only when the triangle inequality
  proves every row in it is farther than the current k-th best.

faiss orders ties by row id, not by (start, path): its answers are compared by their distance
lists (identical for an exact index).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bsdpipe.core.threads import over_ranges
from bsdpipe.search.fastscan import topk_insert
from bsdpipe.search.index import LengthIndex, hamming_row, merge_topk

_U64 = np.uint64


def descriptor_bytes(ix: LengthIndex, lo: int = 0, hi: int | None = None) -> np.ndarray:
    """(rows, ceil(4n / 8)) uint8: the packed descriptor bits of rows [lo, hi) in faiss's
    byte layout."""
    nbytes = (4 * ix.n + 7) // 8
    w = np.ascontiguousarray(ix.row_words(lo, hi))
    b = w.view(np.uint8).reshape(w.shape[0], -1)
    return np.ascontiguousarray(b[:, :nbytes])


ADD_CHUNK_ROWS = 1 << 22  # rows handed to faiss per add: a bounded copy beside its codes


def query_bytes(q: np.ndarray, n: int) -> np.ndarray:
    nbytes = (4 * n + 7) // 8
    return np.ascontiguousarray(np.asarray(q, _U64).reshape(-1, 3)).view(np.uint8)[:, :nbytes]


def _faiss():
    try:
        import faiss
    except ImportError:  # pragma: no cover - dependency listed in pyproject
        from bsdpipe.core.errors import InputError

        raise InputError("faiss is not installed: `pip install faiss-cpu`.") from None
    return faiss


class FaissFlat:
    def __init__(self, ix: LengthIndex, threads: int = 1):
        faiss = _faiss()
        faiss.omp_set_num_threads(threads)
        self.ix = ix
        self.d = 8 * ((4 * ix.n + 7) // 8)
        self.index = faiss.IndexBinaryFlat(self.d)
        for lo in range(0, ix.rows, ADD_CHUNK_ROWS):
            self.index.add(descriptor_bytes(ix, lo, lo + ADD_CHUNK_ROWS))
        self._faiss = faiss

    def query(self, q: np.ndarray, tp: int | None, k: int) -> np.ndarray:
        """Distances (ascending) of the top-k."""
        qb = query_bytes(q, self.ix.n)
        if tp is None:
            dist, _ = self.index.search(qb, k)
        else:
            lo, hi = self.ix.run(tp)
            if hi == lo:
                return np.empty(0, np.int32)
            params = self._faiss.SearchParameters(sel=self._faiss.IDSelectorRange(lo, hi))
            dist, idx = self.index.search(qb, k, params=params)
            dist = dist[:, : min(k, hi - lo)]
        return dist[0].astype(np.int32)


class FaissHash:
    def __init__(self, ix: LengthIndex, b: int = 16, nflip: int = 2, threads: int = 1,
                 nhash: int = 0):
        faiss = _faiss()
        faiss.omp_set_num_threads(threads)
        self.ix = ix
        self.d = 8 * ((4 * ix.n + 7) // 8)
        b = min(b, self.d // max(1, nhash or 1))
        if nhash:
            self.index = faiss.IndexBinaryMultiHash(self.d, nhash, b)
        else:
            self.index = faiss.IndexBinaryHash(self.d, b)
        self.index.add(descriptor_bytes(ix))
        self.index.nflip = nflip

    def query(self, q: np.ndarray, tp: int | None, k: int) -> np.ndarray:
        if tp is not None:
            raise ValueError("faiss hash indexes take no turn filter")
        dist, idx = self.index.search(query_bytes(q, self.ix.n), k)
        return dist[0][idx[0] >= 0].astype(np.int32)


# -- BK-trees per turn pattern ---------------------------------------------------------------
@njit(cache=True, nogil=True)
def _bk_build(words, run_lo, first, sibling, edge, g0, g1):
    """Insert the rows of runs g0..g1 (in order) into each run's tree, rooted at its first
    row."""
    w = words.shape[1]
    for g in range(g0, g1):
        root = run_lo[g]
        for r in range(run_lo[g] + 1, run_lo[g + 1]):
            cur = root
            q = words[r]
            while True:
                d = hamming_row(words, cur, q, w)
                c = first[cur]
                found = -1
                while c >= 0:
                    if edge[c] == d:
                        found = c
                        break
                    c = sibling[c]
                if found < 0:
                    edge[r] = d
                    sibling[r] = first[cur]
                    first[cur] = r
                    break
                cur = found


@njit(cache=True, nogil=True)
def _bk_query(words, start, path, first, sibling, edge, root, q, k, bh, br, stack):
    """Exact top-k in the tree at ``root``; returns (count, rows visited)."""
    w = words.shape[1]
    cnt = 0
    top = 0
    stack[0] = root
    top = 1
    visited = 0
    while top > 0:
        top -= 1
        x = stack[top]
        d = hamming_row(words, x, q, w)
        visited += 1
        cnt = topk_insert(d, x, start, path, bh, br, cnt, k)
        r = bh[k - 1] if cnt == k else np.int64(1 << 30)
        c = first[x]
        while c >= 0:
            e = edge[c]
            if e >= d - r and e <= d + r:  # ties kept: the bound is not strict
                stack[top] = c
                top += 1
            c = sibling[c]
    return cnt, visited


class BKTreeForest:
    """One BK-tree per turn pattern of a length (all trees in flat arrays)."""

    def __init__(self, ix: LengthIndex):
        self.ix = ix
        n = ix.rows
        it = np.int32 if n < 2**31 else np.int64  # 10 bytes a row below 2^31 rows
        self.first = np.full(n, -1, it)
        self.sibling = np.full(n, -1, it)
        self.edge = np.zeros(n, np.int16)
        self.words = ix.words  # (rows, w): the tree walks rows one at a time
        if n:
            import numba

            over_ranges(lambda g0, g1: _bk_build(self.words, ix.run_lo, self.first,
                                                 self.sibling, self.edge, g0, g1),
                        len(ix.run_lo) - 1, numba.get_num_threads(), grain=64)
        self._stack = np.empty(max(n, 1), it)
        self.visited = 0

    def query(self, q: np.ndarray, tp: int, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Top-k (start, path, hamming) among the routes with pattern ``tp``."""
        ix = self.ix
        lo, hi = ix.run(tp)
        if hi == lo:
            e = np.empty(0, np.int64)
            return ix.start[e], ix.path[e], e.astype(np.int32)
        bh = np.empty(k, np.int64)
        br = np.empty(k, np.int64)
        c, self.visited = _bk_query(self.words, ix.start, ix.path, self.first, self.sibling,
                                    self.edge, lo, np.ascontiguousarray(q, _U64), k, bh, br,
                                    self._stack)
        h, r = merge_topk(ix.start, ix.path, bh[:c], br[:c], k)
        return ix.start[r], ix.path[r], h
