"""The map stage in bounded memory (``ingest_stage``): the tables of ``osm.read_osm`` +
``mapdata.write_map``, row for row and value for value, with a working set set by a block of
ways, a block of buildings and a part of the junction search rather than by the extract's
area.

Pass 1, the file (``osm.read_file`` with a sink): the collector's road lists handed over
    every :data:`WAY_BLOCK` incidences and its building lists every :data:`BUILDING_BLOCK`
    buildings, each block pickled to its own file in the stage's scratch folder
    (``layout.map_work``). The node locations: for a file up to
    :data:`LOCATIONS_IN_MEMORY` bytes pyosmium's index of every node in memory (16 bytes a
    node); for a larger one ``nodelocs`` (the nodes in a scratch file, joined with the ways'
    node ids in parts, the index in memory holding one block of ways' nodes at a time).
    The ways of multipolygons not yet assembled stay with pyosmium.
Pass 2, the junctions: the (node, way) incidences split into about ``ceil(incidences /
    JUNCTION_PART)`` parts by ranges of node id, cut at quantiles of a sample of the
    incidences' ids taken in pass 1 (each block read once and appended to the parts'
    scratch files), each part given to ``osm.junction_vertices``, the rule ``read_osm``
    applies to the whole network: it looks only at the incidences of one node at a time,
    and a part holds all of them. Each part's junctions (in the context area, sorted by node
    and layer) are written as they come, the parts in ascending order of node ids, so the
    file is sorted as a whole. Kept: the (node, vertex layer) key of every junction and the
    incidences whose vertex layer is not their way's layer (nodes where layers meet).
Pass 3, the roads a block of ways at a time: each incidence's vertex layer and junction flag
    (a binary search in the junction keys), then ``osmgeom.road_segments`` (a way's segments
    depend only on its own vertices and their flags), ``segment_id`` running across blocks.
Pass 4, the buildings a block at a time (``osmgeom.building_frame``), ``building_id``
    running across blocks.
Roads and buildings go to a scratch Parquet file first: their GeoParquet ``geo`` metadata
(geometry types and bounds, summarised block by block) belongs in the schema written before
the first row group, so the final files are copied from the scratch files in row groups of
:data:`ROW_GROUP` once the summary is known.

The stage runs under ``heap.bounded_heap`` (glibc's mmap threshold fixed, Arrow's system
pool): with the allocators as they come, the memory freed between blocks was kept and peak
RSS rose with the number of blocks.

Peak RSS (docs/RESULTS.md, "The map stage flat in the area"): 267-312 MB from 4x to 49x
Vancouver's area, against 389 MB at 25x with the node index in memory and the junctions
whole, and 1,161 MB for ``read_osm`` + ``write_map``.
"""

from __future__ import annotations

import json
import logging
import pickle
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core import heap
from bsdpipe.core.config import Config, MapConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.geo import LocalProjection, utm_crs
from bsdpipe.core.progress import Progress
from bsdpipe.ingest import mapdata, osm, osmgeom
from bsdpipe.store import layout, parquet_meta

log = logging.getLogger(__name__)

#: road incidences (way nodes) per block of ways handed over by the reader
WAY_BLOCK = 1 << 16
#: buildings per block handed over by the reader
BUILDING_BLOCK = 16384
#: rows per row group of the roads and buildings files (and per batch copied into them)
ROW_GROUP = 16384
#: one road incidence in this many is sampled for the node ids at which the parts are cut
SAMPLE = 64
#: road incidences grouped at once when the junctions are found (the incidences are split
#: into parts of about this many by node id; 2^19 held 316 MB at 49x Vancouver, 2^18 289 MB)
JUNCTION_PART = 1 << 18
#: files up to this size (bytes) are read with pyosmium's index of every node location in
#: memory (16 bytes a node: a .osm.pbf holds about 10 bytes a node, so ~13 MB here); larger
#: ones with ``nodelocs`` (an index of one block of ways in memory, the rest in scratch files)
LOCATIONS_IN_MEMORY = 8 << 20


def _release() -> None:
    """Hand Arrow's freed memory back to the system (its allocator keeps it otherwise: ~60 MB
    more peak RSS at 16x Vancouver's area)."""
    pa.default_memory_pool().release_unused()


def _arrow(schema: dict) -> pa.Schema:
    return pl.DataFrame(schema=schema).to_arrow().schema


