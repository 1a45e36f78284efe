"""Writers for exported layers: GeoParquet 1.1, GeoJSON, GeoPackage, GraphML.

- GeoParquet 1.1: WKB ``geometry`` (WGS84, OGC:CRS84 PROJJSON in the ``geo`` metadata, with
  geometry types and bbox) and a ``bbox`` struct column (xmin, ymin, xmax, ymax) declared as
  the geometry's ``covering`` so readers can skip row groups by bounding box; plus the
  ``bsdpipe:*`` file metadata (attribution, description, version, build digest).
- GeoJSON (RFC 7946, lon/lat WGS84): a FeatureCollection with the attribution as a foreign
  member; uint64 columns are written as decimal strings (JSON numbers lose precision above
  2^53).
- GeoPackage (through pyogrio / GDAL): one layer named after the layer, EPSG:4326; uint64
  columns as decimal strings (GeoPackage integers are signed 64-bit); the attribution in the
  layer metadata.
- GraphML (networkx): the directed node graph: a node per directed node (location_id, lon,
  lat, heading_deg, bsd, bsd_code), an edge per directed edge (turn, length_m).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import shapely

from bsdpipe.core.errors import InputError
from bsdpipe.store import parquet_meta

FORMATS = ("geoparquet", "geojson", "gpkg", "graphml")
SUFFIX = {"geoparquet": ".parquet", "geojson": ".geojson", "gpkg": ".gpkg", "graphml": ".graphml"}
_TYPE_NAMES = {0: "Point", 1: "LineString", 2: "LineString", 3: "Polygon", 4: "MultiPoint",
               5: "MultiLineString", 6: "MultiPolygon", 7: "GeometryCollection"}  # shapely ids


def crs84_projjson() -> dict:
    from pyproj import CRS

    return CRS.from_user_input("OGC:CRS84").to_json_dict()


def _geoms(table: pa.Table) -> np.ndarray:
    return shapely.from_wkb(table.column("geometry").to_numpy(zero_copy_only=False))


def geometry_types(geoms: np.ndarray) -> list[str]:
    ids = shapely.get_type_id(geoms[~shapely.is_missing(geoms)])
    return sorted({_TYPE_NAMES[int(t)] for t in np.unique(ids)})


def geo_metadata(table: pa.Table) -> dict[str, Any]:
    """The GeoParquet 1.1 ``geo`` metadata for a table with a WGS84 WKB ``geometry``."""
    geoms = _geoms(table)
    present = geoms[~shapely.is_missing(geoms)]
    col: dict[str, Any] = {"encoding": "WKB", "geometry_types": geometry_types(geoms),
                           "crs": crs84_projjson(), "edges": "planar",
                           "covering": {"bbox": {"xmin": ["bbox", "xmin"],
                                                 "ymin": ["bbox", "ymin"],
                                                 "xmax": ["bbox", "xmax"],
                                                 "ymax": ["bbox", "ymax"]}}}
    if present.size:
        col["bbox"] = [float(v) for v in shapely.total_bounds(present)]
    return {"version": "1.1.0", "primary_column": "geometry", "columns": {"geometry": col}}


def with_bbox_column(table: pa.Table) -> pa.Table:
    """Add the GeoParquet 1.1 covering column ``bbox`` struct<xmin, ymin, xmax, ymax>."""
    b = shapely.bounds(_geoms(table))  # NaN for missing geometries
    fields = [pa.array(b[:, i], pa.float64(), mask=np.isnan(b[:, i])) for i in range(4)]
    null = pa.array(np.isnan(b[:, 0]))
    bbox = pa.StructArray.from_arrays(fields, names=["xmin", "ymin", "xmax", "ymax"],
                                      mask=null)
    return table.append_column("bbox", bbox)


def _tmp(out: Path) -> Path:
    return out.with_name(f".{out.name}.tmp-{os.getpid()}")


def write_geoparquet(table: pa.Table, out: Path, kind: str, manifest: dict | None) -> None:
    t = with_bbox_column(table)
    md = dict(t.schema.metadata or {})
    md[b"geo"] = json.dumps(geo_metadata(table)).encode()
    t = t.replace_schema_metadata(md)
    tmp = _tmp(out)
    try:
        parquet_meta.write_table(t, tmp, kind, manifest=manifest)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def _plain_columns(table: pa.Table) -> pa.Table:
    """uint64 -> decimal strings; other unsigned ints -> int64 (for GeoJSON / GeoPackage)."""
    for i, f in enumerate(table.schema):
        if f.name == "geometry":
            continue
        if pa.types.is_uint64(f.type):
            table = table.set_column(i, f.name, pc.cast(table.column(i), pa.string()))
        elif pa.types.is_unsigned_integer(f.type):
            table = table.set_column(i, f.name, pc.cast(table.column(i), pa.int64()))
        elif pa.types.is_large_string(f.type) or pa.types.is_string_view(f.type):
            table = table.set_column(i, f.name, pc.cast(table.column(i), pa.string()))
    return table


def _json_value(v: Any) -> Any:
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def write_geojson(table: pa.Table, out: Path, name: str, attribution: str) -> None:
    t = _plain_columns(table)
    geoms = _geoms(t)
    gj = shapely.to_geojson(geoms)
    props = t.drop_columns(["geometry"]).to_pylist()
    tmp = _tmp(out)
    try:
        with open(tmp, "w") as f:
            head = {"type": "FeatureCollection", "name": name, "attribution": attribution}
            f.write(json.dumps(head)[:-1] + ', "features": [\n')
            for i, (p, g) in enumerate(zip(props, gj)):
                p = {k: _json_value(v) for k, v in p.items()}
                f.write(("," if i else "") + '{"type": "Feature", "properties": ' +
                        json.dumps(p, allow_nan=False) + ', "geometry": ' +
                        (g if g is not None else "null") + "}\n")
            f.write("]}\n")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def write_gpkg(table: pa.Table, out: Path, name: str, meta: dict[str, str]) -> None:
    try:
        import pyogrio
    except ImportError:  # pragma: no cover - a dependency of the package
        raise InputError("`format` gpkg needs pyogrio: `pip install pyogrio`.") from None
    t = _plain_columns(table)
    types = geometry_types(_geoms(t))
    gtype = types[0] if len(types) == 1 else ("MultiPolygon" if set(types) <= {
        "Polygon", "MultiPolygon"} else "Unknown")
    if gtype == "MultiPolygon" and len(types) > 1:  # GeoPackage layers have one type
        g = shapely.from_wkb(t.column("geometry").to_numpy(zero_copy_only=False))
        poly = shapely.get_type_id(g) == 3
        g[poly] = shapely.multipolygons(g[poly][:, None])
        t = t.set_column(t.column_names.index("geometry"), "geometry",
                         pa.array(shapely.to_wkb(g), pa.binary()))
    tmp = out.with_name(f".{out.stem}.tmp-{os.getpid()}.gpkg")
    try:
        tmp.unlink(missing_ok=True)
        pyogrio.write_arrow(t, tmp, layer=name.replace("-", "_"), driver="GPKG",
                            geometry_name="geometry", geometry_type=gtype, crs="EPSG:4326",
                            layer_metadata=meta)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)


def write_graphml(version, out: Path, attribution: str) -> dict[str, int]:
    """The directed node graph of ``version`` as GraphML; returns node and edge counts."""
    import networkx as nx

    from bsdpipe.export.layers import edges_layer, nodes_layer

    nodes = nodes_layer(version).drop_columns(["geometry"]).to_pylist()
    edges = edges_layer(version).select(["src", "dst", "turn", "length_m"]).to_pylist()
    g = nx.DiGraph(attribution=attribution, crs="OGC:CRS84",
                   city=str(version.manifest().get("city", "")), version=version.name)
    for r in nodes:
        attrs = {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                 for k, v in r.items() if k != "node_id"}
        g.add_node(int(r["node_id"]), **{k: v for k, v in attrs.items() if v is not None})
    for e in edges:
        a = {"turn": bool(e["turn"])}
        if e["length_m"] is not None and np.isfinite(e["length_m"]):
            a["length_m"] = float(e["length_m"])
        g.add_edge(int(e["src"]), int(e["dst"]), **a)
    tmp = _tmp(out)
    try:
        nx.write_graphml(g, tmp)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"nodes": g.number_of_nodes(), "edges": g.number_of_edges()}


def read_geo_metadata(path: str | Path) -> dict[str, Any]:
    md = pq.read_schema(path).metadata or {}
    return json.loads(md[b"geo"]) if b"geo" in md else {}
