"""Incremental route stage: search again only the start nodes whose routes a change can reach.

The routes of a start node ``s`` (every non-looping route of 1..M nodes) are a function of the
part of the graph within M - 1 steps of ``s``: the nodes reached, their locations (a route
never visits a location twice), their BSDs, and each node's out-edges in order (the path code
counts out-edge indices in ``dst`` order; the radix multiplies the out-degrees) with their turn
flags. So, given the new version's graph and the published (base) version:

1. **Match** each new location to a base location by a structural key (OSM way id, the
   segment's end vertices, its length to the millimetre, the segment's location count and the
   location's index along it), and each node by its location and rank there (forward,
   backward). Node ids may shift (ids are dense, in road order): the match maps them.
2. **Changed nodes**: unmatched, or a BSD that differs, or an out-edge list that does not map
   onto the base node's list element by element (same targets in the same order, same turn
   flags). A key that matches too little only makes more nodes changed, never a wrong row.
3. **Affected start nodes**: every node from which a changed node is reachable in at most
   M - 1 steps (a breadth-first search backwards). Every route of an unaffected start node is
   the base route with the start id mapped: same path code, turn pattern and descriptors.

Pass builder (:func:`build_routes`, the default). The base's routes stage must record the
base graph's digest (its rows are that graph's routes). Counts: per length, the base's rows,
less those of the dropped base start nodes (not mapped to an unaffected new one; counted on
the base graph), plus those of the affected start nodes (counted on the new graph per fine
bucket); they give each length's ``n_buckets`` as in a full build, and every length must
hold exactly that many rows when written. Then, in passes as in
:mod:`bsdpipe.stages.passes` (the pass's rows: the affected start nodes' only), the affected
start nodes are searched, and per (length, bucket) partition (threads): its rows of the
affected start nodes sorted by (tp, start, path); the base rows of that partition decoded
(the same bucket, or the old buckets feeding it if the count changed) with the rows of
dropped start nodes left out and the start ids mapped; both merged (the base file is sorted
by (tp, start, path) and the map keeps the order of start nodes, so the mapped rows stay
sorted; several source files or a map that reorders starts are sorted whole instead); the
file written by the full build's writer. So the rows, the files and the content hash equal a
full build's.

What it saves, and what it cannot: every (length, bucket) file is written again (a start
node's routes fall in every turn-pattern bucket; removed locations shift the dense node ids,
and every file records its version's build digest, so no base file is ever byte-identical to
the new one and none can be linked), and writing (zstd) is ~70 % of a full pass build's CPU
(Vancouver, 115.7 M routes: search ~11-15, sort ~8-9, write ~53-63 CPU s). Decoding and
merging the reused rows (~70-90 + ~25 ns a row) replaces searching and sorting them
(~165-205 ns a row), so the saving grows with the unaffected share and is never a loss
(Vancouver, a street and a building changed: 0.82 of a full pass build's wall and CPU;
London: the same within noise; README, "Incremental rebuilds").

:func:`build_routes_full` builds the stage whole with the pass builder and records the same
change set.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
from numba import njit

from bsdpipe.core.config import Config
from bsdpipe.core.errors import WarehouseError
from bsdpipe.core.progress import Progress
from bsdpipe.stages import passes
from bsdpipe.stages.routedfs import FINE, ROW_WORDS, list_pass, mix64, sorted_columns
from bsdpipe.stages.routes import (
    BUCKET_HASH,
    FORMAT_VERSION,
    SCHEMA,
    GraphArrays,
    check_max_len,
    graph_for,
    n_buckets_for,
    record_results,
    routes_digest,
    routes_info,
    write_bucket,
    writer_kwargs,
)
from bsdpipe.stages.routes import drop_work as _drop_work
from bsdpipe.store import layout
from bsdpipe.store.graph_io import load_graph_arrays
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

COLS = ("start", "path", "tp", "d0", "d1", "d2")  # the route columns, in kernel order
_KEY = ["way_id", "u", "v", "length_mm", "k", "i"]


def location_keys(version: Version) -> pl.DataFrame:
    """location_id and its structural key (module docstring) for a version's graph."""
    from bsdpipe.store import integrity

    integrity.check_read(layout.graph_file(version.stage_path("graph"), "locations"),
                         version.stage_path("map") / "roads.parquet")
    locs = pl.read_parquet(layout.graph_file(version.stage_path("graph"), "locations"),
                           columns=["location_id", "segment_id", "way_id"])
    roads = pl.from_arrow(pq.read_table(version.stage_path("map") / "roads.parquet",
                                        columns=["segment_id", "u", "v", "length_m"]))
    df = locs.join(roads, on="segment_id", how="left").sort("location_id")
    return df.with_columns(
        (pl.col("length_m") * 1000).round().cast(pl.Int64).alias("length_mm"),
        pl.len().over("segment_id").alias("k"),
        (pl.col("location_id") - pl.col("location_id").min().over("segment_id")).alias("i"),
    ).select("location_id", *_KEY)


