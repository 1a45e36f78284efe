"""Street-view panoramas rendered from the map (no street-view service is reachable here).

The world is built once per city (``prepare_scene``): building footprints extruded to their
height (``height``, else ``building:levels`` x level height + 1 m, else a seeded lognormal
number of levels), the road surface and pavements rasterised from the road centrelines
(half-width by highway class), parked cars and street trees along the kerbs, and a small
share of map errors (map buildings left out of the world, unmapped buildings added).

A panorama (``render_panorama``) is ray cast per image column: one horizontal ray per column
against every front-facing wall segment within range (a (columns x segments) numpy
intersection), the nearest ``layers`` hits kept and painted far to near; per pixel row the
elevation decides wall (between the hit's bottom and top elevation), ground (intersected
with the road raster) or sky. Facades get a per-building colour, window grid and a sun-
dependent shade; the panorama gets exposure / colour cast, noise and blur. Everything is
seeded: ``(render.seed, node_id)`` fixes one panorama.

``render_city`` writes JPEGs + ``manifest.csv`` (the ingest format), so rendered panoramas go
through exactly the same ingest as real ones. The manifest reports the node's position and
heading (what a capture system would record); the image is taken from the noisy pose."""

from __future__ import annotations

import csv
import json
import math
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
from bsdpipe.vision.panorama import cv_threads
from bsdpipe.vision.scene import (
    KIND_BUILDING,
    KIND_CAR,
    KIND_CROWN,
    Scene,
    ground_lut,
    hash_noise,
    noise_texture,
    prepare_scene,
)


