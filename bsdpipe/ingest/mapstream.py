"""The map stage in bounded memory (``ingest_stage``): the tables of ``osm.read_osm`` +
``mapdata.write_map``, row for row and value for value, with a working set set by a block of
ways, a block of buildings and DuckDB's memory limit rather than by the extract's area.

Pass 1, the file (``osm.read_file`` with a sink): the road ways handed over every
    :data:`WAY_BLOCK` incidences and the buildings every :data:`BUILDING_BLOCK` buildings,
    each block spilled to its own Parquet files in the stage's scratch folder (per way: id,
    tags, layer, visibility, node count; per (node, way) incidence: its running index, node,
    location, layer, end flag and visibility; per building its tags and rings). What pyosmium
    itself holds while it reads - its node-location index, 16 bytes per OSM node, and the
    ways of multipolygons not yet assembled - is not bounded here.
Pass 2, the junctions (DuckDB over the incidence spill, ``memory_limit``
    :data:`SPILL_MEMORY_MB`, sorted runs and hash partitions spilled to the scratch folder):
    the incidences at nodes where several layers meet are fetched and their vertex layers
    resolved by ``osm.vertex_layers`` (the rule needs all of a node's incidences, which this
    gives); the vertices of nodes with two or more incidences grouped by (node, vertex
    layer) into the junctions (``sql/map/junctions.sql``), in (node, layer) order, projected,
    kept within the context area and written as they come. Kept: the (node, layer) key of
    every junction (9 bytes each) and the incidences whose vertex layer is not their way's.
Pass 3, the roads a block of ways at a time: each incidence's vertex layer and junction flag
    (a binary search in the junction keys), then ``osmgeom.road_segments`` (a way's segments
    depend only on its own vertices and their flags), ``segment_id`` running across blocks.
Pass 4, the buildings a block at a time (``osmgeom.building_frame``), ``building_id``
    running across blocks.
Roads and buildings go to a scratch file first: their GeoParquet ``geo`` metadata (geometry
types and bounds, summarised block by block) belongs in the schema written before the first
row group, so the final files are copied from the scratch files in row groups of
``mapdata.GEO_BLOCK`` once the summary is known.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.config import Config, MapConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.geo import LocalProjection, utm_crs
from bsdpipe.core.progress import Progress
from bsdpipe.core.resources import load_sql
from bsdpipe.ingest import mapdata, osm, osmgeom
from bsdpipe.store import layout, parquet_meta

log = logging.getLogger(__name__)

#: road incidences (way nodes) per block of ways handed over by the reader
WAY_BLOCK = 1 << 17
#: buildings per block handed over by the reader
BUILDING_BLOCK = 32768
#: DuckDB's memory limit for the junction detection (beyond it, it spills to the scratch
#: folder)
SPILL_MEMORY_MB = 64
#: junction rows read back from DuckDB at once
JUNCTION_BATCH = 65536


def _arrow(schema: dict) -> pa.Schema:
    return pl.DataFrame(schema=schema).to_arrow().schema


class _Spill:
    """The reader's sink: each block of ways or buildings to its own scratch Parquet files
    (``ways-K``, ``inc-K``; ``bld-K``, ``rings-K``, ``coords-K``)."""

    def __init__(self, folder: Path):
        self.dir = folder
        self.dir.mkdir(parents=True, exist_ok=True)
        self.way_block = WAY_BLOCK
        self.building_block = BUILDING_BLOCK
        self.n_inc = 0
        self.road_blocks = 0
        self.building_blocks = 0

    def path(self, kind: str, k: int | str) -> Path:
        return self.dir / f"{kind}-{k}.parquet"

    def _write(self, kind: str, k: int, cols: dict) -> None:
        pq.write_table(pa.table(cols), self.path(kind, k), compression="lz4")

    def roads(self, col: osm.Collector) -> None:
        w_n = np.asarray(col.w_n, np.int64)
        way_of, _, is_end = osmgeom.incidences(w_n)
        layer = np.asarray(col.w_layer, np.int8)
        vis = np.asarray(col.w_visible, bool)
        k = self.road_blocks
        self._write("ways", k, {
            "id": np.asarray(col.w_id, np.int64), "hw": pa.array(col.w_hw, pa.string()),
            "name": pa.array(col.w_name, pa.string()),
            "oneway": np.asarray(col.w_oneway, np.int8), "layer": layer, "visible": vis,
            "n": w_n})
        self._write("inc", k, {
            "idx": np.arange(self.n_inc, self.n_inc + way_of.size, dtype=np.int64),
            "ref": np.asarray(col.refs, np.int64), "lon": np.asarray(col.lons, np.float64),
            "lat": np.asarray(col.lats, np.float64), "layer": layer[way_of],
            "is_end": is_end, "vis": vis[way_of]})
        self.n_inc += way_of.size
        self.road_blocks += 1

    def buildings(self, col: osm.Collector) -> None:
        k = self.building_blocks
        self._write("bld", k, {
            "osm_id": np.asarray(col.b_osm_id, np.int64),
            "type": pa.array(col.b_type, pa.string()),
            "building": pa.array(col.b_building, pa.string()),
            "height": pa.array(col.b_height, pa.float64()),
            "levels": pa.array(col.b_levels, pa.float64())})
        self._write("rings", k, {"area": np.asarray(col.r_area, np.int64),
                                 "poly": np.asarray(col.r_poly, np.int64),
                                 "n": np.asarray(col.r_n, np.int64)})
        self._write("coords", k, {"lon": np.asarray(col.r_lon, np.float64),
                                  "lat": np.asarray(col.r_lat, np.float64)})
        self.building_blocks += 1

    def read_roads(self, k: int) -> tuple[SimpleNamespace, np.ndarray, np.ndarray]:
        """Block ``k`` of ways as the collector held it, its incidences' running index and
        their ways' layers."""
        w = pq.read_table(self.path("ways", k))
        inc = pq.read_table(self.path("inc", k), columns=["idx", "ref", "lon", "lat", "layer"])
        blk = SimpleNamespace(
            w_id=w["id"].to_numpy(), w_hw=w["hw"].to_pylist(), w_name=w["name"].to_pylist(),
            w_oneway=w["oneway"].to_numpy(), w_layer=w["layer"].to_numpy(),
            w_visible=w["visible"].to_numpy(), w_n=w["n"].to_numpy(),
            refs=inc["ref"].to_numpy(), lons=inc["lon"].to_numpy(), lats=inc["lat"].to_numpy())
        return blk, inc["idx"].to_numpy(), inc["layer"].to_numpy().astype(np.int64)

    def read_buildings(self, k: int) -> SimpleNamespace:
        b = pq.read_table(self.path("bld", k))
        r = pq.read_table(self.path("rings", k))
        c = pq.read_table(self.path("coords", k))
        return SimpleNamespace(
            b_osm_id=b["osm_id"].to_numpy(), b_type=b["type"].to_pylist(),
            b_building=b["building"].to_pylist(), b_height=b["height"].to_pylist(),
            b_levels=b["levels"].to_pylist(), r_area=r["area"].to_numpy(),
            r_poly=r["poly"].to_numpy(), r_n=r["n"].to_numpy(), r_lon=c["lon"].to_numpy(),
            r_lat=c["lat"].to_numpy())