def _unique_keys(df: pl.DataFrame) -> pl.DataFrame:
    return df.filter(pl.len().over(_KEY) == 1)


def match_nodes(base: Version, new: Version, base_ga: GraphArrays, new_ga: GraphArrays
                ) -> tuple[np.ndarray, np.ndarray]:
    """(base node of each new node, new node of each base node), -1 where none."""
    kb, kn = _unique_keys(location_keys(base)), _unique_keys(location_keys(new))
    j = kn.join(kb, on=_KEY, how="inner", suffix="_base")
    loc_map = np.full(new_ga.n_locations, -1, np.int64)
    loc_map[j["location_id"].to_numpy()] = j["location_id_base"].to_numpy()

    def first_and_count(ga: GraphArrays) -> tuple[np.ndarray, np.ndarray]:
        loc = ga.node_location.astype(np.int64)
        cnt = np.bincount(loc, minlength=ga.n_locations)
        first = np.full(ga.n_locations, loc.size, np.int64)
        np.minimum.at(first, loc, np.arange(loc.size))
        return first, cnt

    fb, cb = first_and_count(base_ga)
    fn, cn = first_and_count(new_ga)
    nl = new_ga.node_location.astype(np.int64)
    rank = np.arange(nl.size) - fn[nl]
    bl = loc_map[nl]
    ok = (bl >= 0)
    ok[ok] &= cb[bl[ok]] == cn[nl[ok]]
    old_of_new = np.full(nl.size, -1, np.int64)
    old_of_new[ok] = fb[bl[ok]] + rank[ok]
    new_of_old = np.full(base_ga.n_nodes, -1, np.int64)
    new_of_old[old_of_new[ok]] = np.flatnonzero(ok)
    return old_of_new, new_of_old


def changed_nodes(base_ga: GraphArrays, new_ga: GraphArrays, old_of_new: np.ndarray,
                  new_of_old: np.ndarray) -> np.ndarray:
    """bool[N new]: the node differs in anything a route of it depends on (module docstring)."""
    n = new_ga.n_nodes
    dirty = old_of_new < 0
    m = np.flatnonzero(~dirty)
    o = old_of_new[m]
    dirty[m[new_ga.bsd[m] != base_ga.bsd[o]]] = True
    deg_n = np.diff(new_ga.indptr)
    deg_o = np.diff(base_ga.indptr)
    dirty[m[deg_n[m] != deg_o[o]]] = True
    m = np.flatnonzero(~dirty)
    o = old_of_new[m]
    d = deg_n[m]
    if d.sum():
        rep_n = np.repeat(new_ga.indptr[m], d)
        rep_o = np.repeat(base_ga.indptr[o], d)
        within = np.arange(int(d.sum())) - np.repeat(np.cumsum(d) - d, d)
        en, eo = rep_n + within, rep_o + within
        bad = ((new_of_old[base_ga.dst[eo]] != new_ga.dst[en])
               | (base_ga.turn[eo] != new_ga.turn[en]))
        per = np.bincount(np.repeat(np.arange(m.size), d), weights=bad, minlength=m.size)
        dirty[m[per > 0]] = True
    assert dirty.shape == (n,)
    return dirty


def affected_starts(ga: GraphArrays, changed: np.ndarray, depth: int) -> np.ndarray:
    """bool[N]: nodes from which a changed node is reachable in at most ``depth`` steps."""
    src = np.repeat(np.arange(ga.n_nodes), np.diff(ga.indptr))
    dst = ga.dst.astype(np.int64)
    seen = changed.copy()
    frontier = changed.copy()
    for _ in range(depth):
        hit = frontier[dst]
        nxt = np.zeros_like(seen)
        nxt[src[hit]] = True
        nxt &= ~seen
        if not nxt.any():
            break
        seen |= nxt
        frontier = nxt
    return seen


