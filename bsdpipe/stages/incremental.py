"""Incremental route stage: rebuild only the start nodes whose routes can touch a change.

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
4. **Plan**: consecutive start-node ranges, split where affected and unaffected nodes meet
   (the shortest unaffected gaps are rebuilt too, to keep the shard count small), each within
   the usual shard limits. Affected ranges are enumerated as in a full build
   (:func:`bsdpipe.stages.shards.build_shard`); unaffected ranges get shard folders without
   rows (:func:`bsdpipe.stages.shards.write_empty_shard`), and the usual finalize, writing each (length, bucket) file, takes their rows from the
   base version's file(s) of that bucket (:class:`BaseRows`: the bucket is a function of the
   turn pattern, so the same bucket, or the old buckets feeding it if the count changed).

A count pass over the whole new graph (one depth-first search per start node, no rows) gives
each start's route count and largest radix; reused base rows that do not add up to those
counts are an error (the routes stage is removed), never a published version. The rows, the files and the content hash
equal those of a full build of the same extract (finalize sorts every bucket by
(tp, start, path), whatever the shard plan).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow.parquet as pq
from numba import njit

from bsdpipe.core.config import Config
from bsdpipe.core.errors import WarehouseError
from bsdpipe.core.progress import Progress
from bsdpipe.stages import shards
from bsdpipe.stages.routes import (
    BUCKET_HASH,
    FORMAT_VERSION,
    GraphArrays,
    check_max_len,
    graph_for,
    routes_info,
)
from bsdpipe.store import layout
from bsdpipe.store.graph_io import load_graph_arrays
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

#: at most this many runs of affected start nodes (shorter unaffected gaps are rebuilt too)
MAX_RUNS = 16
_KEY = ["way_id", "u", "v", "length_mm", "k", "i"]


def location_keys(version: Version) -> pl.DataFrame:
    """location_id and its structural key (module docstring) for a version's graph."""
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


def _runs(mask: np.ndarray, max_runs: int) -> list[tuple[int, int, bool]]:
    """Consecutive (lo, hi, affected) runs of start nodes, at most ``max_runs`` affected ones:
    the shortest unaffected gaps between affected runs are rebuilt too (each run is at least
    one scratch shard, and every shard costs finalize one read per bucket)."""
    m = mask.copy()
    idx = np.flatnonzero(np.diff(np.r_[0, m.astype(np.int8), 0]))
    starts, ends = idx[::2], idx[1::2]  # affected runs [starts, ends)
    if starts.size > max_runs:
        gaps = starts[1:] - ends[:-1]
        for g in np.argsort(gaps, kind="stable")[:starts.size - max_runs]:
            m[ends[g]:starts[g + 1]] = True
    out = []
    n = m.size
    lo = 0
    while lo < n:
        v = bool(m[lo])
        nz = np.flatnonzero(m[lo:] != v)
        hi = lo + int(nz[0]) if nz.size else n
        out.append((lo, hi, v))
        lo = hi
    return out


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


