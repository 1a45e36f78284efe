"""One turn-filtered query answered from its pattern's run in the bucket file, by numpy calls.

A process that asks one question (``search.answer_interpreted``, what ``bsdpipe search``
does) needs the rows of one turn pattern only. A route file holds its rows sorted by (tp,
start, path) (docs/CONTRACTS.md), so the pattern's rows are one contiguous run, already in the
tie-break order: :func:`run_query` reads the bucket's file (checked against the manifest's
record first: size, checksum, page CRCs, column types, row count), finds the run by
``searchsorted`` on ``tp`` and ranks it, without building the bucket's index (its pattern
table, per-pattern runs and column copies cost about as much as reading the file). A file not
in that order, or a bucket of several files, returns None: the caller then answers from the
bucket's index (``index.load_index(stage, n, bucket)``), which sorts what it reads.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bsdpipe.core.arrowcols import column_numpy
from bsdpipe.core.errors import WarehouseError
from bsdpipe.search.numpy_engine import length_files
from bsdpipe.search.query import n_words
from bsdpipe.search.stage import ROUTE_COLUMNS, RoutesStage, bucket_for, open_route_file
from bsdpipe.store import integrity


def _ascending(start: np.ndarray, path: np.ndarray) -> bool:
    """Whether (start, path) rows are strictly ascending (the tie-break order)."""
    if start.size < 2:
        return True
    s0, s1 = start[:-1], start[1:]
    return bool(((s1 > s0) | ((s1 == s0) & (path[1:] > path[:-1]))).all())


def run_query(stage: RoutesStage, n: int, q: np.ndarray, tp: int, k: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Top-k (start uint32, path uint64, hamming int32) of routes of length n with turn
    pattern ``tp`` by (hamming, start, path); None when the bucket's file is not one file in
    (tp, start, path) order."""
    import pyarrow as pa

    bucket = bucket_for(tp, stage.n_buckets(n))
    files = length_files(stage, n, bucket)
    if len(files) != 1:
        return None if files else (np.empty(0, np.uint32), np.empty(0, np.uint64),
                                   np.empty(0, np.int32))
    f = files[0]
    w = n_words(n)
    cols = list(ROUTE_COLUMNS[: 3 + w])
    pf = open_route_file(stage, f, cols)
    want = stage.bucket_rows(n, bucket)
    if want is not None and pf.metadata.num_rows != want:
        raise WarehouseError(f"{stage.length_dir(n)}: {pf.metadata.num_rows} routes in the "
                             f"files of bucket {bucket} but the manifest records {want}; "
                             "rebuild the city.")
    try:
        t = pf.read(columns=cols, use_threads=False)
    except (OSError, pa.ArrowException) as e:
        raise integrity.damaged(f, f"unreadable route file: {e}", stage.version.path) from None
    tps = column_numpy(t.column("tp"))
    if tps.size > 1 and not (tps[1:] >= tps[:-1]).all():
        return None
    return _rank(t, cols, tps, tp, q, k, w)


def _rank(t: Any, cols: list[str], tps: np.ndarray, tp: int, q: np.ndarray, k: int, w: int
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The run of ``tp`` in the table ``t`` (rows sorted by tp) ranked by (hamming, row)."""
    key = np.uint64(tp)
    lo = int(np.searchsorted(tps, key, "left"))
    hi = int(np.searchsorted(tps, key, "right"))
    start = column_numpy(t.column("start"))[lo:hi]
    path = column_numpy(t.column("path"))[lo:hi]
    if not _ascending(start, path):
        return None
    qq = np.asarray(q, np.uint64)
    h = np.zeros(hi - lo, np.uint8)  # at most 4 * 48 = 192 bits
    for j in range(w):
        h += np.bitwise_count(column_numpy(t.column(cols[3 + j]))[lo:hi] ^ qq[j])
    o = np.argsort(h, kind="stable")[:k]
    return start[o], path[o], h[o].astype(np.int32)
