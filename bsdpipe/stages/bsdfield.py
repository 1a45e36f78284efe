"""The map's BSD field along every directed edge, at a forward filter's sub-node resolution.

A capture between two map locations sees what is at its own position, which equals the BSD
of the nearest node only about three times in four. This stage computes the ground-truth
BSD at every sub-position of :class:`bsdpipe.localise.beyond.edge.EdgeFilter`'s state layout: directed edge
``u -> v`` (CSR order) cut into ``m = max(1, round(len / bin_m))`` positions ``k * len / m``
(k = 0..m-1) from ``u``'s location along the straight line to ``v``'s, looking along the road
of the nearest of the two nodes (its grid heading, as an off-location capture does), with
the build's own junctions, buildings and descriptor config (``bsdpipe.stages.descriptors``).

Published versions are immutable, so the field is not written into the version: it is a
derived artifact of the city, ``artifacts/derived/bsdfield-bin-<bin_m>-<build digest>/``
(``field.parquet``: edge index, src, dst, k, x_m, y_m, grid_heading_deg, bsd; ``field.json``),
computed once per build and resolution and written atomically (``bsdpipe.store.artifacts``).
A ``bsdfield/bin-<bin_m>`` stage inside a version (older builds) is still read. ``load_field``
checks that the stored layout is the filter's.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import numpy as np

from bsdpipe.core.credit import OSM_ATTRIBUTION
from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store import parquet_meta
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)


def positions(ga: GraphArrays, bin_m: float) -> dict[str, np.ndarray]:
    """EdgeFilter's sub-positions: edge, k, nearest node, x, y (metric), per state."""
    if not bin_m > 0:
        raise InputError(f"BSD field: bin_m must be > 0, got {bin_m}.")
    if ga.loc_xy is None or not np.isfinite(ga.loc_xy).all():
        raise InputError("BSD field: the graph's locations have no positions (x_m / y_m); the "
                         "field needs a map (an OSM build).")
    src, dst, loc = ga.src.astype(np.int64), ga.dst.astype(np.int64), ga.node_location
    a, b = ga.loc_xy[loc[src]], ga.loc_xy[loc[dst]]
    elen = np.hypot(*(b - a).T)
    m = np.maximum(1, np.rint(elen / bin_m)).astype(np.int64)
    ptr = np.concatenate([[0], np.cumsum(m)])
    edge = np.repeat(np.arange(ga.n_edges, dtype=np.int64), m)
    k = np.arange(int(ptr[-1]), dtype=np.int64) - ptr[edge]
    t = k / m[edge]
    xy = a[edge] + t[:, None] * (b[edge] - a[edge])
    near = np.where(2 * k < m[edge], src[edge], dst[edge])
    return {"edge": edge, "k": k, "node": near, "x": xy[:, 0], "y": xy[:, 1],
            "src": src[edge], "dst": dst[edge]}


def compute_field(ga: GraphArrays, grid_heading: np.ndarray, junctions_xy: np.ndarray,
                  buildings: Any, descriptor_cfg: Any, bin_m: float) -> dict[str, np.ndarray]:
    """Positions (see :func:`positions`) with their grid heading and ground-truth BSD."""
    from bsdpipe.stages.descriptors import compute_bsd

    p = positions(ga, bin_m)
    gh = np.asarray(grid_heading, dtype=np.float64)[p["node"]]
    p["grid_heading"] = gh
    p["bsd"] = np.asarray(compute_bsd(p["x"], p["y"], gh, junctions_xy, buildings,
                                      descriptor_cfg), dtype=np.uint8)
    return p


def map_inputs(version: Any) -> tuple[np.ndarray, Any, np.ndarray, Any]:
    """(junctions_xy, buildings, node grid headings, descriptor config) of a version."""
    from bsdpipe.core.config import Config
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.stages.graph import load_graph

    md = load_map(version.stage_path("map"))
    g = load_graph(version.stage_path("graph"))
    gh = g.nodes.sort("node_id")["grid_heading_deg"].to_numpy().astype(np.float64)
    cfg_d = (version.manifest().get("config") or {})
    try:
        dcfg = Config.from_dict({"descriptors": cfg_d.get("descriptors", {})}).descriptors
    except Exception:  # noqa: BLE001 - an older manifest: the defaults are the paper's
        dcfg = None
    return md.junctions_xy(), md.building_geoms(), gh, dcfg


def stage_name(bin_m: float) -> str:
    """The stage name of the field inside a version (older builds)."""
    return f"bsdfield/bin-{bin_m:g}"


def artifact_name(version: Any, bin_m: float) -> str:
    """The derived artifact's name: one per build digest and resolution."""
    digest = (version.manifest().get("build_digest") or version.name)[:16]
    return f"bsdfield-bin-{bin_m:g}-{digest}"


def field_stage(version: Any, bin_m: float = 2.5) -> Any:
    """The folder holding ``field.parquet`` of ``version`` at ``bin_m``: a stage of an older
    build, or the derived artifact (computed and written when absent; the version itself is
    never written)."""
    import polars as pl

    from bsdpipe.store.artifacts import Artifacts
    from bsdpipe.store.graph_io import load_graph_arrays

    if version.has_stage(stage_name(bin_m)):
        return version.stage_path(stage_name(bin_m))
    area, name = Artifacts.of(version), artifact_name(version, bin_m)
    if area.exists("derived", name):
        return area.path("derived", name)
    version.require("graph", "map")
    ga = load_graph_arrays(version)
    jxy, bld, gh, dcfg = map_inputs(version)
    f = compute_field(ga, gh, jxy, bld, dcfg, bin_m)
    same = float(np.mean(f["bsd"] == ga.bsd[f["node"]]))
    info = {"bin_m": bin_m, "positions": int(f["bsd"].size), "edges": ga.n_edges,
            "equals_nearest_node": round(same, 4), "attribution": OSM_ATTRIBUTION}

    with area.write("derived", name, version, inputs={"bin_m": bin_m}, info=info) as tmp:
        frame = pl.DataFrame({"edge": f["edge"].astype(np.int32), "src": f["src"].astype(np.int32),
                              "dst": f["dst"].astype(np.int32), "k": f["k"].astype(np.int32),
                              "x_m": f["x"], "y_m": f["y"], "grid_heading_deg": f["grid_heading"],
                              "bsd": f["bsd"]})
        parquet_meta.write_polars(frame, tmp / "field.parquet", "bsdfield/field",
                                  extra={"bin_m": bin_m})
        (tmp / "field.json").write_text(json.dumps(info, indent=2))
    log.info("BSD field: %d positions at %.1f m, %.1f%% equal to the nearest node's BSD",
             f["bsd"].size, bin_m, 100 * same)
    return area.path("derived", name)


def load_field(version: Any, ga: GraphArrays, bin_m: float = 2.5) -> np.ndarray:
    """(S,) BSD per EdgeFilter state of ``ga`` at ``bin_m`` (computing the stage if absent)."""
    import polars as pl

    path = field_stage(version, bin_m) / "field.parquet"
    t = pl.read_parquet(path, columns=["edge", "k", "bsd"])
    p = positions(ga, bin_m)
    if t.height != p["edge"].size or not (np.array_equal(t["edge"].to_numpy(), p["edge"])
                                          and np.array_equal(t["k"].to_numpy(), p["k"])):
        raise WarehouseError(f"{path}: the stored BSD field does not match the graph's edge "
                             "layout; remove it (bsdpipe artifacts) and evaluate again to "
                             "recompute it.")
    return t["bsd"].to_numpy().astype(np.uint8)
