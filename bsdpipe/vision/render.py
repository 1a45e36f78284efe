"""Street-view panoramas rendered from the map (no street-view service is reachable here).

The world is built once per city (``scene.prepare_scene``): building footprints extruded to
their height (``height``, else ``building:levels`` x level height + 1 m, else a seeded
lognormal number of levels) with facade colours, windows, materials and roofs, the ground
(``ground`` tiles painted from ``roads.ground_shapes``: carriageways by class and ``lanes``,
kerbs, footways, markings, open ground), street props (``props``: parked cars and vans,
street and map trees, signal poles, pedestrians) and a small share of map errors (map
buildings left out of the world, unmapped buildings added).

A panorama (``render_panorama``) or the four views of a capture (``render_views``) are cast
per image column by the compiled kernel of ``shade`` / ``kernels``; a capture's light, sky,
haze, camera jitter and image degradations are its ``look.Look``. Everything is seeded:
``(render.seed, node_id)`` fixes one panorama, bytes included.

``render_city`` writes JPEGs + ``manifest.csv`` (the ingest format), so rendered panoramas go
through exactly the same ingest as real ones. The manifest reports the node's position and
heading (what a capture system would record); the image is taken from the noisy pose."""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError, SchemaError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import RenderConfig, to_dict
from bsdpipe.vision.ground import spatial_order
from bsdpipe.vision.look import jpeg_quality
from bsdpipe.vision.panorama import cv_threads
from bsdpipe.vision.scene import Scene, map_features, prepare_scene
from bsdpipe.vision.shade import cast_columns, render_panorama, render_views

__all__ = ["cast_columns", "choose_nodes", "prepare_scene", "render_city", "render_folder",
           "render_panorama", "render_stage", "render_views"]


# ---------------------------------------------------------------------------------------
# city rendering -> JPEGs + manifest (the ingest format)
# ---------------------------------------------------------------------------------------

MANIFEST_COLUMNS = ("pano_id", "file", "lat", "lon", "yaw_deg", "heading_deg", "node_id",
                    "true_bsd")


def choose_nodes(graph: Any, n: int | None, seed: int, per_location: bool = True) -> np.ndarray:
    """Node ids to render: one node (random direction) per location, all or a seeded sample
    of ``n`` locations; ``per_location=False`` samples nodes instead."""
    nodes = graph.nodes
    rng = np.random.default_rng([seed, 104729])
    nid = nodes["node_id"].to_numpy().astype(np.int64)
    if per_location:
        loc = nodes["location_id"].to_numpy().astype(np.int64)
        perm = rng.permutation(len(nid))
        _, first = np.unique(loc[perm], return_index=True)  # a random node of each location
        cand = np.sort(nid[perm[first]])
    else:
        cand = np.sort(nid)
    if n is not None and n < len(cand):
        cand = np.sort(rng.choice(cand, size=n, replace=False))
    return cand


