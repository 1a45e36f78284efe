"""Route stage without scratch files: the compiled route search runs once per pass over ALL
start nodes, each pass keeping only the rows of a set of whole (length, bucket) partitions in
one memory buffer, which are then sorted and written straight into the stage.

Same rows, same files (byte for byte) and the same ``routes.content_hash`` as the frontier
reference builder (``bsdpipe.stages.routes.reference``; the search, the fine buckets and the
sort are ``bsdpipe.stages.routedfs``, the writer ``routes.write_bucket``), and nothing is
written twice: a shard builder with scratch would write every route
as a 48-byte row and read it back, which needs ~48 bytes of free disk per route before
finalize (Vancouver 5.57 GB, stitched 500x London ~150 GB); this one needs none. The
route search is cheap next to sorting and compressing (Vancouver: one search over all
115.7 M routes ~1.5 CPU s, against ~40 CPU s to sort and write them), so searching once per
pass costs less than writing and reading scratch.

1. Count. Start nodes are cut into ``CHUNKS_PER_WORKER`` x workers chunks of consecutive
   nodes; one search per chunk (threads) counts the routes per (chunk, length, fine bucket)
   (int32 counts; a key overflow is an error here). The per-length totals give each
   length's ``n_buckets`` (``routes.n_buckets_for``).
2. Passes. The (length, bucket) partitions, longest length first, fill passes of at most
   ``pass_rows_limit`` rows each (half of ``routes.memory_mb``, 48 bytes a row;
   ``plan_passes``). A pass's search stops at its longest length (routes of n nodes grow
   geometrically with n: the passes of shorter routes cost less) and writes a route only
   when its (length, fine) is in the pass: one write cursor per (chunk, partition), placed
   from the counts, so the chunks write in parallel and each partition is one contiguous
   range of the buffer.
3. Write. Per (length, bucket) of the pass (threads): sort its range by (tp, start, path)
   and write ``length=NN/bucket=BB/part-0.parquet``.

Memory: the buffer (at most ``pass_rows_limit`` rows), the counts (chunks x M x 4096 x 4
bytes) and one partition per writing thread. Cost: the count and each pass search all
routes up to the pass's longest length (Vancouver, 115.7 M routes: ~2.5 CPU s each). A killed build starts its routes stage again
(the stage appears atomically; nothing half-written is left).
"""

from __future__ import annotations

import logging
import os
import resource
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from bsdpipe.core.config import Config
from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.core.heap import small_page_array
from bsdpipe.core.progress import Progress
from bsdpipe.stages.routedfs import (
    FINE,
    ROW_BYTES,
    ROW_WORDS,
    list_pass,
    range_pass,
    sorted_columns,
)
from bsdpipe.stages.routes import (
    BUCKET_HASH,
    COLUMNS,
    FORMAT_VERSION,
    SCHEMA,
    GraphArrays,
    check_max_len,
    drop_work,
    graph_for,
    n_buckets_for,
    record_results,
    routes_digest,
    write_bucket,
    writer_kwargs,
)
from bsdpipe.store.warehouse import Version

log = logging.getLogger("bsdpipe.stages.routes.passes")  # a child of the routes stage's logger

CHUNKS_PER_WORKER = 16  # start-node chunks per worker thread (load balance of the searches)


def pass_rows_limit(cfg: Config) -> int:
    """Rows one pass may hold: half of ``routes.memory_mb`` at 48 bytes a row."""
    return max(1 << 16, int(cfg.routes.memory_mb * (1 << 20) / 2 / ROW_BYTES))


def csr_arrays(ga: GraphArrays):
    return (ga.indptr.astype(np.int64), ga.dst.astype(np.int64), ga.turn.astype(np.bool_),
            ga.node_location.astype(np.int32), ga.bsd.astype(np.uint8), int(ga.n_locations))


def pass_usage() -> list[float]:
    """This process's [user s, system s, minor page faults] so far (all its threads): taken
    before and after each pass (the manifest's ``pass_tasks``)."""
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return [round(ru.ru_utime, 3), round(ru.ru_stime, 3), int(ru.ru_minflt)]


def map_threads(fn, items, workers: int) -> list:
    if workers > 1 and len(items) > 1:
        with ThreadPoolExecutor(workers) as ex:
            return list(ex.map(fn, items))
    return [fn(i) for i in items]


