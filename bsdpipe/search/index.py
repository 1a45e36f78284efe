"""Compiled route index for the numpy engine: turn-filtered and full-scan top-k in one call.

Per length the routes are held as flat arrays in the files' own order (each bucket file is
sorted by (tp, start, path), so the rows of one turn pattern are one contiguous run of a
bucket): the descriptor columns ``d0``, ``d1``, ``d2`` (``fastscan.columns``: one array per
word a route of that length can use, ``d2`` uint32 up to n = 40, so 20 bytes a row at n = 40),
``start`` uint32, ``path`` uint64, and per bucket the sorted distinct turn patterns with the
offsets of their runs. A query is one call of a numba kernel:

- turn-filtered: ``bucket = splitmix64(tp) % n_buckets`` (as the writer), a binary search for
  ``tp`` among that bucket's patterns, then the tiled top-k of ``search.fastscan`` over the
  run (one serial kernel call, any run length);
- no turn filter: the rows are split into one block per thread (``core.threads.over_ranges``:
  Python threads over the ``nogil`` kernel; one block on one thread), each keeping its own
  top-k (``fastscan.scan_blocks``); the block results are merged. Threads start only for
  scans of at least ``PARALLEL_MIN_ROWS`` rows (below that, one thread). The distance pass reads only the descriptor columns; ``start``/``path`` are read
  for rows that tie or beat the k-th best.
- batches: turn-filtered queries run in parallel over chunks of queries; unfiltered ones in
  parallel over row blocks, every query of the batch scanning a block before the next.

The order is the project's total order (hamming, start, path) ascending, compared as a whole
key, so row order inside the arrays does not matter and no sort is needed at load time.
Results equal ``search.reference.python_search`` exactly (tests check it).

Per-call cost (measured with ``bsdpipe bench search``): the kernel call and the Python around
it are a few microseconds, independent of the number of rows; the run of a pattern is what
grows with the area.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.arrowcols import column_numpy
from bsdpipe.core.errors import SchemaError, WarehouseError
from bsdpipe.core.threads import over_ranges
from bsdpipe.search.tiles import TILE
from bsdpipe.store import integrity

# numba (and the kernels: ``search.indexkernels``, ``search.fastscan``) is imported on first
# compiled use, so a process that answers by numpy calls (``search.answer_interpreted``, what
# ``bsdpipe search`` does) never imports it (~0.5 s)
_KERNELS = ("hamming_row", "lookup_run")


def __getattr__(name: str):
    if name in _KERNELS:
        from bsdpipe.search import indexkernels

        return getattr(indexkernels, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _numba():
    import numba

    return numba


_turns_kernel: list[Any] = []


def _query_turns() -> Any:
    """``indexkernels.query_turns``, imported once (an import statement per query costs
    about as much as a tenth of the query)."""
    if not _turns_kernel:
        from bsdpipe.search.indexkernels import query_turns

        _turns_kernel.append(query_turns)
    return _turns_kernel[0]


def _turns_entry(ix: LengthIndex) -> Any:
    """The compiled build of ``indexkernels.query_turns`` for this index's column types, a
    query's words (3,) uint64 and ``tp`` uint64, its BSDs and turns as 1-D uint8 and bool
    arrays of any strides, ``k`` int64, the three output arrays; called without numba's type
    dispatch (which types all fourteen arguments on every call: ~0.4 us of a ~10 us query,
    measured on the 2-core test machine). ``Dispatcher.compile`` of the exact signature loads
    the build from numba's cache as a call would. Only :meth:`LengthIndex.query_packed` and
    :meth:`LengthIndex.query_bsd` call it, with arguments of those types."""
    numba = _numba()
    t = numba.types
    sig = tuple(numba.typeof(a) for a in (ix.d0, ix.d1, ix.d2, ix.table, ix.start, ix.path)) \
        + (t.Array(t.uint64, 1, "C"), t.uint64, t.Array(t.uint8, 1, "A"),
           t.Array(t.boolean, 1, "A"), t.int64, t.Array(t.uint32, 1, "C"),
           t.Array(t.uint64, 1, "C"), t.Array(t.int32, 1, "C"))
    return _query_turns().compile(sig)


#: the kernel's "no BSDs given" arguments (the query is its packed words)
_NO_BSD = np.empty(0, np.uint8)
_NO_TURNS = np.empty(0, np.bool_)
_NO_WORDS = np.zeros(3, np.uint64)
_ZERO = np.uint64(0)
_U32, _I32 = np.dtype(np.uint32), np.dtype(np.int32)

log = logging.getLogger(__name__)

_U64 = np.uint64
#: rows per block of an unfiltered batch (every query of the batch scans a block, 1.3 MB at
#: n = 40, before the next block); a single query's scan runs one block per thread
SCAN_BLOCK = 1 << 16


def pattern_table(keys: np.ndarray, run_lo: np.ndarray) -> np.ndarray:
    """(capacity, 3) uint64 slots (tp, lo, hi) of every pattern, linear probing from
    ``splitmix64(tp)``; capacity a power of two >= 1.5x the patterns (hi == 0: empty slot, as
    every run has hi >= 1). One slot is one lookup's first cache line.

    Filled with numpy in rounds (no compiled code at load): in round r every key not yet
    placed tries slot home + r; of the keys that find a slot free, the first per slot takes
    it. A key placed at home + r found home .. home + r - 1 taken, so a probe from home
    reaches it before any empty slot (keys are distinct patterns)."""
    from bsdpipe.stages.routes import splitmix64

    cap = 1 << max(4, int(np.ceil(np.log2(max(1, keys.size) * 1.5))))
    table = np.zeros((cap, 3), np.uint64)
    if keys.size:
        home = (splitmix64(keys) & np.uint64(cap - 1)).astype(np.int64)
        used = np.zeros(cap, bool)
        todo = np.arange(keys.size)
        r = 0
        while todo.size:
            slot = (home[todo] + r) & (cap - 1)
            free = ~used[slot]
            cand, cs = todo[free], slot[free]
            _, first = np.unique(cs, return_index=True)
            win, ws = cand[first], cs[first]
            table[ws, 0] = keys[win]
            table[ws, 1] = run_lo[win]
            table[ws, 2] = run_lo[win + 1]
            used[ws] = True
            todo = np.setdiff1d(todo, win, assume_unique=True)
            r += 1
    return table


#: a batch runs its queries in turn-pattern order from this size-biased mean run (rows)
SORT_MIN_RUN = TILE


#: row visits (rows x queries) from which a call runs on ``numba.get_num_threads()`` threads
PARALLEL_MIN_ROWS = 1 << 22
_PAR_TURNS_MIN_QUERIES = 1 << 14


def _par(work: int) -> bool:
    return work >= PARALLEL_MIN_ROWS and _numba().get_num_threads() > 1


_scan_kernels: list[Any] = []


def _scans() -> Any:
    """``fastscan.scan_blocks`` (the one-query scan over a range of row blocks), imported
    once."""
    if not _scan_kernels:
        from bsdpipe.search.fastscan import scan_blocks

        _scan_kernels.append(scan_blocks)
    return _scan_kernels[0]


def merge_topk(start: np.ndarray, path: np.ndarray, h: np.ndarray, r: np.ndarray, k: int
           ) -> tuple[np.ndarray, np.ndarray]:
    """Top-k of candidate rows (any order) by (hamming, start, path): (hamming, rows)."""
    if r.size == 0:
        return h.astype(np.int32), r
    o = np.lexsort((path[r], start[r], h))[:k]
    return h[o].astype(np.int32), r[o]


# -- index -----------------------------------------------------------------------------------
@dataclass
class LengthIndex:
    """Routes of one length as kernel inputs (see the module docstring)."""

    n: int
    d0: np.ndarray      # uint64 descriptor word 0 of each row
    d1: np.ndarray      # uint64 word 1 (empty when n <= 16)
    d2: np.ndarray      # word 2: uint32 for n <= 40, uint64 above (empty when n <= 32)
    start: np.ndarray   # uint32
    path: np.ndarray    # uint64
    keys: np.ndarray    # uint64: distinct tps, sorted within each bucket, buckets in order
    key_lo: np.ndarray  # int64[nb + 1]: bucket b's keys are keys[key_lo[b]:key_lo[b+1]]
    run_lo: np.ndarray  # int64[len(keys) + 1]: rows of keys[j] are run_lo[j]:run_lo[j+1]
    n_buckets: int
    table: np.ndarray | None = None  # pattern_table(keys, run_lo), built when None
    #: the turn-filtered kernel's compiled build for these columns (``_turns_entry``)
    _entry: Any = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.table is None:
            self.table = pattern_table(self.keys, self.run_lo)
        runs = np.diff(self.run_lo).astype(np.float64)
        #: rows of its pattern that a query for a random route's pattern scans, on average
        #: (the size-biased mean run): London 147, Vancouver 17,052 at n = 40
        self.query_run_rows = float(runs @ runs / runs.sum()) if runs.size else 0.0

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_entry"] = None  # a compiled entry point does not pickle: looked up again
        return state

    @property
    def rows(self) -> int:
        return int(self.start.shape[0])

    @property
    def cols(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.d0, self.d1, self.d2

    @property
    def n_words(self) -> int:
        """Descriptor words a route of this length uses (1..3)."""
        return (4 * self.n + 63) // 64

    @property
    def scan_bytes(self) -> int:
        """Bytes an unfiltered scan reads: the descriptor columns."""
        return int(self.d0.nbytes + self.d1.nbytes + self.d2.nbytes)

    def row_words(self, lo: int = 0, hi: int | None = None) -> np.ndarray:
        """(hi - lo, w) uint64 descriptor words of rows lo..hi (a copy, for peers and tools
        that take rows of words)."""
        hi = self.rows if hi is None else min(hi, self.rows)
        lo = min(lo, hi)
        return np.stack([c[lo:hi].astype(np.uint64) for c in self.cols[: self.n_words]], axis=1)

    @property
    def words(self) -> np.ndarray:
        """(rows, w) uint64 descriptor words (built on each access: see :meth:`row_words`)."""
        return self.row_words()

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.d0, self.d1, self.d2, self.start, self.path,
                                      self.keys, self.key_lo, self.run_lo, self.table))

    def run(self, tp: int) -> tuple[int, int]:
        """Rows [lo, hi) of turn pattern ``tp``."""
        lo, hi = _find_run_py(self, int(tp))
        return lo, hi

    # -- queries ---------------------------------------------------------------------------
    def query(self, q: np.ndarray, tp: int | None, k: int, compiled: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Top-k (start, path, hamming) of one query (q: 3 uint64 words, tp or None). With
        ``compiled=False`` the same answer from numpy calls (:meth:`query_numpy`)."""
        if not compiled:
            return self.query_numpy(q, tp, k)
        qq = np.ascontiguousarray(q, dtype=_U64)
        if tp is not None:
            if qq.shape != (3,):  # (the compiled build reads q[0..2] unchecked)
                qq = np.r_[qq.ravel(), np.zeros(3, _U64)][:3]
            return self.query_packed(qq, _U64(tp), int(k))
        h, r = self.scan(qq, k)
        return self.start[r], self.path[r], h

    def query_packed(self, q: np.ndarray, tp: np.uint64, k: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`query` of a turn-filtered query already in the kernel's types: ``q`` a
        C-contiguous (3,) uint64 array, ``tp`` a ``np.uint64``, ``k`` an int >= 1 (what
        ``search`` passes; nothing is converted or checked here)."""
        return self._turns_call(q, tp, _NO_BSD, _NO_TURNS, k)

    def query_bsd(self, bsd: np.ndarray, turns: np.ndarray, k: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """:meth:`query_packed` of a query given as its BSDs (1-D uint8 array of n = this
        index's length) and turn flags (1-D bool array of n - 1), packed by the kernel;
        None when a BSD is above 15 (the caller's parser then says what is wrong)."""
        return self._turns_call(_NO_WORDS, _ZERO, bsd, turns, k)

    def _turns_call(self, q: np.ndarray, tp: np.uint64, bsd: np.ndarray, turns: np.ndarray,
                    k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The compiled ``query_turns`` into fresh arrays of k: (start, path, hamming) cut to
        the count it answered, None when it refused the BSDs (-1)."""
        call = self._entry
        if call is None:
            call = self._entry = _turns_entry(self)
        s, p, h = np.empty(k, _U32), np.empty(k, _U64), np.empty(k, _I32)
        c = call(self.d0, self.d1, self.d2, self.table, self.start, self.path, q, tp, bsd,
                 turns, k, s, p, h)
        if c == k:
            return s, p, h
        return None if c < 0 else (s[:c], p[:c], h[:c])

    def query_numpy(self, q: np.ndarray, tp: int | None, k: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`query` by numpy calls, no compiled kernel: for a process that answers one
        query (starting numba's compiler costs ~0.2 s, the query microseconds to
        milliseconds). Same rows, same order: (hamming, start, path)."""
        qq = np.asarray(q, dtype=_U64)
        lo, hi = (0, self.rows) if tp is None else self.run(int(tp))
        h = np.zeros(hi - lo, np.uint8)  # at most 4 * 48 = 192 bits: uint8 holds it
        for j, c in enumerate(self.cols[: self.n_words]):
            h += np.bitwise_count(c[lo:hi] ^ qq[j].astype(c.dtype))
        if tp is not None:  # a run is in (start, path) order: (hamming, row) is the order
            o = np.argsort(h, kind="stable")[:k]
            rows = lo + o
        else:
            kth = np.partition(h, min(k, h.size) - 1)[min(k, h.size) - 1] if h.size else 0
            c = np.flatnonzero(h <= kth)
            rows = c[np.lexsort((self.path[c], self.start[c], h[c]))][:k]
            o = rows
        return self.start[rows], self.path[rows], h[o].astype(np.int32)

    def scan(self, q: np.ndarray, k: int, block: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Unfiltered top-k: (hamming int32, rows) by the total order. Without ``block``, one
        block of rows per thread the scan runs on (one running threshold per thread)."""
        rows = self.rows
        par = _par(rows)
        if not block:
            block = -(-max(1, rows) // (_numba().get_num_threads() if par else 1))
        nblocks = max(1, -(-rows // block))
        oh = np.empty((nblocks, k), np.int64)
        orr = np.empty((nblocks, k), np.int64)
        cnt = np.zeros(nblocks, np.int64)
        if rows:
            scan = _scans()
            over_ranges(lambda b0, b1: scan(
                self.d0, self.d1, self.d2, self.start, self.path, q, k, block, b0, b1, oh, orr,
                cnt), nblocks, _numba().get_num_threads() if par else 1)
        if nblocks == 1:  # one block's top-k is already in the total order: nothing to merge
            c = int(cnt[0])
            return oh[0, :c].astype(np.int32), orr[0, :c]
        mask = np.arange(k)[None, :] < cnt[:, None]
        return merge_topk(self.start, self.path, oh[mask], orr[mask], k)

    def query_batch(self, qs: np.ndarray, tps: np.ndarray | None, k: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(start (Q, k), path (Q, k), hamming (Q, k) with -1 padding, count (Q,))."""
        qs = np.ascontiguousarray(qs, dtype=_U64)
        nq = qs.shape[0]
        start = np.zeros((nq, k), np.uint32)
        path = np.zeros((nq, k), np.uint64)
        ham = np.full((nq, k), -1, np.int32)
        if nq == 0 or self.rows == 0:
            return start, path, ham, np.zeros(nq, np.int32)
        if tps is not None:
            oh = np.empty((nq, k), np.int64)
            orr = np.zeros((nq, k), np.int64)
            cnt = np.zeros(nq, np.int64)
            from bsdpipe.search.indexkernels import TURNS_CHUNK, batch_turns

            par = _numba().get_num_threads() > 1 and nq >= _PAR_TURNS_MIN_QUERIES
            tps = np.ascontiguousarray(tps, _U64)
            # in pattern order when a query's run spans tiles (its reuse from cache pays for
            # the sort: Vancouver 2.3x the queries/s); else as given (London: the sort cost
            # ~15% of the batch)
            order = (np.argsort(tps, kind="stable") if self.query_run_rows >= SORT_MIN_RUN
                     else np.arange(nq, dtype=np.int64))
            over_ranges(lambda c0, c1: batch_turns(
                self.d0, self.d1, self.d2, self.table, qs, tps, order, k, c0, c1, oh, orr, cnt),
                -(-nq // TURNS_CHUNK), _numba().get_num_threads() if par else 1, grain=1)
            valid = np.arange(k)[None, :] < cnt[:, None]
            start[valid] = self.start[orr[valid]]
            path[valid] = self.path[orr[valid]]
            ham[valid] = oh[valid]
            return start, path, ham, cnt.astype(np.int32)
        nblocks = max(1, -(-self.rows // SCAN_BLOCK))
        oh = np.empty((nblocks, nq, k), np.int64)
        orr = np.empty((nblocks, nq, k), np.int64)
        cnt = np.zeros((nblocks, nq), np.int64)
        from bsdpipe.search.fastscan import scan_blocks_batch

        over_ranges(lambda b0, b1: scan_blocks_batch(
            self.d0, self.d1, self.d2, self.start, self.path, qs, k, SCAN_BLOCK, b0, b1, oh, orr,
            cnt), nblocks, _numba().get_num_threads() if _par(self.rows * nq) else 1, grain=1)
        counts = np.zeros(nq, np.int32)
        for i in range(nq):
            m = np.arange(k)[None, :] < cnt[:, i, None]
            h, r = merge_topk(self.start, self.path, oh[:, i][m], orr[:, i][m], k)
            c = len(r)
            start[i, :c], path[i, :c], ham[i, :c], counts[i] = self.start[r], self.path[r], h, c
        return start, path, ham, counts


def _find_run_py(ix: LengthIndex, tp: int) -> tuple[int, int]:
    from bsdpipe.stages.routes import bucket_of

    b = bucket_of(tp, ix.n_buckets) if ix.n_buckets > 1 else 0
    a, e = int(ix.key_lo[b]), int(ix.key_lo[b + 1])
    j = a + int(np.searchsorted(ix.keys[a:e], np.uint64(tp)))
    if j < e and int(ix.keys[j]) == tp:
        return int(ix.run_lo[j]), int(ix.run_lo[j + 1])
    return 0, 0


def _tp_start_path_sorted(tp: np.ndarray, start: np.ndarray, path: np.ndarray) -> bool:
    if tp.size < 2:
        return True
    up = tp[1:] > tp[:-1]
    same = tp[1:] == tp[:-1]
    ok = up | (same & ((start[1:] > start[:-1])
                       | ((start[1:] == start[:-1]) & (path[1:] > path[:-1]))))
    return bool(ok.all())


def build_index(n: int, n_buckets: int, bucket_tables: list[tuple[int, Any]]) -> LengthIndex:
    """A LengthIndex from (bucket, pyarrow table) pairs (columns start, path, tp, d0..d2).

    Rows of a bucket are put in (tp, start, path) order (the files' own order; sorted here when
    a bucket is not, e.g. several files per bucket), so each pattern's rows are one run in
    (start, path) order: the turn-filtered kernel breaks ties by row index."""
    by_bucket: dict[int, list[Any]] = {}
    for b, t in bucket_tables:
        by_bucket.setdefault(int(b), []).append(t)
    counts = {b: sum(t.num_rows for t in tabs) for b, tabs in by_bucket.items()}
    return fill_index(n, n_buckets, counts, lambda b: by_bucket.get(b, []))


def fill_index(n: int, n_buckets: int, counts: dict[int, int], read) -> LengthIndex:
    """A LengthIndex whose arrays are allocated once from the rows per bucket (``counts``) and
    filled one bucket at a time: ``read(b)`` returns bucket b's tables, which are dropped
    before the next bucket is read (loading holds the index plus one bucket)."""
    from bsdpipe.stages.routes import bucket_of

    w = (4 * n + 63) // 64
    total = int(sum(counts.values()))
    d2_type = np.uint32 if 4 * n <= 160 else np.uint64  # n <= 40: word 2 holds <= 32 bits
    dcols = [np.empty(total if j < w else 0, d2_type if j == 2 else np.uint64)
             for j in range(3)]
    start = np.empty(total, np.uint32)
    path = np.empty(total, np.uint64)
    keys_parts, run_parts = [], []
    key_lo = np.zeros(n_buckets + 1, np.int64)
    pos = 0
    for b in range(n_buckets):
        m = int(counts.get(b, 0))
        if m:
            tabs = read(b)
            got_rows = sum(t.num_rows for t in tabs)
            if got_rows != m:
                raise SchemaError(f"routes of length {n}, bucket {b}: {got_rows} rows read, "
                                  f"{m} expected; rebuild the routes.")
            cols = {c: np.concatenate([column_numpy(t.column(c)) for t in tabs])
                    for c in ("start", "path", "tp", "d0", "d1", "d2")[: 3 + w]}
            del tabs
            tp = cols["tp"]
            if not _tp_start_path_sorted(tp, cols["start"], cols["path"]):
                o = np.lexsort((cols["path"], cols["start"], tp))
                cols = {c: a[o] for c, a in cols.items()}
                tp = cols["tp"]
            if n_buckets > 1:
                got = bucket_of(tp[:: max(1, m // 64)], n_buckets)
                if (got != b).any():
                    raise SchemaError(f"routes of length {n}: rows in bucket {b} whose turn "
                                      "pattern hashes to another bucket; rebuild the routes.")
            sl = slice(pos, pos + m)
            start[sl], path[sl] = cols["start"], cols["path"]
            if w > 2 and d2_type == np.uint32 and (cols["d2"] >> np.uint64(32)).any():
                raise SchemaError(f"routes of length {n}, bucket {b}: descriptor bits beyond "
                                  f"step {n} (d2 >= 2^32); rebuild the routes.")
            for j in range(w):
                dcols[j][sl] = cols[f"d{j}"]
            cut = np.flatnonzero(tp[1:] != tp[:-1]) + 1
            heads = np.r_[0, cut]
            keys_parts.append(tp[heads])
            run_parts.append(heads + pos)
            pos += m
            del cols, tp
        key_lo[b + 1] = key_lo[b] + (len(keys_parts[-1]) if m else 0)
    keys = np.concatenate(keys_parts) if keys_parts else np.empty(0, np.uint64)
    run_lo = np.r_[np.concatenate(run_parts) if run_parts else np.empty(0, np.int64),
                   pos].astype(np.int64)
    return LengthIndex(n, *dcols, start, path, keys.astype(np.uint64), key_lo, run_lo,
                       int(n_buckets))


# -- loading from a routes stage ----------------------------------------------------------------
_cache: dict[tuple[str, str, int], LengthIndex] = {}
_lock = threading.Lock()


def _bucket_of_file(f: Path) -> int:
    name = f.parent.name
    if not name.startswith("bucket="):
        raise WarehouseError(f"{f}: route file outside a bucket=BB folder; rebuild the routes.")
    return int(name.split("=", 1)[1])


def load_index(stage: Any, n: int, bucket: int | None = None) -> LengthIndex:
    """The LengthIndex of length n of a ``search.RoutesStage``, loaded once per process.

    With ``bucket``, an index of that turn-pattern bucket's rows only (1 of the length's
    ``n_buckets`` buckets: every pattern of the bucket answers as in the whole index), not
    cached: for the one turn-filtered query of a one-shot process."""
    key = (str(stage.version.path), stage.written, int(n))
    hit = _cache.get(key)  # (a dict read needs no lock; the imports below are not free)
    if hit is not None:
        return hit
    import pyarrow as pa
    import pyarrow.parquet as pq

    from bsdpipe.search.numpy_engine import length_files
    from bsdpipe.search.stage import ROUTE_COLUMNS, open_route_file

    files = length_files(stage, n, bucket)
    w = (4 * n + 63) // 64
    cols = list(ROUTE_COLUMNS[: 3 + w])
    by_bucket: dict[int, list[Path]] = {}
    counts: dict[int, int] = {}
    for f in files:  # row counts from the footers; the rows are read one bucket at a time
        meta = open_route_file(stage, f, cols)
        b = _bucket_of_file(f)
        by_bucket.setdefault(b, []).append(f)
        counts[b] = counts.get(b, 0) + meta.metadata.num_rows
    rows = sum(counts.values())
    want = stage.rows(n) if bucket is None else stage.bucket_rows(n, bucket)
    if want is not None and rows != want:
        where = "" if bucket is None else f" of bucket {bucket}"
        raise WarehouseError(f"{stage.length_dir(n)}: {rows} routes in the files{where} but "
                             f"the manifest records {want}; rebuild the city.")

    def read(b: int) -> list[Any]:
        out = []
        for f in by_bucket[b]:
            try:
                out.append(pq.ParquetFile(  # not read_table: no pyarrow.dataset import
                    f, page_checksum_verification=integrity.read_checks()).read(columns=cols))
            except (OSError, ValueError) as e:
                raise integrity.damaged(f, f"unreadable route file: {e}",
                                        stage.version.path) from None
        return out

    ix = fill_index(n, stage.n_buckets(n), counts, read)
    pa.default_memory_pool().release_unused()  # the Parquet buffers: not held by the index
    log.debug("index of length %d: %d routes, %.1f MB", n, ix.rows, ix.nbytes / 1e6)
    if bucket is None:
        with _lock:
            _cache[key] = ix
    return ix


#: counts :func:`clear_cache` calls: an index kept elsewhere (``search`` keeps each in its
#: ``RoutesStage.memo``) is used while the count it was loaded at is current
INDEX_GENERATION = [0]


def clear_cache() -> None:
    with _lock:
        _cache.clear()
        INDEX_GENERATION[0] += 1


def set_threads(n: int | None) -> int:
    """Threads of the parallel kernels (default: all cores numba sees); returns the number."""
    numba = _numba()
    n = n or int(os.environ.get("BSDPIPE_SEARCH_THREADS", numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(max(1, min(n, numba.config.NUMBA_NUM_THREADS)))
    return numba.get_num_threads()