def compatible(base: Version, cfg: Config) -> str | None:
    """None if ``base``'s routes can be reused under ``cfg``; else why not."""
    try:
        info = routes_info(base)
    except WarehouseError as e:
        return str(e)
    if info.get("format") != FORMAT_VERSION or info.get("bucket_hash") != BUCKET_HASH:
        return f"{base.name}'s routes have another format ({info.get('format')})"
    if int(info.get("max_len", -1)) != cfg.routes.max_len:
        return f"{base.name} was built with routes.max_len {info.get('max_len')}"
    return None


@njit(cache=True, nogil=True)
def gather_rows(start, path, tp, d0, d1, d2, new_of_old, reuse, want, hashed, n_buckets):
    """Rows (R, 6) whose start maps to a new start with reuse[new] set, the start mapped;
    with ``hashed`` only rows whose bucket (splitmix64(tp) % n_buckets) is ``want``."""
    n = start.shape[0]
    keep = np.zeros(n, np.bool_)
    c = 0
    for i in range(n):
        s = new_of_old[start[i]]
        if s >= 0 and reuse[s]:
            if hashed:
                z = tp[i] + np.uint64(0x9E3779B97F4A7C15)
                z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
                z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
                z = z ^ (z >> np.uint64(31))
                if np.int64(z % np.uint64(n_buckets)) != want:
                    continue
            keep[i] = True
            c += 1
    rows = np.empty((c, 6), np.uint64)
    p = 0
    for i in range(n):
        if keep[i]:
            rows[p, 0] = new_of_old[start[i]]
            rows[p, 1] = path[i]
            rows[p, 2] = tp[i]
            rows[p, 3] = d0[i]
            rows[p, 4] = d1[i]
            rows[p, 5] = d2[i]
            p += 1
    return rows


# -- the pass builder with the base version's rows ---------------------------------------------
class Change:
    """The change between a base version's graph and a new one: node match, changed nodes,
    affected start nodes (module docstring, steps 1-3)."""

    def __init__(self, version: Version, cfg: Config, base: Version, ga: GraphArrays):
        t0 = time.perf_counter()
        self.m = check_max_len(cfg.routes.max_len)
        self.ga = ga
        self.bga = load_graph_arrays(base)
        self.old_of_new, self.new_of_old = match_nodes(base, version, self.bga, ga)
        self.changed = changed_nodes(self.bga, ga, self.old_of_new, self.new_of_old)
        self.affected = affected_starts(ga, self.changed, self.m - 1)
        self.seconds = time.perf_counter() - t0

    def record(self, base: Version) -> dict[str, Any]:
        """The change set's description of the change (no costs)."""
        ga = self.ga
        return {
            "base_version": base.name,
            "changed_nodes": int(self.changed.sum()),
            "changed_locations": int(np.unique(ga.node_location[self.changed]).size),
            # base nodes gone or changed (their routes vanish with them)
            "base_nodes_gone": int((self.new_of_old < 0).sum()),
            "nodes": int(ga.n_nodes), "base_nodes": int(self.bga.n_nodes),
            "affected_start_nodes": int(self.affected.sum()),
            "depth": self.m - 1,
        }


@njit(cache=True, nogil=True)
def _merge_base(bs, bp, bt, b0, b1, b2, keep_map, want, hashed, n_buckets,
                a_s, a_p, a_t, a0, a1, a2, o_s, o_p, o_t, o0, o1, o2):
    """Merge the base rows (b*, sorted by (tp, start, path)) whose start maps to a new start
    (``keep_map[start] >= 0``; with ``hashed`` only those whose bucket splitmix64(tp) %
    n_buckets is ``want``), their start mapped, with the enumerated rows (a*, sorted by
    (tp, start, path); their starts are never a mapped one) into o* in (tp, start, path)
    order. The map must keep the order of the starts. Returns the rows written, or -1 - i when base row i names a start outside
    ``keep_map``."""
    nbase = bs.shape[0]
    na = a_s.shape[0]
    nmap = keep_map.shape[0]
    i = 0
    j = 0
    k = 0
    while True:
        s = -1
        while i < nbase:
            if bs[i] >= nmap:
                return -1 - i
            s = keep_map[bs[i]]
            if s >= 0:
                if not hashed:
                    break
                if np.int64(mix64(bt[i]) % np.uint64(n_buckets)) == want:
                    break
            s = -1
            i += 1
        if s < 0:
            break
        t = bt[i]
        us = np.uint32(s)
        while j < na and (a_t[j] < t or (a_t[j] == t and a_s[j] < us)):
            o_s[k] = a_s[j]
            o_p[k] = a_p[j]
            o_t[k] = a_t[j]
            o0[k] = a0[j]
            o1[k] = a1[j]
            o2[k] = a2[j]
            j += 1
            k += 1
        o_s[k] = us
        o_p[k] = bp[i]
        o_t[k] = t
        o0[k] = b0[i]
        o1[k] = b1[i]
        o2[k] = b2[i]
        k += 1
        i += 1
    while j < na:
        o_s[k] = a_s[j]
        o_p[k] = a_p[j]
        o_t[k] = a_t[j]
        o0[k] = a0[j]
        o1[k] = a1[j]
        o2[k] = a2[j]
        j += 1
        k += 1
    return k


