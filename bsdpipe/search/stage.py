"""What search needs to know of a version's routes stage (validated, cached), and results.

A version given as a path is resolved (``Path.resolve``: one ``lstat`` per path component)
once per process; each later call costs one ``stat`` of the manifest through the path as given
(device, inode and mtime: a rewritten manifest, a stage written again or a ``current`` link
moved to another version shows as a change; a stat measured 2-3 us on the 2-core test
machine, about a tenth of a turn-filtered query at city scale, so there is no second one for
the routes folder: a published stage is never changed without its manifest). The graph a result is decoded with is loaded once per
stage (per manifest state).
"""

from __future__ import annotations

import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError, SchemaError, WarehouseError
from bsdpipe.search.result import SearchResult
from bsdpipe.stages import routes
from bsdpipe.store import integrity, layout
from bsdpipe.store.graph_io import GraphArrays, decode_batch, load_graph_arrays
from bsdpipe.store.keyview import read_key_view
from bsdpipe.store.warehouse import MANIFEST, Version

ROUTE_COLUMNS = ("start", "path", "tp", "d0", "d1", "d2")
ROUTE_TYPES = {"start": "uint32", "path": "uint64", "tp": "uint64",
                "d0": "uint64", "d1": "uint64", "d2": "uint64"}


def route_type_problems(schema: Any, cols: Any) -> list[str]:
    """The columns ``cols`` of a route file's Arrow schema that are missing or not of the
    routes contract's type, one line each (empty when all are right)."""
    out = []
    for c in cols:
        if schema.get_field_index(c) < 0:
            out.append(f"{c}: missing (want {ROUTE_TYPES[c]})")
        elif str(schema.field(c).type) != ROUTE_TYPES[c]:
            out.append(f"{c}: {schema.field(c).type} (want {ROUTE_TYPES[c]})")
    return out


def open_route_file(stage: Any, f: Path, cols: Any) -> Any:
    """A route file as a ``pyarrow.parquet.ParquetFile`` read with page CRCs, its columns
    ``cols`` checked against the routes contract (one clear error when damaged or wrong)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(f, page_checksum_verification=integrity.read_checks())
    except (OSError, ValueError, pa.ArrowException) as e:
        raise integrity.damaged(f, f"unreadable route file: {e}", stage.version.path) from None
    bad = route_type_problems(pf.schema_arrow, cols)
    if bad:
        raise SchemaError(f"{f}: column types do not match the routes contract: {bad}.")
    return pf


# -- the routes stage of a version ----------------------------------------------------------
def as_version(version: Version | str | Path) -> Version:
    return version if isinstance(version, Version) else Version(Path(version))


@dataclass(frozen=True)
class RoutesStage:
    """What search needs to know about a version's routes stage (validated)."""

    version: Version
    root: Path
    max_len: int
    lengths: dict[int, dict[str, Any]]
    written: str
    #: the version's graph, loaded on first use (see :meth:`graph`)
    _graph: list[GraphArrays] = field(default_factory=list, compare=False, repr=False)
    #: the columns a few keys' decode reads (see :meth:`key_view`)
    _view: list[Any] = field(default_factory=list, compare=False, repr=False)
    #: objects derived from this stage and kept with it (``search`` keeps each length's
    #: index here, so that a call finds it by one dict read)
    memo: dict[Any, Any] = field(default_factory=dict, compare=False, repr=False)

    def graph(self) -> GraphArrays:
        """The version's graph arrays (``graph_io.load_graph_arrays``), kept with the stage."""
        if not self._graph:
            ga = load_graph_arrays(self.version)
            with CACHE_LOCK:
                if not self._graph:
                    self._graph.append(ga)
        return self._graph[0]

    def key_view(self) -> Any:
        """What decoding a few route keys needs: the graph arrays when they are loaded, else
        the CSR and end locations alone (``keyview.read_key_view``; the full graph where it
        declines), kept with the stage."""
        if self._graph:
            return self._graph[0]
        if not self._view:
            kv = read_key_view(self.version)
            kv = self.graph() if kv is None else kv
            with CACHE_LOCK:
                if not self._view:
                    self._view.append(kv)
        return self._view[0]

    def glob(self, n: int) -> str:
        """The files of one length (hive columns length and bucket come from the path; the
        bucket is pruned by ``WHERE bucket = $bucket``)."""
        return layout.length_glob(self.root, n)

    def length_dir(self, n: int) -> Path:
        return layout.length_dir(self.root, n)

    def n_buckets(self, n: int) -> int:
        return int(self.lengths[n]["n_buckets"]) if n in self.lengths else 1

    def rows(self, n: int) -> int:
        """Routes of length n (0 for a length <= M that has none, e.g. in a tiny graph)."""
        return int(self.lengths[n]["rows"]) if n in self.lengths else 0

    def bucket_rows(self, n: int, bucket: int) -> int | None:
        """Routes of length n in one turn-pattern bucket (the manifest's per-bucket count;
        None where the manifest has no per-bucket record)."""
        if n not in self.lengths:
            return 0
        buckets = self.lengths[n].get("buckets")
        return None if not isinstance(buckets, dict) else int(buckets.get(str(int(bucket)), 0))

    def check_length(self, n: int) -> None:
        if not 1 <= n <= self.max_len:
            raise InputError(
                f"query length {n}: the warehouse {self.version.path} holds routes of 1..M = "
                f"{self.max_len} nodes; use a query of at most {self.max_len} BSDs (for longer "
                "observation sequences, search their last M), or rebuild with a larger "
                "routes.max_len."
            )


STAGE_CACHE: dict[tuple[str, int], RoutesStage] = {}


