"""The scan kernels: fused xor + popcount over tiles of packed rows, a running top-k.

The rows of one length are held as descriptor columns ``d0``, ``d1``, ``d2`` (one array per
word, the layout of :func:`columns`): ``d0`` and ``d1`` uint64, ``d2`` uint32 when the length's
descriptor ends within bit 160 (n <= 40: 20 bytes a row instead of 24) and uint64 otherwise;
a column a length does not use is empty (w = 1..3 words). Each scan walks its rows in tiles
(``TILE`` rows over a turn pattern's run, ``SCAN_TILE`` in an unfiltered scan):

1. a branch-free pass computes the tile's distances into a small uint8 buffer
   (``popcount(word ^ q)`` summed over the w words, one contiguous stream per column, so
   LLVM turns the bit-count idiom into the CPU's vector popcount and vectorises the pass) and
   the tile's minimum;
2. when that minimum exceeds the running threshold (the k-th best distance so far) the tile
   holds no candidate and is done; otherwise the rows with distance <= threshold are inserted
   into the sorted top-k by the total order (hamming, start, path), so a tie with the k-th
   best is decided by (start, path), never by row order.

The unfiltered scan splits the rows into one block per thread (``core.threads.over_ranges``:
Python threads over the ``nogil`` kernel); each block keeps one running top-k over all its
rows (a threshold learned once per block, not once per small block). The per-block lists are
merged by the caller (``index.merge_topk``). Results equal the reference exactly: every row
whose distance is <= the final k-th best of its block is offered to the insertion (the
threshold only falls, and a row above it can never enter).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from bsdpipe.core.threads import over_ranges
from bsdpipe.search.tiles import GROUP, SCAN_TILE, TILE  # noqa: F401 (rows per pass)


@njit(inline="always")
def _pc(x):
    x = x - ((x >> np.uint64(1)) & np.uint64(0x5555555555555555))
    x = (x & np.uint64(0x3333333333333333)) + ((x >> np.uint64(2)) & np.uint64(0x3333333333333333))
    x = (x + (x >> np.uint64(4))) & np.uint64(0x0F0F0F0F0F0F0F0F)
    return (x * np.uint64(0x0101010101010101)) >> np.uint64(56)


@njit(inline="always")
def _less(h, s, p, bh, bs, bp):
    if h != bh:
        return h < bh
    if s != bs:
        return s < bs
    return p < bp


@njit(inline="always")
def topk_insert(h, r, start, path, bh, br, cnt, k):
    """Insert row r (distance h) into the sorted top-k (bh, br)[:cnt]; returns the count."""
    s = start[r]
    p = path[r]
    if cnt == k:
        last = br[k - 1]
        if not _less(h, s, p, bh[k - 1], start[last], path[last]):
            return cnt
        j = k - 1
    else:
        j = cnt
        cnt += 1
    while j > 0:
        o = br[j - 1]
        if _less(h, s, p, bh[j - 1], start[o], path[o]):
            bh[j] = bh[j - 1]
            br[j] = o
            j -= 1
        else:
            break
    bh[j] = h
    br[j] = r
    return cnt


def columns(words: np.ndarray, n: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d0, d1, d2) columns of (rows, w) uint64 words (w = 1..3): ``d2`` as uint32 when the
    descriptor of a length n <= 40 ends within its low 32 bits (``n`` given), else uint64;
    unused columns empty."""
    words = np.asarray(words, dtype=np.uint64)
    rows, w = words.shape
    d0 = np.ascontiguousarray(words[:, 0])
    d1 = np.ascontiguousarray(words[:, 1]) if w > 1 else np.empty(0, np.uint64)
    if w > 2:
        d2 = words[:, 2]
        d2 = d2.astype(np.uint32) if n is not None and 4 * n <= 160 else np.ascontiguousarray(d2)
    else:
        d2 = np.empty(0, np.uint32 if n is not None and 4 * n <= 160 else np.uint64)
    return d0, d1, d2


@njit(inline="always")
def n_cols(d0, d1, d2):
    """Descriptor words w of the columns (1..3; 1 for no rows)."""
    if d2.shape[0] > 0:
        return 3
    if d1.shape[0] > 0:
        return 2
    return 1


