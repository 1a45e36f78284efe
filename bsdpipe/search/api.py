"""The search API: ``search`` (one query) and ``search_batch`` (many), engines numpy and duckdb."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.errors import BsdpipeError, InputError
from bsdpipe.search.duckdb_engine import close_connection, duckdb_batch, duckdb_one
from bsdpipe.search.index import INDEX_GENERATION, load_index
from bsdpipe.search.index import clear_cache as clear_index
from bsdpipe.search.numpy_engine import ARRAYS_CACHE
from bsdpipe.search.onerun import run_query
from bsdpipe.search.query import (
    pack_descriptors,
    pack_turns,
    parse_descriptor,
    parse_turns,
    quick_query,
)
from bsdpipe.search.stage import (
    CACHE_LOCK,
    RESOLVED,
    STAGE_CACHE,
    RoutesStage,
    SearchResult,
    bucket_for,
    kernel_result,
    result_frame,
    routes_stage,
)
from bsdpipe.store import graph_io
from bsdpipe.store.warehouse import Version

ENGINES = ("numpy", "duckdb")


def clear_cache() -> None:
    """Drop the per-process caches (arrays, graph, DuckDB connection)."""
    clear_index()
    with CACHE_LOCK:
        ARRAYS_CACHE.clear()
        graph_io.clear_cache()
        STAGE_CACHE.clear()
        RESOLVED.clear()
        close_connection()


# -- public API -----------------------------------------------------------------------------
def _check_engine(engine: str) -> None:
    if engine not in ENGINES:
        raise InputError(f"search engine {engine!r} unknown; choose one of {list(ENGINES)}.")


def _check_k(k: Any) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 1:
        raise InputError(f"k = {k!r}: the number of routes to return must be an integer >= 1.")
    if int(k) > MAX_K:
        raise InputError(f"k = {k}: at most {MAX_K:,} routes can be returned; pass a smaller k.")
    return int(k)


#: largest k (a DuckDB LIMIT and numpy index must hold it; no city has this many routes)
MAX_K = 2**31 - 1
#: a k up to this is passed to the kernels as it is (their buffers hold k results)
_SMALL_K = 1 << 12
_U8, _BOOL = np.dtype(np.uint8), np.dtype(np.bool_)
#: BSDs that fit the 192-bit descriptor
_MAX_STEPS = 48


def _length_index(stage: RoutesStage, n: int) -> Any:
    """The index of length n of ``stage`` (``index.load_index``), kept in the stage's memo
    while no ``index.clear_cache`` has run since it was loaded."""
    memo = stage.memo.get(n)
    if memo is None or memo[0] != INDEX_GENERATION[0]:
        memo = stage.memo[n] = (INDEX_GENERATION[0], load_index(stage, n))
    return memo[1]


def _cap(k: int, ix: Any) -> int:
    """k capped by the routes there are (the kernels hold k results: a huge k must not
    allocate them)."""
    return min(k, max(1, ix.rows))


_interpreted = [0]


def answer_interpreted(calls: int) -> None:
    """The next ``calls`` numpy-engine calls of :func:`search` answer by numpy calls instead
    of the compiled kernels (same answers), a turn-filtered one from its pattern's bucket
    alone (``index.load_index(..., bucket)``, not cached): for a process that asks one
    question, such as ``bsdpipe search``, which then never starts numba's compiler (~0.2 s in
    a fresh process) nor reads the other buckets of the length (seconds at city scale),
    against microseconds to milliseconds for the query itself; the pattern's rows are found
    in the bucket file's (tp, start, path) order (``onerun.run_query``) without building the
    bucket's index."""
    _interpreted[0] = max(0, int(calls))


def search(version: Version | str | Path, descriptor: Any, turns: Any = None, k: int = 10,
           engine: str = "numpy") -> SearchResult:
    """Top-k routes whose length equals the query's, by Hamming distance; with ``turns`` only
    routes with the identical turn pattern. Ties: (hamming, start, path) ascending.

    Returns a :class:`SearchResult` (numpy columns; its polars frame is built when asked
    for, see ``search.result``). A turn-filtered numpy-engine query given as a 1-D uint8
    array of BSDs and a 1-D bool array of turns is packed by the kernel itself and answered through the length's index kept in the
    stage's memo: per call one ``stat``, two dict reads and one compiled call (the Python
    packing, argument conversion and numba's type dispatch cost about as much as the query
    did at city scale)."""
    if engine != "numpy":
        _check_engine(engine)
    if type(k) is not int or not 1 <= k <= MAX_K:
        k = _check_k(k)
    fast = engine == "numpy" and not _interpreted[0]
    if (fast and type(descriptor) is np.ndarray and type(turns) is np.ndarray
            and descriptor.ndim == 1 and turns.ndim == 1 and descriptor.dtype == _U8
            and turns.dtype == _BOOL and 1 < descriptor.shape[0] <= _MAX_STEPS
            and turns.shape[0] == descriptor.shape[0] - 1):
        # the common programmatic call (a uint8 array of BSDs, a bool array of turns): the
        # kernel packs the query itself; a BSD above 15 falls through to the parser's error
        n = descriptor.shape[0]
        try:
            stage = routes_stage(version)
            if n <= stage.max_len:
                ix = _length_index(stage, n)
                got = ix.query_bsd(descriptor, turns, k if k <= _SMALL_K else _cap(k, ix))
                if got is not None:
                    return kernel_result(stage, n, *got)
        except BsdpipeError:  # raised again below, after the query's own checks
            pass
    quick = quick_query(descriptor, turns)
    if quick is not None:  # arrays / lists of ints: packed without the token parser
        n, q, tp = quick
    else:
        bsd = parse_descriptor(descriptor)
        n = len(bsd)
        t = parse_turns(turns, n)
        q = pack_descriptors(bsd[None, :])[0]
        tp = None if t is None else int(pack_turns(t[None, :])[0])
    stage = routes_stage(version)
    if not 1 <= n <= stage.max_len:
        stage.check_length(n)
    if fast and tp is not None:  # one compiled kernel over the length's cached index
        ix = _length_index(stage, n)
        return kernel_result(stage, n, *ix.query_packed(
            q, np.uint64(tp), k if k <= _SMALL_K else _cap(k, ix)))
    compiled = True
    if engine == "duckdb":
        start, path, ham = duckdb_one(stage, n, q, tp, k)
    else:  # compiled kernels over the same rows (bsdpipe.search.index)
        bucket = None
        # the kernels hold k results: k is capped by the routes there are (a huge k must
        # not allocate them)
        kk = min(k, max(1, stage.rows(n)))
        got = None
        if _interpreted[0]:  # one query: of a turn-filtered one, read only its bucket
            _interpreted[0] -= 1
            compiled = False
            if tp is not None:  # its pattern's run in the bucket file, else the bucket's index
                got = run_query(stage, n, q, tp, kk)
                if stage.n_buckets(n) > 1:
                    bucket = bucket_for(tp, stage.n_buckets(n))
        start, path, ham = got if got is not None else load_index(stage, n, bucket).query(
            q, tp, kk, compiled)
    return result_frame(stage, n, start, path, ham, compiled)


