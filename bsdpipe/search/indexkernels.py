"""Compiled kernels of the route index (``search.index``): the pattern table's lookup, one
turn-filtered query, and the batch of turn-filtered queries (``nogil``: the index shares a
batch's chunks out over threads). Imported by the index on first compiled use only (numba's
import alone costs ~0.5 s)."""

from __future__ import annotations

import numpy as np
from numba import njit

from bsdpipe.search.fastscan import scan_run, scan_run_group
from bsdpipe.search.tiles import GROUP, TILE
from bsdpipe.stages.routedfs import mix64  # splitmix64's finaliser, as the bucket writer


@njit(inline="always")
def _popcount(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return np.int64((x * np.uint64(0x0101010101010101)) >> np.uint64(56))


@njit(inline="always")
def hamming_row(words, r, q, w):
    """Distance of row r of (rows, w) words to q."""
    h = _popcount(words[r, 0] ^ q[0])
    if w > 1:
        h += _popcount(words[r, 1] ^ q[1])
    if w > 2:
        h += _popcount(words[r, 2] ^ q[2])
    return h


@njit(inline="always")
def lookup_run(table, tp):
    """(lo, hi) rows of pattern tp from the open-addressing table (lo == hi when absent)."""
    mask = np.uint64(table.shape[0] - 1)
    j = np.int64(mix64(tp) & mask)
    while table[j, 2] != 0:
        if table[j, 0] == tp:
            return np.int64(table[j, 1]), np.int64(table[j, 2])
        j = np.int64((np.uint64(j) + np.uint64(1)) & mask)
    return np.int64(0), np.int64(0)


@njit(cache=True, nogil=True)
def query_turns(d0, d1, d2, table, start, path, q, tp, bsd, turns, k, out_s, out_p, out_h):
    """One turn-filtered query: the pattern's run looked up, the tiled top-k over it, and the
    result's start, path and hamming gathered into ``out_s`` (uint32), ``out_p`` (uint64)
    and ``out_h`` (int32), each of k entries; returns how many it holds. (The caller's
    arrays: arrays made here cost ~0.4 us each to hand back to Python, measured on the 2-core
    test machine, against ~0.15 us for ``np.empty`` there.)

    The query is ``q`` (3 uint64 words) and ``tp``, or, when ``bsd`` is not empty, packed
    here from its BSDs (uint8, n <= 48) and ``turns`` (n - 1 flags) as ``routes.pack`` and
    ``routes.turn_pattern`` pack them (the Python packing of one query costs about a third of
    the query); a BSD above 15, or n above 48, returns -1 and answers nothing."""
    n = bsd.shape[0]
    if n:
        if n > 48:
            return -1
        w = np.zeros(3, np.uint64)
        tp = np.uint64(0)
        for i in range(n):
            v = bsd[i]
            if v > 15:
                return -1
            w[i >> 4] |= np.uint64(v) << np.uint64(4 * (i & 15))
        for i in range(n - 1):
            if turns[i]:
                tp |= np.uint64(1) << np.uint64(i)
        q = w
    bh = np.empty(k, np.int64)
    br = np.empty(k, np.int64)
    lo, hi = lookup_run(table, tp)
    c = scan_run(d0, d1, d2, lo, hi, q, k, bh, br, np.empty(TILE, np.uint8))
    for i in range(c):
        out_s[i] = start[br[i]]
        out_p[i] = path[br[i]]
        out_h[i] = bh[i]
    return c


#: turn-filtered queries per work item of a threaded batch (one distance buffer each)
TURNS_CHUNK = 256


@njit(cache=True, nogil=True)
def batch_turns(d0, d1, d2, table, qs, tps, order, k, c0, c1, out_h, out_r, counts):
    """Chunks c0..c1 of ``TURNS_CHUNK`` queries in ``order`` (sorted by turn pattern), results
    in the queries' own rows; the queries of one pattern (up to ``GROUP`` at a time) scan its
    run together, tile by tile (``fastscan.scan_run_group``), so a tile is read once for all
    of them."""
    nq = qs.shape[0]
    buf = np.empty(TILE, np.uint8)
    gcnt = np.zeros(GROUP, np.int64)
    gthr = np.zeros(GROUP, np.int64)
    j = c0 * TURNS_CHUNK
    end = min(nq, c1 * TURNS_CHUNK)
    while j < end:
        tp = tps[order[j]]
        g1 = j + 1
        while g1 < end and g1 - j < GROUP and tps[order[g1]] == tp:
            g1 += 1
        lo, hi = lookup_run(table, tp)
        scan_run_group(d0, d1, d2, lo, hi, qs, order, j, g1, k, out_h, out_r, counts, buf,
                       gcnt, gthr)
        j = g1
