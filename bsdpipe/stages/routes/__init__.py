"""Route warehouse: every non-looping route of 1..M nodes, packed descriptors, turn patterns.

A route of length n is a node sequence v_0..v_{n-1} along graph edges that visits no
*location* twice (a location's two directed nodes count as one place). For every route we
store (see docs/CONTRACTS.md "Routes"):

- ``start`` uint32: v_0, and ``path`` uint64: the mixed-radix code of the choice indices
  c_i (position of v_{i+1} among v_i's out-edges, CSR order = dst ascending):
  ``path = sum_i c_i * prod_{j<i} outdeg(v_j)``. (n, start, path) + the CSR decode the route.
- ``tp`` uint64: bit i = turn of edge (v_i -> v_{i+1}).
- ``d0, d1, d2`` uint64: step i's BSD at bits [4i, 4i+4) of a 192-bit integer.

Enumeration is level-synchronous frontier expansion in numpy, one shard of start nodes at a
time, split depth-first into pieces of at most ``routes.max_frontier`` partial routes (so
memory is bounded by that, not by the area or the graph's density): the frontier holds, per partial
route, its current node, start, path code, radix (product of out-degrees so far), tp,
d0..d2 and the matrix of the locations visited so far (uint16 when the graph has < 65536
locations). Expanding a level repeats each route once per out-edge (``np.repeat``), drops
children whose location is already on the route, and updates the packed fields; children
of a route come out in choice order, so each length comes out in lexicographic order of
(start, c_0, c_1, ...), i.e. depth-first order. No Python loop runs per route: the loops
are over lengths and pieces.

Warehouse layout: ``routes/length=NN/bucket=BB/part-0.parquet``; ``bucket = bucket_of(tp,
n_buckets(n))`` with ``bucket_of`` = splitmix64(tp) mod n_buckets, n_buckets a power of two
<= 64 chosen per length from its row count (recorded in the manifest; an empty bucket has no
folder). Inside a file, rows are sorted by (tp, start, path): exact-tp queries read one file
and prune row groups by the min/max statistics of ``tp``. Columns are PLAIN-encoded (no
dictionary) and zstd-compressed, which measured smallest (see ``_writer_kwargs``).

Builds are sharded: ``route_shard(version, cfg, i, n)`` writes one shard's routes into a
scratch folder (atomic rename, skipped when already done with the same digest), and
``finalize_routes`` merges the shards into the published ``routes`` stage atomically via
``Version.write_stage``. ``content_hash(version)`` hashes the rows independent of layout.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.config import Config, RouteConfig
from bsdpipe.core.errors import ConfigError, InputError, WarehouseError, raise_all
from bsdpipe.core.progress import Progress
from bsdpipe.store import layout
from bsdpipe.store.graph_io import (  # noqa: F401 (the route-key view of the graph)
    GraphArrays,
    decode,
    decode_batch,
    from_graph,
    graph_arrays,
    load_graph_arrays,
    require_columns,
)
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

FORMAT_VERSION = 1  # bump when the on-disk route format or enumeration semantics change
MAX_DESCRIPTOR_STEPS = 48  # 3 x 64 bits / 4 bits per step
MAX_TURN_STEPS = 64  # tp is one uint64: 64 edges, so routes of up to 65 nodes
WORK_DIR = layout.ROUTES_WORK_DIR
BUCKET_HASH = "splitmix64(tp) % n_buckets"
COLUMNS = ("start", "path", "tp", "d0", "d1", "d2")
SCHEMA = pa.schema([
    ("start", pa.uint32()), ("path", pa.uint64()), ("tp", pa.uint64()),
    ("d0", pa.uint64()), ("d1", pa.uint64()), ("d2", pa.uint64()),
])
U64_MAX = np.uint64(0xFFFFFFFFFFFFFFFF)


# --------------------------------------------------------------------------------------
# graph arrays + validation
# --------------------------------------------------------------------------------------
def check_max_len(max_len: int) -> int:
    """M must be 1..48: 4 bits per step in 192 bits (d0..d2); tp alone would allow 64."""
    if isinstance(max_len, bool) or not isinstance(max_len, (int, np.integer)):
        raise ConfigError(f"routes.max_len (M) must be an integer, got {max_len!r}.")
    m = int(max_len)
    if m < 1 or m > MAX_TURN_STEPS:
        raise ConfigError(f"routes.max_len (M) must be in 1..{MAX_DESCRIPTOR_STEPS}, got {m}: a "
                          "route has at least one node, and the turn pattern tp is one uint64.")
    if m > MAX_DESCRIPTOR_STEPS:
        raise ConfigError(f"routes.max_len (M) = {m} exceeds {MAX_DESCRIPTOR_STEPS}: the packed "
                          f"descriptor d0..d2 holds 192 bits = {MAX_DESCRIPTOR_STEPS} steps of 4 "
                          "bits (tp would hold 64 edges, but a 4th descriptor word is not "
                          f"supported). Use M <= {MAX_DESCRIPTOR_STEPS}.")
    return m


# --------------------------------------------------------------------------------------
# packing
# --------------------------------------------------------------------------------------
def pack(bsd_seq: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pack BSD sequences (n,) or (P, n) of 0..15 into d0, d1, d2 (uint64 arrays of shape (P,)).

    Step i goes to bits [4i, 4i+4) of the 192-bit integer d0 + d1 << 64 + d2 << 128.
    """
    a = np.asarray(bsd_seq)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise InputError(f"pack: expected a (n,) or (P, n) array of BSDs, got shape {a.shape}.")
    if a.shape[1] > MAX_DESCRIPTOR_STEPS:
        raise InputError(f"pack: {a.shape[1]} steps exceed {MAX_DESCRIPTOR_STEPS} (192 bits).")
    if a.size and (a.min() < 0 or a.max() > 15):
        raise InputError("pack: BSD values must be in 0..15.")
    # a fixed number of numpy calls whatever n: pad to 48 steps, shift each 16-step word
    padded = np.zeros((a.shape[0], MAX_DESCRIPTOR_STEPS), dtype=np.uint64)
    padded[:, : a.shape[1]] = a
    shift = (np.arange(16, dtype=np.uint64) * np.uint64(4))[None, None, :]
    words = (padded.reshape(a.shape[0], 3, 16) << shift).sum(axis=2, dtype=np.uint64)
    return words[:, 0].copy(), words[:, 1].copy(), words[:, 2].copy()


