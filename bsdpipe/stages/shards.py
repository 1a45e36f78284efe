"""Route stage in bounded memory: compiled enumeration in shards of start nodes, scratch runs
of route keys, finalize one (length, bucket) partition at a time.

Same rows, same layout and the same ``routes.content_hash`` as ``bsdpipe.routes`` (one
``part-0.parquet`` per ``length=NN/bucket=BB``, rows sorted by (tp, start, path)), built so
that memory does not grow with the area:

1. Plan. A numba depth-first search counts the routes of every start node (no rows are
   materialised: a stack of M entries per thread). Shards are consecutive start-node ranges
   of at most ``routes.shard_start_nodes`` nodes and at most ``shard_rows`` routes, so a
   shard's memory is bounded whatever the graph's density. The per-length totals give each
   length's ``n_buckets`` (``routes.n_buckets_for``) before any row is written.
2. Shards. Per shard, the same search runs twice: once to count routes per (length, fine
   bucket), once to write each route row (start, path, tp, d0, d1, d2 as six uint64: 48
   bytes; the search carries tp and the packed descriptors along, so finalize needs no
   decoding) straight to its place. Fine bucket = the low 12 bits of ``splitmix64(tp)``, bit-reversed, so that the rows of
   any bucket ``splitmix64(tp) % n_buckets`` (n_buckets a power of two <= 4096) are ONE
   contiguous range of the run. Scratch per shard: ``len-NN.keys`` (the keys) and
   ``len-NN.off.npy`` (4097 offsets), written atomically with ``done.json``.
3. Finalize. For every (length, bucket) (in a thread pool): read that range of every shard
   (``np.fromfile`` with offset and count: only those bytes), sort by (tp, start, path),
   write the Parquet file. Memory: the bucket's rows (~``routes.bucket_rows``) per worker.

Peak RSS is bounded by ``routes.memory_mb``: shard_rows = memory_mb / 4 / (workers x 48 B)
(the rest covers the graph arrays, a bucket per finalize worker and the interpreter). The
enumeration order differs from ``routes.enumerate_routes`` (one start node at a time,
depth-first), but the written rows and files are sorted, so the content hash and even the
file bytes do not depend on the shard plan (tests check both).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401 - pa.compute
import pyarrow.parquet as pq
from numba import njit, prange

from bsdpipe.core.config import Config
from bsdpipe.core.errors import InputError, WarehouseError, raise_all
from bsdpipe.core.progress import Progress
from bsdpipe.stages.routedfs import (  # noqa: F401 (fine_range: part of this face)
    FINE,
    FINE_BITS,
    ROW_BYTES,
    ROW_WORDS,
    dfs,
    fine_range,
    range_pass,
    sorted_columns,
)
from bsdpipe.stages.routes import (
    BUCKET_HASH,
    COLUMNS,
    FORMAT_VERSION,
    SCHEMA,
    WORK_DIR,
    GraphArrays,
    check_max_len,
    drop_work,
    graph_for,
    n_buckets_for,
    routes_digest,
    writer_kwargs,
)
from bsdpipe.store import layout, parquet_meta
from bsdpipe.store.warehouse import Version

log = logging.getLogger("bsdpipe.stages.routes.shards")  # a child of the routes stage's logger

SHARD_FORMAT = "keys-v1"
_U64 = np.uint64


@njit(cache=True, nogil=True, parallel=True)
def _count_per_start(indptr, dst, turn, loc, bsd, n_loc, starts, m, nchunks, per_start,
                     per_len, per_radix):
    """Routes per start node (per_start), the largest radix of its routes (per_radix) and
    routes per length, per chunk (per_len (nchunks, m))."""
    n = starts.shape[0]
    step = (n + nchunks - 1) // nchunks
    bad = np.zeros(nchunks, np.int64)
    dummy2 = np.zeros((1, 1), np.int64)
    nolim = np.zeros((1, 1), np.int32)
    for ch in prange(nchunks):
        visited = np.zeros(n_loc, np.bool_)
        counts = np.zeros(m, np.int64)
        rows = np.empty((0, 6), np.uint64)
        stats = np.ones(1, np.uint64)
        for i in range(ch * step, min(n, (ch + 1) * step)):
            before = counts.sum()
            stats[0] = 1
            if dfs(indptr, dst, turn, loc, bsd, visited, starts[i], m, 0, counts, dummy2, rows,
                   dummy2, stats, nolim):
                bad[ch] = starts[i] + 1
                break
            per_start[i] = counts.sum() - before
            per_radix[i] = stats[0]
        for j in range(m):
            per_len[ch, j] = counts[j]
    for ch in range(nchunks):
        if bad[ch]:
            return bad[ch] - 1
    return -1


_shard_pass = range_pass  # the shard's search, looked up at call time


# -- plan ------------------------------------------------------------------------------------
def shard_digest(ga: GraphArrays, cfg: Config) -> str:
    blob = json.dumps({"routes": routes_digest(ga, cfg), "format": SHARD_FORMAT,
                       "fine_bits": FINE_BITS}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def shard_rows_limit(cfg: Config, workers: int) -> int:
    """Route keys one shard may hold: a quarter of ``routes.memory_mb`` over the workers."""
    return max(1 << 16, int(cfg.routes.memory_mb * (1 << 20) / 4 / max(1, workers) / ROW_BYTES))


def _csr(ga: GraphArrays):
    loc_type = np.int32
    return (ga.indptr.astype(np.int64), ga.dst.astype(np.int64), ga.turn.astype(np.bool_),
            ga.node_location.astype(loc_type), ga.bsd.astype(np.uint8), int(ga.n_locations))


def count_routes(ga: GraphArrays, max_len: int, threads: int | None = None,
                 radix: bool = False) -> tuple[np.ndarray, ...]:
    """(routes per start node int64[N], routes per length int64[M]) without writing any;
    ``radix``: also the largest radix (product of out-degrees) of each start's routes
    (uint64[N], the ``max_radix`` of a shard is the largest over its start nodes)."""
    import numba

    m = check_max_len(max_len)
    indptr, dst, turn, loc, bsd, n_loc = _csr(ga)
    starts = np.arange(ga.n_nodes, dtype=np.int64)
    nchunks = max(1, min(ga.n_nodes, 8 * (threads or numba.get_num_threads())))
    per_start = np.zeros(ga.n_nodes, np.int64)
    per_radix = np.ones(ga.n_nodes, np.uint64)
    per_len = np.zeros((nchunks, m), np.int64)
    bad = _count_per_start(indptr, dst, turn, loc, bsd, n_loc, starts, m, nchunks, per_start,
                           per_len, per_radix)
    if bad >= 0:
        raise InputError(
            f"route key overflow: the product of out-degrees along a route from start node "
            f"{bad} exceeds 2^64, so its path code does not fit uint64. Lower routes.max_len "
            f"(now {m}) or simplify the graph.")
    if radix:
        return per_start, per_len.sum(axis=0), per_radix
    return per_start, per_len.sum(axis=0)


def plan_shards(per_start: np.ndarray, max_nodes: int, max_rows: int) -> list[tuple[int, int]]:
    """Consecutive start-node ranges of <= max_nodes nodes and <= max_rows routes (a single
    start node above max_rows gets a shard of its own)."""
    n = per_start.shape[0]
    out = []
    lo = 0
    cum = np.cumsum(per_start)
    while lo < n:
        base = cum[lo - 1] if lo else 0
        hi = int(np.searchsorted(cum, base + max_rows, side="right"))
        hi = max(lo + 1, min(hi, lo + max_nodes, n))
        out.append((lo, hi))
        lo = hi
    return out


def _plan_path(version: Version, digest: str) -> Path:
    return version.stage_path(WORK_DIR) / digest / "plan.json"


def plan(version: Version, cfg: Config, workers: int = 1, graph: Any = None) -> dict[str, Any]:
    """The shard plan of a version (computed once, kept in the scratch folder)."""
    ga = graph_for(version, graph)
    digest = shard_digest(ga, cfg)
    p = _plan_path(version, digest)
    if p.is_file():
        return json.loads(p.read_text())
    t0 = time.perf_counter()
    per_start, per_len = count_routes(ga, cfg.routes.max_len)
    max_rows = plan_rows_limit(cfg, int(per_len.sum()), workers)
    ranges = plan_shards(per_start, cfg.routes.shard_start_nodes, max_rows)
    return save_plan(version, cfg, ga, ranges, per_start, per_len, max_rows,
                     time.perf_counter() - t0)


def plan_rows_limit(cfg: Config, total: int, workers: int) -> int:
    """Routes per shard: bounded by the memory setting; for balance, about 4 shards per worker
    (never fewer than 2^20 routes each: every shard adds one read per bucket to finalize)."""
    return min(shard_rows_limit(cfg, workers), max(1 << 20, -(-total // (4 * max(1, workers)))))


def save_plan(version: Version, cfg: Config, ga: GraphArrays, ranges: list[tuple[int, int]],
              per_start: np.ndarray, per_len: np.ndarray, max_rows: int,
              seconds: float) -> dict[str, Any]:
    """Record a shard plan (consecutive start-node ranges covering every node) in the scratch
    folder, where :func:`build_shard` and :func:`finalize` read it."""
    digest = shard_digest(ga, cfg)
    p = _plan_path(version, digest)
    info = {"digest": digest, "ranges": [list(map(int, r)) for r in ranges],
            "rows_per_length": per_len.tolist(),
            "total": int(per_len.sum()), "shard_rows_limit": max_rows,
            "max_shard_rows": int(max(per_start[a:b].sum() for a, b in ranges)),
            "count_seconds": round(seconds, 3)}
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".plan-{os.getpid()}-{threading.get_ident()}.json")
    tmp.write_text(json.dumps(info))
    os.replace(tmp, p)
    log.info("routes plan: %d routes in %d shards (<= %d routes each), counted in %.1fs",
             info["total"], len(ranges), max_rows, info["count_seconds"])
    return info


# -- shards ----------------------------------------------------------------------------------
def build_shard(version: Version, cfg: Config, index: int, graph: Any = None,
                workers: int = 1) -> Path:
    """Write shard ``index`` of the plan into the scratch folder (atomic; skipped when done)."""
    ga = graph_for(version, graph)
    pl_ = plan(version, cfg, workers, ga)
    ranges = pl_["ranges"]
    if not 0 <= index < len(ranges):
        raise InputError(f"shard index {index} outside 0..{len(ranges) - 1}.")
    lo, hi = ranges[index]
    m = check_max_len(cfg.routes.max_len)
    root = version.stage_path(WORK_DIR) / pl_["digest"]
    name = f"shard-{index:05d}-of-{len(ranges):05d}"
    final = root / name
    if (final / "done.json").is_file():
        return final
    for old in root.glob(f".inprogress-{name}-*"):
        shutil.rmtree(old, ignore_errors=True)
    tmp = root / f".inprogress-{name}-{os.getpid()}-{threading.get_ident()}"
    tmp.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        indptr, dst, turn, loc, bsd, n_loc = _csr(ga)
        fine_counts = np.zeros((m, FINE), np.int64)
        dummy = np.zeros((1, 1), np.int64)
        nolim = np.zeros((1, 1), np.int32)
        stats = np.ones(1, np.uint64)
        bad = _shard_pass(indptr, dst, turn, loc, bsd, n_loc, lo, hi, m, 1, fine_counts, dummy,
                         np.empty((0, ROW_WORDS), np.uint64), stats, nolim)
        if bad >= 0:
            raise InputError(
                f"route key overflow: the product of out-degrees along a route from start node "
                f"{bad} exceeds 2^64, so its path code does not fit uint64. Lower "
                f"routes.max_len (now {m}) or simplify the graph.")
        per_len = fine_counts.sum(axis=1)
        offsets = np.zeros((m, FINE + 1), np.int64)
        np.cumsum(fine_counts, axis=1, out=offsets[:, 1:])
        base = np.r_[0, np.cumsum(per_len)[:-1]]
        rows = np.empty((int(per_len.sum()), ROW_WORDS), np.uint64)
        pos = offsets[:, :-1] + base[:, None]
        _shard_pass(indptr, dst, turn, loc, bsd, n_loc, lo, hi, m, 2, fine_counts, pos, rows,
                   stats, nolim)
        counts = {}
        for j in range(m):
            if per_len[j] == 0:
                continue
            rows[int(base[j]):int(base[j] + per_len[j])].tofile(tmp / f"len-{j + 1:02d}.keys")
            np.save(tmp / f"len-{j + 1:02d}.off.npy", offsets[j])
            counts[str(j + 1)] = int(per_len[j])
        del rows
        big = int(stats[0])
        info = {"digest": pl_["digest"], "shard": index, "start_nodes": [lo, hi],
                "counts": counts, "total": int(per_len.sum()), "max_radix": str(big),
                "seconds": round(time.perf_counter() - t0, 3)}
        (tmp / "done.json").write_text(json.dumps(info))
        if final.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            os.rename(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("routes shard %d/%d: nodes %d..%d, %d routes, %.2fs", index + 1, len(ranges), lo,
              hi, info["total"], info["seconds"])
    return final


def write_empty_shard(version: Version, cfg: Config, index: int, max_radix: int,
                      graph: Any = None, workers: int = 1) -> Path:
    """Record shard ``index`` of the plan as done without rows (``done.json`` only, atomic):
    for a start-node range whose rows :func:`finalize` takes from elsewhere (its ``extra``).
    ``max_radix``: the largest radix of the range's routes (:func:`count_routes`)."""
    ga = graph_for(version, graph)
    pl_ = plan(version, cfg, workers, ga)
    ranges = pl_["ranges"]
    lo, hi = ranges[index]
    root = version.stage_path(WORK_DIR) / pl_["digest"]
    final = root / f"shard-{index:05d}-of-{len(ranges):05d}"
    if (final / "done.json").is_file():
        return final
    tmp = root / f".inprogress-{final.name}-{os.getpid()}-{threading.get_ident()}"
    tmp.mkdir(parents=True)
    info = {"digest": pl_["digest"], "shard": index, "start_nodes": [lo, hi], "counts": {},
            "total": 0, "max_radix": str(max_radix), "seconds": 0.0, "rows": "elsewhere"}
    (tmp / "done.json").write_text(json.dumps(info))
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    return final


