"""Reading a version's routes stage: its manifest entry, files, tables, content hash, disk use."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.errors import WarehouseError
from bsdpipe.stages.routes.pack import COLUMNS, SCHEMA
from bsdpipe.store import integrity, layout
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
    """Parquet files of one length (one bucket, if given). Empty buckets have no file. In a
    published version they are compared with the manifest's record first."""
    root = version.stage_path("routes")
    integrity.check_read(layout.length_dir(root, length) if bucket is None
                         else layout.bucket_dir(root, length, bucket))
    return layout.length_files(root, length, bucket)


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


def partition_hash(version: Version, workers: int = 1) -> str:
    """sha256 over every (length, bucket) partition's rows in file order (sorted by tp, start,
    path), one file in memory at a time: independent of how the build was cut (shards,
    passes, tasks, processes) and of the files' compression, but not of the bucket layout,
    which ``content_hash`` ignores. For stages too large for ``content_hash`` (which holds
    a whole length's rows)."""
    info = routes_info(version)
    parts = [(int(n), int(b), int(rows)) for n, e in info["lengths"].items()
             for b, rows in e["buckets"].items()]
    parts.sort()

    def one(part: tuple[int, int, int]) -> str:
        length, b, rows = part
        files = route_files(version, length, b)
        h = hashlib.sha256()
        got = 0
        for f in files:
            t = pq.read_table(f, columns=list(COLUMNS))
            got += t.num_rows
            for c in COLUMNS:
                a = t.column(c).to_numpy()
                h.update(np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<")).tobytes())
        if got != rows:
            raise WarehouseError(f"{version.path}: routes of length {length}, bucket {b}: "
                                 f"{got} rows in the files, the manifest records {rows}.")
        return h.hexdigest()

    if workers > 1 and len(parts) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as ex:
            digests = list(ex.map(one, parts))
    else:
        digests = [one(p) for p in parts]
    h = hashlib.sha256()
    for (length, b, rows), d in zip(parts, digests):
        h.update(f"length={length};bucket={b};rows={rows};{d}\n".encode())
    return h.hexdigest()


def disk_usage(version: Version) -> dict[str, Any]:
    """Bytes of the routes stage on disk (all files) and per route."""
    root = version.stage_path("routes")
    total = sum(p.stat().st_size for p in root.rglob("*.parquet"))
    rows = routes_info(version)["total"]
    return {"bytes": total, "rows": rows, "bytes_per_route": total / rows if rows else None}
