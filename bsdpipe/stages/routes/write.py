"""What the route builders share: the stage's digest and parameters, the graph arrays of a
version (cached per process), the Parquet writer settings, one partition file written
(``write_bucket``) and the stage's manifest entry from the written partitions
(``record_results``). The builders: ``bsdpipe.stages.passes`` (one process),
``bsdpipe.stages.passtasks`` (the same as tasks), ``bsdpipe.stages.incremental`` (the
unaffected start nodes' rows reused); ``bsdpipe.stages.routes.reference`` is the frontier
builder the tests compare them with."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import threading
import time
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.config import Config, RouteConfig
from bsdpipe.core.errors import WarehouseError
from bsdpipe.stages.routes.pack import (
    BUCKET_HASH,
    COLUMNS,
    FORMAT_VERSION,
    SCHEMA,
)
from bsdpipe.store import integrity, layout, parquet_meta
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


WORK_DIR = layout.ROUTES_WORK_DIR



def route_params(cfg: Config) -> dict[str, Any]:
    rc = cfg.routes
    return {"format": FORMAT_VERSION, "max_len": rc.max_len, "bucket_rows": rc.bucket_rows,
            "max_buckets": rc.max_buckets, "row_group_rows": rc.row_group_rows,
            "zstd_level": rc.zstd_level, "zstd_key_level": rc.zstd_key_level,
            "bucket_hash": BUCKET_HASH}


def routes_digest(ga: GraphArrays, cfg: Config) -> str:
    blob = json.dumps({"graph": ga.digest(), **route_params(cfg)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def graph_nodes(version: Version) -> int:
    p = layout.graph_file(version.stage_path("graph"), "nodes")
    if not p.is_file():
        raise WarehouseError(f"{version.path}: graph stage missing ({p}); build the graph first.")
    return int(pq.ParquetFile(p).metadata.num_rows)


GRAPH_CACHE: dict[tuple, GraphArrays] = {}


GRAPH_CACHE_LOCK = threading.Lock()
GRAPH_LOAD_LOCK = threading.Lock()


def graph_for(version: Version, graph: Any) -> GraphArrays:
    if isinstance(graph, GraphArrays):
        return graph
    if graph is not None:
        return from_graph(graph)
    nodes = layout.graph_file(version.stage_path("graph"), "nodes")
    st = nodes.stat() if nodes.exists() else None
    key = (str(nodes), (st.st_mtime_ns, st.st_size) if st else None)
    with GRAPH_LOAD_LOCK:  # threads asking for the same graph at once load it once
        with GRAPH_CACHE_LOCK:
            ga = GRAPH_CACHE.get(key)
        if ga is None:
            ga = load_graph_arrays(version)
            with GRAPH_CACHE_LOCK:
                GRAPH_CACHE.clear()
                GRAPH_CACHE[key] = ga
    return ga


def writer_kwargs(rc: RouteConfig) -> dict[str, Any]:
    # Measured on London with service roads, length 40 (676 k rows), zstd 9: PLAIN encoding
    # without dictionaries 7.3 B/route; dictionary on tp 8.2; DELTA_BINARY_PACKED on
    # start/path 8.2; BYTE_STREAM_SPLIT on d0..d2 15.9 (it breaks the 8-byte matches that
    # zstd finds between rows sharing descriptor words). Rows in (tp, start, path) order beat
    # depth-first (tp, start, choice sequence) order: 7.3 vs 8.9 B/route. Page size and row
    # group size (128 K vs 1 M rows) change < 1%; splitting a length into more buckets costs
    # (1 bucket 7.5, 2: 8.4, 4: 9.3, 8: 10.0 B/route at zstd 6). Levels per column, measured
    # on Vancouver, London and stitched 10x (lengths 40 and 25-30, ns/row to write | B/row):
    # start and tp are as small at level 2 as at 6 (10x: start 37 ns 1.59 B vs 53 ns 1.62 B)
    # while path and d0..d2 gain 8-17 % at 6 (10x path 1.12 -> 0.92 B, d0 1.69 -> 1.57 B):
    # ``zstd_key_level`` for start and tp, ``zstd_level`` for the others.
    levels = {c: (rc.zstd_key_level if c in ("start", "tp") else rc.zstd_level)
              for c in COLUMNS}
    # page CRCs: every pyarrow reader verifies them (page_checksum_verification=True)
    return {"compression": "zstd", "compression_level": levels, "use_dictionary": False,
            "write_statistics": ["tp", "start"],
            "write_page_checksum": integrity.read_checks()}


def drop_work(version: Version) -> None:
    w = version.stage_path(WORK_DIR)
    if w.exists():
        shutil.rmtree(w, ignore_errors=True)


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
