"""The pass builder (``bsdpipe.stages.passes``) cut into tasks for a cluster: one plan, one
task per pass, one finalize.

A pass needs only the graph and the counts: it searches every start node, keeps the rows of
its (length, bucket) partitions and writes them. So passes are independent, and each can run
in its own process on any machine that sees the warehouse folder:

1. :func:`plan` counts the routes per (start-node chunk, length, fine bucket) and fixes
   ``n_buckets`` per length and the partitions of every pass, exactly as the one-process
   builder does; the counts (``cells.npy``) and the plan (``plan.json``) are kept in the
   version's scratch folder, written once (atomically), read by every task.
2. :func:`build_pass` runs pass ``index``: the search into a buffer of the pass's rows, then
   the sort and the writer of the one-process builder, into
   ``<scratch>/passes-<digest>/pass-IIIII-of-NNNNN/length=NN/bucket=BB/part-0.parquet``. The
   folder appears atomically with a ``done.json`` (its partitions, rows, bytes, largest
   radix, CPU seconds); a finished pass is skipped on a rerun, so a killed flow resumes.
3. :func:`finalize` checks that every pass of the plan is done for this graph and config,
   moves the partition files into the routes stage (a rename each: nothing is rewritten) and
   records the stage, atomically.

The files are the one-process builder's byte for byte (same rows, sort, writer and file
metadata; the pass plan decides only which partitions share a search), so the content hash
is the same too (tests). Memory per task: its pass buffer (at most ``pass_rows_limit`` rows
of 48 bytes, half of ``routes.memory_mb``), the graph arrays (cached per process) and one
partition being written; a cluster of W workers holds W passes at once.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from bsdpipe.core.config import Config
from bsdpipe.core.errors import InputError, WarehouseError, raise_all
from bsdpipe.core.heap import small_page_array
from bsdpipe.stages.coreshare import map_shared, running
from bsdpipe.stages.passes import (
    CHUNKS_PER_WORKER,
    Unit,
    count_cells,
    csr_arrays,
    pass_layout,
    pass_rows_limit,
    pass_usage,
    plan_passes,
)
from bsdpipe.stages.routedfs import FINE, ROW_WORDS, range_pass, sorted_columns
from bsdpipe.stages.routes import (
    BUCKET_HASH,
    COLUMNS,
    FORMAT_VERSION,
    SCHEMA,
    WORK_DIR,
    check_max_len,
    drop_work,
    graph_for,
    n_buckets_for,
    record_results,
    routes_digest,
    write_bucket,
    writer_kwargs,
)
from bsdpipe.store import layout
from bsdpipe.store.warehouse import Version

log = logging.getLogger("bsdpipe.stages.routes.passtasks")


def _root(version: Version, digest: str) -> Path:
    return version.stage_path(WORK_DIR) / f"passes-{digest}"


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}-{os.getpid()}-{threading.get_ident()}")
    write(tmp)
    os.replace(tmp, path)


def plan(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> dict[str, Any]:
    """The pass plan of a version: computed once (``workers`` threads count), kept in the
    scratch folder with its counts. Keys: ``digest``, ``chunks``, ``n_buckets``,
    ``rows_per_length``, ``passes`` (lists of [length, bucket, fine a, fine b, rows]),
    ``pass_rows_limit``, ``count_seconds``, ``count_cpu_seconds``."""
    ga = graph_for(version, graph)
    m = check_max_len(cfg.routes.max_len)
    digest = routes_digest(ga, cfg)
    root = _root(version, digest)
    p = root / "plan.json"
    if p.is_file():
        return json.loads(p.read_text())
    t0 = time.perf_counter()
    cpu0 = sum(os.times()[:2])
    nch = max(1, min(ga.n_nodes, CHUNKS_PER_WORKER * max(1, workers)))
    bounds = np.arange(nch + 1, dtype=np.int64) * ga.n_nodes // nch
    cells = count_cells(ga, m, bounds, max(1, workers))
    totals = cells.sum(axis=0, dtype=np.int64)
    rows_per_len = totals.sum(axis=1).tolist()
    nbs: dict[int, int] = {}
    for length in range(1, m + 1):
        if rows_per_len[length - 1]:
            nb = n_buckets_for(length, int(rows_per_len[length - 1]), cfg.routes)
            if FINE % nb:
                raise WarehouseError(f"n_buckets {nb} does not divide the {FINE} fine buckets.")
            nbs[length] = nb
    limit = pass_rows_limit(cfg)
    passes = plan_passes(totals, nbs, limit)
    info = {"digest": digest, "chunks": nch, "n_nodes": int(ga.n_nodes),
            "n_buckets": {str(k): v for k, v in nbs.items()},
            "rows_per_length": [int(x) for x in rows_per_len],
            "passes": [[list(map(int, u)) for u in units] for units in passes],
            "pass_rows_limit": limit,
            "count_seconds": round(time.perf_counter() - t0, 3),
            "count_cpu_seconds": round(sum(os.times()[:2]) - cpu0, 3)}
    root.mkdir(parents=True, exist_ok=True)
    _write_atomic(root / "cells.npy", lambda t: np.save(open(t, "wb"), cells))
    _write_atomic(p, lambda t: t.write_text(json.dumps(info)))
    log.info("routes plan: %d routes, %d passes (<= %d rows each), counted in %.1fs",
             sum(rows_per_len), len(passes), limit, info["count_seconds"])
    return info


def pass_count(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> int:
    return len(plan(version, cfg, graph, workers)["passes"])


#: the sort and write of one kept row, in routes the search visits (stitched 20x London, per
#: pass: the search ~35 ns of CPU per route visited up to the pass's longest length, the sort
#: and the write ~0.35 us per row kept)
ROW_COST_IN_VISITS = 10


def pass_order(info: dict[str, Any]) -> list[int]:
    """The pass indexes of a plan (:func:`plan`'s dict), the costliest first, by estimate: a
    pass's search visits every route up to its longest length, and it sorts and writes the
    rows it keeps. Tasks handed to a cluster in this order (longest processing time first)
    leave the cheapest passes for last, so that the workers finish close together."""
    cum = np.cumsum([0, *info["rows_per_length"]])
    cost = [int(cum[max(u[0] for u in units)]) + ROW_COST_IN_VISITS * sum(u[4] for u in units)
            for units in info["passes"]]
    return sorted(range(len(cost)), key=lambda i: (-cost[i], i))


def warm_worker(version: Version, cfg: Config) -> dict[str, Any]:
    """Load what this process's first pass of ``version`` would: the graph arrays (cached per
    process, :func:`bsdpipe.stages.routes.graph_for`) and the search kernel (run on no start
    node). A worker that runs this while the plan is counted starts its first pass at once.
    Returns this process's id and the seconds it took."""
    t0 = time.perf_counter()
    ga = graph_for(version, None)
    m = check_max_len(cfg.routes.max_len)
    indptr, dst, turn, loc, bsd, n_loc = csr_arrays(ga)
    range_pass(indptr, dst, turn, loc, bsd, n_loc, 0, 0, m, 3, np.zeros((1, 1), np.int64),
               np.zeros((m, FINE), np.int64), np.zeros((1, ROW_WORDS), np.uint64),
               np.ones(1, np.uint64), np.full((m, FINE), -1, np.int32))
    return {"pid": os.getpid(), "seconds": round(time.perf_counter() - t0, 3)}


