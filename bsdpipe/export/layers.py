"""GIS layers of a warehouse version as Arrow tables with a WGS84 WKB ``geometry`` column.

Layers (``LAYERS``):

    locations      Point per graph location: location_id, heading_deg (road bearing),
                   segment_id, way_id, x_m, y_m (metric CRS)
    nodes          Point per directed node (at its location): node_id, location_id,
                   heading_deg (true bearing of travel), grid_heading_deg, bsd (uint8 FBLR),
                   bsd_code ('0101' = F B L R), junction_front, junction_back, gap_left,
                   gap_right (bool)
    edges          LineString per directed edge, straight from the src node's location to the
                   dst node's location (locations are one spacing apart, ~10 m): src, dst,
                   turn, src_location, dst_location, length_m
    roads          the map's road segments, reprojected from the metric CRS to WGS84
    buildings      the map's building footprints, reprojected to WGS84
    routes-sample  a seeded random sample of stored routes of one length, as LineStrings
                   through their nodes' locations: route, length, start, path, tp, d0, d1, d2
                   (the stored columns), key ('n:start:path'), bsd_seq ('0101,0000,...'),
                   turns ('01..', one character per step transition), end_node

Coordinates are (lon, lat) degrees on WGS84 (OGC:CRS84 axis order). Rows with no position
(capture graphs imported without coordinates) get a null geometry.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import shapely

from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

LAYERS = ("locations", "nodes", "edges", "roads", "buildings", "routes-sample")
GRAPH_LAYERS = ("locations", "nodes", "edges")
EARTH_RADIUS_M = 6_371_008.8


def _read(version: Version, stage: str, name: str) -> pa.Table:
    from bsdpipe.store import integrity

    f = version.stage_path(stage) / f"{name}.parquet"
    integrity.check_read(f)
    if not f.is_file():
        raise WarehouseError(f"{version.path}: no {stage}/{name}.parquet; build the city first "
                             "(`bsdpipe build --city ...`).")
    try:
        t = pq.read_table(f, page_checksum_verification=integrity.read_checks())
    except (OSError, pa.ArrowException) as e:
        raise integrity.damaged(f, f"cannot read it: {e}", version.path) from None
    return t.replace_schema_metadata(None)


def _points(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    ok = np.isfinite(lon) & np.isfinite(lat)
    geoms = np.full(lon.shape[0], None, dtype=object)
    geoms[ok] = shapely.points(lon[ok], lat[ok])
    return geoms


def _wkb(geoms: np.ndarray) -> pa.Array:
    return pa.array(shapely.to_wkb(geoms, output_dimension=2), pa.binary())


def _f64(t: pa.Table, col: str) -> np.ndarray:
    return t.column(col).to_numpy(zero_copy_only=False).astype(np.float64)


def _locations(version: Version) -> pa.Table:
    return _read(version, "graph", "locations")


def _loc_lonlat(locs: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """(lon, lat) arrays indexed by location_id (dense 0..L-1)."""
    ids = locs.column("location_id").to_numpy()
    n = int(ids.max()) + 1 if ids.size else 0
    lon = np.full(n, np.nan)
    lat = np.full(n, np.nan)
    lon[ids] = _f64(locs, "lon")
    lat[ids] = _f64(locs, "lat")
    return lon, lat


def bsd_codes(bsd: np.ndarray) -> list[str]:
    return [format(int(b), "04b") for b in bsd]


def locations_layer(version: Version) -> pa.Table:
    t = _locations(version)
    geoms = _points(_f64(t, "lon"), _f64(t, "lat"))
    return t.append_column("geometry", _wkb(geoms))


def nodes_layer(version: Version) -> pa.Table:
    nodes = _read(version, "graph", "nodes")
    lon, lat = _loc_lonlat(_locations(version))
    loc = nodes.column("location_id").to_numpy()
    bsd = nodes.column("bsd").to_numpy().astype(np.uint8)
    cols: dict[str, Any] = {c: nodes.column(c) for c in nodes.column_names}
    cols["lon"] = pa.array(lon[loc])
    cols["lat"] = pa.array(lat[loc])
    cols["bsd_code"] = pa.array(bsd_codes(bsd), pa.string())
    for name, bit in (("junction_front", 3), ("junction_back", 2), ("gap_left", 1),
                      ("gap_right", 0)):
        cols[name] = pa.array(((bsd >> bit) & 1).astype(bool))
    cols["geometry"] = _wkb(_points(lon[loc], lat[loc]))
    return pa.table(cols)


def _haversine_m(lon1, lat1, lon2, lat2) -> np.ndarray:
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp, dl = p2 - p1, np.radians(lon2 - lon1)
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


def edges_layer(version: Version) -> pa.Table:
    edges = _read(version, "graph", "edges")
    nodes = _read(version, "graph", "nodes")
    lon, lat = _loc_lonlat(_locations(version))
    node_loc = np.full(int(pc.max(nodes.column("node_id")).as_py() or 0) + 1, -1, np.int64)
    node_loc[nodes.column("node_id").to_numpy()] = nodes.column("location_id").to_numpy()
    src = edges.column("src").to_numpy()
    dst = edges.column("dst").to_numpy()
    ls, ld = node_loc[src], node_loc[dst]
    x = np.stack([lon[ls], lon[ld]], axis=1)
    y = np.stack([lat[ls], lat[ld]], axis=1)
    ok = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
    geoms = np.full(src.shape[0], None, dtype=object)
    if ok.any():
        coords = np.stack([x[ok], y[ok]], axis=2).reshape(-1, 2)
        geoms[ok] = shapely.linestrings(coords, indices=np.repeat(np.arange(ok.sum()), 2))
    length = _haversine_m(x[:, 0], y[:, 0], x[:, 1], y[:, 1])
    return pa.table({"src": edges.column("src"), "dst": edges.column("dst"),
                     "turn": edges.column("turn"),
                     "src_location": pa.array(ls.astype(np.int32)),
                     "dst_location": pa.array(ld.astype(np.int32)),
                     "length_m": pa.array(np.where(ok, length, np.nan), from_pandas=True),
                     "geometry": _wkb(geoms)})


def _map_layer(version: Version, name: str) -> pa.Table:
    from pyproj import Transformer

    t = _read(version, "map", name)
    crs = version.manifest().get("crs") or (version.stage_info("map") or {}).get("crs")
    if not crs:
        raise WarehouseError(f"{version.path}: the manifest records no map CRS; rebuild the map.")
    tr = Transformer.from_crs(crs, "OGC:CRS84", always_xy=True)
    geoms = shapely.from_wkb(t.column("geometry").to_numpy(zero_copy_only=False))

    def fwd(xy: np.ndarray) -> np.ndarray:
        lon, lat = tr.transform(xy[:, 0], xy[:, 1])
        return np.column_stack([lon, lat])

    wgs = shapely.transform(geoms, fwd)
    i = t.column_names.index("geometry")
    return t.set_column(i, "geometry", _wkb(wgs))


def roads_layer(version: Version) -> pa.Table:
    return _map_layer(version, "roads")


def buildings_layer(version: Version) -> pa.Table:
    return _map_layer(version, "buildings")


def routes_sample_layer(version: Version, length: int = 10, n: int = 100, seed: int = 0
                        ) -> pa.Table:
    """``n`` routes of ``length`` nodes drawn uniformly without replacement (seeded)."""
    from bsdpipe.stages.routes.pack import unpack, unpack_turns
    from bsdpipe.stages.routes.read import routes_info, routes_table
    from bsdpipe.store.graph_io import decode_batch, load_graph_arrays

    info = routes_info(version)
    have = sorted(int(k) for k in info["lengths"])
    if length not in have:
        raise InputError(f"`length` {length}: {version.path} has routes of lengths "
                         f"{have[0]}..{have[-1]}; pick one of those." if have else
                         f"{version.path}: the routes stage has no routes.")
    if n < 1:
        raise InputError(f"`n` {n}: the sample needs at least one route.")
    t = routes_table(version, length)
    rng = np.random.default_rng(seed)
    k = min(n, t.num_rows)
    idx = np.sort(rng.choice(t.num_rows, size=k, replace=False))
    t = t.take(pa.array(idx))
    ga = load_graph_arrays(version)
    start = t.column("start").to_numpy()
    path = t.column("path").to_numpy()
    nodes = decode_batch(start, path, length, ga.csr)
    lon, lat = _loc_lonlat(_locations(version))
    loc = ga.node_location[nodes]
    x, y = lon[loc], lat[loc]
    coords = np.stack([x, y], axis=2).reshape(-1, 2)
    geoms = np.full(k, None, dtype=object)
    ok = np.isfinite(x).all(axis=1) & np.isfinite(y).all(axis=1)
    if length >= 2 and ok.all():
        geoms[:] = shapely.linestrings(coords, indices=np.repeat(np.arange(k), length))
    elif length == 1:
        geoms[ok] = shapely.points(x[ok, 0], y[ok, 0])
    bsd = unpack(t.column("d0").to_numpy(), t.column("d1").to_numpy(),
                 t.column("d2").to_numpy(), length)
    turns = unpack_turns(t.column("tp").to_numpy(), length) if length > 1 else None
    return pa.table({
        "route": pa.array(np.arange(k, dtype=np.int32)),
        "length": pa.array(np.full(k, length, np.int32)),
        "start": t.column("start"), "path": t.column("path"), "tp": t.column("tp"),
        "d0": t.column("d0"), "d1": t.column("d1"), "d2": t.column("d2"),
        "key": pa.array([f"{length}:{int(s)}:{int(p)}" for s, p in zip(start, path)]),
        "bsd_seq": pa.array([",".join(bsd_codes(row)) for row in bsd]),
        "turns": pa.array(["".join("1" if b else "0" for b in row) for row in turns]
                          if turns is not None else [""] * k),
        "end_node": pa.array(nodes[:, -1].astype(np.int32)),
        "geometry": _wkb(geoms),
    })


def layer_table(version: Version, layer: str, **opts: Any) -> pa.Table:
    """One layer (see the module docstring) as an Arrow table with a WGS84 WKB geometry."""
    fns = {"locations": locations_layer, "nodes": nodes_layer, "edges": edges_layer,
           "roads": roads_layer, "buildings": buildings_layer,
           "routes-sample": routes_sample_layer}
    if layer not in fns:
        raise InputError(f"`layer` {layer!r}: unknown layer; use one of {', '.join(LAYERS)}.")
    if layer != "routes-sample" and opts:
        raise InputError(f"`layer` {layer}: options {sorted(opts)} apply to routes-sample only.")
    return fns[layer](version, **opts)
