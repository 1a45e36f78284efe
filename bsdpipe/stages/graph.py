"""Location graph: locations every ``spacing_m`` along the road segments, directed nodes,
edges between adjacent nodes with turn flags. Also the import of a capture graph (nodes +
edges with no OSM behind them) with the same schema checks.

Locations
    A segment of length L gets k = max(1, round(L / spacing_m)) locations at spacing L / k,
    the first and last half a spacing from the segment's ends. A location's ``heading_deg`` is
    the TRUE bearing of the road's geometry direction at that point (the tangent of the
    polyline edge it lies on, converted from the UTM grid with the meridian convergence).
Nodes
    Each location gets a forward node (heading = road heading) and, unless the road is
    one-way and ``graph.respect_oneway`` is on, a backward node (heading + 180).
Edges
    Along a segment: forward node i -> i+1 and backward node i+1 -> i. Across a vertex where
    segment ends meet (a junction, or a joint between two ways; same OSM node and same vertex
    layer, see ``bsdpipe.ingest.osm``): from the node that arrives at the vertex (the last location
    of a segment travelled towards it) to every node that leaves it through another segment
    end; never through the same end (no U-turns) and never back onto the same location.
    ``turn`` = smallest absolute angle between the two nodes' headings >= turn_threshold_deg
    (or > it with ``graph.turn_rule = ">"``, recorded in the graph's meta and manifest).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import shapely

from bsdpipe.core.config import Config, GraphConfig
from bsdpipe.core.credit import OSM_ATTRIBUTION
from bsdpipe.core.errors import InputError, SchemaError, raise_all
from bsdpipe.core.geo import LocalProjection, utm_crs
from bsdpipe.stages.placement import (  # noqa: F401  (the graph's schemas, re-exported)
    BSD_PATTERNS,
    EDGE_SCHEMA,
    LOCATION_BLOCK,
    LOCATION_SCHEMA,
    NODE_SCHEMA,
    number_nodes,
    place_locations,
    turn_flags,
)
from bsdpipe.store import layout, parquet_meta

log = logging.getLogger(__name__)

@dataclass
class Graph:
    locations: pl.DataFrame
    nodes: pl.DataFrame
    edges: pl.DataFrame
    crs: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        return self.nodes.height

    def csr(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(indptr int64[N+1], dst int32[E], turn bool[E]); out-edges sorted by dst."""
        src = self.edges["src"].to_numpy()
        dst = self.edges["dst"].to_numpy().astype(np.int32)
        turn = self.edges["turn"].to_numpy().astype(bool)
        order = np.lexsort((dst, src))
        if not np.array_equal(order, np.arange(order.size)):
            src, dst, turn = src[order], dst[order], turn[order]
        indptr = np.zeros(self.n_nodes + 1, np.int64)
        np.cumsum(np.bincount(src, minlength=self.n_nodes), out=indptr[1:])
        return indptr, dst, turn

    def with_bsd(self, bsd: np.ndarray) -> Graph:
        bsd = np.asarray(bsd)
        if bsd.shape != (self.n_nodes,):
            raise SchemaError(f"bsd: expected {self.n_nodes} values (one per node), got {bsd.shape}.")
        nodes = self.nodes.with_columns(pl.Series("bsd", bsd.astype(np.uint8), dtype=pl.UInt8))
        return Graph(self.locations, nodes, self.edges, self.crs, dict(self.meta))

    def bsd_histogram(self) -> dict[str, int]:
        b = self.nodes["bsd"].drop_nulls().to_numpy().astype(np.int64)
        cnt = np.bincount(b, minlength=16)
        return {BSD_PATTERNS[i]: int(cnt[i]) for i in range(16)}

    def counts(self) -> dict[str, Any]:
        return {
            "locations": self.locations.height,
            "nodes": self.nodes.height,
            "edges": self.edges.height,
            "turn_edges": int(self.edges["turn"].sum()) if self.edges.height else 0,
        }

    def node_xy(self) -> tuple[np.ndarray, np.ndarray]:
        loc = self.nodes["location_id"].to_numpy()
        return (self.locations["x_m"].to_numpy()[loc], self.locations["y_m"].to_numpy()[loc])

    def validate(self, require_bsd: bool = True) -> Graph:
        validate_tables(self.locations, self.nodes, self.edges, require_bsd=require_bsd)
        return self


