"""Richer descriptors: ground-truth layers from the map beside the paper's 4-bit BSD.

Each layer gives every directed node a small integer (``bits`` wide) by a stated rule; the
extended descriptor of a node is the code ``bsd | layer_1 << 4 | layer_2 << (4 + bits_1) ...``
(:func:`layer_codes`). Layers are off by default: the paper's BSD alone is the default
descriptor everywhere; a layer is used only when a caller names it.

Layers
------
- ``road``: the class of the road the node lies on, 2 bits, from the OSM ``highway`` tag of
  its segment (``ROAD_CLASS``): 0 = residential, unclassified, living_street, service and
  anything else; 1 = tertiary (+ link); 2 = secondary (+ link); 3 = primary, trunk,
  motorway (+ links). A camera sees it as road width, lane count and markings.
- ``oneway``: 1 bit, the node's segment is one-way for cars (the map stage's ``oneway``
  column: OSM ``oneway=yes/1/-1/true`` and the roads the ingest treats as one-way). A camera
  sees one-way signs, lane arrows, and traffic and parked cars all facing one way.

- ``signals``, ``crossing``, ``tree``, ``shop`` (1 bit each), ``lanes`` and ``height``
  (2 bits each): street furniture, lane count and building height near the location, rules
  in :mod:`bsdpipe.stages.maplayers`.

Estimates of a layer are simulated like the BSD bits: each bit flipped independently with
probability ``1 - q`` (:func:`simulate_layer`), and the filter's emission is the product of
the BSD's confusion and the layer bits' (:func:`layer_table`). No classifier on rendered views
estimates these layers yet: their accuracy is the simulated q.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from bsdpipe.core.defaults import check_accuracy
from bsdpipe.core.errors import ConfigError, InputError, WarehouseError
from bsdpipe.stages.maplayers import MAP_LAYERS, map_layer
from bsdpipe.store import layout
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)

ROAD_CLASS: dict[str, int] = {
    "tertiary": 1, "tertiary_link": 1,
    "secondary": 2, "secondary_link": 2,
    "primary": 3, "primary_link": 3, "trunk": 3, "trunk_link": 3,
    "motorway": 3, "motorway_link": 3,
}  # every other highway value: 0
LAYERS: dict[str, int] = {"road": 2, "oneway": 1, **MAP_LAYERS}  # name -> bits


def road_class(version: Any, ga: GraphArrays) -> np.ndarray:
    """(N,) uint8 road class of every node (``ROAD_CLASS``; 0 for unknown segments)."""
    import polars as pl

    return _segment_layer(version, ga, lambda roads: roads.with_columns(
        pl.col("highway").replace_strict(ROAD_CLASS, default=0, return_dtype=pl.UInt8)
        .alias("value")), ["segment_id", "highway"])


def oneway(version: Any, ga: GraphArrays) -> np.ndarray:
    """(N,) uint8: 1 where the node's segment is one-way."""
    import polars as pl

    return _segment_layer(version, ga, lambda roads: roads.with_columns(
        (pl.col("oneway") != 0).cast(pl.UInt8).alias("value")), ["segment_id", "oneway"])


def _segment_layer(version: Any, ga: GraphArrays, rule, columns: list[str]) -> np.ndarray:
    """Per-node values of a per-segment rule (0 for locations without a known segment)."""
    import polars as pl

    lf = layout.graph_file(version.stage_path("graph"), "locations")
    rf = version.stage_path("map") / "roads.parquet"
    from bsdpipe.store import integrity

    integrity.check_read(lf, rf)
    for f in (lf, rf):
        if not f.is_file():
            raise WarehouseError(f"{f}: missing; the road layer needs a full build (map and "
                                 "graph stages), e.g. `bsdpipe build --city NAME`.")
    locs = pl.read_parquet(lf, columns=["location_id", "segment_id"]).sort("location_id")
    vals = rule(pl.read_parquet(rf, columns=columns)).select("segment_id", "value")
    j = locs.join(vals, on="segment_id", how="left")
    per_loc = np.zeros(ga.loc_xy.shape[0], np.uint8)
    per_loc[j["location_id"].to_numpy()] = j["value"].fill_null(0).to_numpy()
    return per_loc[ga.node_location]


def node_frame(version: Any):
    """The version's map, its graph nodes' x, y, grid heading and segment (indexed by node
    id) and its descriptor config."""
    from bsdpipe.core.config import Config
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.stages.graph import load_graph

    md = load_map(version.stage_path("map"))
    g = load_graph(version.stage_path("graph"))
    order = np.argsort(g.nodes["node_id"].to_numpy())
    x, y = (a[order] for a in g.node_xy())
    h = g.nodes["grid_heading_deg"].to_numpy()[order]
    seg = g.locations["segment_id"].to_numpy()[g.nodes["location_id"].to_numpy()[order]]
    cfg_d = (version.manifest().get("config") or {}).get("descriptors", {})
    return md, x, y, h, seg, Config.from_dict({"descriptors": cfg_d}).descriptors