def _read_columns(files: list[Path]) -> list[list[np.ndarray]]:
    """The six columns of each file, decoded in this thread (``pq.read_table`` would decode
    in the dataset scanner's own threads: ~20 % more CPU, most of it not in this thread's
    time)."""
    from bsdpipe.store import integrity

    integrity.check_read(*files)
    out = []
    for f in files:
        t = pq.ParquetFile(f).read(columns=list(COLS), use_threads=False)
        out.append([np.ascontiguousarray(t.column(c).to_numpy()) for c in COLS])
    return out


def _code_bits(radix: int) -> int:
    """``max_code_bits`` of a largest radix (as :func:`bsdpipe.stages.routes.record_results`)."""
    return (radix - 1).bit_length() if radix < (1 << 64) - 1 else 65


def _cells(ga: GraphArrays, m: int, starts: np.ndarray, workers: int
           ) -> tuple[np.ndarray, np.ndarray, int]:
    """(routes per (chunk, length, fine) of the start nodes ``starts`` in chunks, the chunk
    bounds into ``starts``, the largest radix of their routes)."""
    nch = max(1, min(starts.size, passes.CHUNKS_PER_WORKER * workers))
    bounds = np.arange(nch + 1, dtype=np.int64) * starts.size // nch
    radix = np.ones(nch, np.uint64)
    cells = passes.count_cells(ga, m, bounds, workers, starts=starts, radix=radix)
    return cells, bounds, int(radix.max())


class _Buffers(threading.local):
    """One thread's output columns, grown as needed (no fresh pages per partition)."""

    def get(self, n: int) -> list[np.ndarray]:
        cols = getattr(self, "cols", None)
        if cols is None or cols[0].size < n:
            size = max(n, int(1.25 * (cols[0].size if cols else 0)))
            cols = self.cols = [np.empty(size, np.uint32)] + [np.empty(size, np.uint64)
                                                               for _ in range(5)]
        return cols