# ---------------------------------------------------------------------------------------
# schema checks
# ---------------------------------------------------------------------------------------

def _dtype_problems(df: pl.DataFrame, schema: dict, name: str) -> list[str]:
    out = []
    for col, dt in schema.items():
        if col not in df.columns:
            out.append(f"{name}: missing column {col!r}")
        elif df.schema[col] != dt:
            out.append(f"{name}.{col}: type {df.schema[col]}, expected {dt}")
    return out


def _dense_problem(ids: np.ndarray, name: str) -> str | None:
    if ids.size == 0:
        return None
    uniq, cnt = np.unique(ids, return_counts=True)
    if (cnt > 1).any():
        dup = uniq[cnt > 1][:5].tolist()
        return f"{name}: {int((cnt > 1).sum())} duplicate id(s), e.g. {dup}"
    if uniq[0] != 0 or uniq[-1] != ids.size - 1:
        return f"{name}: ids are not dense 0..{ids.size - 1} (range {uniq[0]}..{uniq[-1]})"
    return None


def validate_tables(locations: pl.DataFrame, nodes: pl.DataFrame, edges: pl.DataFrame,
                    require_bsd: bool = True) -> None:
    """Raise one SchemaError listing every contract violation of a graph's three tables."""
    p = _dtype_problems(locations, LOCATION_SCHEMA, "locations")
    p += _dtype_problems(nodes, NODE_SCHEMA, "nodes")
    p += _dtype_problems(edges, EDGE_SCHEMA, "edges")
    if p:
        raise_all(p, SchemaError, "graph")
    for name, col in (("locations.location_id", locations["location_id"]),
                      ("nodes.node_id", nodes["node_id"])):
        if col.null_count():
            p.append(f"{name}: {col.null_count()} null id(s)")
        elif (m := _dense_problem(col.to_numpy(), name)) is not None:
            p.append(m)
    h = nodes["heading_deg"]
    if h.null_count() or h.is_nan().any():
        p.append(f"nodes.heading_deg: {h.null_count() + int(h.is_nan().sum())} null/NaN heading(s)")
    bad_h = int(((h < 0) | (h >= 360)).sum())
    if bad_h:
        p.append(f"nodes.heading_deg: {bad_h} heading(s) outside [0, 360)")
    lh = locations["heading_deg"].drop_nulls()
    if int(((lh < 0) | (lh >= 360)).sum()):
        p.append("locations.heading_deg: heading(s) outside [0, 360)")
    if int((nodes["bsd"].drop_nulls() > 15).sum()):
        p.append(f"nodes.bsd: {int((nodes['bsd'].drop_nulls() > 15).sum())} value(s) > 15")
    if require_bsd and nodes["bsd"].null_count():
        p.append(f"nodes.bsd: {nodes['bsd'].null_count()} node(s) without a BSD")
    n_loc, n_node = locations.height, nodes.height
    nl = nodes["location_id"]
    if nl.null_count() or int(((nl < 0) | (nl >= n_loc)).sum()):
        p.append("nodes.location_id: node(s) whose location is not in locations")
    if edges.height:
        src, dst = edges["src"], edges["dst"]
        if src.null_count() or dst.null_count():
            p.append("edges: null src/dst")
        else:
            dangling = int(((src < 0) | (src >= n_node) | (dst < 0) | (dst >= n_node)).sum())
            if dangling:
                p.append(f"edges: {dangling} edge(s) refer to missing nodes (dangling)")
            else:
                s, d = src.to_numpy(), dst.to_numpy()
                if (s == d).any():
                    p.append(f"edges: {int((s == d).sum())} self loop(s)")
                loc = nl.to_numpy() if not nl.null_count() else None
                if loc is not None and ((loc < n_loc).all()) and (loc[s] == loc[d]).any():
                    p.append(f"edges: {int((loc[s] == loc[d]).sum())} edge(s) between nodes of "
                             "the same location")
                key = s.astype(np.int64) * (n_node + 1) + d
                if (np.diff(key) <= 0).any():
                    p.append("edges: not sorted by (src, dst) or not unique")
    raise_all(p, SchemaError, "graph")


