"""What search needs to know of a version's routes stage (validated, cached), and result frames."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError, SchemaError, WarehouseError
from bsdpipe.stages import routes
from bsdpipe.store import layout
from bsdpipe.store.graph_io import GraphArrays, decode_batch, load_graph_arrays
from bsdpipe.store.warehouse import Version

ROUTE_COLUMNS = ("start", "path", "tp", "d0", "d1", "d2")
ROUTE_TYPES = {"start": "uint32", "path": "uint64", "tp": "uint64",
                "d0": "uint64", "d1": "uint64", "d2": "uint64"}

SearchResult = pl.DataFrame  # rank, start, path, length, hamming, node_ids, end_node, lon, lat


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

    def check_length(self, n: int) -> None:
        if not 1 <= n <= self.max_len:
            raise InputError(
                f"query length {n}: the warehouse {self.version.path} holds routes of 1..M = "
                f"{self.max_len} nodes; use a query of at most {self.max_len} BSDs (for longer "
                "observation sequences, search their last M), or rebuild with a larger "
                "routes.max_len."
            )


STAGE_CACHE: dict[tuple[str, int], RoutesStage] = {}


def routes_stage(version: Version | str | Path) -> RoutesStage:
    """Validate that ``version`` has a complete routes stage; raise WarehouseError if not.
    Cached per process while the manifest file is unchanged (one stat per call)."""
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
           hamming: np.ndarray) -> SearchResult:
    ga = load_graph_arrays(stage.version)
    if ga.loc_lon is None:
        raise WarehouseError(f"{stage.version.path}: graph stage has no locations.parquet "
                             "(search reports each route's end location); rebuild the city.")
    node_ids = decode_keys(ga, start, path, n)
    end = node_ids[:, -1].astype(np.int64)
    loc = ga.node_location[end]
    return pl.DataFrame({
        "rank": pl.Series(np.arange(1, len(start) + 1, dtype=np.int32)),
        "start": pl.Series(np.asarray(start, dtype=np.uint32)),
        "path": pl.Series(np.asarray(path, dtype=np.uint64)),
        "length": pl.Series(np.full(len(start), n, dtype=np.int32)),
        "hamming": pl.Series(np.asarray(hamming, dtype=np.int32)),
        "node_ids": (pl.Series(node_ids).cast(pl.List(pl.Int32)) if len(node_ids)
                     else pl.Series([], dtype=pl.List(pl.Int32))),
        "end_node": pl.Series(end.astype(np.int32)),
        "lon": pl.Series(ga.loc_lon[loc]),
        "lat": pl.Series(ga.loc_lat[loc]),
    })


CACHE_LOCK = threading.RLock()
