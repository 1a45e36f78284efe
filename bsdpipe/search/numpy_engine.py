"""The numpy engine: every route of a length held as arrays (cached per process), turn-pattern
groups found by searchsorted, Hamming distance by ``np.bitwise_count`` over uint64 words."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bsdpipe.core.errors import SchemaError, WarehouseError
from bsdpipe.search.query import MASK32, U64, n_words
from bsdpipe.search.stage import CACHE_LOCK, ROUTE_COLUMNS, ROUTE_TYPES, RoutesStage
from bsdpipe.store import integrity, layout

log = logging.getLogger(__name__)


#: rows per chunk of the full scan (x words x 8 bytes stays in L2) and queries per pass
SCAN_CHUNK = 16384  # measured best of 4K..64K (8K and 16K tie)
SCAN_QUERIES = 1  # measured: blocks of several queries per chunk were slower (see bench)


# -- numpy engine ---------------------------------------------------------------------------
@dataclass
class LengthArrays:
    """All routes of one length, rows in (start, path) order (row index = tie-break order).

    ``tp_perm`` lists the rows sorted by (tp, row) and ``tp_sorted`` their tps, so the rows
    with pattern t are ``tp_perm[lo:hi]`` for ``lo, hi = searchsorted(tp_sorted, t, left /
    right)``, in ascending (start, path) order (guaranteed: callers rely on it).
    """

    n: int
    start: np.ndarray          # uint32
    path: np.ndarray           # uint64
    words: np.ndarray          # (n_words(n), rows) uint64: d0[, d1[, d2]], C-contiguous
    tp_sorted: np.ndarray      # uint64, tp of rows in tp_perm order
    tp_perm: np.ndarray        # int32 (int64 if > 2^31 rows) row indices sorted by (tp, row)

    @property
    def rows(self) -> int:
        return len(self.start)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.start, self.path, self.tp_sorted, self.tp_perm,
                                      self.words))


ARRAYS_CACHE: dict[tuple[str, str, int], LengthArrays] = {}


def length_files(stage: RoutesStage, n: int, bucket: int | None = None) -> list[Path]:
    """The route files of one length (of its turn-pattern ``bucket`` only, if given), compared
    with the manifest's record first (those files only: the routes check at the stage's
    first open compared every route file's name and size)."""
    d = stage.length_dir(n)
    if bucket is None:
        integrity.check_read(d)
        files = layout.length_files(stage.root, n)
        want = stage.rows(n)
    else:
        files = layout.length_files(stage.root, n, bucket)
        integrity.check_read(*files)
        want = stage.bucket_rows(n, bucket)
    if want and not files:
        where = "" if bucket is None else f" in bucket {bucket}"
        raise WarehouseError(f"{d}: no Parquet files{where}, but the manifest records "
                             f"{want} routes of length {n}{where}; rebuild the city.")
    return files


