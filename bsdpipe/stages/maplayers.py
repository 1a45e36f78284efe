"""Map layers from street furniture, lanes and building heights (rules stated per layer).

Every layer but ``open`` gives each location a small integer; both directed nodes of a
location get its value (those layers do not depend on the direction of travel). Distances are
metric, from the location's point on the road centre line to the feature's geometry.

- ``signals`` (1 bit): a ``highway=traffic_signals`` node within ``SIGNALS_M`` (15 m).
- ``crossing`` (1 bit): a pedestrian crossing within ``CROSSING_M`` (10 m): a
  ``highway=crossing`` node, a node with ``crossing=*`` (not a railway crossing) or a
  ``footway=crossing`` way.
- ``tree`` (1 bit): a ``natural=tree`` node or ``natural=tree_row`` way within ``TREE_M``
  (12 m).
- ``shop`` (1 bit): a shop front within ``SHOP_M`` (20 m): a node or way with ``shop=*`` or a
  retail building (``building=retail|commercial|supermarket|kiosk``).
- ``lanes`` (2 bits): the lane count of the location's way, banded 0 = 1 lane, 1 = 2,
  2 = 3, 3 = 4 or more; a way without a ``lanes`` tag counts 1 lane when one-way, else 2.
- ``height`` (2 bits): the tallest building within ``HEIGHT_M`` (25 m) with a known height
  (``height`` tag, else ``building:levels`` x 3 m), banded 0 = none known or < 10 m,
  1 = 10-20 m, 2 = 20-40 m, 3 = >= 40 m. Where few buildings carry either tag the layer is
  mostly 0 (``height_coverage`` gives the share of buildings with a known height).
- ``open`` (2 bits, per directed node, like the BSD's gap bits): open ground beside the road
  instead of a frontage. Bit 0 (value 1) is set when the point ``OPEN_OFFSET_M`` (12 m: past a
  two-lane carriageway and its footway) to the left of the location, perpendicular to the
  node's heading, lies inside an open-space area (``bsdpipe.ingest.features.OPEN_SPACE``:
  parks, pitches, gardens, grass, woods, water, cemeteries, surface car parks, ...); bit 1
  (value 2) the same to the right. The two directed nodes of a location carry the bits
  swapped.

The features come from the OSM file the map was built from (``map.json`` ``info.source``;
:func:`bsdpipe.ingest.features.read_features`).
"""

from __future__ import annotations

import json
import logging
from functools import lru_cache
from typing import Any

import numpy as np

from bsdpipe.core.errors import WarehouseError
from bsdpipe.core.geo import LocalProjection
from bsdpipe.ingest.features import Features, read_features
from bsdpipe.store import layout
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)

SIGNALS_M = 15.0
CROSSING_M = 10.0
TREE_M = 12.0
SHOP_M = 20.0
HEIGHT_M = 25.0
LEVEL_M = 3.0
HEIGHT_BANDS_M = (10.0, 20.0, 40.0)
OPEN_OFFSET_M = 12.0
MAP_LAYERS: dict[str, int] = {"signals": 1, "crossing": 1, "tree": 1, "shop": 1, "lanes": 2,
                              "height": 2, "open": 2}
#: layers whose value depends on the direction of travel (left / right)
DIRECTED_LAYERS = frozenset({"open"})


def _map_json(version: Any) -> dict[str, Any]:
    f = version.stage_path("map") / "map.json"
    if not f.is_file():
        raise WarehouseError(f"{f}: missing; the map layers need a full build (map stage), e.g. "
                             "`bsdpipe build --city NAME`.")
    return json.loads(f.read_text())


@lru_cache(maxsize=4)
def _features(source: str) -> Features:
    return read_features(source)


def _locations(version: Any):
    import polars as pl

    from bsdpipe.store import integrity

    lf = layout.graph_file(version.stage_path("graph"), "locations")
    integrity.check_read(lf)
    if not lf.is_file():
        raise WarehouseError(f"{lf}: missing; the map layers need the graph stage.")
    return pl.read_parquet(lf, columns=["location_id", "x_m", "y_m", "segment_id", "way_id"]
                           ).sort("location_id")


def _near(loc_xy: np.ndarray, geoms: list, radius: float) -> np.ndarray:
    """(L,) bool: a geometry of ``geoms`` lies within ``radius`` m of the location."""
    import shapely

    out = np.zeros(loc_xy.shape[0], bool)
    if not geoms:
        return out
    tree = shapely.STRtree(geoms)
    pts = shapely.points(loc_xy)
    hit = tree.query(pts, predicate="dwithin", distance=radius)
    out[np.unique(hit[0])] = True
    return out


def _source_features(version: Any) -> tuple[Features, LocalProjection]:
    """The features of the OSM file the version's map was built from, and the map's metric
    projection."""
    mj = _map_json(version)
    src = (mj.get("info") or {}).get("source")
    if not src:
        raise WarehouseError(f"{version.stage_path('map') / 'map.json'}: no info.source; the "
                             "map layers cannot find the OSM file. Rebuild the city.")
    return _features(str(src)), LocalProjection(mj["crs"])


