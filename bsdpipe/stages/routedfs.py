"""Compiled kernels of the route builders (``bsdpipe.stages.passes``, ``passtasks``,
``incremental``): the depth-first route search that counts or writes route rows
(start, path, tp, d0, d1, d2 as six uint64) by (length, fine bucket), and the sort of one
partition's rows by (tp, start, path).

Fine bucket = the low ``FINE_BITS`` bits of ``splitmix64(tp)``, bit-reversed, so that the
rows of any bucket ``splitmix64(tp) % n_buckets`` (n_buckets a power of two <= 4096) are ONE
contiguous range of fine buckets (``fine_range``)."""

from __future__ import annotations

import numpy as np
from numba import njit

FINE_BITS = 12
FINE = 1 << FINE_BITS  # fine buckets per length; n_buckets must divide it
ROW_WORDS = 6  # route row: start, path, tp, d0, d1, d2 as uint64 (48 bytes)
ROW_BYTES = 8 * ROW_WORDS
_REV = np.array([int(format(i, f"0{FINE_BITS}b")[::-1], 2) for i in range(FINE)], np.int64)


@njit(inline="always")
def mix64(x):
    """splitmix64's finaliser of a uint64 (the bucket hash)."""
    z = x + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@njit(inline="always")
def fine_of(tp):
    """Bit-reversed low FINE_BITS of splitmix64(tp)."""
    return _REV[mix64(tp) & np.uint64(FINE - 1)]


