"""Candidate search: the top-k routes of the query's length by Hamming distance of the packed
BSD descriptors, optionally restricted to the identical turn pattern (the paper's "closest
route").

Two engines give identical answers (same rows, same order, ties included):

- ``numpy``: per length, the Parquet files of ``routes/length=N/`` are loaded once per
  process into arrays held in (start, path) order, with a permutation sorted by turn pattern
  so a turn-filtered query is a ``searchsorted`` slice; distances are ``np.bitwise_count`` of
  ``xor`` over only the descriptor words a route of that length can use (d0 for n <= 16,
  d0-d1 for n <= 32). The scan without a turn filter runs in cache-sized chunks with a running
  top-k; a chunk whose minimum distance cannot enter the top-k costs one ``min()`` pass.
  ``search_batch`` groups turn-filtered queries by pattern (one distance matrix per group).
- ``duckdb``: one connection per process (Parquet metadata cache on); the SQL in
  ``sql/search/*.sql`` with every value bound as a parameter, including the file glob of the
  length (``read_parquet($glob, hive_partitioning = true)``: a ``CREATE VIEW`` cannot take
  bound parameters in DuckDB 2.0, so views would need the path formatted into SQL). A
  turn-filtered query reads one hive partition (``WHERE length = $length AND bucket =
  $bucket`` with ``bucket = routes.bucket_of(tp, n_buckets)``) and, inside it, only the row
  groups whose tp statistics can hold the pattern (check with :func:`explain`). Batches
  register the queries as a table and join (``min_by(.., k)`` per query).

Measured choices (London, see ``bsdpipe bench search``): the full scan runs one query per
pass over 16K-row chunks (``SCAN_QUERIES = 1``); passes of several queries per chunk
(``SCAN_QUERIES > 1``, kept and tested) were slower with numpy's per-call costs.

Total order for ties: ``(hamming, start, path)`` ascending. A result is a
:class:`SearchResult` (``search.result``): the columns rank, start, path, length, hamming,
node_ids (k, n), end_node, lon, lat (the end location of the route, where the camera is now)
as numpy arrays, the last four decoded from the route keys by one compiled call on first use;
its polars frame (node_ids as list[int32]) is built on first use too and answers every
DataFrame method (``res["hamming"]``, ``res.filter``).
One turn-filtered query through ``search()`` costs 2-4x the kernel call at n = 40 (London,
Vancouver, a 51 M-route stitched city; ``bench/search_percall.py``); building the frame and
decoding every path in each call had made it 24-42x.

Rooms: ``query`` (parsing, packing), ``stage`` (the routes stage as search sees it),
``result`` (the result object and its decoder), ``numpy_engine``, ``duckdb_engine``, ``api`` (``search``, ``search_batch``);
``reference`` holds the slow references for tests and benchmarks. This face re-exports their
public names.
"""

from __future__ import annotations

from bsdpipe.core.resources import load_sql, sql_path  # noqa: F401,E402
from bsdpipe.search.api import (  # noqa: F401
    ENGINES,
    BatchResult,
    answer_interpreted,
    clear_cache,
    search,
    search_batch,
)
from bsdpipe.search.duckdb_engine import (  # noqa: F401
    close_connection,
    connection,
    duckdb_batch,
    duckdb_one,
    explain,
)
from bsdpipe.search.numpy_engine import (  # noqa: F401
    ARRAYS_CACHE,
    DIRECT_MAX,
    SCAN_CHUNK,
    SCAN_QUERIES,
    LengthArrays,
    length_files,
    load_length,
    numpy_any,
    numpy_turns,
    read_length_table,
    scan_one,
    scan_words,
    topk_rows,
)
from bsdpipe.search.query import (  # noqa: F401
    BSD_TOKEN,
    MASK32,
    U64,
    n_words,
    pack_descriptors,
    pack_turns,
    parse_descriptor,
    parse_turns,
)
from bsdpipe.search.stage import (  # noqa: F401
    CACHE_LOCK,
    ROUTE_COLUMNS,
    ROUTE_TYPES,
    STAGE_CACHE,
    RoutesStage,
    SearchResult,
    as_version,
    bucket_for,
    decode_keys,
    result_frame,
    routes_stage,
)