@njit(inline="always")
def _tile_distances(d0, d1, d2, w, t0, m, q0, q1, q2, buf):
    """Distances of rows t0..t0+m into buf[:m]; returns their minimum. Each column's tile is
    sliced first, so the loop indices are provably non-negative (no wraparound selects) and
    LLVM vectorises the loop with vector popcounts."""
    mn = np.uint64(255)
    a0 = d0[t0:t0 + m]
    if w == 1:
        for i in range(m):
            h = _pc(a0[i] ^ q0)
            buf[i] = h
            mn = min(mn, h)
    elif w == 2:
        a1 = d1[t0:t0 + m]
        for i in range(m):
            h = _pc(a0[i] ^ q0) + _pc(a1[i] ^ q1)
            buf[i] = h
            mn = min(mn, h)
    else:
        a1 = d1[t0:t0 + m]
        a2 = d2[t0:t0 + m]
        for i in range(m):
            h = _pc(a0[i] ^ q0) + _pc(a1[i] ^ q1) + _pc(np.uint64(a2[i]) ^ q2)
            buf[i] = h
            mn = min(mn, h)
    return np.int64(mn)


@njit(inline="always")
def _kth_smallest(buf, m, k, mn):
    """The k-th smallest of buf[:m] (m >= k), by a histogram of the uint8 distances."""
    hist = np.zeros(256, np.int32)
    for i in range(m):
        hist[buf[i]] += 1
    c = 0
    d = mn
    while True:
        c += hist[d]
        if c >= k:
            return d
        d += 1


@njit(inline="always")
def scan_range(d0, d1, d2, start, path, lo, hi, q, k, bh, br, buf):
    """Top-k of rows lo..hi into (bh, br); returns the count.

    While fewer than k rows are held, a tile of at least k rows first bounds the threshold by
    its own k-th smallest distance (no row above it can be among the k best), so the insertion
    sees about k rows instead of every row that beats a still-unsettled running threshold."""
    w = n_cols(d0, d1, d2)
    q0 = q[0]
    q1 = q[1] if w > 1 else np.uint64(0)
    q2 = q[2] if w > 2 else np.uint64(0)
    cnt = 0
    thr = np.int64(1 << 30)
    for t0 in range(lo, hi, SCAN_TILE):
        m = min(SCAN_TILE, hi - t0)
        mn = _tile_distances(d0, d1, d2, w, t0, m, q0, q1, q2, buf)
        if mn > thr:
            continue
        if cnt < k and m >= k:
            thr = min(thr, _kth_smallest(buf, m, k, mn))
        for i in range(m):
            h = np.int64(buf[i])
            if h <= thr:
                cnt = topk_insert(h, t0 + i, start, path, bh, br, cnt, k)
                if cnt == k:
                    thr = bh[k - 1]
    return cnt


@njit(cache=True, nogil=True)
def scan_blocks(d0, d1, d2, start, path, q, k, block, b0, b1, out_h, out_r, counts):
    """Blocks b0..b1 of ``block`` rows each: block b's top-k into out_*[b]."""
    n = start.shape[0]
    buf = np.empty(SCAN_TILE, np.uint8)
    for b in range(b0, b1):
        lo = b * block
        hi = min(n, lo + block)
        counts[b] = scan_range(d0, d1, d2, start, path, lo, hi, q, k, out_h[b], out_r[b], buf)


@njit(cache=True, nogil=True)
def scan_blocks_batch(d0, d1, d2, start, path, qs, k, block, b0, b1, out_h, out_r, counts):
    """out_* (nblocks, Q, k): blocks b0..b1's top-k for every query (queries inner, so a
    block's rows are read from cache by all but the first query)."""
    n = start.shape[0]
    buf = np.empty(SCAN_TILE, np.uint8)
    for b in range(b0, b1):
        lo = b * block
        hi = min(n, lo + block)
        for i in range(qs.shape[0]):
            counts[b, i] = scan_range(d0, d1, d2, start, path, lo, hi, qs[i], k, out_h[b, i],
                                       out_r[b, i], buf)