class _Junctions:
    """The (node, layer) keys of the junctions, sorted, and the vertex layers that differ
    from the way's layer; answers "is this incidence a junction"."""

    def __init__(self, ref: np.ndarray, vl: np.ndarray, fix_idx: np.ndarray,
                 fix_vl: np.ndarray):
        self.ref, self.vl = ref, vl
        self.fix_idx, self.fix_vl = fix_idx, fix_vl

    def vertex_layers(self, idx: np.ndarray, layer: np.ndarray) -> np.ndarray:
        out = layer.copy()
        if idx.size and self.fix_idx.size:
            a, b = np.searchsorted(self.fix_idx, [idx[0], idx[-1] + 1])
            out[self.fix_idx[a:b] - idx[0]] = self.fix_vl[a:b]
        return out

    def flags(self, ref: np.ndarray, vl: np.ndarray) -> np.ndarray:
        lo = np.searchsorted(self.ref, ref, side="left")
        hi = np.searchsorted(self.ref, ref, side="right")
        out = np.zeros(ref.size, bool)
        for j in range(int((hi - lo).max()) if ref.size else 0):
            at = lo + j
            ok = at < hi
            out[ok] |= self.vl[at[ok]] == vl[ok]
        return out


def _junctions(spill: _Spill, proj: LocalProjection, context, path: Path) -> tuple[_Junctions, int]:
    """Pass 2: ``junctions.parquet`` at ``path``, and the junction keys; returns them and
    the number of junction rows written."""
    import duckdb

    glob = str(spill.dir / "inc-*.parquet")
    con = duckdb.connect(config={"memory_limit": f"{SPILL_MEMORY_MB}MB", "threads": 1,
                                 "temp_directory": str(spill.dir / "duckdb"),
                                 "preserve_insertion_order": False})
    writer = None
    try:
        multi = con.sql(load_sql("map/multi_layer_nodes.sql"), params={"path": glob}).fetchnumpy()
        m_idx = np.asarray(multi["idx"], np.int64)
        m_layer = np.asarray(multi["layer"], np.int64)
        vl = osm.vertex_layers(np.asarray(multi["ref"], np.int64), m_layer,
                               np.asarray(multi["is_end"], bool))
        moved = vl != m_layer
        fix = pa.table({"idx": m_idx[moved], "vl": vl[moved].astype(np.int8)})
        con.register("vl_fix", fix)
        reader = con.sql(load_sql("map/junctions.sql"), params={"path": glob}
                         ).to_arrow_reader(JUNCTION_BATCH)
        writer = parquet_meta.writer(path, _arrow(mapdata.JUNCTION_SCHEMA), "map/junctions")
        refs, vls, n = [], [], 0
        for batch in reader:
            junc = pl.from_arrow(batch)
            refs.append(junc["ref"].to_numpy().astype(np.int64))
            vls.append(junc["vl"].to_numpy().astype(np.int64))
            jf = osm.junction_frame(junc, proj, context)
            if jf.height:
                writer.write_table(jf.to_arrow())
            n += jf.height
        if not n:
            writer.write_table(pl.DataFrame(schema=mapdata.JUNCTION_SCHEMA).to_arrow())
    finally:
        if writer is not None:
            writer.close()
        con.close()
    keys = _Junctions(_cat(refs), _cat(vls), m_idx[moved], vl[moved])
    return keys, n