def cast_columns(scene: Scene, cx: float, cy: float, az_rad: np.ndarray, max_d: float,
                 layers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest ``layers`` wall hits per column ray: (t (C, K) metres, inf if none;
    segment index (C, K), -1 if none; s (C, K) position along the segment in [0, 1])."""
    C = len(az_rad)
    wx_all = scene.seg_a[:, 0] - cx
    wy_all = scene.seg_a[:, 1] - cy
    near = np.hypot(scene.seg_mid[:, 0] - cx, scene.seg_mid[:, 1] - cy) - 0.5 * scene.seg_len < max_d
    e = scene.seg_b - scene.seg_a
    front = (wx_all * e[:, 1] - wy_all * e[:, 0]) < 0  # camera on the outward side of a CCW edge
    sel = np.flatnonzero(near & front)
    t_out = np.full((C, layers), np.inf, np.float32)
    i_out = np.full((C, layers), -1, np.int64)
    s_out = np.zeros((C, layers), np.float32)
    if len(sel) == 0:
        return t_out, i_out, s_out
    ex = e[sel, 0].astype(np.float32)[None, :]
    ey = e[sel, 1].astype(np.float32)[None, :]
    wx = wx_all[sel].astype(np.float32)[None, :]
    wy = wy_all[sel].astype(np.float32)[None, :]
    dx = np.sin(az_rad).astype(np.float32)[:, None]
    dy = np.cos(az_rad).astype(np.float32)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        den = dx * ey - dy * ex
        inv = 1.0 / den
        t = (wx * ey - wy * ex) * inv
        s = (wx * dy - wy * dx) * inv
    ok = (t > 0.2) & (t < max_d) & (s >= 0) & (s <= 1)
    t = np.where(ok, t, np.inf)
    k = min(layers, t.shape[1])
    if t.shape[1] > k:
        part = np.argpartition(t, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(t.shape[1]), (C, t.shape[1]))
    tk = np.take_along_axis(t, part, 1)
    order = np.argsort(tk, axis=1)
    part = np.take_along_axis(part, order, 1)
    tk = np.take_along_axis(tk, order, 1)
    sk = np.take_along_axis(s, part, 1)
    hit = np.isfinite(tk)
    t_out[:, :k] = tk
    i_out[:, :k] = np.where(hit, sel[part], -1)
    s_out[:, :k] = np.where(hit, sk, 0)
    return t_out, i_out, s_out


def render_panorama(scene: Scene, cx: float, cy: float, grid_yaw_deg: float,
                    cfg: RenderConfig | None = None, seed: int = 0) -> np.ndarray:
    """An equirectangular RGB panorama (H, W, 3) uint8 from camera position (cx, cy) whose
    centre column looks along grid bearing ``grid_yaw_deg``."""
    cfg = cfg or RenderConfig()
    rng = np.random.default_rng([cfg.seed, seed, 31])
    W, H = cfg.width, cfg.height
    hc = cfg.camera_height_m
    lv = cfg.lighting_variation
    az = np.radians(grid_yaw_deg + (np.arange(W) + 0.5) / W * 360.0 - 180.0)
    el = np.radians(90.0 - (np.arange(H) + 0.5) / H * 180.0)
    tan_el = np.tan(el).astype(np.float32)
    sun_az = rng.uniform(0, 360)
    rng.uniform(20, 60)  # sun elevation: drawn to keep the seeded stream (shade uses azimuth)
    exposure = float(np.exp(rng.normal(0, 0.18 * lv)))
    cast = (1.0 + rng.normal(0, 0.06 * lv, 3)).astype(np.float32)
    overcast = float(np.clip(rng.beta(2, 3) * (0.4 + lv), 0, 1))
    ambient = 0.55 + 0.25 * overcast
    diffuse = (1.0 - ambient)

    img = np.empty((H, W, 3), np.float32)
    # --- sky: gradient + low-frequency clouds
    hz = H // 2
    sky_rows = np.clip(el[:hz] / (math.pi / 2), 0, 1).astype(np.float32)[:, None, None]
    zenith = (1 - overcast) * np.array([0.35, 0.55, 0.85], np.float32) + overcast * np.array(
        [0.70, 0.72, 0.75], np.float32)
    horizon = (1 - overcast) * np.array([0.78, 0.85, 0.93], np.float32) + overcast * np.array(
        [0.85, 0.86, 0.87], np.float32)
    sky = horizon + (zenith - horizon) * np.sqrt(sky_rows)
    clouds = cv2.resize(rng.random((6, 24)).astype(np.float32), (W, hz), interpolation=cv2.INTER_CUBIC)
    img[:hz] = sky + (0.25 * overcast + 0.08) * np.clip(clouds - 0.5, 0, 1)[..., None]

    # --- ground: road raster lookup; colour + grain from a tiled lookup table
    tg = -tan_el[hz:]  # > 0 below the horizon
    g = np.minimum(hc / np.maximum(tg, 1e-4), 400.0).astype(np.float32)[:, None]
    x0, y1 = scene.raster_origin
    res = scene.raster_res
    ny, nx = scene.raster.shape
    ix = (np.float32((cx - x0) / res) + g * (np.sin(az) / res).astype(np.float32)[None, :]).astype(np.int32)
    iy = (np.float32((y1 - cy) / res) - g * (np.cos(az) / res).astype(np.float32)[None, :]).astype(np.int32)
    np.clip(ix, 0, nx - 1, out=ix)
    np.clip(iy, 0, ny - 1, out=iy)
    cls = scene.raster[iy, ix].astype(np.int32)
    lut = ground_lut(cfg.texture)
    gcol = lut[(cls << 16) | ((iy >> 1 & 255) << 8) | (ix >> 1 & 255)]
    fog = np.clip(g / 250.0, 0, 1)[..., None]
    img[hz:] = gcol * (1 - fog) + (horizon * 0.9) * fog

    # --- walls, far to near, painted as ids into a per-panorama colour table
    t, si, sp = cast_columns(scene, cx, cy, az, cfg.max_distance_m, cfg.layers)
    rows = tan_el[:, None]
    id_buf = np.full((H, W), -1, np.int32)
    tables = []
    n_tab = 0
    glass = np.array([0.16, 0.19, 0.24], np.float32) + 0.25 * overcast
    a_win = 0.35 + 0.55 * cfg.texture
    for k in range(cfg.layers - 1, -1, -1):
        seg = si[:, k]
        cols = np.flatnonzero(seg >= 0)
        if len(cols) == 0:
            continue
        sg = seg[cols]
        ob = scene.seg_obj[sg]
        tk = t[cols, k]
        z0 = scene.obj_z0[ob]
        z1 = scene.obj_z1[ob]
        lo = (z0 - hc) / tk
        hi = (z1 - hc) / tk
        r0 = max(int(np.searchsorted(-tan_el, -hi.max(), "left")) - 1, 0)
        r1 = min(int(np.searchsorted(-tan_el, -lo.min(), "right")) + 1, H)
        sub = rows[r0:r1]
        mask = (sub >= lo[None, :]) & (sub <= hi[None, :])
        kind = scene.obj_kind[ob]
        isb = kind == KIND_BUILDING
        z = hc + tk[None, :] * sub  # height of each pixel on the wall
        mat = np.zeros(mask.shape, np.int32)
        if isb.any():
            s_m = scene.seg_s0[sg] + sp[cols, k] * scene.seg_len[sg]
            flo = scene.obj_floor_m[ob]
            fs = np.mod(s_m / scene.obj_bay_m[ob], 1.0)
            fz = np.mod(z / flo[None, :], 1.0)
            win = ((fs > 0.28) & (fs < 0.72) & isb)[None, :] & (fz > 0.30) & (fz < 0.78) \
                & (z > flo[None, :]) & (z < z1[None, :] - 0.6)
            mat[win] = 1
            mat[(z < flo[None, :] * 0.95) & isb[None, :]] = 2
            mat[(z > z1[None, :] - 0.35) & isb[None, :]] = 3
        ca = np.flatnonzero(kind == KIND_CAR)
        if len(ca):
            sub_m = mat[:, ca]
            sub_m[z[:, ca] > (z1[ca] - 0.55)[None, :]] = 4
            mat[:, ca] = sub_m
        cr = np.flatnonzero(kind == KIND_CROWN)
        if len(cr):
            leaf = hash_noise(np.arange(r0, r1)[:, None] // 3, cols[cr][None, :] // 3, seed + 1)
            mat[:, cr] = 5 + (leaf * 3).astype(np.int32)
            # ragged crown edge: drop some crown pixels at the rim
            lc, hcr = lo[cr], hi[cr]
            rim = (np.abs(sub - 0.5 * (lc + hcr)[None, :]) > 0.38 * (hcr - lc)[None, :]) & (leaf < 0.5)
            mask[:, cr] &= ~rim
        base = scene.obj_colour[ob]  # (c, 3)
        nb = scene.seg_normal_bearing[sg]
        shade = ambient + diffuse * np.maximum(0.0, np.cos(np.radians(nb - sun_az)))
        shade = np.where(isb, shade, 0.75 + 0.25 * shade).astype(np.float32)
        wall = base * shade[:, None]
        tab = np.empty((len(cols), 8, 3), np.float32)
        tab[:, 0] = wall
        tab[:, 1] = wall * (1 - a_win) + glass * a_win
        tab[:, 2] = wall * 0.72
        tab[:, 3] = wall * 0.6
        tab[:, 4] = np.array([0.12, 0.14, 0.17], np.float32)
        for j, f in enumerate((0.65, 0.95, 1.25)):
            tab[:, 5 + j] = wall * f
        fogw = np.clip(tk / 300.0, 0, 0.5)[:, None, None]
        tab = tab * (1 - fogw) + horizon * fogw
        ids = n_tab + np.arange(len(cols), dtype=np.int32)[None, :] * 8 + mat
        region = id_buf[r0:r1, cols]
        id_buf[r0:r1, cols] = np.where(mask, ids, region)
        tables.append(tab.reshape(-1, 3))
        n_tab += len(cols) * 8
    if tables:
        table = np.concatenate(tables)
        painted = id_buf >= 0
        img = np.where(painted[..., None], table[id_buf], img)

    img *= (exposure * 255.0) * cast  # in place: this image is 1.5 M floats
    if cfg.image_noise > 0:
        nz = noise_texture(H, W, cfg.image_noise * 255.0)
        off = int(rng.integers(0, W))
        img += nz[:, off:off + W]
    np.clip(img, 0, 255, out=img)
    out = img.astype(np.uint8)
    if cfg.blur_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), cfg.blur_px)
    return out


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
                workers: int = 2, scene: Scene | None = None, atomic: bool = True) -> dict[str, Any]:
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
        scene = prepare_scene(mapdata, cfg)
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
        _, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        (tmp / name).write_bytes(buf.tobytes())
        return name

    prog = Progress(len(nid), "render panoramas")
    t1 = time.perf_counter()
    try:
        with cv_threads(1), ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
            names = []
            for name in ex.map(one, range(len(nid))):
                names.append(name)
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
    res = render_city(mapdata, graph, folder, cfg, n=n, workers=workers, atomic=True)
    out = {k: v for k, v in res.items() if k not in ("out_dir", "config")}
    out["config"] = res["config"]
    out["folder"] = str(folder)
    return out