def _name(index: int, n: int) -> str:
    return f"pass-{index:05d}-of-{n:05d}"


def build_pass(version: Version, cfg: Config, index: int, graph: Any = None,
               workers: int = 1) -> Path:
    """Run pass ``index`` of the plan into its scratch folder (atomic; skipped when done);
    ``workers`` threads search and write: the calling thread, and helpers while fewer pass
    tasks run on this machine than it has cores (``bsdpipe.stages.coreshare``)."""
    r0, t_start = pass_usage(), time.time()
    ga = graph_for(version, graph)
    graph_s = time.time() - t_start
    pl_ = plan(version, cfg, ga, workers)
    n = len(pl_["passes"])
    if not 0 <= index < n:
        raise InputError(f"pass index {index} outside 0..{n - 1}.")
    root = _root(version, pl_["digest"])
    final = root / _name(index, n)
    if (final / "done.json").is_file():
        return final
    for old in root.glob(f".inprogress-{final.name}-*"):
        shutil.rmtree(old, ignore_errors=True)
    tmp = root / f".inprogress-{final.name}-{os.getpid()}-{threading.get_ident()}"
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        with running():  # its helper threads work while a core of this machine is free
            info = _run_pass(version, cfg, ga, pl_, index, tmp, max(1, workers))
        info["seconds"] = round(time.perf_counter() - t0, 3)
        info["process_peak_rss_mb"] = round(
            resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
        info["task"] = {"pid": os.getpid(), "process_start": _process_start(),
                        "start": round(t_start, 3), "end": round(time.time(), 3),
                        "graph_s": round(graph_s, 3), "threads": max(1, workers),
                        "split_cpu": info["split_cpu_seconds"],
                        "split_wall": info["split_wall_seconds"],
                        "search_usage_start": info.pop("search_usage_start"),
                        "helped": info.pop("helped"),
                        "usage_start": r0, "usage_end": pass_usage()}
        (tmp / "done.json").write_text(json.dumps(info))
        if final.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("routes pass %d/%d: %d partitions, %d rows, %.1fs", index + 1, n,
             len(info["results"]), sum(r[2] for r in info["results"]), info["seconds"])
    return final


def _process_start() -> float | None:
    """This process's start (epoch seconds; ``/proc``, None where there is none)."""
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        btime = next(int(x.split()[1]) for x in Path("/proc/stat").read_text().splitlines()
                     if x.startswith("btime"))
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    return round(btime + ticks / os.sysconf("SC_CLK_TCK"), 2)


_LOCAL = threading.local()  # one pass buffer per thread, reused by that thread's next pass


def _buffer(rows: int, reserve: int = 0) -> np.ndarray:
    """A (rows, 6) uint64 view of this thread's pass buffer. Reused across pass tasks: a
    fresh 2 GB buffer per task is ~0.5 M first-touch page faults. Made with room for
    ``reserve`` rows (the plan's largest pass), so that a later, slightly larger pass does not
    allocate and fault in a new buffer (the one-process builder's single buffer, likewise).
    Per thread, so that pass tasks run side by side in one process (a thread-pool task
    runner) never share one."""
    need = max(rows, 1)
    buf = getattr(_LOCAL, "buf", None)
    if buf is None or buf.shape[0] < need:
        _LOCAL.buf = None
        _LOCAL.buf = buf = small_page_array((max(need, reserve), ROW_WORDS), np.uint64)
    return buf[:need]


def release_buffer() -> None:
    """Drop this thread's pass buffer (finalize calls it)."""
    _LOCAL.buf = None


def _run_pass(version: Version, cfg: Config, ga: Any, pl_: dict[str, Any], index: int,
              out: Path, workers: int) -> dict[str, Any]:
    m = check_max_len(cfg.routes.max_len)
    cells = np.load(_root(version, pl_["digest"]) / "cells.npy")
    nch = int(pl_["chunks"])
    if cells.shape != (nch, m, FINE):
        raise WarehouseError(f"{version.path}: the route counts of the pass plan have shape "
                             f"{cells.shape}, expected {(nch, m, FINE)}; remove the scratch "
                             f"folder {version.stage_path(WORK_DIR)} and rebuild.")
    bounds = np.arange(nch + 1, dtype=np.int64) * ga.n_nodes // nch
    units: list[Unit] = [tuple(u) for u in pl_["passes"][index]]  # type: ignore[misc]
    pos, starts = pass_layout(cells, units)
    sel = np.full((m, FINE), -1, np.int32)
    for i, (length, _, a, b, _) in enumerate(units):
        sel[length - 1, a:b] = i
    depth = max(u[0] for u in units)
    rows = sum(u[4] for u in units)
    buf = _buffer(rows, max(sum(u[4] for u in us) for us in pl_["passes"]))
    indptr, dst, turn, loc, bsd, n_loc = csr_arrays(ga)
    dummy = np.zeros((1, 1), np.int64)
    stats = np.ones(nch, np.uint64)
    lock = threading.Lock()
    split = {"search": 0.0, "sort": 0.0, "write": 0.0}

    def search(c: int) -> None:
        c0 = time.thread_time()
        st = np.ones(1, np.uint64)
        range_pass(indptr, dst, turn, loc, bsd, n_loc, int(bounds[c]), int(bounds[c + 1]),
                   depth, 3, dummy, pos[c], buf, st, sel)
        with lock:
            stats[c] = st[0]
            split["search"] += time.thread_time() - c0

    rc = cfg.routes
    kw = writer_kwargs(rc)

    def write(task: tuple[int, int, int, int]) -> tuple[int, int, int, int, int]:
        length, bucket, lo, hi = task
        c0 = time.thread_time()
        t = pa.table(sorted_columns(buf[lo:hi], length), schema=SCHEMA)
        c1 = time.thread_time()
        r = write_bucket(out, length, bucket, t, rc, kw)
        with lock:
            split["sort"] += c1 - c0
            split["write"] += time.thread_time() - c1
        return r

    usage0, t0 = pass_usage(), time.perf_counter()
    _, helped_search = map_shared(search, list(range(nch)), workers)
    t1 = time.perf_counter()
    results, helped_write = map_shared(
        write, [(u[0], u[1], lo, lo + u[4]) for u, lo in zip(units, starts)], workers)
    return {"digest": pl_["digest"], "pass": index, "results": [list(r) for r in results],
            "rows": rows, "max_radix": str(int(stats.max())),
            "split_cpu_seconds": {k: round(v, 3) for k, v in split.items()},
            "split_wall_seconds": {"search": round(t1 - t0, 3),
                                   "sort_write": round(time.perf_counter() - t1, 3)},
            "helped": {"search": [helped_search, nch], "write": [helped_write, len(units)]},
            "search_usage_start": usage0}


def finalize(version: Version, cfg: Config, pass_folders: list[Path] | None = None,
             graph: Any = None) -> Path:
    """Move every pass's partitions into the routes stage (atomic) and record it; refuses
    unless every pass of the plan is done for this graph and config."""
    ga = graph_for(version, graph)
    digest = routes_digest(ga, cfg)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == digest:
        drop_work(version)
        return version.stage_path("routes")
    root = _root(version, digest)
    if not (root / "plan.json").is_file():
        raise WarehouseError(f"{version.path}: no route pass plan for this graph and config; "
                             f"run the plan and every pass first.")
    pl_ = plan(version, cfg, ga)
    n = len(pl_["passes"])
    folders = ([Path(f) for f in pass_folders] if pass_folders is not None
               else sorted(root.glob("pass-*")))
    problems, infos = [], []
    for f in folders:
        try:
            pi = json.loads((f / "done.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            problems.append(f"{f}: not a completed route pass (no done.json)")
            continue
        if pi.get("digest") != digest:
            problems.append(f"{f}: built for another graph/config (digest {pi.get('digest')})")
        infos.append(pi)
    if not problems and sorted(pi["pass"] for pi in infos) != list(range(n)):
        problems.append(f"passes done: {len(infos)} of the plan's {n}: run the missing passes "
                        f"first")
    if problems:
        raise_all(problems, WarehouseError, f"{version.path}: finalize routes")
    m = check_max_len(cfg.routes.max_len)
    nbs = {int(k): int(v) for k, v in pl_["n_buckets"].items()}
    t0 = time.perf_counter()
    split = {k: round(sum(pi["split_cpu_seconds"][k] for pi in infos), 3)
             for k in ("search", "sort", "write")}
    info: dict[str, Any] = {
        "max_len": m, "bucket_hash": BUCKET_HASH, "digest": digest, "graph_digest": ga.digest(),
        "format": FORMAT_VERSION, "row_order": "tp, start, path", "columns": list(COLUMNS),
        "builder": "stages.passtasks", "n_passes": n, "pass_rows_limit": pl_["pass_rows_limit"],
        "chunks": pl_["chunks"], "count_seconds": pl_["count_seconds"],
        "count_cpu_seconds": pl_["count_cpu_seconds"],
        "pass_seconds": round(sum(pi["seconds"] for pi in infos), 3),
        "max_pass_rows": max((pi["rows"] for pi in infos), default=0),
        "task_peak_rss_mb": max((pi.get("process_peak_rss_mb", 0) for pi in infos), default=0),
        "cpu_seconds": round(pl_["count_cpu_seconds"] + sum(split.values()), 3),
        "split_cpu_seconds": split, "lengths": {},
        "pass_tasks": [{"pass": pi["pass"], "rows": pi["rows"], **pi["task"]}
                       for pi in sorted(infos, key=lambda pi: pi["pass"]) if "task" in pi],
    }
    release_buffer()
    results = []
    with version.write_stage("routes", info) as tmp:
        for f, pi in zip(folders, infos):
            for length, b, rows, _, _ in pi["results"]:
                if rows:
                    layout.bucket_dir(tmp, length, b).mkdir(parents=True, exist_ok=True)
                    os.rename(layout.route_part(f, length, b), layout.route_part(tmp, length, b))
            results += [tuple(r) for r in pi["results"]]
        big = max((int(pi["max_radix"]) for pi in infos), default=1)
        record_results(info, results, nbs, pl_["rows_per_length"], big)
        info["finalize_seconds"] = round(time.perf_counter() - t0, 3)
    drop_work(version)
    log.info("routes: %d routes of 1..%d nodes from %d passes, %.2f bytes/route, %d files",
             info["total"], m, n, info["bytes_per_route"] or 0, info["files"])
    return version.stage_path("routes")


def build_routes(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> Path:
    """Plan, every pass in turn (finished ones skipped), finalize: the task path in one
    process (tests and resumes)."""
    ga = graph_for(version, graph)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == routes_digest(ga, cfg):
        return version.stage_path("routes")
    n = pass_count(version, cfg, ga, workers)
    folders = [build_pass(version, cfg, i, ga, workers) for i in range(n)]
    return finalize(version, cfg, folders, ga)