def _cat(xs: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(xs) if xs else np.zeros(0, np.int64)


class _GeoFile:
    """A GeoParquet table written a block at a time to a scratch file, then copied to its
    place with the ``geo`` metadata of all its geometries."""

    def __init__(self, scratch: Path, schema: dict):
        self.scratch = scratch
        self.schema = _arrow(schema)
        self.w = pq.ParquetWriter(scratch, self.schema, compression="lz4")
        self.types: set[str] = set()
        self.bounds: list = []
        self.rows = 0

    def write(self, df: pl.DataFrame) -> None:
        if not df.height:
            return
        t, b = mapdata.geo_summary(df["geometry"].to_numpy())
        self.types |= set(t)
        self.bounds += [b] if b else []
        self.w.write_table(df.to_arrow())
        self.rows += df.height

    def publish(self, path: Path, crs: str, extra: dict) -> None:
        self.w.close()
        md = {b"geo": mapdata.geo_metadata(crs, mapdata.merge_geo_summaries(self.types,
                                                                             self.bounds)),
              b"bsdpipe": json.dumps(extra).encode()}
        out = parquet_meta.writer(path, self.schema.with_metadata(md), f"map/{path.stem}")
        try:
            if not self.rows:
                out.write_table(self.schema.empty_table())
            for batch in pq.ParquetFile(self.scratch).iter_batches(batch_size=mapdata.GEO_BLOCK):
                out.write_table(pa.Table.from_batches([batch]),
                                row_group_size=mapdata.GEO_BLOCK)
        finally:
            out.close()
        self.scratch.unlink()


def _write_map(tmp: Path, p: Path, cfg: MapConfig, bbox: Any, sha: str, prog: Progress
               ) -> tuple[dict, str, tuple]:
    """Passes 1-4 into the stage folder ``tmp``; returns (counts, crs, box)."""
    hdr = osm.header_bbox(p)
    user_box = osm.check_bbox(bbox) if bbox is not None else None
    spill = _Spill(layout.map_work(tmp, "spill"))
    col = osm.read_file(p, cfg, sink=spill)
    prog.update()
    box = osm.map_box(p, cfg, col, hdr, user_box)
    proj = LocalProjection(utm_crs((box[0] + box[2]) / 2, (box[1] + box[3]) / 2))
    context = osm.context_area(proj, box, cfg)
    keys, n_junc = _junctions(spill, proj, context, tmp / "junctions.parquet")
    prog.update()
    extra = {"crs": proj.name, "bbox": [float(v) for v in box],
             "attribution": mapdata.ATTRIBUTION}
    roads = _GeoFile(layout.map_work(tmp, "roads.parquet"), mapdata.ROAD_SCHEMA)
    for k in range(spill.road_blocks):
        blk, idx, layer = spill.read_roads(k)
        vlayer = keys.vertex_layers(idx, layer)
        seg = osmgeom.road_segments(blk, vlayer, keys.flags(blk.refs, vlayer), box, proj)
        if seg is not None:
            roads.write(seg.with_columns(pl.col("segment_id") + roads.rows))
    if not roads.rows:
        raise osm.no_roads_error(p, cfg, box)
    roads.publish(tmp / "roads.parquet", proj.name, extra)
    prog.update()
    blds = _GeoFile(layout.map_work(tmp, "buildings.parquet"), mapdata.BUILDING_SCHEMA)
    for k in range(spill.building_blocks):
        blds.write(osmgeom.building_frame(spill.read_buildings(k), proj, context, blds.rows))
    if not blds.rows and not cfg.allow_no_buildings:
        raise osm.no_buildings_error(p, cfg, box)
    blds.publish(tmp / "buildings.parquet", proj.name, extra)
    shutil.rmtree(layout.map_work(tmp, "spill").parent)
    length = pq.read_table(tmp / "roads.parquet", columns=["length_m"])["length_m"]
    road_km = float(pl.from_arrow(length).sum()) / 1000.0
    counts = {"road_km": round(road_km, 3), "segments": roads.rows, "junctions": n_junc,
              "buildings": blds.rows, "crs": proj.name, "bbox": extra["bbox"]}
    info = {**osm.map_info(p, hdr, col), "input_sha256": sha}
    with open(tmp / "map.json", "w") as f:
        json.dump({**extra, "info": info, "counts": counts}, f, indent=2, default=str)
    log.info("read %s: %.2f km road in %d segments, %d junctions, %d buildings", p.name,
             road_km, roads.rows, n_junc, blds.rows)
    return counts, proj.name, box


def ingest_stage(version, osm_path: str | Path, cfg: Config, bbox: Any = None) -> Path:
    """Read the extract and write ``map/`` of ``version`` atomically (the tables
    ``osm.read_osm`` gives, written a block at a time); returns the stage path."""
    from bsdpipe.store.warehouse import sha256_file

    if cfg.map.context_m < cfg.descriptors.radius_m:
        raise ConfigError(
            f"map.context_m ({cfg.map.context_m}) must be >= descriptors.radius_m "
            f"({cfg.descriptors.radius_m}) so that locations near the bbox edge see every "
            "building and junction in range.")
    p = osm.check_osm_path(osm_path)
    prog = Progress(5, f"ingest {p.name}")
    sha = sha256_file(p)
    prog.update()
    info: dict[str, Any] = {}
    with version.write_stage("map", info) as tmp:
        counts, crs, box = _write_map(tmp, p, cfg.map, bbox, sha, prog)
        info.update({**counts, "input": str(p.resolve()), "input_sha256": sha,
                     "config_digest": cfg.digest("map"), "attribution": mapdata.ATTRIBUTION})
    prog.update()
    prog.close()
    version.update_manifest(crs=crs, bbox=[float(v) for v in box])
    return version.stage_path("map")