# ---------------------------------------------------------------------------------------
# building from a map
# ---------------------------------------------------------------------------------------

def build_graph(mapdata, cfg: GraphConfig | None = None) -> Graph:
    """Locations, nodes and edges of the roads in ``mapdata`` (a ``bsdpipe.ingest.osm.MapData``).

    ``nodes.bsd`` is left null; ``graph_stage`` fills it with ``bsdpipe.stages.descriptors``.
    """
    cfg = cfg or GraphConfig()
    roads = mapdata.roads
    if roads.height == 0:
        raise InputError("map has no road segments; nothing to build a graph on.")
    proj = LocalProjection(mapdata.crs)
    geoms = shapely.from_wkb(roads["geometry"].to_numpy())
    seg_len = shapely.length(geoms)
    n_seg = seg_len.size
    s = float(cfg.spacing_m)
    k = np.maximum(1, np.round(seg_len / s)).astype(np.int64)
    n_loc = int(k.sum())
    loc_seg = np.repeat(np.arange(n_seg), k)
    loc_first = np.concatenate([[0], np.cumsum(k)[:-1]])
    (x, y, gh, lon, lat, th), _ = place_locations(geoms, seg_len, k, loc_first, n_loc, proj)
    del geoms

    seg_id = roads["segment_id"].to_numpy()
    way_id = roads["way_id"].to_numpy()
    locations = pl.DataFrame({
        "location_id": np.arange(n_loc, dtype=np.int32), "lon": lon, "lat": lat,
        "x_m": x, "y_m": y, "heading_deg": th,
        "segment_id": seg_id[loc_seg], "way_id": way_id[loc_seg],
    }, schema=LOCATION_SCHEMA)
    del lon, lat, x, y  # in the frame now (the graph's arrays are its peak: freed as used)

    # nodes: forward always, backward unless one-way is respected
    oneway = roads["oneway"].to_numpy().astype(bool)
    has_bwd_seg = ~(oneway & cfg.respect_oneway)
    has_bwd = has_bwd_seg[loc_seg]
    fwd, bwd, n_node, node_location, node_h, node_gh = number_nodes(has_bwd, th, gh)
    del th, gh
    nodes = pl.DataFrame({
        "node_id": np.arange(n_node, dtype=np.int32), "location_id": node_location.astype(np.int32),
        "heading_deg": node_h, "grid_heading_deg": node_gh,
        "bsd": pl.repeat(None, n_node, dtype=pl.UInt8, eager=True),
    }, schema=NODE_SCHEMA)
    del node_h, node_gh

    # edges along segments
    nxt = np.flatnonzero(loc_seg[1:] == loc_seg[:-1])  # location pairs (i, i+1)
    a, b = nxt, nxt + 1
    src = [fwd[a]]
    dst = [fwd[b]]
    bb = has_bwd[a]
    src.append(bwd[b][bb])
    dst.append(bwd[a][bb])

    # edges across vertices: each segment end is (vertex, arrive node, depart node)
    u, v = roads["u"].to_numpy(), roads["v"].to_numpy()
    ul, vl = roads["u_layer"].to_numpy().astype(np.int64), roads["v_layer"].to_numpy().astype(np.int64)
    first_loc = loc_first
    last_loc = loc_first + k - 1
    ends = pl.DataFrame({
        "node": np.concatenate([u, v]),
        "layer": np.concatenate([ul, vl]),
        "end": np.arange(2 * n_seg),
        # at the u end you arrive travelling backward on the first location, leave forward
        "arrive": np.concatenate([bwd[first_loc], fwd[last_loc]]),
        "depart": np.concatenate([fwd[first_loc], bwd[last_loc]]),
    }).filter(pl.col("node") >= 0)
    pairs = ends.select("node", "layer", "end", "arrive").join(
        ends.select("node", "layer", pl.col("end").alias("end2"), "depart"),
        on=["node", "layer"]).filter(
        (pl.col("end") != pl.col("end2")) & (pl.col("arrive") >= 0) & (pl.col("depart") >= 0))
    ja = pairs["arrive"].to_numpy()
    jd = pairs["depart"].to_numpy()
    ok = node_location[ja] != node_location[jd]
    src.append(ja[ok])
    dst.append(jd[ok])
    del pairs, ends, ja, jd, ok, node_location, fwd, bwd, has_bwd, nxt, a, b, bb
    key = np.concatenate(src).astype(np.int64) * (n_node + 1)
    key += np.concatenate(dst)
    del src, dst
    key = np.unique(key)
    src_a, dst_a = key // (n_node + 1), key % (n_node + 1)
    del key
    node_h = nodes["heading_deg"].to_numpy()
    turn = turn_flags(node_h[src_a], node_h[dst_a], cfg.turn_threshold_deg, cfg.turn_rule)
    edges = pl.DataFrame({"src": src_a.astype(np.int32), "dst": dst_a.astype(np.int32),
                          "turn": turn}, schema=EDGE_SCHEMA)
    del src_a, dst_a
    g = Graph(locations, nodes, edges, crs=mapdata.crs,
              meta={"source": "osm", "spacing_m": s, "respect_oneway": cfg.respect_oneway,
                    "turn_threshold_deg": cfg.turn_threshold_deg, "turn_rule": cfg.turn_rule,
                    "bbox": list(mapdata.bbox)})
    g.validate(require_bsd=False)
    log.info("graph: %d locations, %d nodes, %d edges (%d turns)", n_loc, n_node,
             edges.height, int(turn.sum()))
    return g