def build_routes(version: Version, cfg: Config, base: Version, workers: int = 1,
                 graph: Any = None, change: Change | None = None) -> dict[str, Any]:
    """The routes stage of ``version`` (map and graph done) in passes
    (:mod:`bsdpipe.stages.passes`) with ``base``'s rows for every start node no change can
    reach (see the module docstring, "Pass builder"). Returns the change set and its cost."""
    t0 = time.perf_counter()
    cpu0 = sum(os.times()[:2])
    ga = graph_for(version, graph)
    ch = change or Change(version, cfg, base, ga)
    m, rc = ch.m, cfg.routes
    workers = max(1, workers)
    binfo = routes_info(base)
    if binfo.get("graph_digest") != ch.bga.digest():
        raise WarehouseError(
            f"{base.path}: its routes were built from another graph (graph digest "
            f"{binfo.get('graph_digest')}, its graph's is {ch.bga.digest()}), so they cannot be "
            "reused. Rebuild without `osc` (a full build).")
    t_match = time.perf_counter() - t0

    keep = ~ch.affected  # every unaffected start node has a base node (unmatched = changed)
    if (ch.old_of_new[keep] < 0).any():
        raise WarehouseError("incremental plan: an unaffected start node without a base node")
    keep_map = np.full(ch.bga.n_nodes, -1, np.int64)  # base start -> new start, kept rows only
    keep_map[ch.old_of_new[keep]] = np.flatnonzero(keep)
    ordered = bool(np.all(np.diff(ch.old_of_new[keep]) > 0))
    aff = np.flatnonzero(ch.affected).astype(np.int64)
    dropped = np.flatnonzero(keep_map < 0).astype(np.int64)
    # counts: the base's per length, less its dropped start nodes' (on the base graph), plus
    # the affected start nodes' (on the new graph, per fine bucket: the passes' layout)
    cells, bounds, aff_radix = _cells(ga, m, aff, workers)
    nch = bounds.size - 1
    totals = cells.sum(axis=0, dtype=np.int64)
    dcells, _, drop_radix = _cells(ch.bga, m, dropped, workers)
    drop_len = dcells.sum(axis=(0, 2), dtype=np.int64)
    base_len = np.zeros(m, np.int64)
    for k, e in binfo["lengths"].items():
        base_len[int(k) - 1] = int(e.get("rows") or 0)
    kept_len = base_len - drop_len
    if (kept_len < 0).any():
        raise WarehouseError(f"{base.path}: its manifest counts fewer routes than its graph "
                             "has; rebuild without `osc` (a full build).")
    per_len = kept_len + totals.sum(axis=1)
    nbs: dict[int, int] = {}
    for length in range(1, m + 1):
        if per_len[length - 1]:
            nbs[length] = n_buckets_for(length, int(per_len[length - 1]), rc)
    # max_code_bits: the kept start nodes' routes are the base's; the base's largest radix is
    # a kept start node's unless a dropped one reaches its bits (then count the new graph)
    base_bits = int(binfo.get("max_code_bits", 65))
    if _code_bits(drop_radix) < base_bits:
        code_bits = max(base_bits, _code_bits(aff_radix))
    else:
        code_bits = _code_bits(_cells(ga, m, np.arange(ga.n_nodes, dtype=np.int64),
                                      workers)[2])
    limit = passes.pass_rows_limit(cfg)
    plan = passes.plan_passes(totals, nbs, limit, keep_empty=True)
    t_count = time.perf_counter() - t0 - t_match

    base_nb = {int(k): int(e["n_buckets"]) for k, e in binfo["lengths"].items() if e.get("rows")}
    broot = base.stage_path("routes")
    indptr, dst, turn, loc, bsd, n_loc = passes.csr_arrays(ga)
    kw = writer_kwargs(rc)
    info: dict[str, Any] = {
        "max_len": m, "bucket_hash": BUCKET_HASH, "digest": routes_digest(ga, cfg),
        "graph_digest": ga.digest(), "format": FORMAT_VERSION, "row_order": "tp, start, path",
        "columns": list(COLS), "builder": "stages.incremental",
        "base_version": base.name, "n_passes": len(plan), "pass_rows_limit": limit,
        "chunks": nch, "count_seconds": round(t_count, 3), "lengths": {},
    }
    lock = threading.Lock()
    split = {"search": 0.0, "sort": 0.0, "read": 0.0, "merge": 0.0, "write": 0.0}
    bufs = _Buffers()
    results: list[tuple[int, int, int, int, int]] = []
    resorted = [0]
    max_rows = max((sum(u[4] for u in units) for units in plan), default=0)
    buf = np.empty((max(max_rows, 1), ROW_WORDS), np.uint64)
    dummy = np.zeros((1, 1), np.int64)
    prog = Progress(sum(len(u) for u in plan), "routes: write")

    def base_files(length: int, bucket: int, nb: int) -> tuple[list[Path], bool]:
        """The base files holding this partition's rows; True: filter them by bucket."""
        nb_old = base_nb.get(length)
        if nb_old is None:
            return [], False
        if nb <= nb_old:  # old buckets b' with b' % nb == bucket, whole
            return [f for b in range(bucket, nb_old, nb)
                    for f in layout.length_files(broot, length, b)], False
        return layout.length_files(broot, length, bucket % nb_old), True

    def one(task: tuple[int, int, int, int]) -> tuple[int, int, int, int, int]:
        length, bucket, lo, hi = task
        nb = nbs[length]
        c0 = time.thread_time()
        a = sorted_columns(buf[lo:hi], length)
        c1 = time.thread_time()
        files, hashed = base_files(length, bucket, nb)
        src = _read_columns(files)
        c2 = time.thread_time()
        if len(src) <= 1 and ordered:  # both sorted by (tp, start, path): merge
            b = src[0] if src else [np.empty(0, np.uint32)] + [np.empty(0, np.uint64)] * 5
            out = bufs.get(b[0].size + a[0].size)
            k = _merge_base(*b, keep_map, bucket, hashed, nb, *a, *out)
            if k < 0:
                raise WarehouseError(
                    f"{files[0]}: row {-1 - k} names a start node outside the base graph "
                    f"({ch.bga.n_nodes} nodes); the base version does not match its graph. "
                    "Rebuild without `osc` (a full build).")
            cols = [c[:k] for c in out]
        else:  # several base files, or a node match that reorders start nodes: sort
            with lock:
                resorted[0] += 1
            everyone = np.ones(ga.n_nodes, np.bool_)
            parts = [gather_rows(c[0].astype(np.int64), *c[1:], keep_map, everyone, bucket,
                             hashed, nb) for c in src]
            cols = sorted_columns(np.concatenate([*parts, buf[lo:hi]]), length)
        c3 = time.thread_time()
        res = write_bucket(tmp, length, bucket, pa.table(cols, schema=SCHEMA), rc, kw)
        c4 = time.thread_time()
        with lock:
            prog.update()
            split["sort"] += c1 - c0
            split["read"] += c2 - c1
            split["merge"] += c3 - c2
            split["write"] += c4 - c3
        return res

    t_search = 0.0
    with version.write_stage("routes", info) as tmp:
        for units in plan:
            ts = time.perf_counter()
            pos, starts = passes.pass_layout(cells, units)
            if sum(u[4] for u in units):
                sel = np.full((m, FINE), -1, np.int32)
                for i, (length, _, a_, b_, _) in enumerate(units):
                    sel[length - 1, a_:b_] = i
                depth = max(u[0] for u in units if u[4])

                def search(c: int, pos=pos, sel=sel, depth=depth) -> None:
                    c0 = time.thread_time()
                    list_pass(indptr, dst, turn, loc, bsd, n_loc, aff, int(bounds[c]),
                              int(bounds[c + 1]), depth, 3, dummy, pos[c], buf,
                              np.ones(1, np.uint64), sel)
                    with lock:
                        split["search"] += time.thread_time() - c0

                passes.map_threads(search, list(range(nch)), workers)
            t_search += time.perf_counter() - ts
            results += passes.map_threads(one, [(u[0], u[1], lo, lo + u[4])
                                         for u, lo in zip(units, starts, strict=True)], workers)
        buf = None
        prog.close()
        # every length must hold the rows counted (base less dropped plus affected)
        record_results(info, results, nbs, per_len.tolist(), 1)
        info["max_code_bits"] = code_bits
        info["max_pass_rows"] = max_rows
        info["write_seconds"] = round(time.perf_counter() - t0 - t_count - t_match, 3)
        info["cpu_seconds"] = round(sum(os.times()[:2]) - cpu0, 3)
        info["split_cpu_seconds"] = {k: round(v, 3) for k, v in split.items()}
    _drop_work(version)
    total = int(per_len.sum())
    enumerated = int(totals.sum())
    out = ch.record(base)
    out.update({
        "builder": "reuse",
        "rebuilt_start_nodes": int(aff.size),
        "passes": {"total": len(plan), "partitions": sum(len(u) for u in plan),
                   "sorted_whole": int(resorted[0])},
        "routes": {"total": total, "reused": total - enumerated, "enumerated": enumerated},
        "seconds": {"match": round(ch.seconds, 3), "count": round(t_count, 3),
                    "enumerate": round(t_search, 3), "write": info["write_seconds"],
                    "split_cpu": info["split_cpu_seconds"],
                    "total": round(time.perf_counter() - t0, 3)},
    })
    log.info("incremental routes: %d changed nodes, %d of %d start nodes affected; %d of %d "
             "routes reused", out["changed_nodes"], out["affected_start_nodes"], ga.n_nodes,
             total - enumerated, total)
    return out


def build_routes_full(version: Version, cfg: Config, base: Version, workers: int = 1,
                      graph: Any = None) -> dict[str, Any]:
    """The routes stage of ``version`` built whole by the pass builder
    (:func:`bsdpipe.stages.passes.build_routes`), with the change set (changed and affected
    nodes) of the change from ``base`` recorded as for the builders that reuse rows."""
    t0 = time.perf_counter()
    ga = graph_for(version, graph)
    ch = Change(version, cfg, base, ga)
    t1 = time.perf_counter()
    passes.build_routes(version, cfg, graph=ga, workers=workers)
    t_routes = time.perf_counter() - t1
    total = int(version.stage_info("routes")["total"])
    out = ch.record(base)
    out.update({
        "builder": "full",
        "rebuilt_start_nodes": int(ga.n_nodes),
        "routes": {"total": total, "reused": 0, "enumerated": total},
        "seconds": {"match": round(ch.seconds, 3), "routes": round(t_routes, 3),
                    "total": round(time.perf_counter() - t0, 3)},
    })
    return out
