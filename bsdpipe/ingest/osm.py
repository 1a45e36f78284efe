"""OSM ingest: roads, junctions and building footprints from an .osm / .osm.pbf / .osm.bz2 file.

One pass of pyosmium (``FileProcessor`` with node locations and the area assembler for
building multipolygons) collects the road ways of the selected highway classes
(``config.HIGHWAY_CLASSES``) and the building areas. Everything after that is vectorised
numpy / shapely 2 (segments and footprints in ``osmgeom``). :func:`read_osm` holds it all in
memory; the map stage (``mapstream.ingest_stage``) makes the same tables from blocks of the
same collector, with the junction rule applied a part of the nodes at a time:

Roads
    A way is a road if its ``highway`` is in the selected classes and it is not an area
    (``area=yes``). Ways with no street-level view (``tunnel`` other than ``no``,
    ``covered`` other than ``no``: arcades and colonnades under buildings, ``covered=yes``;
    with ``map.covered_any = false`` only ``covered=yes``) produce no road segments when
    ``map.exclude_tunnels`` (the default), but
    they still count as part of the physical network for junction detection (a tunnel mouth
    where a side road joins is a visible junction).
    ``oneway``: ``yes``/``1``/``true`` one-way along the geometry, ``-1``/``reverse`` one-way
    against it (the geometry is reversed so that 1 always means "along the geometry");
    ``junction=roundabout``/``circular`` and ``highway=motorway`` imply one-way unless
    ``oneway=no``. ``reversible``/``alternating`` count as two-way.

Junctions (computed on the WHOLE file's network, before clipping)
    Every (node, way) incidence is a segment end count: 1 if the node is the way's first or
    last node, 2 if it is inside the way. Ways on different ``layer`` s never join, except
    where a node is an endpoint of the ways concerned (bridge and tunnel ends). Precisely:
    at a node whose incidences all have one layer, all incidences share one vertex. At a node
    with several layers, an incidence inside its way belongs to the vertex ``(node, its
    layer)``; an end incidence belongs to the vertex of its own layer if an inside incidence
    has that layer, else to the vertex of the nearest layer that has an inside incidence
    (ties: the lower layer), else (all incidences are ends) to one shared vertex. A vertex is a
    junction if >= 3 segment ends meet there and at least one incident way is visible (not a
    tunnel / covered), so a junction inside a tunnel does not count. ``layers`` lists the
    ``layer`` tags of the ways that meet at the junction (all of them, visible or not): the
    descriptors let a junction set the F/B bits only of roads on one of those layers.

Segments
    Visible road ways are split at junction vertices; a segment therefore runs between
    junctions, way ends (joints with another way, dead ends) and clip points. ``u``/``v`` are
    the OSM node ids at the start / end (-1 at a clip point) and ``u_layer``/``v_layer`` the
    layer of that vertex: two segment ends meet iff (node, layer) are equal.
    Segments are clipped to the box (the file header's bbox, or a user bbox) by a vectorised
    Liang-Barsky clipper in lon/lat (the box edges are meridians and parallels), which keeps
    the direction of the geometry; then projected to the UTM zone of the box centre.

Buildings
    Areas (closed ways and multipolygon relations, assembled by osmium) tagged ``building``
    (not ``no``; ``building=roof`` only with ``map.building_roof``) and, with
    ``map.building_parts``, ``building:part``. Kept if they come within ``map.context_m`` of the
    box. ``height_m`` from ``height`` (metres; ``ft``/``'`` converted), else ``building:levels``
    x ``map.level_height_m``; ``levels`` from ``building:levels``."""

from __future__ import annotations

import logging
import math
import re
from array import array
from pathlib import Path
from typing import Any

import numpy as np
import osmium
import polars as pl
import shapely

from bsdpipe.core.config import MapConfig
from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import LocalProjection, bbox_polygon_metric, utm_crs
from bsdpipe.ingest import nodelocs, osmgeom
from bsdpipe.ingest.mapdata import ATTRIBUTION, JUNCTION_SCHEMA, MapData

log = logging.getLogger(__name__)


