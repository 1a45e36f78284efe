"""Candidate search: the top-k routes of the query's length by Hamming distance of the packed
BSD descriptors, optionally restricted to the identical turn pattern (the paper's "closest
route").

Two engines give identical answers (same rows, same order, ties included):

- ``numpy``: per length, the Parquet files of ``routes/length=NN/`` are loaded once per
  process into arrays held in (start, path) order, with a permutation sorted by turn pattern
  so a turn-filtered query is a ``searchsorted`` slice; distances are ``np.bitwise_count`` of
  ``xor`` over only the descriptor words a route of that length can use (d0 for n <= 16,
  d0-d1 for n <= 32). The scan without a turn filter runs in cache-sized chunks with a running
  top-k; a chunk whose minimum distance cannot enter the top-k costs one ``min()`` pass.
  ``search_batch`` groups turn-filtered queries by pattern (one distance matrix per group).
- ``duckdb``: one connection per process (Parquet metadata cache on); the SQL in
  ``sql/search/*.sql`` with every value bound as a parameter, including the file glob of the
  length (``read_parquet($glob, hive_partitioning = true)``: a ``CREATE VIEW`` cannot take
  bound parameters in DuckDB 2.0, so views would need the path formatted into SQL). A
  turn-filtered query reads one hive partition (``WHERE length = $length AND bucket =
  $bucket`` with ``bucket = routes.bucket_of(tp, n_buckets)``) and, inside it, only the row
  groups whose tp statistics can hold the pattern (check with :func:`explain`). Batches
  register the queries as a table and join (``min_by(.., k)`` per query).

Measured choices (London, see ``bsdpipe bench search``): the full scan runs one query per
pass over 16K-row chunks (``SCAN_QUERIES = 1``); passes of several queries per chunk
(``SCAN_QUERIES > 1``, kept and tested) were slower with numpy's per-call costs. Result rows are decoded from route keys with a small Python-int loop (k
rows), 3.5x faster than numpy calls on arrays of k elements.

Total order for ties: ``(hamming, start, path)`` ascending. A result is a polars frame
with columns rank, start, path, length, hamming, node_ids (list[int32]), end_node, lon, lat
(the end location of the route, where the camera is now).
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError, SchemaError, WarehouseError
from bsdpipe.core.resources import load_sql, sql_path  # noqa: F401
from bsdpipe.stages import routes
from bsdpipe.store import graph_io, layout
from bsdpipe.store.graph_io import GraphArrays, decode_batch, load_graph_arrays
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

ENGINES = ("numpy", "duckdb")
ROUTE_COLUMNS = ("start", "path", "tp", "d0", "d1", "d2")
_ROUTE_TYPES = {"start": "uint32", "path": "uint64", "tp": "uint64",
                "d0": "uint64", "d1": "uint64", "d2": "uint64"}
_BSD_TOKEN = re.compile(r"^[01]{4}$")
_U64 = np.uint64
_MASK32 = np.uint64(0xFFFFFFFF)

#: rows per chunk of the full scan (x words x 8 bytes stays in L2) and queries per pass
SCAN_CHUNK = 16384  # measured best of 4K..64K (8K and 16K tie)
SCAN_QUERIES = 1  # measured: blocks of several queries per chunk were slower (see bench)

SearchResult = pl.DataFrame  # rank, start, path, length, hamming, node_ids, end_node, lon, lat


# -- query parsing and packing ------------------------------------------------------------
def parse_descriptor(descriptor: Any) -> np.ndarray:
    """A query descriptor -> uint8 array of n BSDs (0..15).

    Accepts ``"0000,0101,..."`` (comma separated 4-character FBLR tokens of 0/1), a sequence
    of such tokens, or a sequence/array of ints 0..15.
    """
    if isinstance(descriptor, str):
        tokens: Sequence[Any] = [t.strip() for t in descriptor.split(",")]
    elif isinstance(descriptor, np.ndarray):
        tokens = descriptor.ravel().tolist() if descriptor.ndim <= 1 else None  # type: ignore
        if tokens is None:
            raise InputError(f"query descriptor: expected one sequence of BSDs, got an array "
                             f"of shape {descriptor.shape}; use search_batch for many queries.")
    else:
        try:
            tokens = list(descriptor)
        except TypeError:
            raise InputError(f"query descriptor: expected BSDs like '0000,0101' or ints 0..15, "
                             f"got {type(descriptor).__name__}.") from None
    if len(tokens) == 0:
        raise InputError("query descriptor is empty: give at least one BSD, e.g. '0101'.")
    out = np.empty(len(tokens), np.uint8)
    for i, t in enumerate(tokens):
        if isinstance(t, str):
            if not _BSD_TOKEN.match(t):
                raise InputError(
                    f"query descriptor: BSD token {i + 1} is {t!r}; each BSD is 4 characters "
                    "of 0/1 in FBLR order (front junction, back junction, left gap, right gap), "
                    "e.g. '0101'.")
            out[i] = int(t, 2)
        elif isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, np.integer)):
            raise InputError(f"query descriptor: BSD {i + 1} is {t!r}; expected an int 0..15 "
                             "or a 4-character string of 0/1 like '0101'.")
        elif not 0 <= int(t) <= 15:
            raise InputError(f"query descriptor: BSD {i + 1} is {int(t)}; a BSD is 4 bits, "
                             "so 0..15.")
        else:
            out[i] = int(t)
    return out


def parse_turns(turns: Any, n: int) -> np.ndarray | None:
    """A turn pattern for a query of n BSDs -> bool array of n-1 (or None: no turn filter).

    Accepts ``"0100"`` (one character 0/1 per step), or a sequence of bools / 0 / 1.
    """
    if turns is None:
        return None
    if isinstance(turns, str):
        bad = sorted(set(turns) - {"0", "1"})
        if bad:
            raise InputError(f"turn pattern {turns!r}: characters {bad} are not 0/1; write one "
                             "0 (no turn) or 1 (turn) per step between BSDs, e.g. '0100'.")
        vals = [c == "1" for c in turns]
    else:
        try:
            raw = list(np.asarray(turns).ravel()) if isinstance(turns, np.ndarray) else list(turns)
        except TypeError:
            raise InputError(f"turn pattern: expected a string of 0/1 or a sequence of bools, "
                             f"got {type(turns).__name__}.") from None
        vals = []
        for i, t in enumerate(raw):
            if isinstance(t, (bool, np.bool_)) or (isinstance(t, (int, np.integer)) and int(t) in (0, 1)):
                vals.append(bool(t))
            else:
                raise InputError(f"turn pattern: entry {i + 1} is {t!r}; expected 0/1 or a bool.")
    if len(vals) != n - 1:
        raise InputError(
            f"turn pattern has {len(vals)} entries but the query has {n} BSDs: it needs n-1 = "
            f"{n - 1} (one per step between consecutive BSDs)."
        )
    return np.asarray(vals, dtype=bool)


def n_words(n: int) -> int:
    """Descriptor words (uint64) a route of n steps can use: 4 bits per step."""
    return (4 * n + 63) // 64


def pack_descriptors(bsd: np.ndarray) -> np.ndarray:
    """(Q, n) uint8 BSDs -> (Q, 3) uint64 words d0, d1, d2 (``routes.pack``'s layout)."""
    bsd = np.asarray(bsd, dtype=np.uint8)
    if bsd.shape[1] > 48:
        raise InputError(f"query descriptor of {bsd.shape[1]} BSDs: at most 48 fit the "
                         "192-bit descriptor.")
    return np.stack(routes.pack(bsd), axis=1)


def pack_turns(turns: np.ndarray) -> np.ndarray:
    """(Q, n-1) bool -> (Q,) uint64 turn patterns (``routes.turn_pattern``'s layout)."""
    t = np.asarray(turns, dtype=bool)
    if t.shape[1] > 64:
        raise InputError(f"turn pattern of {t.shape[1]} steps: at most 64 fit in tp (uint64).")
    return routes.turn_pattern(t)


# -- the routes stage of a version ----------------------------------------------------------
def as_version(version: Version | str | Path) -> Version:
    return version if isinstance(version, Version) else Version(Path(version))


@dataclass(frozen=True)
class RoutesStage:
    """What search needs to know about a version's routes stage (validated)."""

    version: Version
    root: Path
    max_len: int
    lengths: dict[int, dict[str, Any]]
    written: str

    def glob(self, n: int) -> str:
        """The files of one length (hive columns length and bucket come from the path; the
        bucket is pruned by ``WHERE bucket = $bucket``)."""
        return layout.length_glob(self.root, n)

    def length_dir(self, n: int) -> Path:
        return layout.length_dir(self.root, n)

    def n_buckets(self, n: int) -> int:
        return int(self.lengths[n]["n_buckets"]) if n in self.lengths else 1

    def rows(self, n: int) -> int:
        """Routes of length n (0 for a length <= M that has none, e.g. in a tiny graph)."""
        return int(self.lengths[n]["rows"]) if n in self.lengths else 0

    def check_length(self, n: int) -> None:
        if not 1 <= n <= self.max_len:
            raise InputError(
                f"query length {n}: the warehouse {self.version.path} holds routes of 1..M = "
                f"{self.max_len} nodes; use a query of at most {self.max_len} BSDs (for longer "
                "observation sequences, search their last M), or rebuild with a larger "
                "routes.max_len."
            )


_stage_cache: dict[tuple[str, int], RoutesStage] = {}


def routes_stage(version: Version | str | Path) -> RoutesStage:
    """Validate that ``version`` has a complete routes stage; raise WarehouseError if not.
    Cached per process while the manifest file is unchanged (one stat per call)."""
    v = as_version(version)
    try:
        key = (str(v.path), v.manifest_path.stat().st_mtime_ns)
    except OSError:
        key = None
    if key is not None and v.stage_path("routes").is_dir():
        hit = _stage_cache.get(key)
        if hit is not None:
            return hit
    stage = _routes_stage(v)
    if key is not None:
        _stage_cache[key] = stage
    return stage


def _routes_stage(v: Version) -> RoutesStage:
    if not v.path.is_dir():
        raise WarehouseError(f"warehouse version {v.path} does not exist; build the city with "
                             "`bsdpipe build --city NAME --osm FILE`.")
    m = v.manifest()  # WarehouseError if missing / corrupt / other schema
    root = v.stage_path("routes")
    info = (m.get("stages") or {}).get("routes")
    if not root.is_dir():
        partial = layout.partial_routes(v.path)
        if partial:
            raise WarehouseError(
                f"{v.path}: the routes stage is half-written ({partial[0]} left by an "
                "interrupted build); rerun `bsdpipe build` for this city to complete it.")
        raise WarehouseError(f"{v.path}: no routes stage; run `bsdpipe build` for this city "
                             "(it enumerates the routes that search reads).")
    if not info or "lengths" not in info:
        raise WarehouseError(
            f"{v.path}: routes/ exists but the manifest records no completed routes stage "
            "(half-written or copied by hand); rerun `bsdpipe build` for this city.")
    try:
        lengths = {int(k): d for k, d in info["lengths"].items()}
        max_len = int(info.get("max_len", max(lengths) if lengths else 0))
        for d in lengths.values():
            int(d["rows"]), int(d["n_buckets"])
    except (KeyError, TypeError, ValueError) as e:
        raise WarehouseError(f"{v.manifest_path}: stages.routes.lengths is malformed ({e!r}); "
                             "rebuild the city.") from None
    return RoutesStage(v, root, max_len, lengths, str(info.get("written", "")))


def _bucket_of(tp: int, n_buckets: int) -> int:
    return int(routes.bucket_of(tp, n_buckets))


def decode_keys(ga: GraphArrays, start: np.ndarray, path: np.ndarray, n: int) -> np.ndarray:
    """(B, n) int32 node ids of a result's route keys; SchemaError when they do not decode
    (the routes and graph stages do not belong together)."""
    try:
        return decode_batch(np.asarray(start), np.asarray(path, dtype=np.uint64), n, ga)
    except InputError:
        raise SchemaError("route key(s) do not decode to routes of this graph (the routes and "
                          "graph stages do not belong together); rebuild the city.") from None


def _frame(stage: RoutesStage, n: int, start: np.ndarray, path: np.ndarray,
           hamming: np.ndarray) -> SearchResult:
    ga = load_graph_arrays(stage.version)
    if ga.loc_lon is None:
        raise WarehouseError(f"{stage.version.path}: graph stage has no locations.parquet "
                             "(search reports each route's end location); rebuild the city.")
    node_ids = decode_keys(ga, start, path, n)
    end = node_ids[:, -1].astype(np.int64)
    loc = ga.node_location[end]
    return pl.DataFrame({
        "rank": pl.Series(np.arange(1, len(start) + 1, dtype=np.int32)),
        "start": pl.Series(np.asarray(start, dtype=np.uint32)),
        "path": pl.Series(np.asarray(path, dtype=np.uint64)),
        "length": pl.Series(np.full(len(start), n, dtype=np.int32)),
        "hamming": pl.Series(np.asarray(hamming, dtype=np.int32)),
        "node_ids": (pl.Series(node_ids).cast(pl.List(pl.Int32)) if len(node_ids)
                     else pl.Series([], dtype=pl.List(pl.Int32))),
        "end_node": pl.Series(end.astype(np.int32)),
        "lon": pl.Series(ga.loc_lon[loc]),
        "lat": pl.Series(ga.loc_lat[loc]),
    })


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


_arrays_cache: dict[tuple[str, str, int], LengthArrays] = {}


def length_files(stage: RoutesStage, n: int) -> list[Path]:
    d = stage.length_dir(n)
    files = layout.length_files(stage.root, n)
    if stage.rows(n) > 0 and not files:
        raise WarehouseError(f"{d}: no Parquet files, but the manifest records "
                             f"{stage.rows(n)} routes of length {n}; rebuild the city.")
    return files


def read_length_table(stage: RoutesStage, n: int):
    """All rows of one length as a pyarrow table (the files of every bucket, concatenated)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = length_files(stage, n)
    tables = []
    for f in files:
        try:
            t = pq.read_table(f, columns=list(ROUTE_COLUMNS))
        except Exception as e:  # noqa: BLE001
            raise WarehouseError(f"{f}: unreadable route file ({e}); rebuild the city.") from None
        bad = [f"{c}: {t.schema.field(c).type} (want {_ROUTE_TYPES[c]})" for c in ROUTE_COLUMNS
               if str(t.schema.field(c).type) != _ROUTE_TYPES[c]]
        if bad:
            raise SchemaError(f"{f}: column types do not match the routes contract: {bad}.")
        tables.append(t)
    if not tables:
        schema = pa.schema([(c, getattr(pa, _ROUTE_TYPES[c])()) for c in ROUTE_COLUMNS])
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
    with _lock:
        hit = _arrays_cache.get(key)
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
    W = np.empty((w, len(start)), dtype=_U64)
    for j, a in enumerate(words):
        W[j] = a
    perm_type = np.int32 if len(start) < 2**31 else np.int64
    arr = LengthArrays(n, start, path, W, tp[tp_perm], tp_perm.astype(perm_type))
    log.debug("loaded %d routes of length %d (%.1f MB)", arr.rows, n, arr.nbytes / 1e6)
    with _lock:
        _arrays_cache[key] = arr
    return arr


_lock = threading.RLock()


def clear_cache() -> None:
    """Drop the per-process caches (arrays, graph, DuckDB connection)."""
    global _con
    with _lock:
        _arrays_cache.clear()
        graph_io.clear_cache()
        _stage_cache.clear()
        if _con is not None:
            _con.close()
        _con = None


def _topk_rows(keys: np.ndarray, k: int) -> np.ndarray:
    """Sorted k smallest of unique uint64 keys along the last axis (fewer if fewer)."""
    if keys.shape[-1] > k:
        keys = np.partition(keys, k - 1, axis=-1)[..., :k]
    return np.sort(keys, axis=-1)


#: a turn-filtered group larger than this (queries x rows) goes through the chunked scan
DIRECT_MAX = 1 << 21


def _numpy_turns(arr: LengthArrays, qw: np.ndarray, tps: np.ndarray, k: int
                 ) -> list[np.ndarray]:
    """Top-k keys (hamming << 32 | row) per query, each query restricted to its own tp.

    Queries are grouped by tp; a group's rows are the slice ``tp_perm[lo:hi]`` (ascending
    row indices, so the tie order is kept); all queries of a group are scored at once.
    """
    out: list[np.ndarray] = [np.empty(0, _U64)] * len(tps)
    uniq, inverse = np.unique(tps, return_inverse=True)
    lo = np.searchsorted(arr.tp_sorted, uniq, side="left")
    hi = np.searchsorted(arr.tp_sorted, uniq, side="right")
    w = arr.words.shape[0]
    for g in np.flatnonzero(hi > lo):
        qi = np.flatnonzero(inverse == g)
        rows = arr.tp_perm[lo[g]:hi[g]]
        sub = arr.words[:, rows]
        if len(qi) * len(rows) > DIRECT_MAX:
            local = _scan_words(sub, qw[qi], k)
            for q, kk in zip(qi, local):
                out[q] = (kk & ~_MASK32) | rows[(kk & _MASK32).astype(np.int64)].astype(_U64)
            continue
        x = np.bitwise_xor(sub[None, :, :], qw[qi, :w, None])
        h = np.bitwise_count(x).sum(axis=1, dtype=np.uint8)
        keys = (h.astype(_U64) << _U64(32)) | rows.astype(_U64)[None, :]
        top = _topk_rows(keys, k)
        for r, q in enumerate(qi):
            out[q] = top[r]
    return out


def _scan_words(words: np.ndarray, qw: np.ndarray, k: int, chunk: int | None = None,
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
        return [np.empty(0, _U64) for _ in range(nq)]
    if block == 1:
        return [_scan_one(words, qw[i, :w], k, chunk) for i in range(nq)]
    for b0 in range(0, nq, block):
        q = np.ascontiguousarray(qw[b0:b0 + block, :w])[:, :, None]
        nb = len(q)
        best = [np.empty(0, _U64) for _ in range(nb)]
        thr = np.full((nb, 1), 255, dtype=np.uint8)  # candidates need hamming < thr (max 192)
        m0 = min(chunk, nrows)
        x = np.empty((nb, w, m0), dtype=_U64)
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
                keys = (hs[r, c].astype(_U64) << _U64(32)) | (c + a).astype(_U64)
                merged = np.concatenate((best[r], keys))
                if merged.size > k:
                    merged = np.partition(merged, k - 1)[:k]
                best[r] = merged
                if merged.size == k:
                    thr[r, 0] = int(merged.max() >> _U64(32))
        out.extend(np.sort(bk) for bk in best)
    return out


def _scan_one(words: np.ndarray, q1: np.ndarray, k: int, chunk: int) -> np.ndarray:
    """:func:`_scan_words` for one query with 2-D buffers (the default path)."""
    w, nrows = words.shape
    q = np.ascontiguousarray(q1[:w])[:, None]
    m0 = min(chunk, nrows)
    x = np.empty((w, m0), dtype=_U64)
    hw = np.empty((w, m0), dtype=np.uint8)
    h = np.empty(m0, dtype=np.uint8)
    best = np.empty(0, _U64)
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
        keys = (hs[c].astype(_U64) << _U64(32)) | (c + a).astype(_U64)
        best = np.concatenate((best, keys))
        if best.size > k:
            best = np.partition(best, k - 1)[:k]
        if best.size == k:
            thr = int(best.max() >> _U64(32))
    return np.sort(best)


def _numpy_any(arr: LengthArrays, qw: np.ndarray, k: int, block: int | None = None
               ) -> list[np.ndarray]:
    """Top-k keys per query over every route of the length (no turn filter)."""
    if arr.rows == 0:
        return [np.empty(0, _U64) for _ in range(len(qw))]
    return _scan_words(arr.words, qw, k, block=block)


# -- duckdb engine --------------------------------------------------------------------------
_con = None


def _connection():
    global _con
    import duckdb

    with _lock:
        if _con is None:
            _con = duckdb.connect()
            # Parquet footers cached across queries: a point query then costs one row group
            # read instead of re-parsing the file metadata (measured ~13 -> ~4.5 ms, London
            # length 40). Versions are immutable folders, so the cache cannot go stale.
            _con.execute("SET parquet_metadata_cache = true")
        return _con


def _duckdb_one(stage: RoutesStage, n: int, q: np.ndarray, tp: int | None, k: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if stage.rows(n) == 0:
        return np.empty(0, np.uint32), np.empty(0, np.uint64), np.empty(0, np.int32)
    params: dict[str, Any] = {"glob": stage.glob(n), "length": int(n), "q0": int(q[0]),
                              "q1": int(q[1]), "q2": int(q[2]), "k": int(k)}
    if tp is None:
        sql = load_sql("search/candidates_any.sql")
    else:
        sql = load_sql("search/candidates.sql")
        params.update(bucket=_bucket_of(tp, stage.n_buckets(n)), tp=int(tp))
    con = _connection()
    with _lock:
        res = con.execute(sql, params).fetchnumpy()
    return (res["start"].astype(np.uint32), res["path"].astype(np.uint64),
            res["hamming"].astype(np.int32))


def explain(version: Version | str | Path, descriptor: Any, turns: Any = None, k: int = 10) -> str:
    """EXPLAIN ANALYZE of the DuckDB query for one search (files and row groups scanned)."""
    stage = routes_stage(version)
    bsd = parse_descriptor(descriptor)
    n = len(bsd)
    stage.check_length(n)
    t = parse_turns(turns, n)
    if stage.rows(n) == 0:
        return f"no routes of length {n} in {stage.version.path}: nothing to scan."
    q = pack_descriptors(bsd[None, :])[0]
    params: dict[str, Any] = {"glob": stage.glob(n), "length": n, "q0": int(q[0]),
                              "q1": int(q[1]), "q2": int(q[2]), "k": int(k)}
    if t is None:
        sql = load_sql("search/candidates_any.sql")
    else:
        tp = int(pack_turns(t[None, :])[0])
        sql = load_sql("search/candidates.sql")
        params.update(bucket=_bucket_of(tp, stage.n_buckets(n)), tp=tp)
    con = _connection()
    with _lock:
        rows = con.execute("EXPLAIN ANALYZE " + sql, params).fetchall()
    return "\n".join(str(r[1]) for r in rows)


def _duckdb_batch(stage: RoutesStage, n: int, qw: np.ndarray, tps: np.ndarray | None, k: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import pyarrow as pa

    if stage.rows(n) == 0:
        e = np.empty(0, np.int64)
        return e, e.astype(np.uint32), e.astype(np.uint64), e.astype(np.int32)
    cols = {"qid": pa.array(np.arange(len(qw), dtype=np.int32)),
            "q0": pa.array(qw[:, 0]), "q1": pa.array(qw[:, 1]), "q2": pa.array(qw[:, 2])}
    if tps is not None:
        cols["tp"] = pa.array(np.asarray(tps, dtype=np.uint64))
        sql = load_sql("search/candidates_batch.sql")
    else:
        sql = load_sql("search/candidates_any_batch.sql")
    con = _connection()
    with _lock:
        con.register("search_queries", pa.table(cols))
        try:
            res = con.execute(sql, {"glob": stage.glob(n), "length": int(n), "k": int(k)}).fetchnumpy()
        finally:
            con.unregister("search_queries")
    qid = res["qid"].astype(np.int64)
    start = res["start"].astype(np.uint32)
    path = res["path"].astype(np.uint64)
    ham = res["hamming"].astype(np.int32)
    o = np.lexsort((path, start, ham, qid))
    return qid[o], start[o], path[o], ham[o]


# -- public API -----------------------------------------------------------------------------
def _check_engine(engine: str) -> None:
    if engine not in ENGINES:
        raise InputError(f"search engine {engine!r} unknown; choose one of {list(ENGINES)}.")


def _check_k(k: Any) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or int(k) < 1:
        raise InputError(f"k = {k!r}: the number of routes to return must be an integer >= 1.")
    return int(k)


def search(version: Version | str | Path, descriptor: Any, turns: Any = None, k: int = 10,
           engine: str = "numpy") -> SearchResult:
    """Top-k routes whose length equals the query's, by Hamming distance; with ``turns`` only
    routes with the identical turn pattern. Ties: (hamming, start, path) ascending."""
    _check_engine(engine)
    k = _check_k(k)
    bsd = parse_descriptor(descriptor)
    n = len(bsd)
    t = parse_turns(turns, n)
    stage = routes_stage(version)
    stage.check_length(n)
    qw = pack_descriptors(bsd[None, :])
    tp = None if t is None else int(pack_turns(t[None, :])[0])
    if engine == "duckdb":
        start, path, ham = _duckdb_one(stage, n, qw[0], tp, k)
    else:
        arr = load_length(stage, n)
        keys = (_numpy_any(arr, qw, k, block=1) if tp is None
                else _numpy_turns(arr, qw, np.array([tp], dtype=_U64), k))[0]
        rows = (keys & _MASK32).astype(np.int64)
        start, path, ham = arr.start[rows], arr.path[rows], (keys >> _U64(32)).astype(np.int32)
    return _frame(stage, n, start, path, ham)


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

    def to_polars(self) -> pl.DataFrame:
        """Long frame: query, rank, start, path, length, hamming (valid rows only)."""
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
        return _frame(routes_stage(version), self.length, self.start[i, :c], self.path[i, :c],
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
        qid, s, p, h = _duckdb_batch(stage, n, qw, tps, k)
        first = np.searchsorted(qid, np.arange(nq))
        rank = np.arange(len(qid)) - first[qid]
        start[qid, rank], path[qid, rank], ham[qid, rank] = s, p, h
        count[:] = np.bincount(qid, minlength=nq)
    else:
        arr = load_length(stage, n)
        keys = _numpy_any(arr, qw, k) if tps is None else _numpy_turns(arr, qw, tps, k)
        for i, kk in enumerate(keys):
            c = len(kk)
            rows = (kk & _MASK32).astype(np.int64)
            start[i, :c], path[i, :c] = arr.start[rows], arr.path[rows]
            ham[i, :c] = (kk >> _U64(32)).astype(np.int32)
            count[i] = c
    return BatchResult(n, start, path, ham, count)