class _Spill:
    """The reader's sink: each block of ways or buildings pickled to its own scratch file
    (``roads-K``, ``buildings-K``: the collector's lists and typed arrays as they were)."""

    ROADS = ("w_id", "w_hw", "w_name", "w_oneway", "w_layer", "w_visible", "w_n", "refs",
             "lons", "lats")
    BUILDINGS = ("b_osm_id", "b_type", "b_building", "b_height", "b_levels", "r_area",
                 "r_poly", "r_n", "r_lon", "r_lat")

    def __init__(self, folder: Path):
        self.dir = folder
        self.dir.mkdir(parents=True, exist_ok=True)
        self.way_block = WAY_BLOCK
        self.building_block = BUILDING_BLOCK
        self.n_inc = 0
        self.road_blocks: list[int] = []  # running index of each block's first incidence
        self.building_blocks = 0
        self.sample: list[np.ndarray] = []  # every SAMPLE-th incidence's node id

    def path(self, kind: str, k: int) -> Path:
        return self.dir / f"{kind}-{k}.pickle"

    def _dump(self, kind: str, k: int, col: osm.Collector, names: tuple[str, ...]) -> None:
        with open(self.path(kind, k), "wb") as f:
            pickle.dump({n: getattr(col, n) for n in names}, f, protocol=pickle.HIGHEST_PROTOCOL)

    def _load(self, kind: str, k: int) -> SimpleNamespace:
        with open(self.path(kind, k), "rb") as f:
            return SimpleNamespace(**pickle.load(f))

    def roads(self, col: osm.Collector) -> None:
        self._dump("roads", len(self.road_blocks), col, self.ROADS)
        self.road_blocks.append(self.n_inc)
        self.n_inc += len(col.refs)
        self.sample.append(np.asarray(col.refs, np.int64)[::SAMPLE])

    def buildings(self, col: osm.Collector) -> None:
        self._dump("buildings", self.building_blocks, col, self.BUILDINGS)
        self.building_blocks += 1

    def read_roads(self, k: int) -> SimpleNamespace:
        return self._load("roads", k)

    def read_buildings(self, k: int) -> SimpleNamespace:
        return self._load("buildings", k)


class _Junctions:
    """The (node, vertex layer) keys of the junctions, sorted, and the incidences whose
    vertex layer is not their way's (by running index); answers "is this incidence at a
    junction"."""

    def __init__(self, ref: np.ndarray, vl: np.ndarray, fix_idx: np.ndarray,
                 fix_vl: np.ndarray):
        order = np.lexsort((vl, ref))
        self.ref, self.vl = ref[order], vl[order]
        order = np.argsort(fix_idx, kind="stable")
        self.fix_idx, self.fix_vl = fix_idx[order], fix_vl[order]

    def vertex_layers(self, idx0: int, layer: np.ndarray) -> np.ndarray:
        """Vertex layers of the incidences ``idx0 ..`` whose ways' layers are ``layer``."""
        out = layer.copy()
        a, b = np.searchsorted(self.fix_idx, [idx0, idx0 + layer.size])
        out[self.fix_idx[a:b] - idx0] = self.fix_vl[a:b]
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


def _parts(spill: _Spill, bounds: np.ndarray):
    """The incidences (node, way layer, end flag, visible, lon, lat, running index) in
    ``bounds.size + 1`` parts by node id (part i: ids in ``[bounds[i-1], bounds[i])``), in
    ascending order of ids: the spill read once, each block's rows of part ``i`` appended
    to the scratch file ``part-i``, the parts then read back one by one (with one part,
    the blocks concatenated)."""
    n_part = bounds.size + 1

    def block(k: int, idx0: int) -> tuple[np.ndarray, ...]:
        arrays = osm.incidence_arrays(spill.read_roads(k))
        return (*arrays, np.arange(idx0, idx0 + arrays[0].size, dtype=np.int64))

    if n_part == 1:
        blocks = [block(k, i0) for k, i0 in enumerate(spill.road_blocks)]
        yield tuple(np.concatenate(c) for c in zip(*blocks))
        return
    paths = [spill.dir / f"part-{i}.pickle" for i in range(n_part)]
    files = [open(q, "wb") for q in paths]
    try:
        for k, idx0 in enumerate(spill.road_blocks):
            cols = block(k, idx0)
            part = np.searchsorted(bounds, cols[0], side="right")
            order = np.argsort(part, kind="stable")
            cuts = np.searchsorted(part[order], np.arange(n_part + 1))
            for i, f in enumerate(files):
                sel = order[cuts[i]:cuts[i + 1]]
                pickle.dump(tuple(x[sel] for x in cols), f, protocol=pickle.HIGHEST_PROTOCOL)
    finally:
        for f in files:
            f.close()
    for q in paths:
        recs = []
        with open(q, "rb") as f:
            while True:
                try:
                    recs.append(pickle.load(f))
                except EOFError:
                    break
        q.unlink()
        yield tuple(np.concatenate(c) for c in zip(*recs))


