"""The tiled scan kernels (``search.fastscan``) against a brute-force top-k on hand-made rows.

Rows are built so that ties are everywhere: few distinct descriptors, many rows at the k-th
distance, (start, path) in an order unrelated to the row order, runs that cross tile and block
boundaries, k above the row count, and every descriptor width (1, 2, 3 words).
"""

from __future__ import annotations

import numpy as np
import pytest

from bsdpipe.core import threads as T
from bsdpipe.search import fastscan as F
from bsdpipe.search import index as X
from bsdpipe.search.numpy_engine import scan_words

# one worker compiles the scan kernels (conftest: groups under xdist)
pytestmark = pytest.mark.xdist_group("kernels-scan")


def brute(words, start, path, q, lo, hi, k):
    """(hamming, rows) of the k best rows lo..hi by (hamming, start, path)."""
    w = words.shape[1]
    rows = np.arange(lo, hi)
    h = np.zeros(rows.size, np.int64)
    for j in range(w):
        h += np.bitwise_count(words[lo:hi, j] ^ q[j]).astype(np.int64)
    o = np.lexsort((path[rows], start[rows], h))[:k]
    return h[o], rows[o]


def rows_with_ties(n, w, distinct, seed):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 2**63, (distinct, w), dtype=np.int64).view(np.uint64)
    words = np.ascontiguousarray(base[rng.integers(0, distinct, n)])
    start = rng.permutation(n).astype(np.uint32) // 3  # repeated starts: path decides
    path = rng.integers(0, 2**40, n).astype(np.uint64)
    return words, start, path, rng


def merged(words, start, path, q, k, block, threads=1):
    oh, orr, cnt = F.scan(F.columns(words), start, path, q, k, block, threads)
    m = np.arange(k)[None, :] < cnt[:, None]
    return X.merge_topk(start, path, oh[m], orr[m], k)


@pytest.mark.parametrize("w", [1, 2, 3])
@pytest.mark.parametrize("n", [1, 9, F.TILE - 1, F.TILE + 1, F.SCAN_TILE + 7])
def test_scan_equals_brute_force(w, n):
    words, start, path, rng = rows_with_ties(n, w, distinct=5, seed=n * 7 + w)
    for _ in range(4):
        q = np.zeros(3, np.uint64)
        q[:w] = words[rng.integers(0, n)] ^ rng.integers(0, 2**63, w).astype(np.uint64) \
            & np.uint64(0x0F0F)
        for k in (1, 4, 25, n + 3):
            want = brute(words, start, path, q, 0, n, k)
            for block in (1, 5, F.TILE, 1 << 16):
                for threads in (1, 2):
                    got = merged(words, start, path, q, k, block, threads)
                    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


@pytest.mark.parametrize("n", [33, 40, 41])
def test_word_two_as_uint32_up_to_forty_steps(n):
    """Rows of a length n: d2 holds 4(n - 32) bits, kept as uint32 for n <= 40 (20 bytes a
    row); the scans equal brute force either way, ties included."""
    words, start, path, rng = rows_with_ties(3 * F.TILE + 5, 3, distinct=6, seed=n)
    words[:, 2] &= np.uint64((1 << (4 * (n - 32))) - 1)
    cols = F.columns(words, n)
    assert cols[2].dtype == (np.uint32 if n <= 40 else np.uint64)
    for _ in range(3):
        q = words[rng.integers(0, len(words))] ^ np.uint64(0x0101)
        for k in (1, 7, 40):
            want = brute(words, start, path, q, 0, len(words), k)
            oh, orr, cnt = F.scan(cols, start, path, q, k, 1000)
            m = np.arange(k)[None, :] < cnt[:, None]
            got = X.merge_topk(start, path, oh[m], orr[m], k)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_all_rows_identical_keep_start_path_order():
    """Every row at the same distance: the top-k is the k smallest (start, path)."""
    n, k = 2000, 10
    words = np.zeros((n, 3), np.uint64)
    words[:, 0] = 0xABCDEF
    rng = np.random.default_rng(0)
    start = rng.integers(0, 50, n).astype(np.uint32)
    path = rng.permutation(n).astype(np.uint64)
    q = np.array([0xABCDEE, 0, 0], np.uint64)
    h, r = merged(words, start, path, q, k, 300)
    assert (h == 1).all()
    want = np.lexsort((path, start))[:k]
    assert np.array_equal(r, want)