def render_city(mapdata: Any, graph: Any, out_dir: str | Path, cfg: RenderConfig | None = None,
                node_ids: Sequence[int] | None = None, n: int | None = None,
                workers: int = 2, scene: Scene | None = None, atomic: bool = True,
                features: Any = None) -> dict[str, Any]:
    """Render panoramas at graph nodes into ``out_dir`` (JPEGs + manifest.csv + render.json).

    Returns counts and timing (panoramas/s of render + encode). With ``atomic`` the folder is
    written into a temporary sibling and renamed into place when complete; without, ``out_dir``
    is written directly (it is then already a temporary folder, e.g. a warehouse stage)."""
    cfg = cfg or RenderConfig()
    import os
    import shutil

    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    if scene is None:
        scene = prepare_scene(mapdata, cfg, features)
    t_scene = time.perf_counter() - t0
    nodes = graph.nodes
    locs = graph.locations
    for col in ("node_id", "location_id", "heading_deg", "grid_heading_deg"):
        if col not in nodes.columns:
            raise SchemaError(f"render: graph nodes lack column {col!r}.")
    if node_ids is None:
        node_ids = choose_nodes(graph, n, cfg.seed)
    node_ids = np.asarray(node_ids, np.int64)
    nd = nodes.join(pl.DataFrame({"node_id": node_ids}).with_columns(
        pl.col("node_id").cast(nodes["node_id"].dtype)), on="node_id", how="semi").sort("node_id")
    if nd.height != len(np.unique(node_ids)):
        raise InputError(f"render: {len(np.unique(node_ids)) - nd.height} requested node id(s) "
                         "are not in the graph.")
    nd = nd.join(locs.select("location_id", "lon", "lat", "x_m", "y_m"), on="location_id", how="left")
    if nd["x_m"].null_count():
        raise InputError("render: some nodes have no metric position (capture graph?); "
                         "rendering needs x_m / y_m.")
    nid = nd["node_id"].to_numpy().astype(np.int64)
    head = nd["heading_deg"].to_numpy().astype(np.float64)
    ghead = nd["grid_heading_deg"].to_numpy().astype(np.float64)
    x = nd["x_m"].to_numpy()
    y = nd["y_m"].to_numpy()
    lon = nd["lon"].to_numpy()
    lat = nd["lat"].to_numpy()
    bsd = nd["bsd"].to_numpy() if "bsd" in nd.columns else np.full(len(nid), -1)

    tmp = out_dir.parent / f".tmp-{out_dir.name}-{os.getpid()}" if atomic else out_dir
    if atomic and tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True, exist_ok=not atomic)

    def one(i: int) -> str:
        r = np.random.default_rng([cfg.seed, int(nid[i]), 17])
        px = x[i] + r.normal(0, cfg.position_noise_m)
        py = y[i] + r.normal(0, cfg.position_noise_m)
        yaw_noise = r.normal(0, cfg.heading_noise_deg)
        img = render_panorama(scene, px, py, ghead[i] + yaw_noise, cfg, seed=int(nid[i]))
        name = f"n{int(nid[i]):07d}.jpg"
        q = jpeg_quality(cfg, int(nid[i]))
        _, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        (tmp / name).write_bytes(buf.tobytes())
        return name

    prog = Progress(len(nid), "render panoramas")
    t1 = time.perf_counter()
    try:
        with cv_threads(1), ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
            names = [""] * len(nid)
            # rendered in spatial order (the ground tiles of one serve the next); the
            # manifest keeps node order
            order = spatial_order(x, y)
            for i, name in zip(order, ex.map(one, order)):
                names[i] = name
                prog.update()
    except BaseException:
        if atomic:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        prog.close()
    t_render = time.perf_counter() - t1
    with open(tmp / "manifest.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(MANIFEST_COLUMNS)
        for i, name in enumerate(names):
            w.writerow([f"n{int(nid[i]):07d}", name, f"{lat[i]:.8f}", f"{lon[i]:.8f}",
                        f"{head[i]:.4f}", f"{head[i]:.4f}", int(nid[i]), int(bsd[i])])
    info = {
        "panoramas": len(names), "size": [cfg.width, cfg.height],
        "scene_seconds": round(t_scene, 3), "render_seconds": round(t_render, 3),
        "panoramas_per_s": round(len(names) / t_render, 2) if t_render > 0 else None,
        "scene": scene.counts, "config": to_dict(cfg),
        "credit": "map data (c) OpenStreetMap contributors, ODbL 1.0",
    }
    (tmp / "render.json").write_text(json.dumps(info, indent=2))
    if not atomic:
        info["out_dir"] = str(out_dir)
        return info
    old = None
    if out_dir.exists():
        old = out_dir.parent / f".old-{out_dir.name}-{os.getpid()}"
        os.rename(out_dir, old)
    os.rename(tmp, out_dir)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    info["out_dir"] = str(out_dir)
    return info


def render_folder(version: Any, name: str) -> Path:
    """Where the render set ``name`` of ``version`` is: ``<city>/renders/<version>/<name>/``
    beside the versions (a published version is never written after publishing), or the
    ``renders/<name>`` stage inside the version (older renders)."""
    beside = Path(version.path).parent / "renders" / version.name / name
    inside = Path(version.path) / "renders" / name
    return inside if inside.is_dir() and not beside.is_dir() else beside


def render_stage(version: Any, cfg: RenderConfig, name: str = "default", n: int | None = None,
                 workers: int = 2) -> dict[str, Any]:
    """Render panoramas of a city version into ``<city>/renders/<version>/<name>/`` (atomic:
    written beside and renamed into place; a set of that name is replaced)."""
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.stages.graph import load_graph

    if not all(c.isalnum() or c in "-_" for c in name) or not name:
        raise InputError(f"render set name {name!r}: use letters, digits, '-' or '_'.")
    version.require("map", "graph")
    mapdata = load_map(version.stage_path("map"))
    graph = load_graph(version.stage_path("graph"))
    folder = Path(version.path).parent / "renders" / version.name / name
    folder.parent.mkdir(parents=True, exist_ok=True)
    res = render_city(mapdata, graph, folder, cfg, n=n, workers=workers, atomic=True,
                      features=map_features(mapdata))
    out = {k: v for k, v in res.items() if k not in ("out_dir", "config")}
    out["config"] = res["config"]
    out["folder"] = str(folder)
    return out