# ---------------------------------------------------------------------------------------
# capture graphs (no OSM behind them)
# ---------------------------------------------------------------------------------------

def _parse_bsd_column(col: pl.Series) -> tuple[np.ndarray | None, list[str]]:
    if col.dtype == pl.Utf8 or col.dtype == pl.String:
        vals = col.to_list()
        bad = [v for v in vals if not (isinstance(v, str) and len(v) == 4 and set(v) <= {"0", "1"})]
        if bad:
            return None, [(f"nodes.bsd: {len(bad)} value(s) are not 4-character FBLR bit "
                           f"strings like '0101', e.g. {bad[:3]}")]
        return np.array([int(v, 2) for v in vals], np.int64), []
    if not col.dtype.is_integer():
        if col.dtype.is_float() and col.drop_nulls().is_finite().all() and (
                col.drop_nulls() == col.drop_nulls().round()).all():
            col = col.cast(pl.Int64)
        else:
            return None, [f"nodes.bsd: type {col.dtype}; expected integers 0..15 or strings like '0101'"]
    if col.null_count():
        return None, [f"nodes.bsd: {col.null_count()} null value(s); every node needs its BSD"]
    b = col.cast(pl.Int64).to_numpy()
    bad = int(((b < 0) | (b > 15)).sum())
    if bad:
        return None, [(f"nodes.bsd: {bad} value(s) outside 0..15, e.g. "
                       f"{b[(b < 0) | (b > 15)][:3].tolist()}")]
    return b, []