def test_run_topk_ranges_and_batch():
    """A run inside the rows (any lo, hi; rows in (start, path) order, as the index keeps each
    pattern's run), and the batch kernel over unordered rows, equal brute force."""
    words, start, path, rng = rows_with_ties(5000, 3, distinct=7, seed=4)
    o = np.lexsort((path, start))
    words, start, path = np.ascontiguousarray(words[o]), start[o], path[o]
    qs = np.ascontiguousarray(words[rng.integers(0, 5000, 6)] ^ np.uint64(0x11))
    for lo, hi in ((0, 0), (10, 11), (100, 100 + F.TILE), (37, 4999), (0, 5000)):
        for q in qs:
            for k in (1, 10, 700):
                bh = np.empty(k, np.int64)
                br = np.empty(k, np.int64)
                c = F.run_topk(*F.columns(words), lo, hi, q, k, bh, br,
                               np.empty(F.TILE, np.uint8))
                want = brute(words, start, path, q, lo, hi, k)
                assert np.array_equal(bh[:c], want[0]) and np.array_equal(br[:c], want[1])
    words, start, path, rng = rows_with_ties(5000, 3, distinct=7, seed=5)
    k = 9
    nb = -(-5000 // 700)
    oh = np.empty((nb, len(qs), k), np.int64)
    orr = np.empty((nb, len(qs), k), np.int64)
    cnt = np.zeros((nb, len(qs)), np.int64)
    F.scan_blocks_batch(*F.columns(words), start, path, qs, k, 700, 0, nb, oh, orr, cnt)
    for i, q in enumerate(qs):
        m = np.arange(k)[None, :] < cnt[:, i, None]
        h, r = X.merge_topk(start, path, oh[:, i][m], orr[:, i][m], k)
        want = brute(words, start, path, q, 0, 5000, k)
        assert np.array_equal(h, want[0]) and np.array_equal(r, want[1])


def test_run_topk_distances_near_and_above_128():
    """A run whose distances straddle 128 (the eight-at-a-time candidate test holds for bytes
    below 128 and a threshold <= 128 only; other words and thresholds go row by row)."""
    rng = np.random.default_rng(11)
    n = 3 * F.TILE + 5
    for p_bit in (0.62, 0.66, 0.75):  # distances to q = 0 around 119, 127, 144 of 192 bits
        bits = rng.random((n, 192)) < p_bit
        words = np.packbits(bits, axis=1, bitorder="little").view("<u8").astype(np.uint64)
        start = np.arange(n, dtype=np.uint32)
        path = np.zeros(n, np.uint64)
        q = np.zeros(3, np.uint64)
        for k in (1, 10, 60):
            bh, br = np.empty(k, np.int64), np.empty(k, np.int64)
            c = F.run_topk(*F.columns(words), 0, n, q, k, bh, br, np.empty(F.TILE, np.uint8))
            want = brute(words, start, path, q, 0, n, k)
            assert np.array_equal(bh[:c], want[0]) and np.array_equal(br[:c], want[1])


def test_group_scan_equals_one_query_at_a_time():
    """Queries of one run scanned together tile by tile (more than GROUP of them, ties
    everywhere) give each query's own answer."""
    words, start, path, rng = rows_with_ties(4 * F.TILE + 9, 3, distinct=5, seed=9)
    cols = F.columns(words)
    nq, k = F.GROUP + 7, 12
    qs = np.ascontiguousarray(words[rng.integers(0, len(words), nq)] ^ np.uint64(0x30))
    order = rng.permutation(nq).astype(np.int64)
    for lo, hi in ((0, len(words)), (5, 5 + F.TILE), (17, 18)):
        oh = np.empty((nq, k), np.int64)
        orr = np.empty((nq, k), np.int64)
        cnt = np.zeros(nq, np.int64)
        buf = np.empty(F.TILE, np.uint8)
        for g0 in range(0, nq, F.GROUP):
            F.scan_run_group(*cols, lo, hi, qs, order, g0, min(nq, g0 + F.GROUP), k, oh, orr,
                             cnt, buf, np.zeros(F.GROUP, np.int64), np.zeros(F.GROUP, np.int64))
        for i in range(nq):
            bh, br = np.empty(k, np.int64), np.empty(k, np.int64)
            c = F.run_topk(*cols, lo, hi, qs[i], k, bh, br, buf)
            assert cnt[i] == c and np.array_equal(oh[i, :c], bh[:c]) \
                and np.array_equal(orr[i, :c], br[:c])


def test_equals_numpy_engine_scan():
    """Rows in (start, path) order: the numpy engine's chunked scan gives the same keys."""
    words, start, path, rng = rows_with_ties(20000, 3, distinct=11, seed=8)
    o = np.lexsort((path, start))
    words, start, path = np.ascontiguousarray(words[o]), start[o], path[o]
    qs = np.ascontiguousarray(words[rng.integers(0, 20000, 5)] ^ np.uint64(0x101))
    ref = scan_words(np.ascontiguousarray(words.T), qs, 10)
    for q, keys in zip(qs, ref):
        h, r = merged(words, start, path, q, 10, 4096)
        assert np.array_equal(h, (keys >> np.uint64(32)).astype(np.int32))
        assert np.array_equal(r, (keys & np.uint64(0xFFFFFFFF)).astype(np.int64))


def test_pattern_table_finds_every_run():
    rng = np.random.default_rng(3)
    keys = np.unique(rng.integers(0, 2**39, 3000).astype(np.uint64))
    keys = np.r_[np.uint64(0), keys]  # pattern 0 (no turn) is a real key
    run_lo = np.r_[0, np.cumsum(rng.integers(1, 9, keys.size))].astype(np.int64)
    table = X.pattern_table(keys, run_lo)
    assert table.shape[0] & (table.shape[0] - 1) == 0 and table.shape[0] >= 1.5 * keys.size
    for j in rng.permutation(keys.size)[:500]:
        assert X.lookup_run(table, keys[j]) == (run_lo[j], run_lo[j + 1])
    for tp in rng.integers(2**39, 2**40, 200).astype(np.uint64):
        assert X.lookup_run(table, tp) == (0, 0)


def test_over_ranges_cuts_the_range_over_threads_at_once():
    """The ranges cover [0, n) exactly once, run on distinct threads at the same time (each
    waits for the other), and an error in any range reaches the caller."""
    import threading

    seen, barrier = [], threading.Barrier(3, timeout=10)

    def fn(lo, hi):
        seen.append((lo, hi, threading.get_ident()))
        barrier.wait()  # returns only when all three ranges run at once

    T.over_ranges(fn, 10, 3)
    assert sorted(r[:2] for r in seen) == [(0, 3), (3, 6), (6, 10)]
    assert len({r[2] for r in seen}) == 3
    seen.clear()
    T.over_ranges(lambda lo, hi: seen.append((lo, hi)), 2, 8)  # never more threads than items
    assert sorted(seen) == [(0, 1), (1, 2)]
    T.over_ranges(lambda lo, hi: seen.append((lo, hi)), 0, 2)
    assert sorted(seen) == [(0, 1), (1, 2)]

    def fails(lo, hi):
        if lo:
            raise ValueError("second range")

    with pytest.raises(ValueError, match="second range"):
        T.over_ranges(fails, 4, 2)


def test_over_ranges_works_in_a_forked_child():
    """A child forked after the pool started gets its own threads (the parent's are gone)."""
    import multiprocessing as mp

    T.over_ranges(lambda lo, hi: None, 4, 2)  # the pool exists in this process
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        got = pool.apply_async(_ranges_in_child, (6, 2)).get(timeout=60)
    assert got == [(0, 3), (3, 6)]


def _ranges_in_child(n, threads):
    seen = []
    T.over_ranges(lambda lo, hi: seen.append((lo, hi)), n, threads)
    return sorted(seen)
