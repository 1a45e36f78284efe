"""The frontier builder of the routes stage: the test reference of the route builders (as
``bsdpipe.search.reference`` is for search). Shards of start nodes are enumerated by the
numpy frontier expansion (``routes.enumeration``) into scratch folders of Arrow files, then
finalized length by length into ``routes/length=N/bucket=B/part-0.parquet`` (atomic) with
the manifest entry. Simple and slow (about 44 B/route of scratch; finalize holds a length's
keys at once); the builders that run (``stages.passes``, ``stages.passtasks``,
``stages.incremental``) are tested to write its files byte for byte."""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.config import Config, RouteConfig
from bsdpipe.core.errors import InputError, WarehouseError, raise_all
from bsdpipe.core.progress import Progress
from bsdpipe.stages.routes.enumeration import enumerate_routes
from bsdpipe.stages.routes.pack import (
    BUCKET_HASH,
    COLUMNS,
    FORMAT_VERSION,
    SCHEMA,
    U64_MAX,
    bucket_of,
    check_max_len,
    n_buckets_for,
)
from bsdpipe.stages.routes.write import (
    WORK_DIR,
    drop_work,
    graph_for,
    graph_nodes,
    routes_digest,
    writer_kwargs,
)
from bsdpipe.store import layout, parquet_meta
from bsdpipe.store.warehouse import Version

log = logging.getLogger("bsdpipe.stages.routes.write")  # the routes stage's logger, as before


def write_routes(version: Version, cfg: Config, graph: Any = None, workers: int = 1) -> Path:
    """Whole routes stage in one call with the numpy frontier enumerator: every shard
    (skipping finished ones), then finalize. Builds run
    ``bsdpipe.stages.passes`` / ``passtasks`` (bounded memory; the same rows and files)."""
    ga = graph_for(version, graph)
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


def shard_count(version: Version, cfg: Config) -> int:
    """Number of enumeration shards: ceil(N / routes.shard_start_nodes) (at least 1)."""
    check_max_len(cfg.routes.max_len)
    return max(1, math.ceil(graph_nodes(version) / cfg.routes.shard_start_nodes))


def shard_range(n_nodes: int, index: int, n_shards: int) -> tuple[int, int]:
    if not (0 <= index < n_shards):
        raise InputError(f"shard index {index} outside 0..{n_shards - 1}.")
    return index * n_nodes // n_shards, (index + 1) * n_nodes // n_shards


def work_root(version: Version, digest: str) -> Path:
    return version.stage_path(WORK_DIR) / digest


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
    ga = graph_for(version, graph)
    digest = routes_digest(ga, cfg)
    lo, hi = shard_range(ga.n_nodes, shard_index, n_shards)
    root = work_root(version, digest)
    name = f"shard-{shard_index:04d}-of-{n_shards:04d}"
    final = root / name
    if (final / "done.json").is_file():
        log.debug("routes %s: done already, skipped", name)
        return final
    root.mkdir(parents=True, exist_ok=True)
    from bsdpipe.store.lock import may_clean

    for old in root.glob(f".inprogress-{name}-*"):  # left by an interrupted (dead) run
        if may_clean(old.name):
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


def read_shard_length(folder: Path, length: int) -> pa.Table | None:
    p = folder / f"len-{length:02d}.arrow"
    if not p.is_file():
        return None
    with pa.memory_map(str(p)) as src:
        return pa.ipc.open_file(src).read_all()


def sort_rows(tp: np.ndarray, st: np.ndarray, pth: np.ndarray, idx: np.ndarray | None,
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


def write_length(tmp: Path, length: int, tables: list[pa.Table], rc: RouteConfig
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
    b = bucket_of(tp, nb).astype(np.uint16) if nb > 1 else None
    kw = writer_kwargs(rc)
    schema = parquet_meta.with_file_metadata(SCHEMA, tmp, "routes", extra={"length": length})
    for bucket in range(nb):
        idx = np.flatnonzero(b == bucket) if b is not None else None
        if idx is not None and idx.size == 0:
            continue
        order = sort_rows(tp, st, pth, idx, length)
        sub = t.take(order)
        folder = layout.bucket_dir(tmp, length, bucket)
        folder.mkdir(parents=True)
        path = layout.route_part(tmp, length, bucket)
        with pq.ParquetWriter(path, schema, **kw) as w:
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
    ga = graph_for(version, graph)
    digest = routes_digest(ga, cfg)
    info0 = version.stage_info("routes") if version.manifest_path.exists() else None
    if info0 and info0.get("digest") == digest:
        drop_work(version)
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
            tabs = [read_shard_length(f, length) for f in folders]
            return length, write_length(tmp, length, tabs, rc)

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
    drop_work(version)
    log.info("routes: %d routes of 1..%d nodes, %.2f bytes/route, %d files", info["total"], m,
             info["bytes_per_route"] or 0, info["files"])
    return version.stage_path("routes")