def read_length_table(stage: RoutesStage, n: int):
    """All rows of one length as a pyarrow table (the files of every bucket, concatenated)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = length_files(stage, n)
    tables = []
    for f in files:
        try:
            t = pq.read_table(f, columns=list(ROUTE_COLUMNS), page_checksum_verification=integrity.read_checks())
        except Exception as e:  # noqa: BLE001
            raise integrity.damaged(f, f"unreadable route file: {e}", stage.version.path) from None
        bad = [f"{c}: {t.schema.field(c).type} (want {ROUTE_TYPES[c]})" for c in ROUTE_COLUMNS
               if str(t.schema.field(c).type) != ROUTE_TYPES[c]]
        if bad:
            raise SchemaError(f"{f}: column types do not match the routes contract: {bad}.")
        tables.append(t)
    if not tables:
        schema = pa.schema([(c, getattr(pa, ROUTE_TYPES[c])()) for c in ROUTE_COLUMNS])
        return schema.empty_table()
    table = pa.concat_tables(tables)
    if table.num_rows != stage.rows(n):
        raise WarehouseError(
            f"{stage.length_dir(n)}: {table.num_rows} routes in the files but the manifest "
            f"records {stage.rows(n)} (half-written or modified); rebuild the city.")
    return table


def load_length(stage: RoutesStage, n: int) -> LengthArrays:
    """The numpy arrays of one length, loaded once per process (cache keyed by version)."""
    stage.check_length(n)
    key = (str(stage.version.path), stage.written, n)
    with CACHE_LOCK:
        hit = ARRAYS_CACHE.get(key)
    if hit is not None:
        return hit
    table = read_length_table(stage, n)

    def col(name: str) -> np.ndarray:
        return table.column(name).combine_chunks().to_numpy(zero_copy_only=False)

    start, path, tp = col("start"), col("path"), col("tp")
    order = np.lexsort((path, start))
    start, path, tp = start[order], path[order], tp[order]
    w = n_words(n)
    words = []
    for i, c in enumerate(("d0", "d1", "d2")):
        a = col(c)
        if i < w:
            words.append(a[order])
        elif a.size and a.any():
            raise SchemaError(f"{stage.length_dir(n)}: {c} is non-zero for routes of length "
                              f"{n} (only {4 * n} descriptor bits exist); rebuild the routes.")
    if len(start) > 1:
        dup = (start[1:] == start[:-1]) & (path[1:] == path[:-1])
        if dup.any():
            raise SchemaError(f"{stage.length_dir(n)}: duplicate route keys (start, path); "
                              "rebuild the routes.")
    tp_perm = np.argsort(tp, kind="stable")
    W = np.empty((w, len(start)), dtype=U64)
    for j, a in enumerate(words):
        W[j] = a
    perm_type = np.int32 if len(start) < 2**31 else np.int64
    arr = LengthArrays(n, start, path, W, tp[tp_perm], tp_perm.astype(perm_type))
    log.debug("loaded %d routes of length %d (%.1f MB)", arr.rows, n, arr.nbytes / 1e6)
    with CACHE_LOCK:
        ARRAYS_CACHE[key] = arr
    return arr


def topk_rows(keys: np.ndarray, k: int) -> np.ndarray:
    """Sorted k smallest of unique uint64 keys along the last axis (fewer if fewer)."""
    if keys.shape[-1] > k:
        keys = np.partition(keys, k - 1, axis=-1)[..., :k]
    return np.sort(keys, axis=-1)


#: a turn-filtered group larger than this (queries x rows) goes through the chunked scan
DIRECT_MAX = 1 << 21


def numpy_turns(arr: LengthArrays, qw: np.ndarray, tps: np.ndarray, k: int
                 ) -> list[np.ndarray]:
    """Top-k keys (hamming << 32 | row) per query, each query restricted to its own tp.

    Queries are grouped by tp; a group's rows are the slice ``tp_perm[lo:hi]`` (ascending
    row indices, so the tie order is kept); all queries of a group are scored at once.
    """
    out: list[np.ndarray] = [np.empty(0, U64)] * len(tps)
    uniq, inverse = np.unique(tps, return_inverse=True)
    lo = np.searchsorted(arr.tp_sorted, uniq, side="left")
    hi = np.searchsorted(arr.tp_sorted, uniq, side="right")
    w = arr.words.shape[0]
    for g in np.flatnonzero(hi > lo):
        qi = np.flatnonzero(inverse == g)
        rows = arr.tp_perm[lo[g]:hi[g]]
        sub = arr.words[:, rows]
        if len(qi) * len(rows) > DIRECT_MAX:
            local = scan_words(sub, qw[qi], k)
            for q, kk in zip(qi, local):
                out[q] = (kk & ~MASK32) | rows[(kk & MASK32).astype(np.int64)].astype(U64)
            continue
        x = np.bitwise_xor(sub[None, :, :], qw[qi, :w, None])
        h = np.bitwise_count(x).sum(axis=1, dtype=np.uint8)
        keys = (h.astype(U64) << U64(32)) | rows.astype(U64)[None, :]
        top = topk_rows(keys, k)
        for r, q in enumerate(qi):
            out[q] = top[r]
    return out


def scan_words(words: np.ndarray, qw: np.ndarray, k: int, chunk: int | None = None,
                block: int | None = None) -> list[np.ndarray]:
    """Top-k keys (hamming << 32 | row) per query over all rows of ``words`` (w, N): a chunked
    scan with a running top-k, ``block`` queries per pass over each cache-sized chunk
    (xor, bitwise_count and the sum over words are one numpy call each per chunk).

    Rows come in index order, so a later row ties an earlier one only to lose: once a query
    holds k keys, only rows with hamming strictly below its k-th best are candidates.
    """
    chunk = chunk or SCAN_CHUNK
    block = block or SCAN_QUERIES
    w, nrows = words.shape
    nq = len(qw)
    out: list[np.ndarray] = []
    if nrows == 0:
        return [np.empty(0, U64) for _ in range(nq)]
    if block == 1:
        return [scan_one(words, qw[i, :w], k, chunk) for i in range(nq)]
    for b0 in range(0, nq, block):
        q = np.ascontiguousarray(qw[b0:b0 + block, :w])[:, :, None]
        nb = len(q)
        best = [np.empty(0, U64) for _ in range(nb)]
        thr = np.full((nb, 1), 255, dtype=np.uint8)  # candidates need hamming < thr (max 192)
        m0 = min(chunk, nrows)
        x = np.empty((nb, w, m0), dtype=U64)
        hw = np.empty((nb, w, m0), dtype=np.uint8)
        h = np.empty((nb, m0), dtype=np.uint8)
        for a in range(0, nrows, chunk):
            m = min(chunk, nrows - a)
            xs, hws, hs = x[:, :, :m], hw[:, :, :m], h[:, :m]
            np.bitwise_xor(words[None, :, a:a + m], q, out=xs)
            if w == 1:
                np.bitwise_count(xs[:, 0, :], out=hs)
            else:
                np.bitwise_count(xs, out=hws)
                np.add(hws[:, 0], hws[:, 1], out=hs)
                if w == 3:
                    np.add(hs, hws[:, 2], out=hs)
            if m > k:  # a query not yet holding k keys keeps only this chunk's k best (+ ties)
                for r in np.flatnonzero(thr[:, 0] == 255):
                    thr[r, 0] = int(np.partition(hs[r], k - 1)[k - 1]) + 1
            # once thresholds settle most chunks hold no candidate: one min() pass says so
            # (measured 6.6 -> 2.4 ms per full scan at length 40, London)
            if nb == 1:
                if hs[0].min() >= thr[0, 0]:
                    continue
                ci = np.flatnonzero(hs[0] < thr[0, 0])
                qi = np.zeros(ci.size, dtype=np.int64)
            else:
                if (hs.min(axis=1) >= thr[:, 0]).all():
                    continue
                qi, ci = np.nonzero(hs < thr)
            if qi.size == 0:
                continue
            cut = np.flatnonzero(np.diff(qi)) + 1
            for s, e in zip(np.r_[0, cut], np.r_[cut, qi.size]):
                r = int(qi[s])
                c = ci[s:e]
                keys = (hs[r, c].astype(U64) << U64(32)) | (c + a).astype(U64)
                merged = np.concatenate((best[r], keys))
                if merged.size > k:
                    merged = np.partition(merged, k - 1)[:k]
                best[r] = merged
                if merged.size == k:
                    thr[r, 0] = int(merged.max() >> U64(32))
        out.extend(np.sort(bk) for bk in best)
    return out


def scan_one(words: np.ndarray, q1: np.ndarray, k: int, chunk: int) -> np.ndarray:
    """:func:`scan_words` for one query with 2-D buffers (the default path)."""
    w, nrows = words.shape
    q = np.ascontiguousarray(q1[:w])[:, None]
    m0 = min(chunk, nrows)
    x = np.empty((w, m0), dtype=U64)
    hw = np.empty((w, m0), dtype=np.uint8)
    h = np.empty(m0, dtype=np.uint8)
    best = np.empty(0, U64)
    thr = 255  # candidates need hamming < thr (max is 192)
    for a in range(0, nrows, chunk):
        m = min(chunk, nrows - a)
        xs, hws, hs = x[:, :m], hw[:, :m], h[:m]
        np.bitwise_xor(words[:, a:a + m], q, out=xs)
        if w == 1:
            np.bitwise_count(xs[0], out=hs)
        else:
            np.bitwise_count(xs, out=hws)
            np.add(hws[0], hws[1], out=hs)
            if w == 3:
                np.add(hs, hws[2], out=hs)
        if best.size < k and m > k:  # keep only this chunk's k best (+ ties) to start
            thr = int(np.partition(hs, k - 1)[k - 1]) + 1
        if hs.min() >= thr:  # most chunks, once thr settles: one pass says "nothing here"
            continue
        c = np.flatnonzero(hs < thr)
        keys = (hs[c].astype(U64) << U64(32)) | (c + a).astype(U64)
        best = np.concatenate((best, keys))
        if best.size > k:
            best = np.partition(best, k - 1)[:k]
        if best.size == k:
            thr = int(best.max() >> U64(32))
    return np.sort(best)


def numpy_any(arr: LengthArrays, qw: np.ndarray, k: int, block: int | None = None
               ) -> list[np.ndarray]:
    """Top-k keys per query over every route of the length (no turn filter)."""
    if arr.rows == 0:
        return [np.empty(0, U64) for _ in range(len(qw))]
    return scan_words(arr.words, qw, k, block=block)