OSM_SUFFIXES = (".osm", ".osm.pbf", ".pbf", ".osm.bz2", ".osm.gz", ".xml", ".xml.bz2", ".osm.xml")
_ONEWAY_FWD = {"yes", "1", "true"}
_ONEWAY_REV = {"-1", "reverse"}
_ONEWAY_NO = {"no", "0", "false"}
_NUM = re.compile(r"^\s*([-+]?\d+(?:[.,]\d+)?)\s*(m|meters?|metres?|ft|feet|')?\s*$", re.IGNORECASE)


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------

def check_osm_path(path: str | Path) -> Path:
    p = Path(path)
    if not p.exists():
        raise InputError(f"OSM file {str(p)!r} does not exist; pass the path of an .osm, "
                         ".osm.pbf or .osm.bz2 extract.")
    if not p.is_file():
        raise InputError(f"OSM file {str(p)!r} is not a file; pass the path of an extract.")
    name = p.name.lower()
    if not name.endswith(OSM_SUFFIXES):
        raise InputError(f"OSM file {str(p)!r}: unknown format (name must end in one of "
                         f"{', '.join(OSM_SUFFIXES)}); rename it or convert it with osmium-tool.")
    if p.stat().st_size == 0:
        raise InputError(f"OSM file {str(p)!r} is empty; download the extract again.")
    return p


def _osm_error(p: Path, e: Exception) -> InputError:
    return InputError(f"OSM file {str(p)!r} is truncated or corrupt ({e}); download or "
                      "export the extract again.")


def header_bbox(path: str | Path) -> tuple[float, float, float, float] | None:
    """The bbox (W, S, E, N) in the file header (``<bounds>`` in XML), or None."""
    p = check_osm_path(path)
    try:
        r = osmium.io.Reader(str(p), osmium.osm.NOTHING)
        try:
            box = r.header().box()
        finally:
            r.close()
    except RuntimeError as e:
        raise _osm_error(p, e) from None
    if not box.valid():
        return None
    bl, tr = box.bottom_left, box.top_right
    return (bl.lon, bl.lat, tr.lon, tr.lat)


def check_bbox(bbox: Any, what: str = "bbox") -> tuple[float, float, float, float]:
    """Parse and check a lon/lat box: a 'W,S,E,N' string or a 4-sequence."""
    try:
        if isinstance(bbox, str):
            vals = [float(v) for v in bbox.split(",")]
        else:
            vals = [float(v) for v in bbox]
    except (TypeError, ValueError):
        raise InputError(f"{what} {bbox!r}: expected four numbers W,S,E,N "
                         "(e.g. -0.114,51.511,-0.093,51.523).") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what} {bbox!r}: expected four finite numbers W,S,E,N.")
    w, s, e, n = vals
    if not (-180 <= w < e <= 180 and -90 <= s < n <= 90):
        raise InputError(f"{what} {bbox!r}: need -180 <= W < E <= 180 and -90 <= S < N <= 90 "
                         "(lon/lat degrees, west,south,east,north).")
    return (w, s, e, n)


def _tag_height(v: str | None) -> float | None:
    if v is None:
        return None
    m = _NUM.match(v)
    if not m:
        return None
    x = float(m.group(1).replace(",", "."))
    unit = (m.group(2) or "m").lower()
    if unit in ("ft", "feet", "'"):
        x *= 0.3048
    return x if x >= 0 else None


def _tag_float(v: str | None) -> float | None:
    if v is None:
        return None
    try:
        x = float(v.replace(",", ".").split(";")[0])
    except ValueError:
        return None
    return x if math.isfinite(x) and x >= 0 else None


def _tag_layer(v: str | None) -> int:
    if v is None:
        return 0
    try:
        x = round(float(v.split(";")[0]))
    except ValueError:
        return 0
    return max(-100, min(100, x))


def _oneway(tags) -> int:
    """+1 one-way along the way, -1 against it, 0 two-way."""
    ow = (tags.get("oneway") or "").strip().lower()
    if ow in _ONEWAY_FWD:
        return 1
    if ow in _ONEWAY_REV:
        return -1
    if ow in _ONEWAY_NO:
        return 0
    if tags.get("junction") in ("roundabout", "circular") or tags.get("highway") == "motorway":
        return 1
    return 0