def _geoms(version: Any, kind: str) -> list:
    """Metric geometries of one feature kind (points, lines, areas)."""
    import shapely

    f, proj = _source_features(version)
    kinds = np.asarray(f.point_kind)
    sel = np.flatnonzero(kinds == kind) if kinds.size else np.zeros(0, int)
    out = []
    if sel.size:
        x, y = proj.to_metric(np.asarray(f.point_lon)[sel], np.asarray(f.point_lat)[sel])
        out += list(shapely.points(np.column_stack([x, y])))
    for k, ll in f.lines:
        if k == kind:
            out.append(shapely.linestrings(np.column_stack(proj.to_metric(ll[:, 0], ll[:, 1]))))
    for k, ll in f.areas:
        if k == kind:
            out.append(shapely.polygons(np.column_stack(proj.to_metric(ll[:, 0], ll[:, 1]))))
    return out


def near_layer(version: Any, ga: GraphArrays, kind: str, radius: float) -> np.ndarray:
    """(N,) uint8: 1 where a feature of ``kind`` lies within ``radius`` m of the location."""
    locs = _locations(version)
    xy = np.column_stack([locs["x_m"].to_numpy(), locs["y_m"].to_numpy()])
    per_loc = _near(xy, _geoms(version, kind), radius).astype(np.uint8)
    return per_loc[ga.node_location]


def lanes_band(version: Any, ga: GraphArrays) -> np.ndarray:
    """(N,) uint8 lane band of every node (module docstring)."""
    import polars as pl

    f, _ = _source_features(version)
    locs = _locations(version)
    from bsdpipe.store import integrity

    integrity.check_read(version.stage_path("map") / "roads.parquet")
    roads = pl.read_parquet(version.stage_path("map") / "roads.parquet",
                            columns=["segment_id", "oneway"])
    j = locs.join(roads, on="segment_id", how="left")
    way = j["way_id"].fill_null(-1).to_numpy()
    ow = j["oneway"].fill_null(0).to_numpy() != 0
    lanes = np.array([f.lanes.get(int(w), 0) for w in way], np.int64)
    lanes = np.where(lanes > 0, lanes, np.where(ow, 1, 2))
    band = np.clip(lanes - 1, 0, 3).astype(np.uint8)
    return band[ga.node_location]


def building_heights(version: Any) -> tuple[np.ndarray, list]:
    """Known heights (m, nan when unknown) and metric geometries of the map's buildings."""
    import polars as pl
    import shapely

    from bsdpipe.store import integrity

    integrity.check_read(version.stage_path("map") / "buildings.parquet")
    b = pl.read_parquet(version.stage_path("map") / "buildings.parquet",
                        columns=["height_m", "levels", "geometry"])
    h = b["height_m"].to_numpy().astype(float)
    lv = b["levels"].to_numpy().astype(float) * LEVEL_M
    h = np.where(np.isfinite(h), h, lv)
    return h, list(shapely.from_wkb(b["geometry"].to_numpy()))


def height_coverage(version: Any) -> dict[str, Any]:
    """How many of the map's buildings carry a height (``height`` or ``building:levels``)."""
    h, _ = building_heights(version)
    k = int(np.isfinite(h).sum())
    return {"buildings": int(h.size), "with_height": k,
            "share": round(k / h.size, 4) if h.size else 0.0}


def height_band(version: Any, ga: GraphArrays) -> np.ndarray:
    """(N,) uint8 height band of the tallest known building within HEIGHT_M."""
    import shapely

    h, geoms = building_heights(version)
    keep = np.flatnonzero(np.isfinite(h))
    locs = _locations(version)
    xy = np.column_stack([locs["x_m"].to_numpy(), locs["y_m"].to_numpy()])
    tallest = np.zeros(xy.shape[0])
    if keep.size:
        tree = shapely.STRtree([geoms[i] for i in keep])
        hit = tree.query(shapely.points(xy), predicate="dwithin", distance=HEIGHT_M)
        np.maximum.at(tallest, hit[0], h[keep][hit[1]])
    band = np.searchsorted(np.asarray(HEIGHT_BANDS_M), tallest, side="right").astype(np.uint8)
    return band[ga.node_location]


def open_sides(version: Any, ga: GraphArrays) -> np.ndarray:
    """(N,) uint8 open-ground bits of every directed node (module docstring): 1 = left,
    2 = right."""
    import shapely

    ga.require("heading", what="the open-ground layer (left / right of travel)")
    f, proj = _source_features(version)
    areas = []
    for w in f.open_areas:
        g = shapely.from_wkb(w)
        areas.append(shapely.transform(g, lambda ll: np.column_stack(
            proj.to_metric(ll[:, 0], ll[:, 1]))))
    locs = _locations(version)
    xy = np.column_stack([locs["x_m"].to_numpy(), locs["y_m"].to_numpy()])[ga.node_location]
    th = np.radians(ga.heading)
    left = np.column_stack([-np.cos(th), np.sin(th)])  # heading is a bearing (0 = north)
    out = np.zeros(ga.n_nodes, np.uint8)
    if not areas:
        return out
    tree = shapely.STRtree(areas)
    for bit, side in ((1, 1.0), (2, -1.0)):
        hit = tree.query(shapely.points(xy + side * OPEN_OFFSET_M * left), predicate="within")
        out[np.unique(hit[0])] |= bit
    return out


RADII = {"signals": SIGNALS_M, "crossing": CROSSING_M, "tree": TREE_M, "shop": SHOP_M}


def map_layer(version: Any, ga: GraphArrays, name: str) -> np.ndarray:
    """(N,) values of one of MAP_LAYERS."""
    if name == "lanes":
        return lanes_band(version, ga)
    if name == "height":
        return height_band(version, ga)
    if name == "open":
        return open_sides(version, ga)
    return near_layer(version, ga, name, RADII[name])