def count_cells(ga: GraphArrays, m: int, bounds: np.ndarray, workers: int = 1,
                starts: np.ndarray | None = None,
                radix: np.ndarray | None = None) -> np.ndarray:
    """Routes per (chunk, length, fine bucket), int32 (chunks, m, FINE); chunk c holds the
    start nodes [bounds[c], bounds[c + 1]), or ``starts[bounds[c]:bounds[c + 1]]`` when a
    list of start nodes is given. ``radix`` (uint64[chunks], optional): set to the largest
    radix (product of out-degrees) of each chunk's routes."""
    indptr, dst, turn, loc, bsd, n_loc = csr_arrays(ga)
    nch = len(bounds) - 1
    cells = np.zeros((nch, m, FINE), np.int32)
    dummy = np.zeros((1, 1), np.int64)
    nolim = np.zeros((1, 1), np.int32)

    def one(c: int) -> int:
        fc = np.zeros((m, FINE), np.int64)
        st = np.ones(1, np.uint64)
        args = (m, 1, fc, dummy, np.empty((0, ROW_WORDS), np.uint64), st, nolim)
        if starts is None:
            bad = range_pass(indptr, dst, turn, loc, bsd, n_loc, int(bounds[c]),
                             int(bounds[c + 1]), *args)
        else:
            bad = list_pass(indptr, dst, turn, loc, bsd, n_loc, starts, int(bounds[c]),
                            int(bounds[c + 1]), *args)
        cells[c] = fc
        if radix is not None:
            radix[c] = st[0]
        return bad

    bad = [b for b in map_threads(one, list(range(nch)), workers) if b >= 0]
    if bad:
        raise InputError(
            f"route key overflow: the product of out-degrees along a route from start node "
            f"{min(bad)} exceeds 2^64, so its path code does not fit uint64. Lower "
            f"routes.max_len (now {m}) or simplify the graph.")
    return cells


Unit = tuple[int, int, int, int, int]  # (length, bucket, fine a, fine b, rows)


def plan_passes(totals: np.ndarray, nbs: dict[int, int], limit: int,
                keep_empty: bool = False) -> list[list[Unit]]:
    """The (length, bucket) partitions of each pass: in order of length (longest first),
    then bucket, each pass filled up to ``limit`` rows (a partition over the limit alone
    gets a pass of its own). Length order lets a pass's search stop at its longest length:
    routes of n nodes grow geometrically with n, so the passes of short routes cost little.
    ``totals``: routes per (length, fine), (m, FINE); ``keep_empty``: also the partitions
    without rows in ``totals`` (of the lengths in ``nbs``)."""
    units: list[Unit] = []
    for j in range(totals.shape[0] - 1, -1, -1):
        nb = nbs.get(j + 1)
        if not nb:
            continue
        w = FINE // nb
        per = totals[j].reshape(nb, w).sum(axis=1)  # by fine order
        units += sorted((j + 1, _bucket_at(r * w, nb), r * w, (r + 1) * w, int(per[r]))
                        for r in range(nb) if per[r] or keep_empty)
    out: list[list[Unit]] = []
    cur: list[Unit] = []
    rows = 0
    for u in units:
        if cur and rows + u[4] > limit:
            out.append(cur)
            cur, rows = [], 0
        cur.append(u)
        rows += u[4]
    if cur:
        out.append(cur)
    return out


def pass_layout(cells: np.ndarray, units: list[Unit]) -> tuple[np.ndarray, list[int]]:
    """Buffer places of one pass: pos int64 (chunks, 1, units), where chunk c writes its next
    row of unit u (one write cursor per partition and chunk, not per fine bucket: a few
    hundred hot places instead of ~10^5), and the first row of each unit. Order: unit,
    chunk."""
    nch = cells.shape[0]
    per = np.stack([cells[:, length - 1, a:b].sum(axis=1, dtype=np.int64)
                    for length, _, a, b, _ in units], axis=1)  # (chunks, units)
    flat = per.T.ravel()  # unit-major
    ex = np.zeros_like(flat)
    np.cumsum(flat[:-1], out=ex[1:])
    pos = ex.reshape(len(units), nch).T.copy().reshape(nch, 1, len(units))
    starts = [int(x) for x in ex.reshape(len(units), nch)[:, 0]]
    return pos, starts