# -- finalize --------------------------------------------------------------------------------
_OFFSETS: dict[tuple[str, int], np.ndarray] = {}
_OFF_LOCK = threading.Lock()


def _offsets(folder: Path, length: int) -> np.ndarray:
    key = (str(folder), length)
    with _OFF_LOCK:
        off = _OFFSETS.get(key)
    if off is None:
        off = np.load(folder / f"len-{length:02d}.off.npy")
        with _OFF_LOCK:
            _OFFSETS[key] = off
    return off


def _read_range(folder: Path, length: int, a: int, b: int) -> np.ndarray:
    off = _offsets(folder, length)
    lo, hi = int(off[a]), int(off[b])
    if hi <= lo:
        return np.empty((0, ROW_WORDS), np.uint64)
    return np.fromfile(folder / f"len-{length:02d}.keys", dtype=np.uint64,
                       count=(hi - lo) * ROW_WORDS, offset=lo * ROW_BYTES).reshape(-1, ROW_WORDS)


def bucket_table(ga: GraphArrays, folders: list[Path], length: int, bucket: int,
                 n_buckets: int, timing: dict[str, float] | None = None,
                 extra: Any = None) -> pa.Table:
    """The rows of one (length, bucket) from every shard, sorted by (tp, start, path).
    ``folders``: the shard folders holding this length; ``extra(length, bucket, n_buckets)``:
    more rows of that bucket ((R, 6) uint64, e.g. taken from an earlier version)."""
    a, b = fine_range(bucket, n_buckets)
    t0 = time.perf_counter()
    parts = [_read_range(f, length, a, b) for f in folders]
    if extra is not None:
        parts.append(extra(length, bucket, n_buckets))
    rows = np.concatenate(parts) if parts else np.empty((0, ROW_WORDS), np.uint64)
    del parts
    t1 = time.perf_counter()
    t = pa.table(sorted_columns(rows, length), schema=SCHEMA)
    if timing is not None:
        t2 = time.perf_counter()
        timing["read"] += t1 - t0
        timing["sort"] += t2 - t1
    return t


