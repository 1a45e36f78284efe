"""Route warehouse: every non-looping route of 1..M nodes, packed descriptors, turn patterns.

A route of length n is a node sequence v_0..v_{n-1} along graph edges that visits no
*location* twice (a location's two directed nodes count as one place). For every route we
store (see docs/CONTRACTS.md "Routes"):

- ``start`` uint32: v_0, and ``path`` uint64: the mixed-radix code of the choice indices
  c_i (position of v_{i+1} among v_i's out-edges, CSR order = dst ascending):
  ``path = sum_i c_i * prod_{j<i} outdeg(v_j)``. (n, start, path) + the CSR decode the route.
- ``tp`` uint64: bit i = turn of edge (v_i -> v_{i+1}).
- ``d0, d1, d2`` uint64: step i's BSD at bits [4i, 4i+4) of a 192-bit integer.

Enumeration is level-synchronous frontier expansion in numpy, one shard of start nodes at a
time, split depth-first into pieces of at most ``routes.max_frontier`` partial routes (so
memory is bounded by that, not by the area or the graph's density): the frontier holds, per partial
route, its current node, start, path code, radix (product of out-degrees so far), tp,
d0..d2 and the matrix of the locations visited so far (uint16 when the graph has < 65536
locations). Expanding a level repeats each route once per out-edge (``np.repeat``), drops
children whose location is already on the route, and updates the packed fields; children
of a route come out in choice order, so each length comes out in lexicographic order of
(start, c_0, c_1, ...), i.e. depth-first order. No Python loop runs per route: the loops
are over lengths and pieces.

Warehouse layout: ``routes/length=N/bucket=B/part-0.parquet``; ``bucket = bucket_of(tp,
n_buckets(n))`` with ``bucket_of`` = splitmix64(tp) mod n_buckets, n_buckets a power of two
<= 64 chosen per length from its row count (recorded in the manifest; an empty bucket has no
folder). Inside a file, rows are sorted by (tp, start, path): exact-tp queries read one file
and prune row groups by the min/max statistics of ``tp``. Columns are PLAIN-encoded (no
dictionary) and zstd-compressed, which measured smallest (see ``writer_kwargs``).

The stage is built by ``bsdpipe.stages.passes`` (one process) or ``passtasks`` (the same as
tasks); the frontier enumeration above is the test reference (``reference``:
``route_shard(version, cfg, i, n)`` writes one shard's routes into a scratch folder,
``finalize_routes`` merges the shards into the stage atomically, ``write_routes`` does both).
``content_hash(version)`` hashes the rows independent of layout.

Rooms: ``pack`` (bit packing, buckets), ``enumeration`` (route enumeration), ``write`` (what
the builders share: digest, graph arrays, writer, partition files, manifest entry),
``reference`` (the frontier builder), ``read`` (reading it back). The route-key view of the graph
(``GraphArrays``, ``decode``) lives in :mod:`bsdpipe.store.graph_io`. This face re-exports
their public names (those of ``reference`` and ``write`` on first use).
"""

from __future__ import annotations

import importlib
from typing import Any

from bsdpipe.stages.routes.enumeration import (  # noqa: F401
    Frontier,
    RouteBatch,
    brute_force_routes,
    describe_routes,
    enumerate_routes,
    expand,
)
from bsdpipe.stages.routes.pack import (  # noqa: F401
    BUCKET_HASH,
    COLUMNS,
    FORMAT_VERSION,
    MAX_DESCRIPTOR_STEPS,
    MAX_TURN_STEPS,
    SCHEMA,
    U64_MAX,
    bucket_of,
    check_max_len,
    n_buckets_for,
    pack,
    splitmix64,
    turn_pattern,
    unpack,
    unpack_turns,
)
from bsdpipe.stages.routes.read import (  # noqa: F401
    content_hash,
    disk_usage,
    partition_hash,
    route_files,
    routes_info,
    routes_table,
)
from bsdpipe.store.graph_io import (  # noqa: F401 (the route-key view of the graph)
    GraphArrays,
    decode,
    decode_batch,
    from_graph,
    graph_arrays,
    load_graph_arrays,
)

#: the builders' names (``reference``, ``write``), imported on first use: a reader of the
#: stage (a one-shot search) then imports neither them nor the build configuration
_LAZY = {
    **dict.fromkeys(("finalize_routes", "read_shard_length", "route_shard", "shard_count",
                     "shard_range", "sort_rows", "work_root", "write_length", "write_routes"),
                    "reference"),
    **dict.fromkeys(("GRAPH_CACHE", "GRAPH_CACHE_LOCK", "WORK_DIR", "drop_work", "graph_for",
                     "graph_nodes", "record_results", "route_params", "routes_digest",
                     "write_bucket", "writer_kwargs"), "write"),
}


def __getattr__(name: str) -> Any:
    if name in ("reference", "write"):
        return importlib.import_module(f"{__name__}.{name}")
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})