class Collector:
    """Python-side accumulation of the few things pyosmium must hand over per object.

    With a ``sink`` (``sink.roads(col)`` / ``sink.buildings(col)``, ``sink.way_block`` /
    ``sink.building_block``) the road lists are handed over and emptied whenever they hold
    ``way_block`` incidences or more, and the building lists whenever they hold
    ``building_block`` buildings (at way and building boundaries); without one everything
    stays here."""

    def __init__(self, cfg: MapConfig, sink: Any = None):
        self.cfg = cfg
        self.highways = cfg.highways
        self.sink = sink
        self.n_ways = 0
        self.n_tunnel = 0
        self.n_bad_ways = 0
        self.extent: tuple[float, float, float, float] | None = None  # of roads handed over
        self.n_poly = 0
        self.n_bad_areas = 0
        self.clear_roads()
        self.clear_buildings()

    def clear_roads(self) -> None:
        self.w_id: list[int] = []
        self.w_hw: list[str] = []
        self.w_name: list[str | None] = []
        self.w_oneway: list[int] = []
        self.w_layer: list[int] = []
        self.w_visible: list[bool] = []
        # vertices in typed arrays (8 bytes a value; a list holds a 32-byte object per value)
        self.w_n = array("q")
        self.refs = array("q")
        self.lons = array("d")
        self.lats = array("d")

    def clear_buildings(self) -> None:
        # buildings: one record per ring
        self.b_osm_id: list[int] = []
        self.b_type: list[str] = []
        self.b_building: list[str] = []
        self.b_height: list[float | None] = []
        self.b_levels: list[float | None] = []
        self.r_area = array("q")  # building index (in these lists) of each ring
        self.r_poly = array("q")  # polygon index (global) of each ring
        self.r_n = array("q")
        self.r_lon = array("d")
        self.r_lat = array("d")

    def road_extent(self) -> tuple[float, float, float, float] | None:
        """(W, S, E, N) of every road vertex collected (handed over or not), or None."""
        boxes = [self.extent] if self.extent else []
        if self.lons:
            lo, la = np.asarray(self.lons), np.asarray(self.lats)
            boxes.append((float(lo.min()), float(la.min()), float(lo.max()), float(la.max())))
        if not boxes:
            return None
        return (min(b[0] for b in boxes), min(b[1] for b in boxes),
                max(b[2] for b in boxes), max(b[3] for b in boxes))

    def flush_roads(self) -> None:
        if self.sink is not None and self.w_id:
            self.extent = self.road_extent()
            self.sink.roads(self)
            self.clear_roads()

    def flush_buildings(self) -> None:
        if self.sink is not None and self.b_osm_id:
            self.sink.buildings(self)
            self.clear_buildings()

    def way(self, w) -> None:
        tags = w.tags
        hw = tags.get("highway")
        if hw not in self.highways or tags.get("area") == "yes":
            return
        refs, lons, lats = [], [], []
        for nd in w.nodes:
            if not nd.location.valid():
                self.n_bad_ways += 1
                return
            if refs and refs[-1] == nd.ref:  # repeated node
                continue
            refs.append(nd.ref)
            lons.append(nd.lon)
            lats.append(nd.lat)
        if len(refs) < 2:
            return
        ow = _oneway(tags)
        if ow == -1:
            refs.reverse()
            lons.reverse()
            lats.reverse()
        tunnel = tags.get("tunnel")
        covered = tags.get("covered")
        hidden = (tunnel is not None and tunnel != "no") or (
            covered == "yes" if not self.cfg.covered_any else covered not in (None, "no"))
        self.n_tunnel += hidden
        self.w_id.append(w.id)
        self.w_hw.append(hw)
        self.w_name.append(tags.get("name"))
        self.w_oneway.append(1 if ow else 0)
        self.w_layer.append(_tag_layer(tags.get("layer")))
        self.w_visible.append(not (hidden and self.cfg.exclude_tunnels))
        self.w_n.append(len(refs))
        self.refs.extend(refs)
        self.lons.extend(lons)
        self.lats.extend(lats)
        self.n_ways += 1
        if self.sink is not None and len(self.refs) >= self.sink.way_block:
            self.flush_roads()

    def area(self, a) -> None:
        tags = a.tags
        b = tags.get("building")
        if b is not None and b != "no":
            if b == "roof" and not self.cfg.building_roof:
                return
        elif self.cfg.building_parts and tags.get("building:part") not in (None, "no"):
            b = "part:" + tags.get("building:part")
        else:
            return
        k = len(self.b_osm_id)
        nrings = 0
        try:
            for outer in a.outer_rings():
                shell = [(n.lon, n.lat) for n in outer]
                if len(shell) < 4:  # degenerate shell: skip the polygon with its holes
                    continue
                rings = [shell] + [[(n.lon, n.lat) for n in r] for r in a.inner_rings(outer)]
                for pts in rings:
                    if len(pts) < 4:
                        continue
                    self.r_area.append(k)
                    self.r_poly.append(self.n_poly)
                    self.r_n.append(len(pts))
                    self.r_lon.extend(p[0] for p in pts)
                    self.r_lat.extend(p[1] for p in pts)
                    nrings += 1
                self.n_poly += 1
        except (osmium.InvalidLocationError, RuntimeError):  # a node missing from the file
            self.n_bad_areas += 1
            # drop rings already appended for this area
            while self.r_area and self.r_area[-1] == k:
                n = self.r_n.pop()
                self.r_area.pop()
                self.r_poly.pop()
                del self.r_lon[-n:]
                del self.r_lat[-n:]
            return
        if nrings == 0:
            return
        levels = _tag_float(tags.get("building:levels"))
        height = _tag_height(tags.get("height"))
        if height is None and levels is not None:
            height = levels * self.cfg.level_height_m
        self.b_osm_id.append(a.orig_id())
        self.b_type.append("way" if a.from_way() else "relation")
        self.b_building.append(b)
        self.b_height.append(height)
        self.b_levels.append(levels)
        if self.sink is not None and len(self.b_osm_id) >= self.sink.building_block:
            self.flush_buildings()