@njit(cache=True, nogil=True)
def dfs(indptr, dst, turn, loc, bsd, visited, s, m, mode, counts, pos, rows, fine_counts,
        stats, sel):
    """All routes of 1..m nodes from start node s, depth first.

    mode 0: counts[len-1] += 1 per route. mode 1: fine_counts[len-1, fine] += 1.
    mode 2: write the row (s, path, tp, d0, d1, d2) at position pos[len-1, fine] (then += 1)
    of ``rows`` (R, 6). Every mode keeps the largest radix of a route in stats[0]. mode 3: as
    mode 2 at pos[0, k] for the routes with k = sel[len-1, fine] >= 0 (the others skipped).
    Returns 0, or 1 when a route key would overflow uint64 (product of out-degrees)."""
    U1 = np.uint64(1)
    st_node = np.empty(m, np.int64)
    st_c = np.empty(m, np.int64)
    st_path = np.empty(m, np.uint64)
    st_radix = np.empty(m, np.uint64)
    st_ovf = np.zeros(m, np.bool_)
    st_tp = np.empty(m, np.uint64)
    st_d = np.zeros((m, 3), np.uint64)
    umax = np.uint64(0xFFFFFFFFFFFFFFFF)
    st_node[0] = s
    st_c[0] = 0
    st_path[0] = 0
    st_radix[0] = 1
    st_ovf[0] = False
    st_tp[0] = 0
    st_d[0, 0] = np.uint64(bsd[s])
    st_d[0, 1] = 0
    st_d[0, 2] = 0
    visited[loc[s]] = True
    d = 0
    # the route of length 1
    if mode == 0:
        counts[0] += 1
    else:
        f = fine_of(np.uint64(0))
        if mode == 1:
            fine_counts[0, f] += 1
        else:
            cj = f if mode == 2 else np.int64(sel[0, f])
            if cj >= 0:
                p = pos[0, cj]
                rows[p, 0] = s
                rows[p, 1] = 0
                rows[p, 2] = 0
                rows[p, 3] = st_d[0, 0]
                rows[p, 4] = 0
                rows[p, 5] = 0
                pos[0, cj] = p + 1
    while d >= 0:
        v = st_node[d]
        lo = indptr[v]
        deg = indptr[v + 1] - lo
        c = st_c[d]
        if d + 1 >= m or c >= deg:
            visited[loc[v]] = False
            d -= 1
            continue
        st_c[d] = c + 1
        e = lo + c
        w = dst[e]
        if visited[loc[w]]:
            continue
        if st_ovf[d]:
            for i in range(d + 1):
                visited[loc[st_node[i]]] = False
            return 1
        r = st_radix[d]
        ud = np.uint64(deg)
        nd = d + 1
        st_node[nd] = w
        st_c[nd] = 0
        st_path[nd] = st_path[d] + np.uint64(c) * r
        st_ovf[nd] = r > umax // ud
        st_radix[nd] = r * ud
        tp = st_tp[d]
        if turn[e]:
            tp |= U1 << np.uint64(d)
        st_tp[nd] = tp
        st_d[nd, 0] = st_d[d, 0]
        st_d[nd, 1] = st_d[d, 1]
        st_d[nd, 2] = st_d[d, 2]
        st_d[nd, nd // 16] |= np.uint64(bsd[w]) << np.uint64(4 * (nd % 16))
        visited[loc[w]] = True
        d = nd
        if mode == 0:
            counts[nd] += 1
        else:
            f = fine_of(tp)
            if mode == 1:
                fine_counts[nd, f] += 1
            else:
                if mode == 2:
                    ci = nd
                    cj = f
                else:
                    ci = 0
                    cj = np.int64(sel[nd, f])
                if cj >= 0:
                    p = pos[ci, cj]
                    rows[p, 0] = s
                    rows[p, 1] = st_path[nd]
                    rows[p, 2] = tp
                    rows[p, 3] = st_d[nd, 0]
                    rows[p, 4] = st_d[nd, 1]
                    rows[p, 5] = st_d[nd, 2]
                    pos[ci, cj] = p + 1
        rr = umax if st_ovf[nd] else st_radix[nd]
        if rr > stats[0]:
            stats[0] = rr
    return 0




@njit(cache=True, nogil=True)
def _composite(rows, sb):
    """(tp << sb) | start per row of ``rows`` (R, 6)."""
    n = rows.shape[0]
    key = np.empty(n, np.uint64)
    s = np.uint64(sb)
    for i in range(n):
        key[i] = (rows[i, 2] << s) | rows[i, 0]
    return key


@njit(cache=True, nogil=True)
def _ties_and_gather(rows, key, order, start, path, tp, d0, d1, d2):
    """``order`` sorts ``key``; put each run of equal keys in path order (start and tp are
    equal there, (start, path) is unique: the order is then by (tp, start, path)) and gather
    the six columns in that order."""
    n = order.shape[0]
    i = 0
    while i < n:
        k = key[order[i]]
        j = i + 1
        while j < n and key[order[j]] == k:
            j += 1
        if j - i > 32:
            sub = order[i:j].copy()
            p = np.empty(j - i, np.uint64)
            for a in range(j - i):
                p[a] = rows[sub[a], 1]
            o = np.argsort(p)
            for a in range(j - i):
                order[i + a] = sub[o[a]]
        elif j - i > 1:
            for a in range(i + 1, j):
                oa = order[a]
                pa_ = rows[oa, 1]
                b = a - 1
                while b >= i and rows[order[b], 1] > pa_:
                    order[b + 1] = order[b]
                    b -= 1
                order[b + 1] = oa
        i = j
    for i in range(n):
        o = order[i]
        start[i] = np.uint32(rows[o, 0])
        path[i] = rows[o, 1]
        tp[i] = rows[o, 2]
        d0[i] = rows[o, 3]
        d1[i] = rows[o, 4]
        d2[i] = rows[o, 5]


def sorted_columns(rows: np.ndarray, length: int) -> list[np.ndarray]:
    """The six columns of scratch rows (R, 6), in (tp, start, path) order."""
    n = rows.shape[0]
    cols = [np.empty(n, np.uint32)] + [np.empty(n, np.uint64) for _ in range(5)]
    if n == 0:
        return cols
    sb = max(1, int(rows[:, 0].max()).bit_length())
    if length - 1 + sb <= 64:  # tp has length - 1 bits: (tp, start) fits one uint64
        key = _composite(rows, sb)
        order = np.argsort(key)  # not stable; ties are put in path order next
    else:
        order = np.lexsort((rows[:, 1], rows[:, 0], rows[:, 2]))
        key = np.empty(n, np.uint64)
        key[order] = np.arange(n, dtype=np.uint64)  # the rank: all distinct, no runs to fix
    _ties_and_gather(rows, key, order.astype(np.int64), *cols)
    return cols


@njit(cache=True, nogil=True)
def range_pass(indptr, dst, turn, loc, bsd, n_loc, lo, hi, m, mode, fine_counts, pos, rows,
               stats, sel):
    """``dfs`` from every start node in [lo, hi); returns the first start node whose route
    key overflows, or -1."""
    visited = np.zeros(n_loc, np.bool_)
    counts = np.zeros(m, np.int64)
    for s in range(lo, hi):
        if dfs(indptr, dst, turn, loc, bsd, visited, s, m, mode, counts, pos, rows,
               fine_counts, stats, sel):
            return s
    return -1


@njit(cache=True, nogil=True)
def list_pass(indptr, dst, turn, loc, bsd, n_loc, starts, lo, hi, m, mode, fine_counts, pos,
              rows, stats, sel):
    """``dfs`` from the start nodes ``starts[lo:hi]`` (any ids, in that order); returns the
    first start node whose route key overflows, or -1."""
    visited = np.zeros(n_loc, np.bool_)
    counts = np.zeros(m, np.int64)
    for i in range(lo, hi):
        s = starts[i]
        if dfs(indptr, dst, turn, loc, bsd, visited, s, m, mode, counts, pos, rows,
               fine_counts, stats, sel):
            return s
    return -1


def _bit_reverse(x: int, bits: int) -> int:
    return int(format(x, f"0{bits}b")[::-1], 2) if bits else 0


def fine_range(bucket: int, n_buckets: int) -> tuple[int, int]:
    """Fine-bucket range [a, b) holding bucket ``bucket`` of ``n_buckets`` (a power of two)."""
    j = n_buckets.bit_length() - 1
    r = _bit_reverse(bucket, j)
    width = 1 << (FINE_BITS - j)
    return r * width, (r + 1) * width