def graded_bsd(version: Any, ga: GraphArrays) -> np.ndarray:
    """(N,) uint8 graded BSD of every node (``grades.grade_bsd``, with the version's
    descriptor config and layer rule), checked against the graph's BSDs: one clear error if
    the map and graph were rebuilt apart."""
    from bsdpipe.stages.grades import bsd_of_grades, grade_bsd

    t0 = time.perf_counter()
    md, x, y, h, seg, dcfg = node_frame(version)
    g = grade_bsd(x, y, h, md.junctions_xy(), md.building_geoms(), dcfg,
                  node_layer=md.roads["layer"].to_numpy()[seg],
                  junction_layers=md.junctions["layers"].to_list())
    if g.shape != ga.bsd.shape or not np.array_equal(bsd_of_grades(g), ga.bsd):
        bad = int(np.sum(bsd_of_grades(g) != ga.bsd)) if g.shape == ga.bsd.shape else g.size
        raise InputError(f"{version.path}: the map's graded BSDs disagree with the graph's "
                         f"BSDs at {bad} node(s); the map or graph was rebuilt apart: rebuild "
                         "the city.")
    log.info("graded BSDs of %d nodes: %.1f s", g.size, time.perf_counter() - t0)
    return g


def load_layers(version: Any, ga: GraphArrays, names: list[str]) -> list[tuple[str, np.ndarray,
                                                                                int]]:
    """[(name, values (N,), bits)] for the named layers."""
    out = []
    for n in names:
        if n not in LAYERS:
            raise ConfigError(f"descriptor layer {n!r} unknown; choose from {list(LAYERS)}.")
        if n == "road":
            vals = road_class(version, ga)
        elif n == "oneway":
            vals = oneway(version, ga)
        else:
            vals = map_layer(version, ga, n)
        out.append((n, vals, LAYERS[n]))
    return out


def layer_codes(bsd: np.ndarray, layers: list[tuple[str, np.ndarray, int]],
                base_bits: int = 4) -> np.ndarray:
    """Extended descriptor code per node: ``bsd | layer_1 << base_bits | ...`` (the BSD's
    field 4 bits, or the 8 of a graded BSD)."""
    code = np.asarray(bsd, dtype=np.int64).copy()
    shift = base_bits
    for name, v, bits in layers:
        v = np.asarray(v, dtype=np.int64)
        if v.shape != code.shape:
            raise InputError(f"layer {name}: {v.size} values for {code.size} nodes.")
        if v.size and (v.min() < 0 or v.max() >= 1 << bits):
            raise InputError(f"layer {name}: values outside 0..{(1 << bits) - 1}.")
        code |= v << shift
        shift += bits
    return code


def bit_table(bits: int, q: float) -> np.ndarray:
    """(2^bits, 2^bits) P(estimate | true) with every bit right with probability q."""
    check_accuracy(q, "layer accuracy q")
    k = 1 << bits
    t = np.arange(k)[:, None]
    e = np.arange(k)[None, :]
    diff = np.zeros((k, k), np.int64)
    for b in range(bits):
        diff += ((t >> b) & 1) != ((e >> b) & 1)
    return (q ** (bits - diff)) * ((1 - q) ** diff)


def layer_table(bsd_table: np.ndarray, layers: list[tuple[str, np.ndarray, int]],
                q_layer: float) -> np.ndarray:
    """(K, K) ``P(estimate | true)`` of the extended code: the BSD's (16, 16) confusion
    (``ObservationModel.likelihood_table()``) x the layer bits'."""
    table = np.asarray(bsd_table, dtype=np.float64)
    for _, _, bits in layers:
        table = np.kron(bit_table(bits, q_layer), table)
    return table


def simulate_layer(values: np.ndarray, bits: int, q: float, rng: np.random.Generator
                   ) -> np.ndarray:
    """Flip each bit of ``values`` independently with probability ``1 - q``."""
    v = np.asarray(values, dtype=np.int64)
    flips = np.zeros(v.shape, np.int64)
    for b in range(bits):
        flips |= (rng.random(v.shape) < 1 - q).astype(np.int64) << b
    return v ^ flips


def layer_share(values: np.ndarray, bits: int) -> dict[str, float]:
    """Share of the nodes in each value of a layer."""
    c = np.bincount(np.asarray(values, np.int64), minlength=1 << bits)
    return {str(i): round(float(x) / max(c.sum(), 1), 4) for i, x in enumerate(c)}