def import_capture_graph(nodes: pl.DataFrame, edges: pl.DataFrame,
                         cfg: GraphConfig | None = None, name: str = "capture") -> Graph:
    """A graph from a user-supplied node + edge table (e.g. a street-view capture).

    nodes: node_id, location_id, lon, lat, heading_deg (true bearing, [0, 360)), bsd
    (0..15 or 'FBLR' strings); lon/lat may be null. edges: src, dst (node ids). Node and
    location ids may be any unique integers: they are renumbered densely in ascending order
    (the original node id is kept as ``nodes.source_node_id``). Turn flags are computed from
    the headings. Every problem is reported at once as a ``SchemaError``.
    """
    cfg = cfg or GraphConfig()
    p: list[str] = []
    need_n = ["node_id", "location_id", "lon", "lat", "heading_deg", "bsd"]
    miss_n = [c for c in need_n if c not in nodes.columns]
    miss_e = [c for c in ("src", "dst") if c not in edges.columns]
    if miss_n:
        p.append(f"{name} nodes: missing column(s) {miss_n} (need {need_n})")
    if miss_e:
        p.append(f"{name} edges: missing column(s) {miss_e} (need ['src', 'dst'])")
    raise_all(p, SchemaError, f"capture graph {name!r}")
    if nodes.height == 0:
        raise SchemaError(f"capture graph {name!r}: the node table is empty.")
    for c in ("node_id", "location_id"):
        dt = nodes.schema[c]
        if not dt.is_integer():
            p.append(f"nodes.{c}: type {dt}, expected integers")
        elif nodes[c].null_count():
            p.append(f"nodes.{c}: {nodes[c].null_count()} null value(s)")
    for c in ("src", "dst"):
        if not edges.schema[c].is_integer():
            p.append(f"edges.{c}: type {edges.schema[c]}, expected integer node ids")
        elif edges[c].null_count():
            p.append(f"edges.{c}: {edges[c].null_count()} null value(s)")
    for c in ("lon", "lat", "heading_deg"):
        dt = nodes.schema[c]
        if dt == pl.String and nodes[c].null_count() == nodes.height:
            nodes = nodes.with_columns(pl.col(c).cast(pl.Float64))  # an empty CSV column
        elif not (dt.is_numeric() or dt == pl.Null):
            p.append(f"nodes.{c}: type {dt}, expected numbers")
    raise_all(p, SchemaError, f"capture graph {name!r}")

    nid = nodes["node_id"].cast(pl.Int64).to_numpy()
    uniq, cnt = np.unique(nid, return_counts=True)
    if (cnt > 1).any():
        p.append(f"nodes.node_id: {int((cnt > 1).sum())} duplicate id(s), e.g. "
                 f"{uniq[cnt > 1][:5].tolist()}; every node needs a unique id")
    h = nodes["heading_deg"].cast(pl.Float64)
    if h.null_count() or h.is_nan().any():
        p.append(f"nodes.heading_deg: {h.null_count() + int(h.is_nan().sum())} null/NaN value(s)")
    else:
        bad = (h < 0) | (h >= 360)
        if bad.any():
            p.append(f"nodes.heading_deg: {int(bad.sum())} value(s) outside [0, 360), e.g. "
                     f"{h.filter(bad).head(3).to_list()}; give true compass bearings in degrees")
    bsd, bp = _parse_bsd_column(nodes["bsd"])
    p += bp
    lon = nodes["lon"].cast(pl.Float64)
    lat = nodes["lat"].cast(pl.Float64)
    if (lon.is_null() != lat.is_null()).any():
        p.append("nodes.lon/lat: lon and lat must be both given or both null")
    lon_np = lon.to_numpy()
    lat_np = lat.to_numpy()
    known = np.isfinite(lon_np) & np.isfinite(lat_np)
    if known.any() and ((np.abs(lon_np[known]) > 180) | (np.abs(lat_np[known]) > 90)).any():
        p.append("nodes.lon/lat: coordinates outside [-180, 180] x [-90, 90]")
    raise_all(p, SchemaError, f"capture graph {name!r}")

    order = np.argsort(nid, kind="stable")
    new_id = np.empty(nid.size, np.int64)
    new_id[order] = np.arange(nid.size)
    lid_raw = nodes["location_id"].cast(pl.Int64).to_numpy()
    luniq, lnew = np.unique(lid_raw, return_inverse=True)
    # map edges to new ids
    esrc = edges["src"].cast(pl.Int64).to_numpy()
    edst = edges["dst"].cast(pl.Int64).to_numpy()
    si = np.searchsorted(uniq, esrc)
    di = np.searchsorted(uniq, edst)
    s_ok = (si < uniq.size) & (uniq[np.minimum(si, uniq.size - 1)] == esrc)
    d_ok = (di < uniq.size) & (uniq[np.minimum(di, uniq.size - 1)] == edst)
    if not (s_ok & d_ok).all():
        badrows = np.flatnonzero(~(s_ok & d_ok))
        p.append(f"edges: {badrows.size} edge(s) refer to node ids not in the node table "
                 f"(dangling), e.g. rows {badrows[:5].tolist()}")
    raise_all(p, SchemaError, f"capture graph {name!r}")
    # uniq is sorted, so its index is the new dense id
    s_new, d_new = si, di
    node_location = lnew  # dense location of each input row
    loc_of_new = np.empty(nid.size, np.int64)
    loc_of_new[new_id] = node_location
    self_loop = s_new == d_new
    same_loc = loc_of_new[s_new] == loc_of_new[d_new]
    if self_loop.any():
        p.append(f"edges: {int(self_loop.sum())} self loop(s) (src == dst)")
    if (same_loc & ~self_loop).any():
        p.append(f"edges: {int((same_loc & ~self_loop).sum())} edge(s) join two nodes of the same "
                 "location; an edge must move to an adjacent location")
    raise_all(p, SchemaError, f"capture graph {name!r}")
    key = np.unique(s_new * (nid.size + 1) + d_new)
    if key.size < s_new.size:
        log.warning("capture graph %s: dropped %d duplicate edge(s)", name, s_new.size - key.size)
    s_new, d_new = key // (nid.size + 1), key % (nid.size + 1)

    heading = np.empty(nid.size)
    heading[new_id] = h.to_numpy()
    bsd_new = np.empty(nid.size, np.int64)
    bsd_new[new_id] = bsd
    # locations: position = mean of its nodes' positions; heading = its first node's heading
    n_loc = luniq.size
    ldf = pl.DataFrame({"loc": node_location, "lon": lon_np, "lat": lat_np,
                        "h": h.to_numpy(), "nid": nid}).sort("nid")
    agg = ldf.group_by("loc").agg(pl.col("lon").mean(), pl.col("lat").mean(),
                                  pl.col("h").first()).sort("loc")
    l_lon, l_lat = agg["lon"].to_numpy(), agg["lat"].to_numpy()
    crs = None
    lx = np.full(n_loc, np.nan)
    ly = np.full(n_loc, np.nan)
    kn = np.isfinite(l_lon) & np.isfinite(l_lat)
    if kn.any():
        crs = utm_crs(float(np.mean(l_lon[kn])), float(np.mean(l_lat[kn])))
        lx[kn], ly[kn] = LocalProjection(crs).to_metric(l_lon[kn], l_lat[kn])
    locations = pl.DataFrame({
        "location_id": np.arange(n_loc, dtype=np.int32),
        "lon": l_lon, "lat": l_lat, "x_m": lx, "y_m": ly,
        "heading_deg": agg["h"].to_numpy(),
        "segment_id": pl.Series([None] * n_loc, dtype=pl.Int64),
        "way_id": pl.Series([None] * n_loc, dtype=pl.Int64),
    }, schema=LOCATION_SCHEMA).with_columns(pl.col("lon", "lat", "x_m", "y_m").fill_nan(None))
    nodes_out = pl.DataFrame({
        "node_id": np.arange(nid.size, dtype=np.int32),
        "location_id": loc_of_new.astype(np.int32),
        "heading_deg": heading,
        "grid_heading_deg": pl.Series([None] * nid.size, dtype=pl.Float64),
        "bsd": bsd_new.astype(np.uint8),
        "source_node_id": uniq,
    }, schema={**NODE_SCHEMA, "source_node_id": pl.Int64})
    edges_out = pl.DataFrame({
        "src": s_new.astype(np.int32), "dst": d_new.astype(np.int32),
        "turn": turn_flags(heading[s_new], heading[d_new], cfg.turn_threshold_deg, cfg.turn_rule),
    }, schema=EDGE_SCHEMA)
    g = Graph(locations, nodes_out, edges_out, crs=crs,
              meta={"source": "capture", "name": name,
                    "turn_threshold_deg": cfg.turn_threshold_deg, "turn_rule": cfg.turn_rule})
    g.validate()
    return g


