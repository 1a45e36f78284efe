"""Rendered view sets: the four F/B/L/R crops of each capture rendered directly into a
panorama-set artifact, skipping the equirectangular JPEG and its ingest.

A capture's views are rendered at the crop's own resolution whatever its field of view
(``shade.render_views``): a 90 x 40 deg ``horizon`` crop of 227 px has 5.7 rows per degree,
where a 1024 x 512 panorama has 2.8. The artifact is the one ``ingest-panoramas`` writes
(``artifacts/panoramas/<set>/``: ``index.parquet``, ``crops.parquet`` of encoded crops,
``rejects.parquet``), so ``train --set`` and ``classify --set`` read it unchanged; the index
row of a capture has ``path`` ``rendered:<node_id>``, snap distance 0 and ``width`` /
``height`` the crop size. ``artifact.json`` records the render config and the crop geometry.

A capture is rendered from the node's noisy pose (``position_noise_m`` / ``heading_noise_deg``,
the same draws as ``render_city``) and its crops are cut relative to the node's heading.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import VIEWS, CropConfig, RenderConfig, to_dict
from bsdpipe.store import parquet_meta
from bsdpipe.store.artifacts import Artifacts
from bsdpipe.vision.ground import spatial_order
from bsdpipe.vision.look import jpeg_quality
from bsdpipe.vision.panorama import (
    CROPS_SCHEMA,
    INDEX_SCHEMA,
    REJECTS_SCHEMA,
    cv_threads,
    set_key,
)
from bsdpipe.vision.render import choose_nodes
from bsdpipe.vision.scene import map_features, prepare_scene
from bsdpipe.vision.shade import render_views


def encode_views(views: np.ndarray, quality: int, encoding: str = "jpeg") -> list[bytes]:
    out = []
    for v in views:
        bgr = np.ascontiguousarray(v[..., ::-1])
        if encoding == "jpeg":
            ok, b = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        else:
            ok, b = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:  # pragma: no cover - OpenCV failure on a valid array
            raise RuntimeError("OpenCV failed to encode a view")
        out.append(b.tobytes())
    return out


def version_scene(version: Any, cfg: RenderConfig) -> Any:
    """The renderable scene of a city version (its map and the map's OSM features)."""
    from bsdpipe.ingest.mapdata import load_map

    version.require("map")
    mapdata = load_map(version.stage_path("map"))
    return prepare_scene(mapdata, cfg, map_features(mapdata))


def render_captures(scene: Any, x: np.ndarray, y: np.ndarray, grid_heading_deg: np.ndarray,
                    cfg: RenderConfig, crop: CropConfig, seeds: np.ndarray,
                    workers: int = 2) -> np.ndarray:
    """The four views of many captures: (N, 4, S, S, 3) uint8 RGB (F, B, L, R), capture i
    at (x[i], y[i]) looking along grid heading ``grid_heading_deg[i]`` with look seed
    ``seeds[i]`` (the same inputs give the same pixels, whatever ``workers``). Captures are
    rendered in spatial order (tile reuse); the result keeps the input order."""
    n = len(x)
    out = np.empty((n, 4, crop.size, crop.size, 3), np.uint8)
    order = spatial_order(np.asarray(x, np.float64), np.asarray(y, np.float64))

    def one(i: int) -> None:
        out[i] = render_views(scene, float(x[i]), float(y[i]), float(grid_heading_deg[i]),
                              cfg, crop, seed=int(seeds[i]))

    with cv_threads(1), ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
        list(ex.map(one, order))
    return out


def render_view_set(version: Any, cfg: RenderConfig, crop: CropConfig, name: str,
                    n: int | None = None, workers: int = 2, batch: int = 128) -> dict[str, Any]:
    """Render the views of ``n`` seeded locations (all when None) of a city version into the
    panorama set ``name`` (an artifact of the city). Returns counts and timing."""
    from bsdpipe.stages.graph import load_graph

    if not name or not all(c.isalnum() or c in "-_" for c in name):
        raise InputError(f"view set name {name!r}: use letters, digits, '-' or '_'.")
    version.require("map", "graph")
    t0 = time.perf_counter()
    scene = version_scene(version, cfg)
    graph = load_graph(version.stage_path("graph"))
    t_scene = time.perf_counter() - t0
    node_ids = choose_nodes(graph, n, cfg.seed)
    nd = (graph.nodes.filter(pl.col("node_id").is_in(node_ids.tolist()))
          .join(graph.locations.select("location_id", "lon", "lat", "x_m", "y_m"),
                on="location_id", how="left").sort("node_id"))
    if nd["x_m"].null_count():
        raise InputError("render: some nodes have no metric position (capture graph?); "
                         "rendering needs x_m / y_m.")
    nid = nd["node_id"].to_numpy().astype(np.int64)
    loc = nd["location_id"].to_numpy().astype(np.int64)
    head = nd["heading_deg"].to_numpy().astype(np.float64)
    ghead = nd["grid_heading_deg"].to_numpy().astype(np.float64)
    x, y = nd["x_m"].to_numpy(), nd["y_m"].to_numpy()
    lon, lat = nd["lon"].to_numpy(), nd["lat"].to_numpy()
    # rendered (and stored) in spatial order: the ground tiles of one capture serve the next
    order = spatial_order(x, y)
    nid, loc, head, ghead = nid[order], loc[order], head[order], ghead[order]
    x, y, lon, lat = x[order], y[order], lon[order], lat[order]

    def one(i: int) -> list[bytes]:
        r = np.random.default_rng([cfg.seed, int(nid[i]), 17])
        px = x[i] + r.normal(0, cfg.position_noise_m)
        py = y[i] + r.normal(0, cfg.position_noise_m)
        yaw_noise = r.normal(0, cfg.heading_noise_deg)
        s = int(nid[i])
        views = render_views(scene, px, py, ghead[i] + yaw_noise, cfg, crop, seed=s)
        return encode_views(views, min(jpeg_quality(cfg, s), crop.jpeg_quality), crop.encoding)

    info: dict[str, Any] = {}
    area = Artifacts.of(version)
    made = {"rendered": {"render": to_dict(cfg), "crop": to_dict(crop)}}
    prog = Progress(len(nid), "render views")
    t1 = time.perf_counter()
    with cv_threads(1), area.write("panoramas", set_key(name), version, made, info) as tmp:
        src = {"source": "rendered views", "name": name}
        m = version.manifest()
        writer = pq.ParquetWriter(tmp / "crops.parquet", parquet_meta.with_file_metadata(
            CROPS_SCHEMA, tmp, "panoramas/crops", source=src, manifest=m), compression="none")
        try:
            with ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
                for b0 in range(0, len(nid), batch):
                    idx = range(b0, min(b0 + batch, len(nid)))
                    blobs = list(ex.map(one, idx))
                    pid = [f"n{int(nid[i]):07d}" for i in idx]
                    writer.write_table(pa.table(
                        [pa.array([p for p in pid for _ in VIEWS], pa.string()),
                         pa.array([int(nid[i]) for i in idx for _ in VIEWS], pa.int32()),
                         pa.array([v for _ in idx for v in range(len(VIEWS))], pa.int8()),
                         pa.array([b for bl in blobs for b in bl], pa.binary())],
                        schema=CROPS_SCHEMA))
                    prog.update(len(idx))
        finally:
            writer.close()
            prog.close()
        t_render = time.perf_counter() - t1
        k = len(nid)
        index = {
            "pano_id": [f"n{int(i):07d}" for i in nid], "path": [f"rendered:{int(i)}" for i in nid],
            "lon": lon, "lat": lat, "yaw_deg": head, "heading_deg": head,
            "node_id": nid.astype(np.int32), "location_id": loc.astype(np.int32),
            "snap_m": np.zeros(k), "heading_diff_deg": np.zeros(k),
            "width": np.full(k, crop.size, np.int32), "height": np.full(k, crop.size, np.int32)}
        parquet_meta.write_table(pa.table({c: pa.array(v, INDEX_SCHEMA.field(c).type)
                                           for c, v in index.items()}, schema=INDEX_SCHEMA),
                                 tmp / "index.parquet", "panoramas/index", source=src, manifest=m,
                                 compression="snappy")
        parquet_meta.write_table(pa.table([pa.array([], pa.string())] * 3, schema=REJECTS_SCHEMA),
                                 tmp / "rejects.parquet", "panoramas/rejects", source=src,
                                 manifest=m, compression="snappy")
        info.update({
            "folder": None, "manifest_rows": k, "ingested": k, "rejected": 0,
            "reject_reasons": {}, "crops": k * len(VIEWS), "views": list(VIEWS),
            "crop": {"size": crop.size, "hfov_deg": crop.hfov_deg, "vfov_deg": crop.vfov,
                     "centre_el_deg": crop.centre_el_deg, "encoding": crop.encoding},
            "rendered": True, "render": to_dict(cfg), "scene": scene.counts,
            "scene_seconds": round(t_scene, 3), "render_seconds": round(t_render, 3),
            "captures_per_s": round(k / t_render, 2) if t_render > 0 else None,
            "seconds": round(time.perf_counter() - t0, 3),
            "credit": "map data (c) OpenStreetMap contributors, ODbL 1.0"})
    info["stage"] = f"panoramas-{name}"
    info["path"] = str(area.path("panoramas", set_key(name)))
    return dict(info)