def build_routes(version: Version, cfg: Config, base: Version, workers: int = 1,
                 graph: Any = None) -> dict[str, Any]:
    """The routes stage of ``version`` (map and graph done), reusing ``base``'s rows for every
    start node no change can reach; returns the change set and its cost."""
    t0 = time.perf_counter()
    m = check_max_len(cfg.routes.max_len)
    ga = graph_for(version, graph)
    bga = load_graph_arrays(base)
    old_of_new, new_of_old = match_nodes(base, version, bga, ga)
    changed = changed_nodes(bga, ga, old_of_new, new_of_old)
    # base nodes gone or changed (their routes vanish with them); reported, not needed for
    # correctness: a changed base node's predecessors are changed new nodes (their lists differ)
    base_gone = int((new_of_old < 0).sum())
    affected = affected_starts(ga, changed, m - 1)
    t_match = time.perf_counter() - t0
    per_start, per_len, per_radix = shards.count_routes(ga, m, radix=True)
    max_rows = shards.plan_rows_limit(cfg, int(per_len.sum()), workers)
    ranges, rebuilt = [], []
    for lo, hi, aff in _runs(affected, MAX_RUNS):
        for a, b in shards.plan_shards(per_start[lo:hi], cfg.routes.shard_start_nodes, max_rows):
            ranges.append((lo + a, lo + b))
            rebuilt.append(aff)
    shards.save_plan(version, cfg, ga, ranges, per_start, per_len, max_rows,
                     time.perf_counter() - t0 - t_match)
    t_count = time.perf_counter() - t0 - t_match
    full_plan = shards.plan_shards(per_start, cfg.routes.shard_start_nodes, max_rows)
    touched = sum(bool(affected[a:b].any()) for a, b in full_plan)

    t1 = time.perf_counter()
    todo = [i for i, r in enumerate(rebuilt) if r]
    prog = Progress(len(todo), "routes: rebuilt shards")
    folders: dict[int, Path] = {}
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            for i, f in zip(todo, ex.map(lambda i: shards.build_shard(
                    version, cfg, i, graph=ga, workers=workers), todo), strict=True):
                folders[i] = f
                prog.update()
    else:
        for i in todo:
            folders[i] = shards.build_shard(version, cfg, i, graph=ga, workers=workers)
            prog.update()
    prog.close()
    t_enum = time.perf_counter() - t1

    # reused ranges: shard folders without rows; finalize takes their rows from the base
    t2 = time.perf_counter()
    reused_idx = [i for i, r in enumerate(rebuilt) if not r]
    reuse = np.zeros(ga.n_nodes, bool)
    for i in reused_idx:
        lo, hi = ranges[i]
        reuse[lo:hi] = True
        folders[i] = shards.write_empty_shard(
            version, cfg, i, int(per_radix[lo:hi].max()) if hi > lo else 1, graph=ga)
    base_rows = BaseRows(base, reuse & ~affected, new_of_old)
    if (reuse & affected).any():
        raise WarehouseError("incremental plan: an affected start node in a reused range")
    t3 = time.perf_counter()
    shards.finalize(version, cfg, [folders[i] for i in range(len(ranges))], graph=ga,
                    workers=workers, extra=base_rows if reused_idx else None)
    t_final = time.perf_counter() - t3
    bad = np.flatnonzero(reuse & (base_rows.got != per_start))
    if bad.size:
        import shutil

        shutil.rmtree(version.stage_path("routes"), ignore_errors=True)
        b = int(bad[0])
        raise WarehouseError(
            f"{base.path}: start node {b} has {base_rows.got[b]} routes in the base version, "
            f"the new graph counts {per_start[b]}; the base version does not match its "
            "graph. Rebuild without --osc (a full build).")
    reused_rows = base_rows.rows
    t_reuse = base_rows.seconds + (t3 - t2)
    total = int(per_len.sum())
    changed_locs = np.unique(ga.node_location[changed]).size
    out = {
        "base_version": base.name,
        "changed_nodes": int(changed.sum()), "changed_locations": int(changed_locs),
        "base_nodes_gone": base_gone,
        "nodes": int(ga.n_nodes), "base_nodes": int(bga.n_nodes),
        "affected_start_nodes": int(affected.sum()),
        "rebuilt_start_nodes": int(sum(b - a for (a, b), r in zip(ranges, rebuilt, strict=True)
                                       if r)),
        "shards": {"rebuilt": len(todo), "reused": len(reused_idx), "total": len(ranges)},
        "full_plan_shards": {"touched": int(touched), "total": len(full_plan)},
        "routes": {"total": total, "reused": int(reused_rows),
                   "enumerated": total - int(reused_rows)},
        "depth": m - 1,
        "seconds": {"match": round(t_match, 3), "count": round(t_count, 3),
                    "enumerate": round(t_enum, 3),
                    "finalize": round(t_final, 3), "reuse_in_finalize": round(t_reuse, 3),
                    "total": round(time.perf_counter() - t0, 3)},
    }
    log.info("incremental routes: %d changed nodes, %d of %d start nodes affected; shards "
             "rebuilt %d of %d, %d of %d routes reused", out["changed_nodes"],
             out["affected_start_nodes"], ga.n_nodes, len(todo), len(ranges), reused_rows, total)
    return out


@njit(cache=True, nogil=True)
def _gather(start, path, tp, d0, d1, d2, new_of_old, reuse, want, hashed, n_buckets):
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


class BaseRows:
    """The rows of reused start nodes for one new (length, bucket), read from the base
    version's files of that length: the same bucket when the bucket count is unchanged (the
    bucket is a function of the turn pattern), else the old buckets that feed it. Counts the
    rows per new start node (:attr:`got`) for the check against the new graph's counts."""

    COLS = ("start", "path", "tp", "d0", "d1", "d2")

    def __init__(self, base: Version, reuse: np.ndarray, new_of_old: np.ndarray):
        self.root = base.stage_path("routes")
        self.nb = {int(k): int(e["n_buckets"]) for k, e in routes_info(base)["lengths"].items()
                   if e.get("rows")}
        self.reuse, self.new_of_old = reuse, new_of_old
        self.got = np.zeros(reuse.size, np.int64)
        self.rows = 0
        self.seconds = 0.0
        self._lock = threading.Lock()

    def __call__(self, length: int, bucket: int, n_buckets: int) -> np.ndarray:
        t0 = time.perf_counter()
        nb_old = self.nb.get(length)
        if nb_old is None:
            return np.empty((0, 6), np.uint64)
        if n_buckets <= nb_old:  # old buckets b' with b' % n_buckets == bucket, whole
            olds, hashed = list(range(bucket, nb_old, n_buckets)), False
        else:  # old bucket bucket % nb_old, only the rows now in this bucket
            olds, hashed = [bucket % nb_old], True
        parts = []
        for b in olds:
            for f in layout.length_files(self.root, length, b):
                t = pq.read_table(f, columns=list(self.COLS))
                arr = [np.ascontiguousarray(t.column(c).to_numpy()) for c in self.COLS]
                del t
                parts.append(_gather(arr[0].astype(np.int64), *arr[1:], self.new_of_old,
                                     self.reuse, bucket, hashed, n_buckets))
        rows = np.concatenate(parts) if parts else np.empty((0, 6), np.uint64)
        per = np.bincount(rows[:, 0].astype(np.int64), minlength=self.got.size)
        with self._lock:
            self.got += per
            self.rows += rows.shape[0]
            self.seconds += time.perf_counter() - t0
        return rows