def unpack(d0: Any, d1: Any, d2: Any, n: int) -> np.ndarray:
    """Inverse of :func:`pack`: (P, n) uint8 BSDs."""
    words = np.stack([np.atleast_1d(np.asarray(d, dtype=np.uint64)) for d in (d0, d1, d2)])
    out = np.empty((words.shape[1], n), dtype=np.uint8)
    for i in range(n):
        out[:, i] = (words[i // 16] >> np.uint64(4 * (i % 16))) & np.uint64(15)
    return out


def turn_pattern(turn_seq: Any) -> np.ndarray:
    """Turn sequences (n-1,) or (P, n-1) of bools -> tp uint64 (P,): bit i = turn of edge i."""
    a = np.asarray(turn_seq, dtype=bool)
    if a.ndim == 1:
        a = a[None, :]
    if a.shape[1] > MAX_TURN_STEPS:
        raise InputError(f"turn_pattern: {a.shape[1]} edges exceed 64 bits.")
    shift = np.arange(a.shape[1], dtype=np.uint64)[None, :]
    return (a.astype(np.uint64) << shift).sum(axis=1, dtype=np.uint64)


def unpack_turns(tp: Any, n: int) -> np.ndarray:
    """Inverse of :func:`turn_pattern` for routes of n nodes: (P, n-1) bool."""
    t = np.atleast_1d(np.asarray(tp, dtype=np.uint64))
    sh = np.arange(max(n - 1, 0), dtype=np.uint64)
    return ((t[:, None] >> sh[None, :]) & np.uint64(1)).astype(bool)


# --------------------------------------------------------------------------------------
# buckets
# --------------------------------------------------------------------------------------
def splitmix64(x: Any) -> np.ndarray:
    """The splitmix64 finaliser (Steele et al.), vectorised over uint64 (wrapping arithmetic)."""
    z = np.atleast_1d(np.asarray(x, dtype=np.uint64)).copy()
    with np.errstate(over="ignore"):
        z += np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return z


def bucket_of(tp: Any, n_buckets: int) -> Any:
    """Bucket of turn pattern(s) ``tp``: ``splitmix64(tp) % n_buckets`` (int, or int64 array).

    splitmix64(x) = z ^ (z >> 31) with z from x + 0x9E3779B97F4A7C15, then
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9, z = (z ^ (z >> 27)) * 0x94D049BB133111EB,
    all mod 2^64. Search computes the same to read only the query's bucket.
    """
    if int(n_buckets) < 1:
        raise InputError(f"bucket_of: n_buckets must be >= 1, got {n_buckets}.")
    scalar = np.ndim(tp) == 0
    b = (splitmix64(tp) % np.uint64(n_buckets)).astype(np.int64)
    return int(b[0]) if scalar else b


def n_buckets_for(length: int, rows: int, rc: RouteConfig) -> int:
    """Buckets for one length: a power of two <= 64 giving ~``rc.bucket_rows`` rows each, and
    never more than the 2^(n-1) possible turn patterns."""
    want = max(1, math.ceil(rows / rc.bucket_rows))
    nb = 1 << (want - 1).bit_length()
    return int(min(nb, rc.max_buckets, 1 << min(length - 1, 62)))


# --------------------------------------------------------------------------------------
# enumeration
# --------------------------------------------------------------------------------------
@dataclass
class RouteBatch:
    """All routes of one ``length`` from a range of start nodes, in (start, choices) order."""

    length: int
    start: np.ndarray  # uint32
    path: np.ndarray  # uint64
    tp: np.ndarray  # uint64
    d0: np.ndarray  # uint64
    d1: np.ndarray
    d2: np.ndarray
    radix: np.ndarray  # uint64: prod of out-degrees of v_0..v_{n-2} (path < radix)

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def table(self) -> pa.Table:
        return pa.table([self.start, self.path, self.tp, self.d0, self.d1, self.d2],
                        schema=SCHEMA)


@dataclass
class _Frontier:
    """Partial routes of one length, in (start, choice sequence) order."""

    cur: np.ndarray  # int32 current node
    start: np.ndarray  # uint32
    path: np.ndarray  # uint64
    radix: np.ndarray  # uint64
    ovf: np.ndarray  # bool: radix overflowed (the route must not be extended)
    tp: np.ndarray  # uint64
    d: list[np.ndarray]  # d0, d1, d2 uint64
    hist: np.ndarray  # (P, n) locations visited

    def __len__(self) -> int:
        return int(self.cur.shape[0])

    def piece(self, lo: int, hi: int) -> _Frontier:
        return _Frontier(self.cur[lo:hi], self.start[lo:hi], self.path[lo:hi],
                         self.radix[lo:hi], self.ovf[lo:hi], self.tp[lo:hi],
                         [w[lo:hi] for w in self.d], self.hist[lo:hi])

    def batch(self, n: int) -> RouteBatch:
        return RouteBatch(n, self.start, self.path, self.tp, self.d[0], self.d[1], self.d[2],
                          np.where(self.ovf, U64_MAX, self.radix))


def enumerate_routes(ga: GraphArrays, max_len: int, starts: Any = None,
                     max_frontier: int = 262144) -> Iterator[RouteBatch]:
    """Yield RouteBatches of every route of 1..max_len nodes starting at ``starts``.

    Level-synchronous expansion, split depth-first into pieces of at most ``max_frontier``
    partial routes, so memory stays bounded (about max_frontier x (2M + 60) bytes per level
    in flight) however dense the graph. Batches of one length come out in
    (start, choice sequence) order; a length may come in several batches.
    Raises InputError if a route key would overflow uint64 (product of out-degrees > 2^64-1).
    """
    m = check_max_len(max_len)
    if max_frontier < 1:
        raise InputError(f"enumerate_routes: max_frontier must be >= 1, got {max_frontier}.")
    n_nodes = ga.n_nodes
    if starts is None:
        starts = np.arange(n_nodes)
    starts = np.asarray(starts, dtype=np.int64)
    if starts.size and (starts.min() < 0 or starts.max() >= n_nodes):
        raise InputError(f"enumerate_routes: start nodes must be in 0..{n_nodes - 1}.")
    if starts.size > 1 and np.any(np.diff(starts) <= 0):
        starts = np.unique(starts)
    loc_dtype = np.uint16 if ga.n_locations <= np.iinfo(np.uint16).max else np.int32
    ctx = (ga.node_location.astype(loc_dtype), ga.bsd.astype(np.uint64), ga.indptr, ga.dst,
           ga.turn, np.diff(ga.indptr).astype(np.int64), m)
    loc, bsd = ctx[0], ctx[1]
    p = starts.size
    cur = starts.astype(np.int32)
    root = _Frontier(cur, starts.astype(np.uint32), np.zeros(p, np.uint64), np.ones(p, np.uint64),
                     np.zeros(p, bool), np.zeros(p, np.uint64),
                     [bsd[cur], np.zeros(p, np.uint64), np.zeros(p, np.uint64)],
                     loc[cur][:, None])
    stack = [(root.piece(lo, lo + max_frontier), 1)
             for lo in range(0, max(len(root), 1), max_frontier)][::-1]
    while stack:
        fr, n = stack.pop()
        if len(fr) == 0:
            continue
        yield fr.batch(n)
        if n == m:
            continue
        child = _expand(ctx, fr, n + 1)
        if child is None:
            continue
        k = len(child)
        stack.extend((child.piece(lo, lo + max_frontier), n + 1)
                     for lo in reversed(range(0, k, max_frontier)))


def _expand(ctx: tuple, fr: _Frontier, n: int) -> _Frontier | None:
    """Children (routes of n nodes) of the routes of n-1 nodes in ``fr``, in choice order."""
    loc, bsd, indptr, dst, turn, outdeg, m = ctx
    cur = fr.cur
    deg = outdeg[cur]
    total = int(deg.sum())
    if total == 0:
        return None
    parent = np.repeat(np.arange(cur.size, dtype=np.int64), deg)
    first = np.cumsum(deg) - deg  # index in `parent` of each route's first child
    choice = np.arange(total, dtype=np.int64) - np.repeat(first, deg)
    eidx = indptr[cur][parent] + choice
    nxt = dst[eidx]
    nloc = loc[nxt]
    hp = fr.hist[parent]
    keep = ~(hp == nloc[:, None]).any(axis=1)
    parent, choice, eidx, nxt = parent[keep], choice[keep], eidx[keep], nxt[keep]
    if parent.size == 0:
        return None
    if fr.ovf.any() and fr.ovf[parent].any():
        i = int(parent[fr.ovf[parent]][0])
        raise InputError(
            f"route key overflow: the product of out-degrees along a route from start node "
            f"{int(fr.start[i])} exceeds 2^64 at length {n}, so its path code does not fit "
            f"uint64. Lower routes.max_len (now {m}) or simplify the graph.")
    hist = np.empty((parent.size, n), dtype=hp.dtype)
    hist[:, :-1] = hp[keep]
    hist[:, -1] = nloc[keep]
    r = fr.radix[parent]
    path = fr.path[parent] + choice.astype(np.uint64) * r
    pdeg = deg[parent].astype(np.uint64)
    ovf = r > (U64_MAX // np.maximum(pdeg, np.uint64(1)))
    with np.errstate(over="ignore"):
        radix = r * pdeg
    tp = fr.tp[parent] | (turn[eidx].astype(np.uint64) << np.uint64(n - 2))  # edge n-2
    d = [w[parent] for w in fr.d]
    step = n - 1
    d[step // 16] |= bsd[nxt] << np.uint64(4 * (step % 16))
    return _Frontier(nxt, fr.start[parent], path, radix, ovf, tp, d, hist)


def brute_force_routes(ga: GraphArrays, max_len: int, starts: Any = None
                       ) -> set[tuple[int, int, int, int, int, int, int]]:
    """Obviously-correct recursive enumeration (tests only): {(n, start, path, tp, d0, d1, d2)}."""
    out: set[tuple[int, ...]] = set()
    loc = ga.node_location.tolist()
    bsd = ga.bsd.tolist()
    indptr, dst, turn = ga.indptr.tolist(), ga.dst.tolist(), ga.turn.tolist()

    def rec(nodes: list[int], locs: set[int], path: int, radix: int, tp: int, desc: int) -> None:
        n = len(nodes)
        mask = 2**64 - 1
        out.add((n, nodes[0], path, tp, desc & mask, (desc >> 64) & mask, desc >> 128))
        if n == max_len:
            return
        v = nodes[-1]
        deg = indptr[v + 1] - indptr[v]
        for c in range(deg):
            e = indptr[v] + c
            w = dst[e]
            if loc[w] in locs:
                continue
            rec(nodes + [w], locs | {loc[w]}, path + c * radix, radix * deg,
                tp | (int(turn[e]) << (n - 1)), desc | (bsd[w] << (4 * n)))

    for s in (range(ga.n_nodes) if starts is None else [int(x) for x in starts]):
        rec([s], {loc[s]}, 0, 1, 0, bsd[s])
    return out


# --------------------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------------------
def describe_routes(ga: GraphArrays, nodes: np.ndarray, lengths: Any) -> dict[str, np.ndarray]:
    """Recompute (tp, d0, d1, d2, adjacent, simple) from decoded node matrices (for checks)."""
    nodes = np.asarray(nodes)
    lens = np.broadcast_to(np.atleast_1d(np.asarray(lengths, dtype=np.int64)), nodes.shape[:1])
    b, w = nodes.shape
    valid = np.arange(w)[None, :] < lens[:, None]
    safe = np.where(valid, nodes, 0)
    bsd = np.where(valid, ga.bsd[safe], 0)
    d0, d1, d2 = pack(bsd)
    tp = np.zeros(b, np.uint64)
    adjacent = np.ones(b, bool)
    n_nodes = np.int64(ga.n_nodes)
    ekey = np.repeat(np.arange(ga.n_nodes, dtype=np.int64), ga.outdeg) * n_nodes + ga.dst
    for i in range(w - 1):
        act = lens > i + 1
        q = safe[:, i].astype(np.int64) * n_nodes + safe[:, i + 1]
        pos = np.minimum(np.searchsorted(ekey, q), max(ekey.size - 1, 0))
        found = ekey[pos] == q if ekey.size else np.zeros(b, bool)
        adjacent &= ~act | found
        t = act & found & ga.turn[pos] if ekey.size else np.zeros(b, bool)
        tp |= t.astype(np.uint64) << np.uint64(i)
    locs = np.where(valid, ga.node_location[safe], -1 - np.arange(w)[None, :])
    srt = np.sort(locs, axis=1)
    simple = ~(srt[:, 1:] == srt[:, :-1]).any(axis=1) if w > 1 else np.ones(b, bool)
    return {"tp": tp, "d0": d0, "d1": d1, "d2": d2, "adjacent": adjacent, "simple": simple}


# --------------------------------------------------------------------------------------
# build: shards + finalize
# --------------------------------------------------------------------------------------
def _params(cfg: Config) -> dict[str, Any]:
    rc = cfg.routes
    return {"format": FORMAT_VERSION, "max_len": rc.max_len, "bucket_rows": rc.bucket_rows,
            "max_buckets": rc.max_buckets, "row_group_rows": rc.row_group_rows,
            "zstd_level": rc.zstd_level, "bucket_hash": BUCKET_HASH}


def routes_digest(ga: GraphArrays, cfg: Config) -> str:
    blob = json.dumps({"graph": ga.digest(), **_params(cfg)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _n_nodes(version: Version) -> int:
    p = layout.graph_file(version.stage_path("graph"), "nodes")
    if not p.is_file():
        raise WarehouseError(f"{version.path}: graph stage missing ({p}); build the graph first.")
    return int(pq.ParquetFile(p).metadata.num_rows)


def shard_count(version: Version, cfg: Config) -> int:
    """Number of enumeration shards: ceil(N / routes.shard_start_nodes) (at least 1)."""
    check_max_len(cfg.routes.max_len)
    return max(1, math.ceil(_n_nodes(version) / cfg.routes.shard_start_nodes))


def shard_range(n_nodes: int, index: int, n_shards: int) -> tuple[int, int]:
    if not (0 <= index < n_shards):
        raise InputError(f"shard index {index} outside 0..{n_shards - 1}.")
    return index * n_nodes // n_shards, (index + 1) * n_nodes // n_shards


def _work_root(version: Version, digest: str) -> Path:
    return version.stage_path(WORK_DIR) / digest


_GRAPH_CACHE: dict[tuple, GraphArrays] = {}
_CACHE_LOCK = threading.Lock()


def _graph_for(version: Version, graph: Any) -> GraphArrays:
    if isinstance(graph, GraphArrays):
        return graph
    if graph is not None:
        return from_graph(graph)
    nodes = layout.graph_file(version.stage_path("graph"), "nodes")
    st = nodes.stat() if nodes.exists() else None
    key = (str(nodes), (st.st_mtime_ns, st.st_size) if st else None)
    with _CACHE_LOCK:
        ga = _GRAPH_CACHE.get(key)
    if ga is None:
        ga = load_graph_arrays(version)
        with _CACHE_LOCK:
            _GRAPH_CACHE.clear()
            _GRAPH_CACHE[key] = ga
    return ga


def route_shard(version: Version, cfg: Config, shard_index: int, n_shards: int,
                graph: Any = None) -> Path:
    """Enumerate the routes of one shard of start nodes into a scratch folder; returns it.

    The folder appears atomically (written as ``.inprogress-*``, then renamed) with a
    ``done.json`` recording the digest of graph + config + shard; a rerun with the same
    digest returns at once. Files: ``len-NN.arrow`` (Arrow IPC, uncompressed: lz4 cost 5x the
    write time; scratch is ~44 B/route and is removed by finalize), rows in
    (start, choice sequence) order.
    """
    m = check_max_len(cfg.routes.max_len)
    ga = _graph_for(version, graph)
    digest = routes_digest(ga, cfg)
    lo, hi = shard_range(ga.n_nodes, shard_index, n_shards)
    root = _work_root(version, digest)
    name = f"shard-{shard_index:04d}-of-{n_shards:04d}"
    final = root / name
    if (final / "done.json").is_file():
        log.debug("routes %s: done already, skipped", name)
        return final
    root.mkdir(parents=True, exist_ok=True)
    for old in root.glob(f".inprogress-{name}-*"):  # left by an interrupted run
        shutil.rmtree(old, ignore_errors=True)
    tmp = root / f".inprogress-{name}-{os.getpid()}-{threading.get_ident()}"
    tmp.mkdir()
    t0 = time.perf_counter()
    counts: dict[str, int] = {}
    max_radix = 1
    max_path = 0
    try:
        opts = pa.ipc.IpcWriteOptions(compression=None)
        writers: dict[int, Any] = {}
        try:
            for batch in enumerate_routes(ga, m, np.arange(lo, hi), cfg.routes.max_frontier):
                key = str(batch.length)
                counts[key] = counts.get(key, 0) + len(batch)
                max_radix = max(max_radix, int(batch.radix.max()))
                max_path = max(max_path, int(batch.path.max()))
                w = writers.get(batch.length)
                if w is None:
                    sink = pa.OSFile(str(tmp / f"len-{batch.length:02d}.arrow"), "wb")
                    w = writers[batch.length] = (sink, pa.ipc.new_file(sink, SCHEMA, options=opts))
                w[1].write_table(batch.table())
        finally:
            for sink, w in writers.values():
                w.close()
                sink.close()
        info = {"digest": digest, "shard": shard_index, "n_shards": n_shards,
                "start_nodes": [lo, hi], "counts": counts, "total": sum(counts.values()),
                "max_path_bits": max_path.bit_length(),
                "max_code_bits": (max_radix - 1).bit_length() if max_radix < int(U64_MAX) else 65,
                "seconds": round(time.perf_counter() - t0, 3)}
        (tmp / "done.json").write_text(json.dumps(info, indent=1))
        if final.exists():  # a concurrent run finished the same shard first
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("routes shard %d/%d: nodes %d..%d, %d routes, %.1fs", shard_index + 1, n_shards,
             lo, hi, info["total"], info["seconds"])
    return final


def _read_shard_length(folder: Path, length: int) -> pa.Table | None:
    p = folder / f"len-{length:02d}.arrow"
    if not p.is_file():
        return None
    with pa.memory_map(str(p)) as src:
        return pa.ipc.open_file(src).read_all()


def _writer_kwargs(rc: RouteConfig) -> dict[str, Any]:
    # Measured on London with service roads, length 40 (676 k rows), zstd 9: PLAIN encoding
    # without dictionaries 7.3 B/route; dictionary on tp 8.2; DELTA_BINARY_PACKED on
    # start/path 8.2; BYTE_STREAM_SPLIT on d0..d2 15.9 (it breaks the 8-byte matches that
    # zstd finds between rows sharing descriptor words). Rows in (tp, start, path) order beat
    # depth-first (tp, start, choice sequence) order: 7.3 vs 8.9 B/route. Page size and row
    # group size (128 K vs 1 M rows) change < 1%; splitting a length into more buckets costs
    # (1 bucket 7.5, 2: 8.4, 4: 9.3, 8: 10.0 B/route at zstd 6).
    return {"compression": "zstd", "compression_level": rc.zstd_level, "use_dictionary": False,
            "write_statistics": ["tp", "start"]}


def _sort_rows(tp: np.ndarray, st: np.ndarray, pth: np.ndarray, idx: np.ndarray | None,
               length: int) -> np.ndarray:
    """Row order by (tp, start, path) (of rows ``idx``, or all). (start, path) is unique, so:
    any sort by path, then a stable sort by the composite key tp << bits(start) | start
    (when it fits 64 bits; twice as fast as a 3-key lexsort)."""
    if idx is not None:
        tp, st, pth = tp[idx], st[idx], pth[idx]
    sb = max(1, int(st.max()).bit_length()) if st.size else 1
    if length - 1 + sb <= 64:
        o1 = np.argsort(pth)
        key = (tp[o1] << np.uint64(sb)) | st[o1].astype(np.uint64)
        order = o1[np.argsort(key, kind="stable")]
    else:
        order = np.lexsort((pth, st, tp))
    return order if idx is None else idx[order]


def _write_length(tmp: Path, length: int, tables: list[pa.Table], rc: RouteConfig
                  ) -> dict[str, Any]:
    """Bucket one length's shard tables, sort each bucket by (tp, start, path) and write it;
    returns the manifest entry. The shard tables are memory-mapped; besides them this holds
    21 bytes per row of the length (tp, start, path, bucket) plus one bucket's rows."""
    tabs = [t for t in tables if t is not None and t.num_rows]
    rows = sum(t.num_rows for t in tabs)
    nb = n_buckets_for(length, rows, rc)
    entry: dict[str, Any] = {"rows": rows, "n_buckets": nb, "buckets": {}, "bytes": 0, "files": 0}
    if rows == 0:
        return entry
    t = pa.concat_tables(tabs)  # zero-copy: chunks over the shard files
    tp = t.column("tp").to_numpy()
    st = t.column("start").to_numpy()
    pth = t.column("path").to_numpy()
    b = bucket_of(tp, nb).astype(np.uint8) if nb > 1 else None
    kw = _writer_kwargs(rc)
    for bucket in range(nb):
        idx = np.flatnonzero(b == bucket) if b is not None else None
        if idx is not None and idx.size == 0:
            continue
        order = _sort_rows(tp, st, pth, idx, length)
        sub = t.take(order)
        folder = layout.bucket_dir(tmp, length, bucket)
        folder.mkdir(parents=True)
        path = layout.route_part(tmp, length, bucket)
        with pq.ParquetWriter(path, SCHEMA, **kw) as w:
            w.write_table(sub, row_group_size=rc.row_group_rows)
        entry["buckets"][str(bucket)] = int(order.size)
        entry["bytes"] += path.stat().st_size
        entry["files"] += 1
    return entry


def finalize_routes(version: Version, cfg: Config, shard_folders: Iterable[Path],
                    graph: Any = None, workers: int | None = None) -> Path:
    """Merge shard folders into the ``routes`` stage (atomic) and record it in the manifest.

    Lengths are written by ``workers`` threads (default: up to 2; zstd releases the GIL)."""
    if workers is None:
        workers = min(2, os.cpu_count() or 1)
    m = check_max_len(cfg.routes.max_len)
    ga = _graph_for(version, graph)
    digest = routes_digest(ga, cfg)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == digest:
        _drop_work(version)
        return version.stage_path("routes")
    folders = [Path(f) for f in shard_folders]
    problems = []
    covered = 0
    shard_infos = []
    for f in folders:
        try:
            si = json.loads((f / "done.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            problems.append(f"{f}: not a completed route shard (no done.json)")
            continue
        if si.get("digest") != digest:
            problems.append(f"{f}: built for another graph/config (digest {si.get('digest')}, "
                            f"expected {digest})")
        shard_infos.append(si)
    if not problems:
        ranges = sorted(tuple(si["start_nodes"]) for si in shard_infos)
        pos = 0
        for lo, hi in ranges:
            if lo != pos:
                problems.append(f"shards do not cover start nodes {pos}..{lo - 1} exactly")
            pos = hi
            covered += hi - lo
        if pos != ga.n_nodes:
            problems.append(f"shards cover start nodes up to {pos}, the graph has {ga.n_nodes}")
    if problems:
        raise_all(problems, WarehouseError, f"{version.path}: finalize routes")
    # shards in start order (the rows are re-sorted per length anyway)
    order = sorted(range(len(folders)), key=lambda i: shard_infos[i]["start_nodes"][0])
    folders = [folders[i] for i in order]
    rc = cfg.routes
    t0 = time.perf_counter()
    info: dict[str, Any] = {
        "max_len": m, "bucket_hash": BUCKET_HASH, "digest": digest, "graph_digest": ga.digest(),
        "format": FORMAT_VERSION, "row_order": "tp, start, path",
        "columns": list(COLUMNS), "n_shards": len(folders),
        "max_path_bits": max(si["max_path_bits"] for si in shard_infos),
        "max_code_bits": max(si["max_code_bits"] for si in shard_infos),
        "enumerate_seconds": round(sum(si["seconds"] for si in shard_infos), 3),
        "lengths": {},
    }
    prog = Progress(m, "routes: write")
    with version.write_stage("routes", info) as tmp:
        def one(length: int) -> tuple[int, dict[str, Any]]:
            tabs = [_read_shard_length(f, length) for f in folders]
            return length, _write_length(tmp, length, tabs, rc)

        lengths = list(range(m, 0, -1))  # biggest first: better packing across workers
        if workers > 1:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(workers) as ex:
                results = []
                for r in ex.map(one, lengths):
                    results.append(r)
                    prog.update()
        else:
            results = []
            for length in lengths:
                results.append(one(length))
                prog.update()
        prog.close()
        for length, entry in sorted(results):
            if entry["rows"]:
                info["lengths"][str(length)] = entry
        info["total"] = sum(e["rows"] for e in info["lengths"].values())
        info["bytes"] = sum(e["bytes"] for e in info["lengths"].values())
        info["files"] = sum(e["files"] for e in info["lengths"].values())
        info["bytes_per_route"] = round(info["bytes"] / info["total"], 3) if info["total"] else None
        info["write_seconds"] = round(time.perf_counter() - t0, 3)
    _drop_work(version)
    log.info("routes: %d routes of 1..%d nodes, %.2f bytes/route, %d files", info["total"], m,
             info["bytes_per_route"] or 0, info["files"])
    return version.stage_path("routes")


def _drop_work(version: Version) -> None:
    w = version.stage_path(WORK_DIR)
    if w.exists():
        shutil.rmtree(w, ignore_errors=True)


def write_routes(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> Path:
    """Whole routes stage in one call: every shard (skipping finished ones), then finalize."""
    ga = _graph_for(version, graph)
    check_max_len(cfg.routes.max_len)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == routes_digest(ga, cfg):
        return version.stage_path("routes")
    n = max(1, math.ceil(ga.n_nodes / cfg.routes.shard_start_nodes))
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            shards = list(ex.map(lambda i: route_shard(version, cfg, i, n, graph=ga), range(n)))
    else:
        shards = [route_shard(version, cfg, i, n, graph=ga) for i in range(n)]
    return finalize_routes(version, cfg, shards, graph=ga, workers=workers)


# --------------------------------------------------------------------------------------
# readers
# --------------------------------------------------------------------------------------
def routes_info(version: Version) -> dict[str, Any]:
    version.require("routes")
    info = version.stage_info("routes")
    if not info or "lengths" not in info:
        raise WarehouseError(f"{version.path}: the manifest has no routes entry; rebuild the city.")
    return info


def route_files(version: Version, length: int, bucket: int | None = None) -> list[Path]:
    """Parquet files of one length (one bucket, if given). Empty buckets have no file."""
    return layout.length_files(version.stage_path("routes"), length, bucket)


def routes_table(version: Version, length: int, bucket: int | None = None,
                 columns: Sequence[str] | None = None) -> pa.Table:
    """All routes of one length (or one bucket of it) as one Arrow table (contract columns)."""
    files = route_files(version, length, bucket)
    cols = list(columns) if columns else list(COLUMNS)
    if not files:
        return pa.table({c: pa.array([], SCHEMA.field(c).type) for c in cols})
    return pa.concat_tables([pq.read_table(f, columns=cols) for f in files])


def content_hash(version: Version) -> str:
    """sha256 of every route row, sorted by (length, start, path): independent of files,
    buckets and row order."""
    info = routes_info(version)
    h = hashlib.sha256()
    for length in sorted(int(k) for k in info["lengths"]):
        t = routes_table(version, length)
        cols = {c: t.column(c).to_numpy() for c in COLUMNS}
        order = np.lexsort((cols["path"], cols["start"]))
        h.update(f"length={length};rows={t.num_rows};".encode())
        for c in COLUMNS:
            a = cols[c][order]
            h.update(np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes())
    return h.hexdigest()


def disk_usage(version: Version) -> dict[str, Any]:
    """Bytes of the routes stage on disk (all files) and per route."""
    root = version.stage_path("routes")
    total = sum(p.stat().st_size for p in root.rglob("*.parquet"))
    rows = routes_info(version)["total"]
    return {"bytes": total, "rows": rows, "bytes_per_route": total / rows if rows else None}
