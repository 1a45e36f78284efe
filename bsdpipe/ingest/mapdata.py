"""The map stage's tables (roads, junctions, buildings) and their files: GeoParquet roads and
buildings (WKB geometry, CRS as PROJJSON), plain junctions, ``map.json``."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from bsdpipe.core.credit import OSM_ATTRIBUTION as ATTRIBUTION  # noqa: E402
from bsdpipe.core.errors import SchemaError
from bsdpipe.core.geo import LocalProjection
from bsdpipe.store import parquet_meta

ROAD_SCHEMA = {
    "segment_id": pl.Int64, "way_id": pl.Int64, "highway": pl.Utf8, "name": pl.Utf8,
    "oneway": pl.Int8, "layer": pl.Int8, "u": pl.Int64, "v": pl.Int64,
    "u_layer": pl.Int8, "v_layer": pl.Int8, "length_m": pl.Float64, "geometry": pl.Binary,
}
JUNCTION_SCHEMA = {
    "osm_node_id": pl.Int64, "layer": pl.Int8, "x_m": pl.Float64, "y_m": pl.Float64,
    "lon": pl.Float64, "lat": pl.Float64, "degree": pl.Int16, "layers": pl.List(pl.Int8),
}
BUILDING_SCHEMA = {
    "building_id": pl.Int64, "osm_id": pl.Int64, "osm_type": pl.Utf8, "building": pl.Utf8,
    "height_m": pl.Float64, "levels": pl.Float64, "geometry": pl.Binary,
}


@dataclass
class MapData:
    crs: str
    bbox: tuple[float, float, float, float]
    roads: pl.DataFrame
    junctions: pl.DataFrame
    buildings: pl.DataFrame
    info: dict[str, Any] = field(default_factory=dict)

    # -- convenience --------------------------------------------------------------------
    @property
    def projection(self) -> LocalProjection:
        return LocalProjection(self.crs)

    def road_geoms(self) -> np.ndarray:
        return shapely.from_wkb(self.roads["geometry"].to_numpy())

    def building_geoms(self) -> np.ndarray:
        return shapely.from_wkb(self.buildings["geometry"].to_numpy())

    def junctions_xy(self) -> np.ndarray:
        return np.column_stack([self.junctions["x_m"].to_numpy(), self.junctions["y_m"].to_numpy()])

    @property
    def road_km(self) -> float:
        return float(self.roads["length_m"].sum()) / 1000.0 if self.roads.height else 0.0

    def counts(self) -> dict[str, Any]:
        return {
            "road_km": round(self.road_km, 3),
            "segments": self.roads.height,
            "junctions": self.junctions.height,
            "buildings": self.buildings.height,
            "crs": self.crs,
            "bbox": list(self.bbox),
        }


# ---------------------------------------------------------------------------------------
# GeoParquet I/O
# ---------------------------------------------------------------------------------------

#: geometries decoded at once for the GeoParquet metadata, and rows per row group of the map's
#: GeoParquet files (the graph stage reads them a block at a time)
GEO_BLOCK = 65536


def geo_summary(wkb: np.ndarray) -> tuple[list[str], list[float]]:
    """(sorted geometry type ids, total bounds) of WKB geometries, decoded a block at a time
    (min / max of the blocks' bounds: the bounds of the whole)."""
    types: set[str] = set()
    blocks = []
    for a in range(0, len(wkb), GEO_BLOCK):
        g = shapely.from_wkb(wkb[a:a + GEO_BLOCK])
        types |= {str(t) for t in shapely.get_type_id(g)}
        blocks.append(shapely.total_bounds(g))
    return merge_geo_summaries(sorted(types), blocks)


def merge_geo_summaries(types, bounds: list) -> tuple[list[str], list[float]]:
    """One summary from the type ids and the bounds (a list of [minx, miny, maxx, maxy]) of
    several parts of a geometry column."""
    if not bounds:
        return [], []
    b = np.array(bounds)
    return sorted(set(types)), [float(np.fmin.reduce(b[:, 0])), float(np.fmin.reduce(b[:, 1])),
                                float(np.fmax.reduce(b[:, 2])), float(np.fmax.reduce(b[:, 3]))]


def geo_metadata(crs: str, summary: tuple[list[str], list[float]]) -> bytes:
    """The GeoParquet ``geo`` metadata of a geometry column with this :func:`geo_summary`."""
    types, bounds = summary
    names = {"1": "LineString", "3": "Polygon", "5": "MultiLineString", "6": "MultiPolygon"}
    meta = {
        "version": "1.1.0",
        "primary_column": "geometry",
        "columns": {"geometry": {
            "encoding": "WKB",
            "geometry_types": [names.get(t, t) for t in types],
            "crs": LocalProjection(crs).projjson(),
            **({"bbox": [float(v) for v in bounds]} if bounds and np.isfinite(bounds).all() else {}),
        }},
    }
    return json.dumps(meta).encode()


def write_geoparquet(df: pl.DataFrame, path: Path, crs: str, extra: dict | None = None) -> None:
    table = df.to_arrow()
    md = dict(table.schema.metadata or {})
    md[b"geo"] = geo_metadata(crs, geo_summary(df["geometry"].to_numpy() if df.height
                                               else np.zeros(0, object)))
    if extra:
        md[b"bsdpipe"] = json.dumps(extra).encode()
    parquet_meta.write_table(table.replace_schema_metadata(md), path, f"map/{Path(path).stem}",
                             row_group_size=GEO_BLOCK)


def read_geoparquet(path: Path) -> tuple[pl.DataFrame, dict, dict]:
    try:
        t = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as e:
        raise SchemaError(f"{path}: not a readable Parquet file ({e}); rebuild the map stage.") from None
    md = t.schema.metadata or {}
    if b"geo" not in md:
        raise SchemaError(f"{path}: no GeoParquet 'geo' metadata; rebuild the map stage.")
    geo = json.loads(md[b"geo"])
    extra = json.loads(md[b"bsdpipe"]) if b"bsdpipe" in md else {}
    return pl.from_arrow(t), geo, extra


def _check_columns(df: pl.DataFrame, schema: dict, where: str) -> pl.DataFrame:
    missing = [c for c in schema if c not in df.columns]
    if missing:
        raise SchemaError(f"{where}: missing column(s) {missing}; rebuild the map stage.")
    return df.select(list(schema)).cast(schema)


def write_map(md: MapData, folder: str | Path) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    extra = {"crs": md.crs, "bbox": list(md.bbox), "attribution": ATTRIBUTION}
    write_geoparquet(md.roads, folder / "roads.parquet", md.crs, extra)
    write_geoparquet(md.buildings, folder / "buildings.parquet", md.crs, extra)
    parquet_meta.write_table(md.junctions.to_arrow(), folder / "junctions.parquet", "map/junctions")
    with open(folder / "map.json", "w") as f:
        json.dump({**extra, "info": md.info, "counts": md.counts()}, f, indent=2, default=str)


def load_map(folder: str | Path) -> MapData:
    from bsdpipe.store import integrity

    folder = Path(folder)
    integrity.check_read(folder)  # a published map stage: every file against its record
    for name in ("roads.parquet", "buildings.parquet", "junctions.parquet", "map.json"):
        if not (folder / name).exists():
            raise SchemaError(f"{folder}: map stage incomplete ({name} missing); rebuild it "
                              "with `bsdpipe graph --osm FILE --city NAME`.")
    with open(folder / "map.json") as f:
        meta = json.load(f)
    roads, _, _ = read_geoparquet(folder / "roads.parquet")
    buildings, _, _ = read_geoparquet(folder / "buildings.parquet")
    junctions = pl.read_parquet(folder / "junctions.parquet")
    return MapData(
        crs=meta["crs"], bbox=tuple(meta["bbox"]),
        roads=_check_columns(roads, ROAD_SCHEMA, f"{folder}/roads.parquet"),
        junctions=_check_columns(junctions, JUNCTION_SCHEMA, f"{folder}/junctions.parquet"),
        buildings=_check_columns(buildings, BUILDING_SCHEMA, f"{folder}/buildings.parquet"),
        info=meta.get("info", {}),
    )


# ---------------------------------------------------------------------------------------
# reading a block at a time (the graph stage's bounded-memory path)
# ---------------------------------------------------------------------------------------

MAP_TABLES = {"roads": ROAD_SCHEMA, "junctions": JUNCTION_SCHEMA, "buildings": BUILDING_SCHEMA}


def map_meta(folder: str | Path) -> dict:
    """``map.json`` of a map stage (crs, bbox, counts), its files checked first (as
    :func:`load_map` does)."""
    from bsdpipe.store import integrity

    folder = Path(folder)
    integrity.check_read(folder)
    for name in (*(f"{t}.parquet" for t in MAP_TABLES), "map.json"):
        if not (folder / name).exists():
            raise SchemaError(f"{folder}: map stage incomplete ({name} missing); rebuild it "
                              "with `bsdpipe graph --osm FILE --city NAME`.")
    with open(folder / "map.json") as f:
        return json.load(f)


def iter_map_table(folder: str | Path, table: str, columns: list[str],
                   batch_size: int = 65536):
    """The ``columns`` of one map table (``roads``, ``junctions``, ``buildings``) as polars
    frames of up to ``batch_size`` rows in file order (never across a row group), cast to
    the table's schema; page checksums verified (``integrity.read_checks``)."""
    from bsdpipe.store import integrity

    path = Path(folder) / f"{table}.parquet"
    schema = MAP_TABLES[table]
    try:
        pf = pq.ParquetFile(path, page_checksum_verification=integrity.read_checks())
    except (OSError, pa.ArrowInvalid) as e:
        raise SchemaError(f"{path}: not a readable Parquet file ({e}); rebuild the map stage.") from None
    missing = [c for c in columns if c not in pf.schema_arrow.names]
    if missing:
        raise SchemaError(f"{path}: missing column(s) {missing}; rebuild the map stage.")
    # a row group at a time: ``iter_batches`` keeps memory that grows with the rows read
    for i in range(pf.num_row_groups):
        group = pf.read_row_group(i, columns=columns, use_threads=False).select(columns)
        for lo in range(0, group.num_rows, batch_size):
            yield pl.from_arrow(group.slice(lo, batch_size)).cast({c: schema[c] for c in columns})
