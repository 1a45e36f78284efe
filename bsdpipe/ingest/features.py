"""Street furniture and road attributes from an OSM file, for the map layers beside the BSD.

:func:`read_features` reads, in one pass over the file (pyosmium, node locations kept):

- ``points`` (lon, lat, kind) with kind one of
  ``signals`` (``highway=traffic_signals`` nodes),
  ``crossing`` (``highway=crossing`` nodes and nodes with any ``crossing=*`` that are not
  railway crossings),
  ``tree`` (``natural=tree`` nodes),
  ``shop`` (nodes with any ``shop=*``);
- ``lines`` (kind, list of lon/lat arrays): ``tree`` for ``natural=tree_row`` ways,
  ``crossing`` for ``footway=crossing`` ways;
- ``areas`` (kind ``shop``, lon/lat rings): closed ways with ``shop=*`` or a retail building
  (``building=retail|commercial|supermarket|kiosk``): shop fronts on the ground floor;
- ``lanes`` per way id: the ``lanes`` tag as an integer (the sum of ``lanes:forward`` and
  ``lanes:backward`` when only those are given); ways without either are absent;
- ``open_areas``: open ground a camera sees beside the road instead of a frontage (WKB
  multipolygons, lon/lat, from closed ways and multipolygon relations, assembled by pyosmium):
  the tags of ``OPEN_SPACE`` (parks, pitches, playgrounds, gardens, golf courses, grass,
  meadows, woods, cemeteries, allotments, water, beaches, wetland, surface car parks).

The layer rules (which of these lies near a location) are in ``bsdpipe.stages.maplayers``.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import osmium

from bsdpipe.core.errors import InputError

log = logging.getLogger(__name__)

RETAIL_BUILDINGS = frozenset({"retail", "commercial", "supermarket", "kiosk"})
#: key -> values of an area that is open ground (no frontage) seen from the street
OPEN_SPACE: dict[str, frozenset[str]] = {
    "leisure": frozenset({"park", "pitch", "playground", "garden", "golf_course", "common",
                          "nature_reserve", "recreation_ground", "dog_park"}),
    "landuse": frozenset({"grass", "meadow", "forest", "cemetery", "recreation_ground",
                          "village_green", "allotments"}),
    "natural": frozenset({"wood", "scrub", "water", "grassland", "heath", "beach", "wetland"}),
    "amenity": frozenset({"parking", "grave_yard"}),
}
_INT = re.compile(r"^\s*(\d+)")


@dataclass
class Features:
    point_lon: list[float] = field(default_factory=list)
    point_lat: list[float] = field(default_factory=list)
    point_kind: list[str] = field(default_factory=list)
    lines: list[tuple[str, np.ndarray]] = field(default_factory=list)  # kind, (n, 2) lon/lat
    areas: list[tuple[str, np.ndarray]] = field(default_factory=list)
    lanes: dict[int, int] = field(default_factory=dict)  # way id -> lanes
    open_areas: list[bytes] = field(default_factory=list)  # WKB multipolygons, lon/lat

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for k in self.point_kind:
            out[f"node:{k}"] = out.get(f"node:{k}", 0) + 1
        for k, _ in self.lines:
            out[f"line:{k}"] = out.get(f"line:{k}", 0) + 1
        for k, _ in self.areas:
            out[f"area:{k}"] = out.get(f"area:{k}", 0) + 1
        out["ways_with_lanes"] = len(self.lanes)
        out["area:open"] = len(self.open_areas)
        return out


def parse_lanes(tags) -> int | None:
    """Lane count of a way's tags (``lanes``, else ``lanes:forward`` + ``lanes:backward``)."""
    m = _INT.match(tags.get("lanes") or "")
    if m:
        return int(m.group(1))
    fw = _INT.match(tags.get("lanes:forward") or "")
    bw = _INT.match(tags.get("lanes:backward") or "")
    if fw or bw:
        return (int(fw.group(1)) if fw else 0) + (int(bw.group(1)) if bw else 0)
    return None


def _point_kind(tags) -> str | None:
    hw = tags.get("highway")
    if hw == "traffic_signals":
        return "signals"
    if hw == "crossing" or ("crossing" in tags and "railway" not in tags):
        return "crossing"
    if tags.get("natural") == "tree":
        return "tree"
    if "shop" in tags:
        return "shop"
    return None


def is_open_space(tags) -> bool:
    """Whether an area's tags are open ground (``OPEN_SPACE``); a building never is."""
    if "building" in tags:
        return False
    return any(tags.get(k) in vals for k, vals in OPEN_SPACE.items())


def _coords(w) -> np.ndarray | None:
    out = []
    for nd in w.nodes:
        if not nd.location.valid():
            return None
        out.append((nd.location.lon, nd.location.lat))
    return np.asarray(out, np.float64)


def read_features(path: str | Path) -> Features:
    """Every feature of the module docstring from the OSM file at ``path``."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: the OSM file the map was built from is missing; the map layers "
                         "(signals, crossing, tree, shop, lanes) read it again. Restore it or "
                         "rebuild the city from a file that exists.")
    f = Features()
    wkb = osmium.geom.WKBFactory()
    try:
        for obj in osmium.FileProcessor(str(p)).with_areas():
            tags = obj.tags
            if obj.is_area():
                if is_open_space(tags):
                    try:
                        f.open_areas.append(bytes.fromhex(wkb.create_multipolygon(obj)))
                    except RuntimeError:  # a broken ring: pyosmium cannot assemble it
                        continue
            elif obj.is_node():
                k = _point_kind(tags)
                if k is not None and obj.location.valid():
                    f.point_lon.append(obj.location.lon)
                    f.point_lat.append(obj.location.lat)
                    f.point_kind.append(k)
            elif obj.is_way():
                if "highway" in tags:
                    n = parse_lanes(tags)
                    if n is not None:
                        f.lanes[int(obj.id)] = n
                kind = ("tree" if tags.get("natural") == "tree_row" else
                        "crossing" if tags.get("footway") == "crossing" else None)
                shop = "shop" in tags or tags.get("building") in RETAIL_BUILDINGS
                if kind is None and not shop:
                    continue
                xy = _coords(obj)
                if xy is None or len(xy) < 2:
                    continue
                if kind is not None:
                    f.lines.append((kind, xy))
                if shop:
                    closed = len(xy) >= 4 and obj.nodes[0].ref == obj.nodes[-1].ref
                    (f.areas if closed else f.lines).append(("shop", xy))
    except RuntimeError as e:
        raise InputError(f"{p}: not a readable OSM file ({e}).") from None
    log.info("%s: map-layer features %s", p, f.counts())
    return f