def read_file(p: Path, cfg: MapConfig, sink: Any = None, work: Path | None = None
              ) -> Collector:
    """One pass of pyosmium over the file: its road ways and building areas, collected (or
    handed to ``sink`` a block at a time, the last block included: :class:`Collector`).
    The node locations come from pyosmium's index of every node in memory, or with
    ``work`` (a scratch folder) from ``nodelocs.iterate``: the same objects with the same
    locations, an index of one block of ways in memory."""
    from osmium.filter import EntityFilter, KeyFilter

    col = Collector(cfg, sink)
    keys = ["building"] + (["building:part"] if cfg.building_parts else [])
    way_or_area = osmium.osm.WAY | osmium.osm.AREA
    try:
        filters = [EntityFilter(way_or_area),
                   KeyFilter("highway", *keys).enable_for(way_or_area)]
        if work is None:
            fp = osmium.FileProcessor(str(p)).with_locations().with_areas(KeyFilter(*keys))
            for f in filters:
                fp = fp.with_filter(f)
        else:
            fp = nodelocs.iterate(p, work, [KeyFilter(*keys)], filters)
        for obj in fp:
            if obj.is_area():
                col.area(obj)
            elif obj.is_way():
                col.way(obj)
    except RuntimeError as e:
        raise _osm_error(p, e) from None
    col.flush_roads()
    col.flush_buildings()
    if col.n_bad_ways or col.n_bad_areas:
        log.warning("%s: skipped %d road ways and %d building areas that refer to nodes missing "
                    "from the file", p, col.n_bad_ways, col.n_bad_areas)
    return col


# ---------------------------------------------------------------------------------------
# junctions (whole network) and segments
# ---------------------------------------------------------------------------------------