def write_bucket(tmp: Path, length: int, b: int, t: pa.Table, rc: Any, kw: dict[str, Any],
                 timing: dict[str, float] | None = None) -> tuple[int, int, int, int, int]:
    """Write one sorted (length, bucket) table as its partition file of the stage folder
    ``tmp``; returns (length, bucket, rows, bytes, largest path code)."""
    if t.num_rows == 0:
        return length, b, 0, 0, 0
    layout.bucket_dir(tmp, length, b).mkdir(parents=True, exist_ok=True)
    path = layout.route_part(tmp, length, b)
    t0w = time.perf_counter()
    # the same file metadata as the frontier builder's (bsdpipe.store.parquet_meta)
    schema = parquet_meta.with_file_metadata(SCHEMA, tmp, "routes", extra={"length": length})
    with pq.ParquetWriter(path, schema, **kw) as w:
        w.write_table(t, row_group_size=rc.row_group_rows)
    if timing is not None:
        timing["write"] = timing.get("write", 0.0) + time.perf_counter() - t0w
    pmax = int(pa.compute.max(t.column("path")).as_py())
    return length, b, t.num_rows, path.stat().st_size, pmax


def record_results(info: dict[str, Any], results: list[tuple[int, int, int, int, int]],
                   nbs: dict[int, int], rows_per_len: list[int], max_radix: int) -> None:
    """Fill the stage's manifest entry from the written partitions (``write_bucket``'s
    results); a length whose rows differ from the count is an error."""
    U64_MAX = (1 << 64) - 1
    info["max_path_bits"] = max(r[4] for r in results).bit_length() if results else 0
    info["max_code_bits"] = (max_radix - 1).bit_length() if max_radix < U64_MAX else 65
    for length, b, rows, nbytes, _ in sorted(results):
        e = info["lengths"].setdefault(str(length), {"rows": 0, "n_buckets": nbs[length],
                                                     "buckets": {}, "bytes": 0, "files": 0})
        if rows:
            e["rows"] += rows
            e["buckets"][str(b)] = rows
            e["bytes"] += nbytes
            e["files"] += 1
    for length, e in info["lengths"].items():
        if e["rows"] != int(rows_per_len[int(length) - 1]):
            raise WarehouseError(f"routes of length {length}: {e['rows']} written, the plan "
                                 f"counted {rows_per_len[int(length) - 1]}; rebuild.")
    info["total"] = sum(e["rows"] for e in info["lengths"].values())
    info["bytes"] = sum(e["bytes"] for e in info["lengths"].values())
    info["files"] = sum(e["files"] for e in info["lengths"].values())
    info["bytes_per_route"] = round(info["bytes"] / info["total"], 3) if info["total"] else None