def build_routes(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> Path:
    """The whole routes stage in passes (see the module docstring); skipped when the
    published stage has this graph's and config's digest."""
    ga = graph_for(version, graph)
    m = check_max_len(cfg.routes.max_len)
    digest = routes_digest(ga, cfg)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == digest:
        drop_work(version)
        return version.stage_path("routes")
    rc = cfg.routes
    workers = max(1, workers)
    t0 = time.perf_counter()
    cpu0 = sum(os.times()[:2])  # process CPU (user + sys, all threads)
    nch = max(1, min(ga.n_nodes, CHUNKS_PER_WORKER * workers))
    bounds = np.arange(nch + 1, dtype=np.int64) * ga.n_nodes // nch
    cells = count_cells(ga, m, bounds, workers)
    totals = cells.sum(axis=0, dtype=np.int64)  # (m, FINE)
    rows_per_len = totals.sum(axis=1).tolist()
    nbs: dict[int, int] = {}
    for length in range(1, m + 1):
        if rows_per_len[length - 1]:
            nb = n_buckets_for(length, int(rows_per_len[length - 1]), rc)
            if FINE % nb:
                raise WarehouseError(f"n_buckets {nb} does not divide the {FINE} fine buckets.")
            nbs[length] = nb
    limit = pass_rows_limit(cfg)
    passes = plan_passes(totals, nbs, limit)
    t_count = time.perf_counter() - t0
    cpu_count = sum(os.times()[:2]) - cpu0
    log.info("routes: %d routes, %d passes (<= %d rows each), counted in %.1fs",
             sum(rows_per_len), len(passes), limit, t_count)
    indptr, dst, turn, loc, bsd, n_loc = csr_arrays(ga)
    kw = writer_kwargs(rc)
    info: dict[str, Any] = {
        "max_len": m, "bucket_hash": BUCKET_HASH, "digest": digest, "graph_digest": ga.digest(),
        "format": FORMAT_VERSION, "row_order": "tp, start, path", "columns": list(COLUMNS),
        "builder": "stages.passes", "n_passes": len(passes), "pass_rows_limit": limit,
        "chunks": nch, "count_seconds": round(t_count, 3),
        "count_cpu_seconds": round(cpu_count, 3), "lengths": {},
    }
    n_tasks = sum(len(units) for units in passes)
    prog = Progress(n_tasks, "routes: write")
    lock = threading.Lock()
    split = {"search": 0.0, "sort": 0.0, "write": 0.0}  # CPU seconds of the threads
    stats = np.ones(nch, np.uint64)
    results: list[tuple[int, int, int, int, int]] = []
    max_rows = max((sum(u[4] for u in units) for units in passes), default=0)
    buf = small_page_array((max(max_rows, 1), ROW_WORDS), np.uint64)  # one buffer for every pass
    dummy = np.zeros((1, 1), np.int64)

    def one(task: tuple[int, int, int, int]) -> tuple[int, int, int, int, int]:
        length, bucket, lo, hi = task
        c0 = time.thread_time()
        t = pa.table(sorted_columns(buf[lo:hi], length), schema=SCHEMA)
        c1 = time.thread_time()
        out = write_bucket(tmp, length, bucket, t, rc, kw)
        c2 = time.thread_time()
        with lock:
            prog.update()
            split["sort"] += c1 - c0
            split["write"] += c2 - c1
        return out

    timeline: list[dict[str, Any]] = []
    with version.write_stage("routes", info) as tmp:
        for index, units in enumerate(passes):
            r0, p0 = pass_usage(), time.time()
            pos, starts = pass_layout(cells, units)
            sel = np.full((m, FINE), -1, np.int32)
            for i, (length, _, a, b, _) in enumerate(units):
                sel[length - 1, a:b] = i  # the unit's write cursor

            depth = max(u[0] for u in units)  # the search stops at the pass's longest route

            def search(c: int, pos=pos, sel=sel, depth=depth) -> None:
                c0 = time.thread_time()
                st = np.ones(1, np.uint64)
                range_pass(indptr, dst, turn, loc, bsd, n_loc, int(bounds[c]),
                           int(bounds[c + 1]), depth, 3, dummy, pos[c], buf, st, sel)
                with lock:
                    stats[c] = max(stats[c], st[0])
                    split["search"] += time.thread_time() - c0

            map_threads(search, list(range(nch)), workers)
            results += map_threads(one, [(u[0], u[1], lo, lo + u[4]) for u, lo in zip(units, starts)],
                            workers)
            timeline.append({"pass": index, "rows": sum(u[4] for u in units), "pid": os.getpid(),
                             "start": round(p0, 3), "end": round(time.time(), 3),
                             "threads": workers, "usage_start": r0, "usage_end": pass_usage()})
        buf = None
        prog.close()
        record_results(info, results, nbs, rows_per_len, int(stats.max()))
        info["max_pass_rows"] = max_rows
        info["write_seconds"] = round(time.perf_counter() - t0 - t_count, 3)
        info["cpu_seconds"] = round(sum(os.times()[:2]) - cpu0, 3)
        info["split_cpu_seconds"] = {k: round(v, 3) for k, v in split.items()}
        info["pass_tasks"] = timeline
    drop_work(version)
    log.info("routes: %d routes of 1..%d nodes in %d passes, %.2f bytes/route, %d files",
             info["total"], m, len(passes), info["bytes_per_route"] or 0, info["files"])
    return version.stage_path("routes")


def _bucket_at(fine: int, n_buckets: int) -> int:
    """The bucket of ``n_buckets`` whose fine range starts at ``fine``."""
    j = n_buckets.bit_length() - 1
    w = FINE // n_buckets
    r = fine // w
    return int(format(r, f"0{j}b")[::-1], 2) if j else 0
