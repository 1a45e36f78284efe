"""Key-value metadata written into every Parquet file bsdpipe produces.

Each file carries, beside Arrow's own ``ARROW:schema`` (and ``geo`` for GeoParquet):

    bsdpipe:kind          what the file is (``routes``, ``graph/nodes``, ``eval/results`` ...)
    bsdpipe:attribution   the data's credit: the OpenStreetMap ODbL credit for everything
                          derived from an OSM extract, or the capture source of an imported
                          street-view capture graph
    bsdpipe:license       the licence of the data (ODbL 1.0 for OSM-derived files)
    bsdpipe:description   the columns and how they are packed (bit layouts, key encodings)
    bsdpipe:version       the bsdpipe package version that wrote it
    bsdpipe:build_digest  the build digest of the warehouse version it belongs to (the
                          ``build_digest`` of the version's manifest; absent outside a warehouse)

``file_metadata(path, kind)`` finds the version's ``manifest.json`` in the file's folder or up
to four folders above it (stage folders are written in a temporary sibling folder of the final
one, so the manifest is still found), reads the digest and the graph's source from it, and
returns the dict; ``with_file_metadata`` / ``write_table`` / ``write_polars`` attach it.
``read_file_metadata(path)`` returns the ``bsdpipe:*`` keys of a file (the footer only).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

PREFIX = "bsdpipe:"
OSM_CREDIT = ("Map data (c) OpenStreetMap contributors, ODbL 1.0 "
              "(https://www.openstreetmap.org/copyright)")
OSM_LICENSE = "ODbL-1.0"

_BSD = ("bsd uint8 = binary semantic descriptor FBLR: bit3 junction in front, bit2 junction "
        "behind, bit1 gap between buildings on the left, bit0 gap on the right")
_ROUTE = ("one row per non-looping route of `length` directed nodes v_0..v_{n-1}. start uint32 "
          "= node id of v_0; path uint64 = mixed-radix code of the choice index c_i of v_{i+1} "
          "among v_i's out-edges sorted by dst: path = sum_i c_i * prod_{j<i} outdeg(v_j) "
          "(decode with the graph's CSR); tp uint64 = turn pattern, bit i set when edge "
          "v_i -> v_{i+1} is a turn; d0, d1, d2 uint64 = the route descriptor, step i's 4-bit "
          "BSD (FBLR, bit3 F .. bit0 R) at bits [4i, 4i+4) of the 192-bit d0 | d1 << 64 | "
          "d2 << 128. Hive partitions length=<nodes>/bucket=<splitmix64(tp) % n_buckets>; rows "
          "sorted by (tp, start, path)")
DESCRIPTIONS: dict[str, str] = {
    "map/roads": "road segments between junctions, way ends, dead ends and clip points; "
                 "geometry WKB LineString in the map's metric (UTM) CRS given in 'geo'",
    "map/buildings": "building footprints (ways and multipolygon relations tagged building=*); "
                     "geometry WKB Polygon/MultiPolygon in the map's metric CRS",
    "map/junctions": "OSM nodes where >= 3 road segment ends meet on one layer; x_m/y_m in the "
                     "map's metric CRS, lon/lat WGS84 degrees",
    "graph/locations": "locations every spacing_m metres along the roads: lon/lat WGS84, "
                       "x_m/y_m metric, heading_deg = true bearing of the road geometry",
    "graph/nodes": "directed nodes (a location and a direction of travel): heading_deg = true "
                   "bearing of travel, grid_heading_deg = the same in the metric grid; " + _BSD,
    "graph/edges": "directed edges src -> dst between node ids at adjacent locations; turn = "
                   "the heading changes by more than the turn threshold",
    "routes": _ROUTE,
    "bsdfield/field": "the map's BSD along each directed edge every bin_m metres: edge (CSR index), "
                "src, dst, k (position index from src), x_m/y_m metric, grid_heading_deg, " + _BSD,
    "eval/test_routes": "test routes of the evaluation: route_id, step (0-based), node_id",
    "eval/results": "one row per test route x method x setting x step (1-based) of the "
                    "evaluation; best_start/best_path are route keys (see the routes files)",
    "eval/localisation": "one row per test route x method x setting x criterion: localised_at "
                         "(step, null = never), correct, false",
    "eval/per_route": "one row per reported route x method of a robust evaluation: route "
                      "(index), method, localised_at (capture, 0 = never), correct",
    "estimates": "estimated BSD per node from images: node_id, " + _BSD +
                 "; p_front..p_right per-bit probabilities",
    "panoramas/index": "ingested panoramas snapped to graph nodes",
    "panoramas/crops": "front/back/left/right crops of each panorama (encoded images)",
    "panoramas/rejects": "panoramas not ingested, with the reason",
    "export/locations": "graph locations as WGS84 points (GeoParquet 1.1)",
    "export/nodes": "directed nodes as WGS84 points with their heading and BSD "
                    "(bsd_code '0101' = F B L R bits) (GeoParquet 1.1); " + _BSD,
    "export/edges": "directed edges as WGS84 LineStrings from the src to the dst location "
                    "(GeoParquet 1.1)",
    "export/roads": "road segments, WGS84 LineStrings (GeoParquet 1.1)",
    "export/buildings": "building footprints, WGS84 polygons (GeoParquet 1.1)",
    "export/routes-sample": "a seeded sample of routes as WGS84 LineStrings through their "
                            "nodes' locations, with the route key and packed columns; " + _ROUTE,
    "sql": "result of an analytics query over the warehouse",
}


@lru_cache(maxsize=1)
def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bsdpipe")
    except PackageNotFoundError:  # running from a source tree that was never installed
        return "unknown"


def find_manifest(path: str | Path, levels: int = 4) -> dict[str, Any] | None:
    """The ``manifest.json`` of the warehouse version that holds ``path`` (None outside one)."""
    p = Path(path).resolve()
    for d in [p if p.is_dir() else p.parent, *list(p.parents)[: levels]]:
        f = d / "manifest.json"
        if f.is_file():
            try:
                m = json.loads(f.read_text())
            except (OSError, ValueError):  # unreadable, not JSON, not UTF-8
                return None
            return m if isinstance(m, dict) and "schema_version" in m else None
    return None


def attribution_of(manifest: dict[str, Any] | None, source: dict[str, Any] | None = None
                   ) -> tuple[str, str | None]:
    """(attribution, license) for data of a version: OSM unless its graph is a capture."""
    src = dict(source or {})
    if not src and manifest:
        g = (manifest.get("stages") or {}).get("graph") or {}
        if g.get("source") == "capture":
            src = {"source": "capture", "name": g.get("name"), "inputs": g.get("inputs")}
    if src.get("source") == "images":
        return (f"panorama images from {src.get('name') or 'an image folder'} (their own "
                "licence applies), snapped to a graph derived from " +
                ("a capture graph" if manifest and ((manifest.get("stages") or {}).get("graph")
                                                    or {}).get("source") == "capture"
                 else OSM_CREDIT), None)
    if src.get("source") == "capture":
        name = src.get("name") or "unnamed"
        return (f"street-view capture graph {name!r} imported with `bsdpipe graph --nodes "
                f"--edges`; not OpenStreetMap data (the capture's own licence applies)", None)
    return OSM_CREDIT, OSM_LICENSE


def file_metadata(path: str | Path, kind: str, *, source: dict[str, Any] | None = None,
                  extra: dict[str, Any] | None = None,
                  manifest: dict[str, Any] | None = None) -> dict[str, str]:
    """The ``bsdpipe:*`` key-value metadata for a file written at ``path``.

    ``source``: the graph's ``meta`` when it is known to the writer (``{"source": "capture",
    "name": ...}`` for a capture graph); otherwise it is read from the version's manifest
    (``manifest``, or the one found above ``path``)."""
    base = kind.split("/")[0] if kind not in DESCRIPTIONS else kind
    manifest = manifest if manifest is not None else find_manifest(path)
    credit, lic = attribution_of(manifest, source)
    md = {"kind": kind, "attribution": credit, "description": DESCRIPTIONS.get(kind) or
          DESCRIPTIONS.get(base, ""), "version": package_version()}
    if lic:
        md["license"] = lic
    if manifest and manifest.get("build_digest"):
        md["build_digest"] = str(manifest["build_digest"])
    if manifest and manifest.get("city"):
        md["city"] = str(manifest["city"])
    for k, v in (extra or {}).items():
        md[k] = v if isinstance(v, str) else json.dumps(v, default=str)
    return {PREFIX + k: v for k, v in md.items()}


def _merged(schema: pa.Schema, md: dict[str, str]) -> dict[bytes, bytes]:
    out = dict(schema.metadata or {})
    out.update({k.encode(): v.encode() for k, v in md.items()})
    return out


def with_file_metadata(obj: pa.Table | pa.Schema, path: str | Path, kind: str, **kw: Any
                       ) -> pa.Table | pa.Schema:
    """A table or schema with the file metadata added (existing keys such as ``geo`` kept)."""
    md = file_metadata(path, kind, **kw)
    schema = obj if isinstance(obj, pa.Schema) else obj.schema
    merged = _merged(schema, md)
    return obj.with_metadata(merged) if isinstance(obj, pa.Schema) else obj.replace_schema_metadata(merged)


def write_table(table: pa.Table, path: str | Path, kind: str, *, source: dict[str, Any] | None = None,
                extra: dict[str, Any] | None = None, manifest: dict[str, Any] | None = None,
                **write_kwargs: Any) -> None:
    """``pyarrow.parquet.write_table`` with the file metadata (default compression zstd, page
    checksums on: readers verify them with ``page_checksum_verification=True``)."""
    from bsdpipe.store import integrity

    write_kwargs.setdefault("compression", "zstd")
    write_kwargs.setdefault("write_page_checksum", integrity.read_checks())
    pq.write_table(with_file_metadata(table, path, kind, source=source, extra=extra,
                                      manifest=manifest), path, **write_kwargs)


def writer(path: str | Path, schema: pa.Schema, kind: str, *,
           source: dict[str, Any] | None = None, **write_kwargs: Any) -> pq.ParquetWriter:
    """A ``pyarrow.parquet.ParquetWriter`` for a file written a row group at a time, with the
    file metadata and the defaults of :func:`write_table` (zstd, page checksums)."""
    from bsdpipe.store import integrity

    write_kwargs.setdefault("compression", "zstd")
    write_kwargs.setdefault("write_page_checksum", integrity.read_checks())
    return pq.ParquetWriter(path, with_file_metadata(schema, path, kind, source=source),
                            **write_kwargs)


def write_polars(df: Any, path: str | Path, kind: str, *, compression: str = "zstd",
                 **kw: Any) -> None:
    """A polars DataFrame written like ``DataFrame.write_parquet``, with the file metadata."""
    write_table(df.to_arrow(), path, kind, compression=compression, **kw)


def read_file_metadata(path: str | Path) -> dict[str, str]:
    """The ``bsdpipe:*`` keys of a Parquet file (prefix stripped), from its footer only."""
    md = pq.read_schema(path).metadata or {}
    return {k.decode()[len(PREFIX):]: v.decode() for k, v in md.items()
            if k.decode().startswith(PREFIX)}