def finalize(version: Version, cfg: Config, shard_folders: list[Path] | None = None,
             graph: Any = None, workers: int = 1, extra: Any = None) -> Path:
    """Merge the shards into the published ``routes`` stage (atomic), one bucket at a time.
    ``extra``: rows of the start nodes of shards written without rows (see
    :func:`bucket_table`); the plan's totals count them."""
    ga = graph_for(version, graph)
    digest = routes_digest(ga, cfg)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == digest:
        drop_work(version)
        return version.stage_path("routes")
    pl_ = plan(version, cfg, workers, ga)
    root = version.stage_path(WORK_DIR) / pl_["digest"]
    folders = ([Path(f) for f in shard_folders] if shard_folders is not None else
               sorted(root.glob("shard-*")))
    problems, infos = [], []
    for f in folders:
        try:
            si = json.loads((f / "done.json").read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            problems.append(f"{f}: not a completed route shard (no done.json)")
            continue
        if si.get("digest") != pl_["digest"]:
            problems.append(f"{f}: built for another graph/config (digest {si.get('digest')})")
        infos.append(si)
    if not problems:
        got = sorted(tuple(si["start_nodes"]) for si in infos)
        if got != [tuple(r) for r in pl_["ranges"]]:
            problems.append(f"shards cover {len(got)} start-node ranges, the plan has "
                            f"{len(pl_['ranges'])}: build the missing shards first")
    if problems:
        raise_all(problems, WarehouseError, f"{version.path}: finalize routes")
    m = check_max_len(cfg.routes.max_len)
    rc = cfg.routes
    kw = writer_kwargs(rc)
    rows_per_len = pl_["rows_per_length"]
    tasks = []
    nbs = {}
    for length in range(m, 0, -1):
        rows = int(rows_per_len[length - 1])
        if rows == 0:
            continue
        nb = n_buckets_for(length, rows, rc)
        if FINE % nb:
            raise WarehouseError(f"n_buckets {nb} does not divide the {FINE} fine buckets.")
        nbs[length] = nb
        tasks += [(length, b) for b in range(nb)]
    t0 = time.perf_counter()
    info: dict[str, Any] = {
        "max_len": m, "bucket_hash": BUCKET_HASH, "digest": digest, "graph_digest": ga.digest(),
        "format": FORMAT_VERSION, "row_order": "tp, start, path", "columns": list(COLUMNS),
        "n_shards": len(folders), "builder": "stages.shards", "shard_format": SHARD_FORMAT,
        "shard_rows_limit": pl_["shard_rows_limit"], "max_shard_rows": pl_["max_shard_rows"],
        "count_seconds": pl_["count_seconds"],
        "enumerate_seconds": round(sum(si["seconds"] for si in infos), 3), "lengths": {},
    }
    prog = Progress(len(tasks), "routes: write")
    lock = threading.Lock()
    split: dict[str, float] = {}
    have = {n: [f for f in folders if (f / f"len-{n:02d}.keys").is_file()] for n in nbs}
    with version.write_stage("routes", info) as tmp:
        def one(task: tuple[int, int]) -> tuple[int, int, int, int, int]:
            length, b = task
            tm = {"read": 0.0, "sort": 0.0}
            t = bucket_table(ga, have[length], length, b, nbs[length], tm, extra)
            out = write_bucket(tmp, length, b, t, rc, kw, tm)
            with lock:
                prog.update()
                for key, val in tm.items():
                    split[key] = split.get(key, 0.0) + val
            return out

        if workers > 1:
            with ThreadPoolExecutor(workers) as ex:
                results = list(ex.map(one, tasks))
        else:
            results = [one(t) for t in tasks]
        prog.close()
        big = max((int(si.get("max_radix", 1)) for si in infos), default=1)
        record_results(info, results, nbs, rows_per_len, big)
        info["write_seconds"] = round(time.perf_counter() - t0, 3)
        info["write_split_seconds"] = {k: round(v, 3) for k, v in split.items()}
    drop_work(version)
    log.info("routes: %d routes of 1..%d nodes, %.2f bytes/route, %d files", info["total"], m,
             info["bytes_per_route"] or 0, info["files"])
    return version.stage_path("routes")


def build_routes(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> Path:
    """The whole routes stage: plan, every shard (skipping finished ones), finalize."""
    ga = graph_for(version, graph)
    check_max_len(cfg.routes.max_len)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == routes_digest(ga, cfg):
        return version.stage_path("routes")
    n = len(plan(version, cfg, workers, ga)["ranges"])
    prog = Progress(n, "routes: shards")

    def one(i: int) -> Path:
        f = build_shard(version, cfg, i, graph=ga, workers=workers)
        prog.update()
        return f

    if workers > 1:
        with ThreadPoolExecutor(workers) as ex:
            shards = list(ex.map(one, range(n)))
    else:
        shards = [one(i) for i in range(n)]
    prog.close()
    return finalize(version, cfg, shards, graph=ga, workers=workers)


def shard_count(version: Version, cfg: Config, workers: int = 1) -> int:
    return len(plan(version, cfg, workers)["ranges"])