def _junctions(spill: _Spill, proj: LocalProjection, context, path: Path
               ) -> tuple[_Junctions, int]:
    """Pass 2: the junction keys, and the junctions table written to ``path`` a part at a
    time; returns (keys, number of junctions). The incidences are grouped in about
    ``ceil(incidences / JUNCTION_PART)`` parts by ranges of node id cut at quantiles of a
    sample (:func:`_parts`), each given to ``osm.junction_vertices`` (a part holds every
    incidence of its nodes, which is all the rule looks at); each part's junctions, sorted
    by (node, layer), follow those of the part of lower ids."""
    n_part = max(1, -(-spill.n_inc // JUNCTION_PART))
    sample = np.sort(_cat(spill.sample))
    bounds = np.unique(sample[(np.arange(1, n_part) * sample.size) // n_part]) \
        if sample.size else np.zeros(0, np.int64)
    refs, vls, fix_idx, fix_vl = [], [], [], []
    out = parquet_meta.writer(path, _arrow(mapdata.JUNCTION_SCHEMA), "map/junctions")
    n_junc = 0
    try:
        for ref, layer, is_end, vis, lon, lat, idx in _parts(spill, bounds):
            junc, vlayer, _ = osm.junction_vertices(ref, layer, is_end, vis, lon, lat,
                                                    flags=False)
            moved = vlayer != layer
            fix_idx.append(idx[moved])
            fix_vl.append(vlayer[moved])
            refs.append(junc["ref"].to_numpy())
            vls.append(junc["vl"].to_numpy().astype(np.int64))
            table = osm.junction_frame(junc, proj, context)
            if table.height:
                out.write_table(table.to_arrow())
            n_junc += table.height
            del ref, layer, is_end, vis, lon, lat, idx, junc, vlayer, table
            _release()
        if not n_junc:
            out.write_table(_arrow(mapdata.JUNCTION_SCHEMA).empty_table())
    finally:
        out.close()
    return _Junctions(*(_cat(x) for x in (refs, vls, fix_idx, fix_vl))), n_junc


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
        _release()

    def publish(self, path: Path, crs: str, extra: dict) -> None:
        self.w.close()
        md = {b"geo": mapdata.geo_metadata(crs, mapdata.merge_geo_summaries(self.types,
                                                                             self.bounds)),
              b"bsdpipe": json.dumps(extra).encode()}
        out = parquet_meta.writer(path, self.schema.with_metadata(md), f"map/{path.stem}")
        try:
            if not self.rows:
                out.write_table(self.schema.empty_table())
            # the scratch file's row groups (one per block) one at a time, cut into row
            # groups of ROW_GROUP rows: ``iter_batches`` over the whole file held more and
            # more (69 -> 257 MB over the 1.5 M buildings of 49x Vancouver's area)
            src = pq.ParquetFile(self.scratch)
            rest = self.schema.empty_table()
            for i in range(src.num_row_groups):
                rest = pa.concat_tables([rest, src.read_row_group(i)])
                while rest.num_rows >= ROW_GROUP:
                    out.write_table(rest.slice(0, ROW_GROUP), row_group_size=ROW_GROUP)
                    rest = rest.slice(ROW_GROUP)
                _release()
            if rest.num_rows:
                out.write_table(rest, row_group_size=ROW_GROUP)
            del rest
        finally:
            out.close()
        self.scratch.unlink()


def _write_map(tmp: Path, p: Path, cfg: MapConfig, bbox: Any, sha: str, prog: Progress
               ) -> tuple[dict, str, tuple]:
    """Passes 1-4 into the stage folder ``tmp``; returns (counts, crs, box)."""
    hdr = osm.header_bbox(p)
    user_box = osm.check_bbox(bbox) if bbox is not None else None
    spill = _Spill(layout.map_work(tmp, "spill"))
    work = layout.map_work(tmp, "locations") if p.stat().st_size > LOCATIONS_IN_MEMORY else None
    col = osm.read_file(p, cfg, sink=spill, work=work)
    prog.update()
    box = osm.map_box(p, cfg, col, hdr, user_box)
    proj = LocalProjection(utm_crs((box[0] + box[2]) / 2, (box[1] + box[3]) / 2))
    context = osm.context_area(proj, box, cfg)
    keys, n_junc = _junctions(spill, proj, context, tmp / "junctions.parquet")
    _release()
    prog.update()
    extra = {"crs": proj.name, "bbox": [float(v) for v in box],
             "attribution": mapdata.ATTRIBUTION}
    roads = _GeoFile(layout.map_work(tmp, "roads.parquet"), mapdata.ROAD_SCHEMA)
    for k, idx0 in enumerate(spill.road_blocks):
        blk = spill.read_roads(k)
        layer = osm.incidence_arrays(blk)[1]
        vlayer = keys.vertex_layers(idx0, layer)
        seg = osmgeom.road_segments(blk, vlayer, keys.flags(np.asarray(blk.refs, np.int64), vlayer), box, proj)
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
    length = pq.ParquetFile(tmp / "roads.parquet").read(columns=["length_m"])["length_m"]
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
    with version.write_stage("map", info) as tmp, heap.bounded_heap():
        counts, crs, box = _write_map(tmp, p, cfg.map, bbox, sha, prog)
        info.update({**counts, "input": str(p.resolve()), "input_sha256": sha,
                     "config_digest": cfg.digest("map"), "attribution": mapdata.ATTRIBUTION})
    prog.update()
    prog.close()
    version.update_manifest(crs=crs, bbox=[float(v) for v in box])
    return version.stage_path("map")
