"""The graph stage in bounded memory (what ``graph.graph_stage`` runs): the three tables of
``graph.build_graph`` + ``descriptors.compute_bsd`` + ``graph.write_graph``, row for row and value for
value, with a peak set by a block of roads, a descriptor tile, a batch of each sorted spill and
DuckDB's sort buffer, not by the extract's area: nothing is kept per node, edge, segment or
junction between the passes but in scratch files (``graph/_work/``).

Pass 1, the roads :data:`ROAD_BLOCK` segments at a time in file order: each block's
    locations (``graph.place_locations``, the running length along the vertices carried
    from block to block, so each location's arithmetic is the whole-city one), nodes and
    along-road edges. Locations go straight to ``locations.parquet`` (a row group per
    block); nodes and along-road edges to scratch files; each node's position, grid heading
    and road layer to a spill keyed by its descriptor tile (a fixed grid of
    ``descriptors.TILE_M`` squares); each segment end (vertex and layer, the nodes that
    arrive and leave there, their location and headings) to a spill keyed by (vertex, layer).
Pass 2, the edges across vertices: the segment ends sorted by (vertex, layer) out of core
    (``spillsort``) and paired a run of whole vertices at a time as in ``build_graph`` (never
    through the same end, never back onto the same location), to a spill.
Pass 3, descriptors: the buildings spilled under every tile their box grown by
    ``radius_m`` + 1 m meets, the junctions under every tile whose grown square may hold
    them; the three spills sorted by (tile, id) and read back together a tile at a time.
    Each tile's BSDs come from ``descriptors.tile_bsd`` with its nodes, the buildings near
    them in input order and the junctions in its grown square in input order (those the
    whole city's STRtree gives), so they equal the untiled ones bit for bit (the argument
    of ``compute_bsd``); they go to a spill keyed by node.
Pass 4: ``nodes.parquet`` and ``edges.parquet`` a block at a time, with the BSDs and the
    edges across vertices read back sorted by node and by (src, dst) (a block's along-road
    edges with the edges across vertices that leave its nodes, sorted, duplicates dropped).

The peak RSS this leaves is flat in the extract's area from Vancouver to 49x its area
(docs/RESULTS.md, "The graph stage flat in the area"); the spills need scratch disk in the
stage's temp folder instead.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import shapely
from shapely import STRtree

from bsdpipe.core import heap
from bsdpipe.core.config import Config
from bsdpipe.core.credit import OSM_ATTRIBUTION
from bsdpipe.core.errors import InputError, SchemaError
from bsdpipe.core.geo import LocalProjection
from bsdpipe.core.progress import Progress
from bsdpipe.ingest import mapdata
from bsdpipe.stages import descriptors, spillsort
from bsdpipe.stages.placement import (
    BSD_PATTERNS,
    EDGE_SCHEMA,
    LOCATION_SCHEMA,
    NODE_SCHEMA,
    number_nodes,
    place_locations,
    turn_flags,
)
from bsdpipe.store import layout, parquet_meta

log = logging.getLogger(__name__)

#: road segments per block of pass 1 (and row group of the graph's files)
ROAD_BLOCK = 8192
#: buildings read at once when they are spilled
BUILDING_BATCH = 16384
#: segment-end pairs made at once when the edges across vertices are found
PAIR_CHUNK = 1 << 20
_ROAD_COLUMNS = ["segment_id", "way_id", "oneway", "layer", "u", "v", "u_layer", "v_layer",
                 "geometry"]
_NODE0 = pa.schema([("node_id", pa.int32()), ("location_id", pa.int32()),
                    ("heading_deg", pa.float64()), ("grid_heading_deg", pa.float64())])
_ALONG = pa.schema([("src", pa.int32()), ("dst", pa.int32()), ("turn", pa.bool_())])
_XY = pa.schema([("tile", pa.int64()), ("id", pa.int32()), ("x", pa.float64()),
                 ("y", pa.float64()), ("h", pa.float64()), ("layer", pa.int8())])
_BLD = pa.schema([("tile", pa.int64()), ("id", pa.int64()), ("wkb", pa.binary())])
_JUNC = pa.schema([("tile", pa.int64()), ("id", pa.int64()), ("x", pa.float64()),
                   ("y", pa.float64()), ("layers", pa.list_(pa.int8()))])
#: a segment end: key = vertex << 8 | (layer + 128), the nodes arriving and leaving there,
#: its location and their headings
_ENDS = pa.schema([("key", pa.int64()), ("arrive", pa.int32()), ("depart", pa.int32()),
                   ("loc", pa.int32()), ("ha", pa.float64()), ("hd", pa.float64())])
#: an edge across a vertex: key = src << 32 | dst
_CROSS = pa.schema([("key", pa.int64()), ("turn", pa.bool_())])
_BSD = pa.schema([("key", pa.int64()), ("bsd", pa.uint8())])
#: map vertex ids must stay below this to make an end's key
_VERTEX_LIMIT = 1 << 55


def _arrow(schema: dict) -> pa.Schema:
    return pl.DataFrame(schema=schema).to_arrow().schema


def tile_key(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """One int64 per (column, row) of the descriptor grid (column-major order)."""
    return cx.astype(np.int64) * (1 << 32) + (cy.astype(np.int64) + (1 << 31))


def _cells(v: np.ndarray, tile_m: float) -> np.ndarray:
    return np.floor(v / tile_m).astype(np.int64)


class _Scratch:
    """Scratch Parquet files of one stage being written, and the writers open on them."""

    def __init__(self, tmp: Path):
        self.dir = layout.graph_work(tmp, "x").parent
        self.dir.mkdir(parents=True, exist_ok=True)
        self.tmp = tmp
        self.writers: dict[str, pq.ParquetWriter] = {}

    def path(self, name: str) -> Path:
        return layout.graph_work(self.tmp, name)

    def open(self, name: str, schema: pa.Schema) -> pq.ParquetWriter:
        self.writers[name] = pq.ParquetWriter(self.path(name), schema, compression="lz4")
        return self.writers[name]

    def close(self) -> None:
        for w in self.writers.values():
            w.close()
        self.writers.clear()

    def remove(self) -> None:
        self.close()
        shutil.rmtree(self.dir, ignore_errors=True)


def _road_blocks(map_dir: Path, cfg: Config, proj: LocalProjection, loc_w, scratch: _Scratch
                 ) -> tuple[list[tuple[int, int, int]], int, int]:
    """Pass 1: (node range and along-road edges per block, locations, nodes); the segment
    ends go to the ``ends`` spill."""
    g = cfg.graph
    s = float(g.spacing_m)
    nodes_w = scratch.open("nodes", _NODE0)
    along_w = scratch.open("along", _ALONG)
    xy_w = scratch.open("xy", _XY)
    ends_w = scratch.open("ends", _ENDS)
    blocks = []
    loc0 = node0 = seg0 = 0
    cum = 0.0
    for roads in mapdata.iter_map_table(map_dir, "roads", _ROAD_COLUMNS, ROAD_BLOCK):
        n_seg = roads.height
        geoms = shapely.from_wkb(roads["geometry"].to_numpy())
        seg_len = shapely.length(geoms)
        k = np.maximum(1, np.round(seg_len / s)).astype(np.int64)
        n_loc = int(k.sum())
        loc_seg = np.repeat(np.arange(n_seg), k)
        loc_first = np.concatenate([[0], np.cumsum(k)[:-1]])
        (x, y, gh, lon, lat, th), cum = place_locations(geoms, seg_len, k, loc_first, n_loc,
                                                        proj, cum)
        del geoms
        loc_w.write_table(pl.DataFrame({
            "location_id": np.arange(loc0, loc0 + n_loc, dtype=np.int32), "lon": lon,
            "lat": lat, "x_m": x, "y_m": y, "heading_deg": th,
            "segment_id": roads["segment_id"].to_numpy()[loc_seg],
            "way_id": roads["way_id"].to_numpy()[loc_seg]}, schema=LOCATION_SCHEMA).to_arrow())
        del lon, lat

        oneway = roads["oneway"].to_numpy().astype(bool)
        has_bwd = (~(oneway & g.respect_oneway))[loc_seg]
        fwd, bwd, n_node, node_loc, node_h, node_gh = number_nodes(has_bwd, th, gh)  # local ids
        nodes_w.write_table(pa.table({
            "node_id": np.arange(node0, node0 + n_node, dtype=np.int32),
            "location_id": (node_loc + loc0).astype(np.int32),
            "heading_deg": node_h, "grid_heading_deg": node_gh}, schema=_NODE0))
        nx, ny = x[node_loc], y[node_loc]
        xy_w.write_table(pa.table({
            "tile": tile_key(_cells(nx, descriptors.TILE_M), _cells(ny, descriptors.TILE_M)),
            "id": np.arange(node0, node0 + n_node, dtype=np.int32), "x": nx, "y": ny,
            "h": node_gh, "layer": roads["layer"].to_numpy()[loc_seg][node_loc]}, schema=_XY))
        del x, y, gh, th, nx, ny, node_gh

        # along the segments: forward i -> i+1, backward i+1 -> i
        a = np.flatnonzero(loc_seg[1:] == loc_seg[:-1])
        b = a + 1
        bb = has_bwd[a]
        src = np.concatenate([fwd[a], bwd[b][bb]])
        dst = np.concatenate([fwd[b], bwd[a][bb]])
        along_w.write_table(pa.table({
            "src": (src + node0).astype(np.int32), "dst": (dst + node0).astype(np.int32),
            "turn": turn_flags(node_h[src], node_h[dst], g.turn_threshold_deg, g.turn_rule)},
            schema=_ALONG))

        # segment ends: u end (arrive backward on the first location, leave forward), v end
        first, last = loc_first, loc_first + k - 1
        arrive = np.concatenate([bwd[first], fwd[last]])
        depart = np.concatenate([fwd[first], bwd[last]])
        node = np.concatenate([roads["u"].to_numpy(), roads["v"].to_numpy()])
        at = node >= 0  # a clip point joins nothing
        if at.any() and node[at].max() >= _VERTEX_LIMIT:
            raise InputError(f"{map_dir / 'roads.parquet'}: vertex id {node[at].max()} is not "
                             f"below 2^55; renumber the map's vertices.")
        layer = np.concatenate([roads["u_layer"].to_numpy(), roads["v_layer"].to_numpy()])
        ends_w.write_table(pa.table({
            "key": (node[at] << 8) + (layer[at].astype(np.int64) + 128),
            "arrive": np.where(arrive >= 0, arrive + node0, -1)[at].astype(np.int32),
            "depart": np.where(depart >= 0, depart + node0, -1)[at].astype(np.int32),
            "loc": (np.concatenate([first, last]) + loc0)[at].astype(np.int32),
            "ha": np.where(arrive >= 0, node_h[np.maximum(arrive, 0)], np.nan)[at],
            "hd": np.where(depart >= 0, node_h[np.maximum(depart, 0)], np.nan)[at]},
            schema=_ENDS))
        blocks.append((node0, node0 + n_node, len(src)))
        heap.release_unused()
        loc0, node0, seg0 = loc0 + n_loc, node0 + n_node, seg0 + n_seg
    if seg0 == 0:
        raise InputError("map has no road segments; nothing to build a graph on.")
    scratch.close()
    return blocks, loc0, node0


def _pairs(end: pa.Table, cfg: Config, out: pq.ParquetWriter) -> None:
    """The edges across vertices of a run of segment ends sorted by key, every (vertex,
    layer) whole: every pair of distinct ends at one (vertex, layer), from the node arriving
    at the first to the node leaving through the second, unless either is missing (one-way)
    or both are at one location; written to ``out``, about :data:`PAIR_CHUNK` pairs at a
    time."""
    key = end.column("key").to_numpy()
    arrive, depart = end.column("arrive").to_numpy(), end.column("depart").to_numpy()
    loc = end.column("loc").to_numpy()
    ha, hd = end.column("ha").to_numpy(), end.column("hd").to_numpy()
    new = np.ones(len(key), bool)
    new[1:] = key[1:] != key[:-1]
    start = np.flatnonzero(new)
    size = np.diff(np.append(start, len(key)))
    # chunks of whole vertices, ~PAIR_CHUNK pairs each
    cum = np.cumsum(size * size)
    cuts = np.unique(np.searchsorted(cum, np.arange(PAIR_CHUNK, cum[-1] if len(cum) else 0,
                                                     PAIR_CHUNK), side="right"))
    for g0, g1 in zip(np.r_[0, cuts], np.r_[cuts, len(start)]):
        if g1 <= g0:
            continue
        st, sz = start[g0:g1], size[g0:g1]
        a = np.repeat(st, sz) + (np.arange(int(sz.sum())) - np.repeat(np.cumsum(sz) - sz, sz))
        reps = np.repeat(sz, sz)  # each end pairs with every end of its vertex
        a = np.repeat(a, reps)
        b = np.repeat(np.repeat(st, sz), reps) + (
            np.arange(len(a)) - np.repeat(np.cumsum(reps) - reps, reps))
        keep = (a != b) & (arrive[a] >= 0) & (depart[b] >= 0) & (loc[a] != loc[b])
        a, b = a[keep], b[keep]
        if len(a):
            out.write_table(pa.table({
                "key": (arrive[a].astype(np.int64) << 32) + depart[b],
                "turn": turn_flags(ha[a], hd[b], cfg.graph.turn_threshold_deg,
                                   cfg.graph.turn_rule)}, schema=_CROSS))


def _cross_edges(sorter: spillsort.Sorter, scratch: _Scratch, cfg: Config) -> None:
    """Pass 2: the ``cross`` spill, the edges across vertices (unsorted, a key may repeat;
    an edge's turn flag is a function of its two nodes, so repeats agree), from the segment
    ends sorted by (vertex, layer)."""
    out = scratch.open("cross", _CROSS)
    for run in spillsort.whole_keys(sorter.sorted(scratch.path("ends"), "by_key.sql", "key")):
        _pairs(run, cfg, out)
        heap.release_unused()
    scratch.close()


def _tiles_under(x0, x1, y0, y1, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Each box (x0..x1, y0..y1) once for every tile of side ``t`` it meets: (the box's row,
    the tile's key) per pair, boxes in order."""
    cx0, cx1 = _cells(x0, t), _cells(x1, t)
    cy0, cy1 = _cells(y0, t), _cells(y1, t)
    ny = cy1 - cy0 + 1
    n = (cx1 - cx0 + 1) * ny
    rep = np.repeat(np.arange(len(n)), n)
    within = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    return rep, tile_key(cx0[rep] + within // ny[rep], cy0[rep] + within % ny[rep])


def _spill_buildings(map_dir: Path, scratch: _Scratch, halo: float) -> int:
    """Every building under each tile its box grown by ``halo`` meets (checked as
    ``WkbBuildings`` checks them); returns the count."""
    w = scratch.open("buildings", _BLD)
    off = 0
    t = descriptors.TILE_M
    for batch in mapdata.iter_map_table(map_dir, "buildings", ["geometry"], BUILDING_BATCH):
        wkb = batch["geometry"].to_numpy()
        bd = shapely.bounds(descriptors.checked_buildings(shapely.from_wkb(wkb), offset=off))
        rep, tile = _tiles_under(bd[:, 0] - halo, bd[:, 2] + halo, bd[:, 1] - halo,
                                 bd[:, 3] + halo, t)
        w.write_table(pa.table({
            "tile": tile, "id": rep + off, "wkb": pa.array(wkb[rep], pa.binary())}, schema=_BLD))
        off += len(wkb)
    scratch.close()
    return off


def _spill_junctions(map_dir: Path, scratch: _Scratch, halo: float) -> None:
    """Every junction under each tile whose square grown by ``halo`` may hold it (a metre
    more each way; :func:`_tile_junctions` keeps those it holds)."""
    w = scratch.open("junctions", _JUNC)
    off = 0
    t = descriptors.TILE_M
    for junc in mapdata.iter_map_table(map_dir, "junctions", ["x_m", "y_m", "layers"],
                                       BUILDING_BATCH):
        x, y = junc["x_m"].to_numpy(), junc["y_m"].to_numpy()
        rep, tile = _tiles_under(x - halo - 1.0, x + halo + 1.0, y - halo - 1.0,
                                 y + halo + 1.0, t)
        w.write_table(pa.table({
            "tile": tile, "id": rep + off, "x": x[rep], "y": y[rep],
            "layers": junc["layers"].to_arrow().cast(pa.list_(pa.int8())).take(pa.array(rep))},
            schema=_JUNC))
        off += len(x)
    scratch.close()


def _tile_junctions(jn: pa.Table | None, box: tuple, same_layer: bool):
    """(xy, STRtree, layer keys) of the junctions of one tile's spill rows (in id order)
    whose points lie in ``box``: the junctions ``STRtree.query(box)`` finds among all, so
    that ``descriptors.tile_bsd`` gives what it gives with all of them."""
    if jn is None:
        return np.zeros((0, 2)), None, (np.zeros(0, np.int64) if same_layer else None)
    x, y = jn.column("x").to_numpy(), jn.column("y").to_numpy()
    inside = np.flatnonzero((x >= box[0]) & (x <= box[2]) & (y >= box[1]) & (y <= box[3]))
    jxy = np.column_stack([x[inside], y[inside]])
    keys = (descriptors.layer_keys(jn.column("layers").take(pa.array(inside)).to_pylist())
            if same_layer else None)
    return jxy, (STRtree(shapely.points(jxy)) if len(jxy) else None), keys


def _descriptors(map_dir: Path, sorter: spillsort.Sorter, scratch: _Scratch,
                 cfg: Config) -> np.ndarray:
    """Pass 3: the ``bsd`` spill (node id, BSD), a tile at a time; returns the histogram of
    the BSDs."""
    dcfg = cfg.descriptors
    halo = dcfg.radius_m + 1.0
    _spill_buildings(map_dir, scratch, halo)
    _spill_junctions(map_dir, scratch, halo)
    out = scratch.open("bsd", _BSD)
    hist = np.zeros(16, np.int64)
    nodes = spillsort.groups(sorter.sorted(scratch.path("xy"), "by_tile.sql", "tile"))
    blds = spillsort.groups(sorter.sorted(scratch.path("buildings"), "by_tile.sql", "tile",
                                                     16384))
    juncs = spillsort.groups(sorter.sorted(scratch.path("junctions"), "by_tile.sql", "tile",
                                                      16384))
    bt, bg = next(blds, (None, None))
    jt, jg = next(juncs, (None, None))
    t = descriptors.TILE_M
    for tile, nd in nodes:
        while bt is not None and bt < tile:
            bt, bg = next(blds, (None, None))
        while jt is not None and jt < tile:
            jt, jg = next(juncs, (None, None))
        wkb = (bg.column("wkb").to_numpy(zero_copy_only=False) if bt == tile
               else np.zeros(0, object))
        cx, cy = tile >> 32, (tile & 0xFFFFFFFF) - (1 << 31)
        box = (cx * t - halo, cy * t - halo, (cx + 1) * t + halo, (cy + 1) * t + halo)
        jxy, jtree, keys = _tile_junctions(jg if jt == tile else None, box,
                                           dcfg.same_layer_junctions)
        bsd = descriptors.tile_bsd(
            nd.column("x").to_numpy(), nd.column("y").to_numpy(),
            np.mod(nd.column("h").to_numpy(), 360.0), nd.column("layer").to_numpy(), jxy,
            jtree, keys, shapely.from_wkb(wkb), box, dcfg)
        out.write_table(pa.table({"key": nd.column("id").to_numpy().astype(np.int64),
                                  "bsd": bsd}, schema=_BSD))
        hist += np.bincount(bsd, minlength=16)
        heap.release_unused()
    scratch.close()
    return hist


def write_nodes_edges(tmp: Path, sorter: spillsort.Sorter, scratch: _Scratch, blocks,
                      meta: dict) -> tuple[int, int]:
    """Pass 4: ``nodes.parquet`` and ``edges.parquet`` (the BSDs and the edges across
    vertices read back sorted by node, and by (src, dst)); returns (edges, turn edges)."""
    bsds = spillsort.KeyCursor(sorter.sorted(scratch.path("bsd"), "by_key.sql", "key"), _BSD)
    cross = spillsort.KeyCursor(sorter.sorted(scratch.path("cross"), "by_key.sql", "key"),
                                _CROSS)
    nodes_w = parquet_meta.writer(layout.graph_file(tmp, "nodes"), _arrow(NODE_SCHEMA),
                                  "graph/nodes", source=meta)
    edges_w = parquet_meta.writer(layout.graph_file(tmp, "edges"), _arrow(EDGE_SCHEMA),
                                  "graph/edges", source=meta)
    node_schema = _arrow(NODE_SCHEMA)
    if node_schema.names != [*_NODE0.names, "bsd"]:
        raise SchemaError(f"graph: node columns {node_schema.names} are not the scratch's + bsd")
    nodes_r = pq.ParquetFile(scratch.path("nodes"))
    along_r = pq.ParquetFile(scratch.path("along"))
    n_edges = n_turn = 0
    last = rg = -1
    try:
        for i, (lo, hi, n_along) in enumerate(blocks):
            nd = nodes_r.read_row_group(i, use_threads=False)
            h = nd.column("heading_deg").to_numpy()
            if np.isnan(h).any() or bool(((h < 0) | (h >= 360)).any()):
                raise SchemaError(f"graph: nodes {lo}..{hi - 1}: heading(s) outside [0, 360)")
            bt = bsds.until(hi)
            if not np.array_equal(bt.column("key").to_numpy(), np.arange(lo, hi)):
                raise SchemaError(f"graph: BSDs of nodes {lo}..{hi - 1} do not match")
            nodes_w.write_table(pa.table([*(nd.column(c) for c in _NODE0.names),
                                          bt.column("bsd")], schema=node_schema))
            if n_along:  # a block without along-road edges wrote no row group
                rg += 1
                al = along_r.read_row_group(rg, use_threads=False)
            else:
                al = pa.table({"src": [], "dst": [], "turn": []}, schema=_ALONG)
            if al.num_rows != n_along or nd.num_rows != hi - lo:
                raise SchemaError(f"graph: scratch of nodes {lo}..{hi - 1} does not match")
            cr = cross.until(hi << 32)
            key = np.concatenate([(al.column("src").to_numpy().astype(np.int64) << 32)
                                  + al.column("dst").to_numpy(), cr.column("key").to_numpy()])
            turn = np.concatenate([al.column("turn").to_numpy(zero_copy_only=False),
                                   cr.column("turn").to_numpy(zero_copy_only=False)])
            key, first = np.unique(key, return_index=True)
            turn = turn[first]
            src, dst = key >> 32, key & 0xFFFFFFFF
            if len(key) and (key[0] <= last or (src == dst).any()):
                raise SchemaError(f"graph: edges of nodes {lo}..{hi - 1}: self loops or not "
                                  "sorted by (src, dst)")
            last = int(key[-1]) if len(key) else last
            edges_w.write_table(pa.table({"src": src.astype(np.int32),
                                          "dst": dst.astype(np.int32), "turn": turn},
                                         schema=_arrow(EDGE_SCHEMA)))
            n_edges += len(key)
            n_turn += int(turn.sum())
            heap.release_unused()
        if bsds.rest() or cross.rest():
            raise SchemaError("graph: BSDs or edges of nodes beyond the last block")
    finally:
        nodes_w.close()
        edges_w.close()
    return n_edges, n_turn


def graph_stage(version, cfg: Config) -> Path:
    """Read ``map/`` a block at a time, build the graph with ground-truth BSDs, write
    ``graph/`` (the tables ``build_graph`` + ``compute_bsd`` + ``write_graph`` give)."""
    version.require("map")
    map_dir = version.stage_path("map")
    mm = mapdata.map_meta(map_dir)
    g = cfg.graph
    meta = {"source": "osm", "spacing_m": float(g.spacing_m), "respect_oneway": g.respect_oneway,
            "turn_threshold_deg": g.turn_threshold_deg, "turn_rule": g.turn_rule,
            "bbox": list(mm["bbox"])}
    prog = Progress(4, "graph")
    info = {"config_digest": cfg.digest("graph", "descriptors"), "crs": mm["crs"],
            "turn_threshold_deg": g.turn_threshold_deg, "turn_rule": g.turn_rule,
            "attribution": OSM_ATTRIBUTION}
    with version.write_stage("graph", info) as tmp:
        scratch = _Scratch(tmp)
        sorter = None
        try:
            loc_w = parquet_meta.writer(layout.graph_file(tmp, "locations"),
                                        _arrow(LOCATION_SCHEMA), "graph/locations", source=meta)
            try:
                blocks, n_loc, n_node = _road_blocks(map_dir, cfg, LocalProjection(mm["crs"]),
                                                     loc_w, scratch)
            finally:
                loc_w.close()
            prog.update()
            sorter = spillsort.Sorter(scratch.dir)
            _cross_edges(sorter, scratch, cfg)
            prog.update()
            hist = _descriptors(map_dir, sorter, scratch, cfg)
            prog.update()
            n_edges, n_turn = write_nodes_edges(tmp, sorter, scratch, blocks, meta)
        finally:
            if sorter is not None:
                sorter.close()
            scratch.remove()
        counts = {"locations": n_loc, "nodes": n_node, "edges": n_edges, "turn_edges": n_turn}
        bsd_hist = {BSD_PATTERNS[i]: int(hist[i]) for i in range(16)}
        with open(layout.graph_file(tmp, layout.GRAPH_META), "w") as f:
            json.dump({"crs": mm["crs"], "meta": meta, "counts": counts,
                       "bsd_histogram": bsd_hist, "attribution": OSM_ATTRIBUTION}, f, indent=2,
                      default=str)
        info.update({**counts, "bsd_histogram": bsd_hist})
        log.info("graph: %d locations, %d nodes, %d edges (%d turns)", n_loc, n_node, n_edges,
                 n_turn)
    prog.update()
    prog.close()
    return version.stage_path("graph")
