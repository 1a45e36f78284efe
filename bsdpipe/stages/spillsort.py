"""Scratch spills of the graph stage sorted out of core and read back in key order.

A spill is a Parquet file written a block at a time in any order. :class:`Sorter` sorts it
with DuckDB under a fixed memory limit (sorted runs beyond it go to the stage's scratch
folder) into a sorted Parquet file, which Arrow reads back a batch at a time (so several
can be read side by side while DuckDB holds nothing). :class:`KeyCursor` takes such a
stream one key range at a time, :func:`whole_keys` in runs that never split a key, and
:func:`groups` one key (value of ``tile``) at a time. Nothing here holds more than a batch
and the rows of one key beyond it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.errors import SchemaError
from bsdpipe.core.resources import load_sql

#: DuckDB's memory limit for sorting a spill (one connection for the stage, sorts in turn)
SPILL_MEMORY_MB = 64
#: rows per batch read back from a sorted spill
SORT_BATCH = 65536


class Sorter:
    """One DuckDB connection with a memory limit, a thread and a temp folder, sorting the
    stage's spills one at a time (``sql/graph/by_tile.sql``: by (tile, id);
    ``sql/graph/by_key.sql``: by key) into sorted Parquet files, read back by Arrow."""

    def __init__(self, temp_dir: Path, memory_mb: int | None = None):
        import duckdb

        mb = SPILL_MEMORY_MB if memory_mb is None else memory_mb
        self.con = duckdb.connect(config={"memory_limit": f"{mb}MB", "threads": 1,
                                          "temp_directory": str(temp_dir)})

    def sorted(self, path: Path, sql: str, key: str,
               batch: int | None = None) -> Iterator[pa.Table]:
        """The spill at ``path`` in the order of ``sql/graph/<sql>`` (written sorted next to
        it, the spill removed), in batches of :data:`SORT_BATCH` rows or of ``batch`` if
        fewer; a batch out of order by column ``key`` is a SchemaError."""
        rows = SORT_BATCH if batch is None else min(batch, SORT_BATCH)
        out = path.with_name(f"{path.stem}-sorted.parquet")
        (self.con.sql(load_sql(f"graph/{sql}"), params={"path": str(path)})
         .write_parquet(str(out), row_group_size=rows))
        path.unlink()
        return read_sorted(out, key, rows)

    def close(self) -> None:
        self.con.close()


def read_sorted(path: Path, key: str, rows: int) -> Iterator[pa.Table]:
    """A Parquet file sorted by column ``key``, in tables of up to ``rows`` rows; rows out of
    order by ``key`` are a SchemaError."""
    last = None
    pf = pq.ParquetFile(path)
    # a row group (about ``rows`` rows, as written) at a time: ``iter_batches`` keeps memory
    # that grows with the rows read
    for i in range(pf.num_row_groups):
        group = pf.read_row_group(i, use_threads=False)
        k = group.column(key).to_numpy()
        if len(k) and ((last is not None and k[0] < last) or (np.diff(k) < 0).any()):
            raise SchemaError(f"{path}: rows not sorted by {key}")
        last = k[-1] if len(k) else last
        for lo in range(0, group.num_rows, rows):
            yield group.slice(lo, rows)


class KeyCursor:
    """The rows of a stream sorted by column ``key``, taken in ascending key ranges."""

    def __init__(self, batches: Iterator[pa.Table], schema: pa.Schema, key: str = "key"):
        self._batches = iter(batches)
        self._schema = schema
        self._key = key
        self._head: pa.Table | None = None

    def until(self, bound: int) -> pa.Table:
        """The next rows, those with key < ``bound``."""
        parts = []
        while True:
            if self._head is None:
                self._head = next(self._batches, None)
                if self._head is None:
                    break
            k = self._head.column(self._key).to_numpy()
            i = int(np.searchsorted(k, bound, side="left"))
            if i < len(k):
                parts.append(self._head.slice(0, i))
                self._head = self._head.slice(i)
                break
            parts.append(self._head)
            self._head = None
        return pa.concat_tables(parts) if parts else self._schema.empty_table()

    def rest(self) -> int:
        """How many rows are left (read to the end)."""
        n = 0 if self._head is None else self._head.num_rows
        self._head = None
        return n + sum(b.num_rows for b in self._batches)


def whole_keys(batches: Iterator[pa.Table], key: str = "key") -> Iterator[pa.Table]:
    """Consecutive runs of a stream sorted by ``key``, about a batch each, every key's rows
    in one run."""
    pending = None
    for batch in batches:
        if not batch.num_rows:
            continue
        t = batch
        if pending is not None:
            t = pa.concat_tables([pending, t])
        k = t.column(key).to_numpy()
        cut = int(np.searchsorted(k, k[-1], side="left"))
        if cut:
            yield t.slice(0, cut)
        pending = t.slice(cut)
    if pending is not None and pending.num_rows:
        yield pending


def groups(batches: Iterator[pa.Table], key: str = "tile") -> Iterator[tuple[int, pa.Table]]:
    """(key, rows) of a stream sorted by ``key``, one key at a time."""
    pending = None
    for batch in batches:
        t = batch
        if pending is not None:
            t = pa.concat_tables([pending, t])
        keys = t.column(key).to_numpy()
        cuts = np.concatenate([[0], np.flatnonzero(np.diff(keys)) + 1])
        for a, b in zip(cuts[:-1], cuts[1:]):
            yield int(keys[a]), t.slice(a, b - a)
        pending = t.slice(cuts[-1])
    if pending is not None and pending.num_rows:
        yield int(pending.column(key)[0].as_py()), pending