def vertex_layers(refs: np.ndarray, inc_layer: np.ndarray, is_end: np.ndarray) -> np.ndarray:
    """Layer of the vertex each incidence belongs to (see module docstring for the rule)."""
    vlayer = inc_layer.copy()
    df = pl.DataFrame({"ref": refs, "layer": inc_layer})
    multi = (df.group_by("ref").agg(pl.col("layer").n_unique().alias("k"))
             .filter(pl.col("k") > 1)["ref"].to_numpy())
    if multi.size == 0:
        return vlayer
    # rare case (nodes shared by ways on several layers): resolve them one node at a time
    idx = np.flatnonzero(np.isin(refs, multi))
    order = idx[np.argsort(refs[idx], kind="stable")]
    bounds = np.flatnonzero(np.diff(refs[order])) + 1
    for group in np.split(order, bounds):
        lay, end = inc_layer[group], is_end[group]
        inner = np.unique(lay[~end])
        if inner.size == 0:
            vlayer[group] = lay.min()
            continue
        for j in group[end]:
            own = inc_layer[j]
            if own in inner:
                continue
            d = np.abs(inner - own)
            vlayer[j] = inner[np.flatnonzero(d == d.min())[0]]
    return vlayer


def junction_vertices(refs: np.ndarray, inc_layer: np.ndarray, is_end: np.ndarray,
                      vis: np.ndarray, lon: np.ndarray, lat: np.ndarray, flags: bool = True):
    """Junction vertices (``ref``, ``vl``, ``degree``, ``vis``, ``lon``, ``lat``, ``layers``)
    among (node, way) incidences that hold every incidence of each of their nodes; the
    vertex layer of every incidence and (with ``flags``) whether it is at a junction."""
    vlayer = vertex_layers(refs, inc_layer, is_end)
    # vertex degree = number of segment ends (1 at a way end, 2 inside a way)
    vdf = pl.DataFrame({"ref": refs, "vl": vlayer, "ends": np.where(is_end, 1, 2),
                        "vis": vis, "lon": lon, "lat": lat, "wl": inc_layer.astype(np.int8)})
    verts = vdf.group_by(["ref", "vl"]).agg(
        pl.col("ends").sum().alias("degree"), pl.col("vis").any().alias("vis"),
        pl.col("lon").first(), pl.col("lat").first(),
        pl.col("wl").unique().sort().alias("layers"))
    junc = verts.filter((pl.col("degree") >= 3) & pl.col("vis"))
    if not flags:
        return junc, vlayer, None
    jkeys = vdf.join(junc.select("ref", "vl").with_columns(pl.lit(True).alias("j")),
                     on=["ref", "vl"], how="left", maintain_order="left")["j"].fill_null(False)
    return junc, vlayer, jkeys.to_numpy()


def incidence_arrays(col) -> tuple[np.ndarray, ...]:
    """(node, way layer, end flag, way visible, lon, lat) of every incidence of ``col``."""
    way_of, _, is_end = osmgeom.incidences(np.asarray(col.w_n, np.int64))
    return (np.asarray(col.refs, np.int64), np.asarray(col.w_layer, np.int64)[way_of], is_end,
            np.asarray(col.w_visible, bool)[way_of], np.asarray(col.lons, np.float64),
            np.asarray(col.lats, np.float64))


def map_box(p: Path, cfg: MapConfig, col: Collector, hdr, user_box):
    """The clip box of the map (module docstring of :func:`read_osm`); raises ``InputError``
    when the file has no roads of the selected classes or ``user_box`` misses its data."""
    if not col.n_ways:
        raise InputError(
            f"OSM file {str(p)!r} has no roads of the selected classes {list(cfg.road_classes)} "
            f"(highway={sorted(cfg.highways)}); pick another extract or add classes "
            "(e.g. `service`).")
    data_box = col.road_extent()
    if user_box is not None:
        ref = hdr or data_box
        if ref is not None and not boxes_overlap(user_box, ref):
            raise InputError(
                f"bbox {user_box} lies outside the data of {str(p)!r} (extent {tuple(round(v, 5) for v in ref)}); "
                "pass a bbox inside the extract.")
        box = user_box
        if hdr is not None:  # never clip beyond the data actually covered by the extract
            box = (max(box[0], hdr[0]), max(box[1], hdr[1]), min(box[2], hdr[2]), min(box[3], hdr[3]))
    elif hdr is not None:
        box = hdr
    else:
        log.warning("%s has no bbox in its header; clipping to the extent of its roads", p)
        box = data_box
    return box


def no_roads_error(p: Path, cfg: MapConfig, box) -> InputError:
    return InputError(
        f"OSM file {str(p)!r}: no roads of the selected classes {list(cfg.road_classes)} "
        f"inside the bbox {tuple(box)} (tunnels excluded); pass a bbox that contains roads, "
        "or add road classes (e.g. `service`).")