@dataclass(frozen=True)
class _Resolved:
    """A version argument's stage, valid while ``stat(manifest)`` gives ``sig`` (mtime,
    inode, device)."""

    sig: tuple[int, int, int]
    manifest: str
    stage: RoutesStage


#: version argument (absolute path as given) -> its resolved stage; cleared with STAGE_CACHE
RESOLVED: dict[str, _Resolved] = {}


def _arg_key(version: Version | str | Path) -> str:
    if isinstance(version, Version):
        return str(version.path)
    p = os.fspath(version)
    return p if os.path.isabs(p) else os.path.join(os.getcwd(), p)


def _sig(path: str) -> tuple[int, int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_mtime_ns, st.st_ino, st.st_dev


def routes_stage(version: Version | str | Path) -> RoutesStage:
    """Validate that ``version`` has a complete routes stage; raise WarehouseError if not.
    Cached per process while the manifest file is unchanged (one stat per call)."""
    key = str(version.path) if type(version) is Version else _arg_key(version)
    hit = RESOLVED.get(key)
    if hit is not None:
        try:
            st = os.stat(hit.manifest)
        except OSError:
            st = None
        if st is not None and (st.st_mtime_ns, st.st_ino, st.st_dev) == hit.sig:
            return hit.stage
    manifest = os.path.join(key, MANIFEST)
    sig = _sig(manifest)
    stage = _resolve(version)
    if sig is not None:
        RESOLVED[key] = _Resolved(sig, manifest, stage)
    return stage


def _resolve(version: Version | str | Path) -> RoutesStage:
    v = as_version(version)
    try:
        key = (str(v.path), v.manifest_path.stat().st_mtime_ns)
    except OSError:
        key = None
    if key is not None and v.stage_path("routes").is_dir():
        hit = STAGE_CACHE.get(key)
        if hit is not None:
            return hit
    stage = _routes_stage(v)
    if key is not None:
        STAGE_CACHE[key] = stage
    return stage


def _routes_stage(v: Version) -> RoutesStage:
    if not v.path.is_dir():
        raise WarehouseError(f"warehouse version {v.path} does not exist; build the city with "
                             "`bsdpipe build --city NAME --osm FILE`.")
    m = v.manifest()  # WarehouseError if missing / corrupt / other schema
    root = v.stage_path("routes")
    info = (m.get("stages") or {}).get("routes")
    if not root.is_dir():
        partial = layout.partial_routes(v.path)
        if partial:
            raise WarehouseError(
                f"{v.path}: the routes stage is half-written ({partial[0]} left by an "
                "interrupted build); rerun `bsdpipe build` for this city to complete it.")
        raise WarehouseError(f"{v.path}: no routes stage; run `bsdpipe build` for this city "
                             "(it enumerates the routes that search reads).")
    if not info or "lengths" not in info:
        raise WarehouseError(
            f"{v.path}: routes/ exists but the manifest records no completed routes stage "
            "(half-written or copied by hand); rerun `bsdpipe build` for this city.")
    try:
        lengths = {int(k): d for k, d in info["lengths"].items()}
        max_len = int(info.get("max_len", max(lengths) if lengths else 0))
        for d in lengths.values():
            int(d["rows"]), int(d["n_buckets"])
    except (KeyError, TypeError, ValueError) as e:
        raise WarehouseError(f"{v.manifest_path}: stages.routes.lengths is malformed ({e!r}); "
                             "rebuild the city.") from None
    from bsdpipe.store import integrity

    integrity.check_routes(v.path, m, v.manifest_path.stat().st_mtime_ns)
    return RoutesStage(v, root, max_len, lengths, str(info.get("written", "")))


def bucket_for(tp: int, n_buckets: int) -> int:
    return int(routes.bucket_of(tp, n_buckets))


def decode_keys(ga: GraphArrays, start: np.ndarray, path: np.ndarray, n: int) -> np.ndarray:
    """(B, n) int32 node ids of a result's route keys; SchemaError when they do not decode
    (the routes and graph stages do not belong together)."""
    try:
        return decode_batch(np.asarray(start), np.asarray(path, dtype=np.uint64), n, ga)
    except InputError:
        raise SchemaError("route key(s) do not decode to routes of this graph (the routes and "
                          "graph stages do not belong together); rebuild the city.") from None


def result_frame(stage: RoutesStage, n: int, start: np.ndarray, path: np.ndarray,
                 hamming: np.ndarray, compiled: bool = True) -> SearchResult:
    """The SearchResult of route keys (start, path) of n nodes with their distances (node
    sequences, end node and location decoded on first use; by numpy with ``compiled=False``,
    from :meth:`RoutesStage.key_view` unless the graph is loaded)."""
    ga = stage.graph() if compiled else stage.key_view()
    if ga.loc_lon is None:
        raise WarehouseError(f"{stage.version.path}: graph stage has no locations.parquet "
                             "(search reports each route's end location); rebuild the city.")
    return SearchResult(n, np.asarray(start, dtype=np.uint32), np.asarray(path, dtype=np.uint64),
                        np.asarray(hamming, dtype=np.int32), ga, compiled)


def kernel_result(stage: RoutesStage, n: int, start: np.ndarray, path: np.ndarray,
                  hamming: np.ndarray) -> SearchResult:
    """:func:`result_frame` of a compiled kernel's answer, whose arrays are already uint32,
    uint64 and int32 (not converted again: ~0.5 us a call)."""
    g = stage._graph
    ga = g[0] if g else stage.graph()
    if ga.loc_lon is None:
        raise WarehouseError(f"{stage.version.path}: graph stage has no locations.parquet "
                             "(search reports each route's end location); rebuild the city.")
    return SearchResult(n, start, path, hamming, ga, True)


CACHE_LOCK = threading.RLock()
