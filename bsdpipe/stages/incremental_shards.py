"""Incremental route stage through the shard builder (``--routes-builder shards``): the rows
of unaffected start nodes taken from the base version by the shard finalize
(:mod:`bsdpipe.stages.incremental` describes the match, the changed and affected nodes, and
why the pass builder's reuse there is the default)."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from bsdpipe.core.config import Config
from bsdpipe.core.errors import WarehouseError
from bsdpipe.core.progress import Progress
from bsdpipe.stages import shards
from bsdpipe.stages.incremental import (
    COLS,
    affected_starts,
    changed_nodes,
    gather_rows,
    match_nodes,
)
from bsdpipe.stages.routes import check_max_len, graph_for, routes_info
from bsdpipe.store import integrity, layout
from bsdpipe.store.graph_io import load_graph_arrays
from bsdpipe.store.warehouse import Version

log = logging.getLogger("bsdpipe.stages.incremental")

#: at most this many runs of affected start nodes (shorter unaffected gaps are rebuilt too)
MAX_RUNS = 16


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


def build_routes_shards(version: Version, cfg: Config, base: Version, workers: int = 1,
                        graph: Any = None) -> dict[str, Any]:
    """The routes stage of ``version`` (map and graph done) through the shard builder
    (scratch shard folders, then :func:`bsdpipe.stages.shards.finalize`), reusing ``base``'s
    rows for every start node no change can reach; returns the change set and its cost."""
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
            "graph. Rebuild without `osc` (a full build).")
    reused_rows = base_rows.rows
    t_reuse = base_rows.seconds + (t3 - t2)
    total = int(per_len.sum())
    changed_locs = np.unique(ga.node_location[changed]).size
    out = {
        "builder": "shards",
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


class BaseRows:
    """The rows of reused start nodes for one new (length, bucket), read from the base
    version's files of that length: the same bucket when the bucket count is unchanged (the
    bucket is a function of the turn pattern), else the old buckets that feed it. Counts the
    rows per new start node (:attr:`got`) for the check against the new graph's counts."""

    COLS = COLS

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
                integrity.check_read(f)  # the base version's file, against its record
                t = pq.read_table(f, columns=list(self.COLS))
                arr = [np.ascontiguousarray(t.column(c).to_numpy()) for c in self.COLS]
                del t
                parts.append(gather_rows(arr[0].astype(np.int64), *arr[1:], self.new_of_old,
                                     self.reuse, bucket, hashed, n_buckets))
        rows = np.concatenate(parts) if parts else np.empty((0, 6), np.uint64)
        per = np.bincount(rows[:, 0].astype(np.int64), minlength=self.got.size)
        with self._lock:
            self.got += per
            self.rows += rows.shape[0]
            self.seconds += time.perf_counter() - t0
        return rows