def read_table(path: str | Path, what: str) -> pl.DataFrame:
    """A node or edge table from .parquet or .csv."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{what} file {str(p)!r} does not exist; pass a .parquet or .csv table.")
    try:
        if p.suffix.lower() == ".parquet":
            return pl.read_parquet(p)
        if p.suffix.lower() in (".csv", ".txt"):
            return pl.read_csv(p, null_values=["", "NA", "null"], infer_schema_length=None)
    except (pl.exceptions.PolarsError, OSError, ValueError) as e:
        raise InputError(f"{what} file {str(p)!r} could not be read ({e}); check its format.") from None
    raise InputError(f"{what} file {str(p)!r}: unknown format; use .parquet or .csv.")


# ---------------------------------------------------------------------------------------
# I/O and stage
# ---------------------------------------------------------------------------------------

def write_graph(graph: Graph, folder: str | Path) -> None:
    graph.validate()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name in layout.GRAPH_FILES:
        parquet_meta.write_table(getattr(graph, name).to_arrow(), layout.graph_file(folder, name),
                                 f"graph/{name}", source=graph.meta)
    with open(layout.graph_file(folder, layout.GRAPH_META), "w") as f:
        doc = {"crs": graph.crs, "meta": graph.meta, "counts": graph.counts(),
               "bsd_histogram": graph.bsd_histogram()}
        if graph.meta.get("source") == "osm":
            doc["attribution"] = OSM_ATTRIBUTION
        json.dump(doc, f, indent=2, default=str)


def load_graph(folder: str | Path) -> Graph:
    from bsdpipe.store import integrity

    folder = Path(folder)
    integrity.check_read(folder)  # a published graph stage: every file against its record
    files = tuple(layout.graph_file(folder, n).name for n in layout.GRAPH_FILES)
    missing = [f for f in files if not (folder / f).exists()]
    if missing:
        raise SchemaError(f"{folder}: graph stage incomplete ({missing} missing); rebuild it "
                          "with `bsdpipe graph`.")
    meta = {}
    if (layout.graph_file(folder, layout.GRAPH_META)).exists():
        with open(layout.graph_file(folder, layout.GRAPH_META)) as f:
            meta = json.load(f)
    g = Graph(pl.read_parquet(folder / files[0]), pl.read_parquet(folder / files[1]),
              pl.read_parquet(folder / files[2]), crs=meta.get("crs"), meta=meta.get("meta", {}))
    return g.validate()


def graph_stage(version, cfg: Config) -> Path:
    """Build ``graph/`` (with ground-truth BSDs) from ``map/``, in bounded memory: see
    ``bsdpipe.stages.graphstream`` (the same tables as :func:`build_graph` +
    ``descriptors.compute_bsd`` + :func:`write_graph`)."""
    from bsdpipe.stages import graphstream

    return graphstream.graph_stage(version, cfg)


def import_stage(version, nodes_path: str | Path, edges_path: str | Path, cfg: Config) -> Path:
    """Write a user-supplied capture graph as ``graph/`` of ``version``."""
    from bsdpipe.store.warehouse import sha256_file

    nodes = read_table(nodes_path, "capture node")
    edges = read_table(edges_path, "capture edge")
    g = import_capture_graph(nodes, edges, cfg.graph, name=Path(nodes_path).name)
    info = {**g.counts(), "bsd_histogram": g.bsd_histogram(), "source": "capture",
            "inputs": {"nodes": {"path": str(Path(nodes_path).resolve()),
                                 "sha256": sha256_file(nodes_path)},
                       "edges": {"path": str(Path(edges_path).resolve()),
                                 "sha256": sha256_file(edges_path)}},
            "config_digest": cfg.digest("graph"), "crs": g.crs,
            "turn_threshold_deg": cfg.graph.turn_threshold_deg, "turn_rule": cfg.graph.turn_rule}
    with version.write_stage("graph", info) as tmp:
        write_graph(g, tmp)
    return version.stage_path("graph")