@dataclass
class BatchResult:
    """Top-k of Q queries of one length: arrays (Q, k), padded where a query has fewer than k
    matches (``count`` per query; padding has hamming -1)."""

    length: int
    start: np.ndarray    # (Q, k) uint32
    path: np.ndarray     # (Q, k) uint64
    hamming: np.ndarray  # (Q, k) int32, -1 = no route
    count: np.ndarray    # (Q,) int32

    def __len__(self) -> int:
        return len(self.count)

    def to_polars(self) -> Any:
        """Long frame: query, rank, start, path, length, hamming (valid rows only)."""
        import polars as pl

        q, r = np.nonzero(self.hamming >= 0)
        return pl.DataFrame({
            "query": pl.Series(q.astype(np.int32)), "rank": pl.Series((r + 1).astype(np.int32)),
            "start": pl.Series(self.start[q, r]), "path": pl.Series(self.path[q, r]),
            "length": pl.Series(np.full(len(q), self.length, np.int32)),
            "hamming": pl.Series(self.hamming[q, r]),
        })

    def frame(self, version: Version | str | Path, i: int) -> SearchResult:
        """Query i as a full SearchResult (decoded node ids, end location)."""
        c = int(self.count[i])
        return result_frame(routes_stage(version), self.length, self.start[i, :c], self.path[i, :c],
                      self.hamming[i, :c])


def _parse_batch(descriptors: Any, turns: Any) -> tuple[np.ndarray, np.ndarray | None]:
    d = np.asarray(descriptors)
    if d.ndim != 2 or d.shape[1] == 0:
        raise InputError(f"descriptors: expected a (Q, n) array of BSDs, got shape {d.shape}.")
    if d.dtype.kind not in "ui" or (d.size and (d.min() < 0 or d.max() > 15)):
        raise InputError("descriptors: BSDs must be integers 0..15 (4 bits each).")
    d = d.astype(np.uint8)
    if turns is None:
        return d, None
    t = np.asarray(turns)
    if t.ndim != 2 or t.shape != (d.shape[0], d.shape[1] - 1):
        raise InputError(f"turns: expected shape (Q, n-1) = ({d.shape[0]}, {d.shape[1] - 1}) "
                         f"for descriptors of shape {d.shape}, got {t.shape}.")
    if t.dtype != bool and (t.dtype.kind not in "ui" or (t.size and not np.isin(t, (0, 1)).all())):
        raise InputError("turns: entries must be bools or 0/1.")
    return d, t.astype(bool)


def search_batch(version: Version | str | Path, descriptors: Any, turns: Any = None, k: int = 10,
                 engine: str = "numpy") -> BatchResult:
    """Many queries of one length n at once: descriptors (Q, n) uint8, turns (Q, n-1) bool or
    None (no turn filter for any). Row i of the result equals ``search(descriptors[i], ...)``."""
    _check_engine(engine)
    k = _check_k(k)
    d, t = _parse_batch(descriptors, turns)
    nq, n = d.shape
    stage = routes_stage(version)
    stage.check_length(n)
    qw = pack_descriptors(d)
    tps = None if t is None else pack_turns(t)
    start = np.zeros((nq, k), np.uint32)
    path = np.zeros((nq, k), np.uint64)
    ham = np.full((nq, k), -1, np.int32)
    count = np.zeros(nq, np.int32)
    if nq == 0:
        return BatchResult(n, start, path, ham, count)
    if engine == "duckdb":
        qid, s, p, h = duckdb_batch(stage, n, qw, tps, k)
        first = np.searchsorted(qid, np.arange(nq))
        rank = np.arange(len(qid)) - first[qid]
        start[qid, rank], path[qid, rank], ham[qid, rank] = s, p, h
        count[:] = np.bincount(qid, minlength=nq)
    else:
        start, path, ham, count = load_index(stage, n).query_batch(qw, tps, k)
    return BatchResult(n, start, path, ham, count)