def scan(cols: tuple[np.ndarray, np.ndarray, np.ndarray], start: np.ndarray, path: np.ndarray,
         q: np.ndarray, k: int, block: int, threads: int = 1
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-block top-k of one query over the columns ``cols`` = (d0, d1, d2), the blocks
    shared out over ``threads``: (hamming (B, k), rows (B, k), counts (B,))."""
    rows = start.shape[0]
    nblocks = max(1, -(-rows // block))
    oh = np.empty((nblocks, k), np.int64)
    orr = np.empty((nblocks, k), np.int64)
    cnt = np.zeros(nblocks, np.int64)
    if rows:
        over_ranges(lambda b0, b1: scan_blocks(*cols, start, path, q, k, block, b0, b1, oh, orr,
                                               cnt), nblocks, threads)
    return oh, orr, cnt


@njit(inline="always")
def _insert_rows(h, r, bh, br, cnt, k):
    """Insert (h, r) into the sorted top-k by (hamming, row); returns the count."""
    if cnt == k:
        if h > bh[k - 1] or (h == bh[k - 1] and r > br[k - 1]):
            return cnt
        j = k - 1
    else:
        j = cnt
        cnt += 1
    while j > 0 and (bh[j - 1] > h or (bh[j - 1] == h and br[j - 1] > r)):
        bh[j] = bh[j - 1]
        br[j] = br[j - 1]
        j -= 1
    bh[j] = h
    br[j] = r
    return cnt


@njit(inline="always")
def _run_tile(d0, d1, d2, w, t0, m, q0, q1, q2, k, bh, br, buf, cnt, thr):
    """One tile of a run's scan by (hamming, row): (count, threshold) after it.

    The rows below the threshold are found eight distances at a time while it is <= 128: a
    word of ``buf`` whose bytes are all < 128 and none below ``thr`` (the borrow test
    ``(x - thr * 0x01..01) & ~x & 0x80..80 == 0``, exact for such bytes) is skipped whole,
    so the insertion loop visits the few words that hold a candidate (one thread, a
    15,606-row run read from cache: ~5 % of the query)."""
    mn = _tile_distances(d0, d1, d2, w, t0, m, q0, q1, q2, buf)
    if mn >= thr:
        return cnt, thr
    if cnt < k and m >= k:
        thr = min(thr, _kth_smallest(buf, m, k, mn) + 1)
    i0 = 0
    if thr <= 128:
        nw = m >> 3
        words = buf[: nw * 8].view(np.uint64)
        b = _ONES * np.uint64(thr)
        for j in range(nw):
            x = words[j]
            if (x & _HIGH) == 0 and ((x - b) & ~x & _HIGH) == 0:
                continue
            for i in range(8 * j, 8 * j + 8):
                h = np.int64(buf[i])
                if h < thr:
                    cnt = _insert_rows(h, t0 + i, bh, br, cnt, k)
                    if cnt == k:
                        thr = bh[k - 1]
                        b = _ONES * np.uint64(thr)
        i0 = 8 * nw
    for i in range(i0, m):
        h = np.int64(buf[i])
        if h < thr:
            cnt = _insert_rows(h, t0 + i, bh, br, cnt, k)
            if cnt == k:
                thr = bh[k - 1]
    return cnt, thr


_ONES = np.uint64(0x0101010101010101)
_HIGH = np.uint64(0x8080808080808080)


@njit(inline="always")
def scan_run(d0, d1, d2, lo, hi, q, k, bh, br, buf):
    """Top-k of rows lo..hi by (hamming, row) into (bh, br); returns the count.

    For a run whose rows are in (start, path) order (``index.build_index`` guarantees it for
    every turn pattern's run) this is the total order (hamming, start, path), decided without
    reading ``start`` or ``path``: the scan touches only the run's descriptor words, and a tie
    with the k-th best (a later row) never enters, so the threshold is strict."""
    w = n_cols(d0, d1, d2)
    q0 = q[0]
    q1 = q[1] if w > 1 else np.uint64(0)
    q2 = q[2] if w > 2 else np.uint64(0)
    cnt = 0
    thr = np.int64(1 << 30)  # rows need hamming < thr once k are held (ties lose to earlier rows)
    for t0 in range(lo, hi, TILE):
        cnt, thr = _run_tile(d0, d1, d2, w, t0, min(TILE, hi - t0), q0, q1, q2, k, bh, br, buf,
                             cnt, thr)
    return cnt




@njit(inline="always")
def scan_run_group(d0, d1, d2, lo, hi, qs, members, g0, g1, k, out_h, out_r, counts, buf,
                   gcnt, gthr):
    """:func:`scan_run` of the queries ``members[g0:g1]`` (all of one run lo..hi), tile by
    tile: each tile's rows are read from memory once and from L1 by the other queries. Each
    query sees the same tiles in the same order as alone, so its answer is the same."""
    w = n_cols(d0, d1, d2)
    ng = g1 - g0
    for g in range(ng):
        gcnt[g] = 0
        gthr[g] = 1 << 30
    for t0 in range(lo, hi, TILE):
        m = min(TILE, hi - t0)
        for g in range(ng):
            i = members[g0 + g]
            q = qs[i]
            q1 = q[1] if w > 1 else np.uint64(0)
            q2 = q[2] if w > 2 else np.uint64(0)
            gcnt[g], gthr[g] = _run_tile(d0, d1, d2, w, t0, m, q[0], q1, q2, k, out_h[i],
                                         out_r[i], buf, gcnt[g], gthr[g])
    for g in range(ng):
        counts[members[g0 + g]] = gcnt[g]


@njit(cache=True, nogil=True)
def run_topk(d0, d1, d2, lo, hi, q, k, bh, br, buf):
    """Top-k of the contiguous rows lo..hi (one turn pattern's run, rows in (start, path)
    order) by the total order; returns the count."""
    return scan_run(d0, d1, d2, lo, hi, q, k, bh, br, buf)