def no_buildings_error(p: Path, cfg: MapConfig, box) -> InputError:
    return InputError(
        f"OSM file {str(p)!r} has no buildings within {cfg.context_m} m of the bbox "
        f"{tuple(box)}: every gap bit would be 0. Use an extract with building footprints, "
        "or pass `allow_no_buildings` (map.allow_no_buildings) to accept this.")


def context_area(proj: LocalProjection, box, cfg: MapConfig):
    """The box grown by ``cfg.context_m`` (metric): junctions and buildings kept within it."""
    return shapely.buffer(bbox_polygon_metric(proj, box), cfg.context_m, join_style="mitre")


def junction_frame(junc: pl.DataFrame, proj: LocalProjection, context) -> pl.DataFrame:
    """The junctions table from junction vertices (``ref``, ``vl``, ``degree``, ``lon``,
    ``lat``, ``layers``): projected, those within ``context``, sorted by (node, layer)."""
    jx, jy = proj.to_metric(junc["lon"].to_numpy(), junc["lat"].to_numpy())
    jin = shapely.contains_xy(context, jx, jy)
    return pl.DataFrame({
        "osm_node_id": junc["ref"].to_numpy(), "layer": junc["vl"].to_numpy().astype(np.int8),
        "x_m": jx, "y_m": jy, "lon": junc["lon"].to_numpy(), "lat": junc["lat"].to_numpy(),
        "degree": junc["degree"].to_numpy().astype(np.int16),
        "layers": junc["layers"],
    }, schema=JUNCTION_SCHEMA).filter(pl.Series(jin)).sort("osm_node_id", "layer")


def map_info(p: Path, hdr, col: Collector) -> dict[str, Any]:
    return {
        "source": str(p), "header_bbox": list(hdr) if hdr else None,
        "road_ways": col.n_ways, "hidden_ways": col.n_tunnel,
        "skipped_ways": col.n_bad_ways, "skipped_areas": col.n_bad_areas,
        "attribution": ATTRIBUTION,
    }


def read_osm(path: str | Path, cfg: MapConfig | None = None, bbox: Any = None) -> MapData:
    """Roads, junctions and buildings of an OSM extract, clipped to ``bbox`` (or the header's),
    all in memory (the map stage, ``mapstream.ingest_stage``, writes the same tables with a
    bounded working set).

    A user ``bbox`` ('W,S,E,N' or a 4-sequence of lon/lat) is intersected with the header's
    (the extract holds no complete data outside it); with neither, the extent of the roads is
    used. Raises ``InputError`` for a missing, truncated or corrupt file, a bbox outside the data,
    an extract with no roads of the selected classes in the box, or one with no buildings
    (unless ``cfg.allow_no_buildings``).
    """
    cfg = cfg or MapConfig()
    p = check_osm_path(path)
    hdr = header_bbox(p)
    user_box = check_bbox(bbox) if bbox is not None else None
    col = read_file(p, cfg)
    box = map_box(p, cfg, col, hdr, user_box)
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    proj = LocalProjection(utm_crs(cx, cy))
    junc, vlayer, is_junc = junction_vertices(*incidence_arrays(col))
    roads = osmgeom.road_segments(col, vlayer, is_junc, box, proj)
    col.refs, col.lons, col.lats = array("q"), array("d"), array("d")  # done with
    if roads is None or roads.height == 0:
        raise no_roads_error(p, cfg, box)
    context = context_area(proj, box, cfg)
    junctions = junction_frame(junc, proj, context)
    buildings = osmgeom.building_frame(col, proj, context)
    col.r_lon, col.r_lat = array("d"), array("d")
    if buildings.height == 0 and not cfg.allow_no_buildings:
        raise no_buildings_error(p, cfg, box)
    md = MapData(crs=proj.name, bbox=tuple(float(v) for v in box), roads=roads,
                 junctions=junctions, buildings=buildings, info=map_info(p, hdr, col))
    log.info("read %s: %.2f km road in %d segments, %d junctions, %d buildings", p.name,
             md.road_km, roads.height, junctions.height, buildings.height)
    return md


def boxes_overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]
