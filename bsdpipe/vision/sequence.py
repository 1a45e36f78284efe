"""Rendered capture sequences for judging ``bsdpipe locate`` end to end.

``render_routes`` draws random routes of a city's graph (the evaluation's sampler,
``bsdpipe.evaluate.inputs.draw_test_routes``) and renders one panorama per route node, in
order, into ``<out>/route-NNN/``:

- ``manifest.csv``: seq, pano_id, file, yaw_deg (the compass bearing the capture system
  records: the node's travel heading), distance_m (metres along the route since the previous
  capture, the odometry a vehicle would record); no positions;
- ``truth.csv``: capture_id, node_id, lon, lat, true_bsd (only for reporting the error);
- with ``front_hfov_deg``: also ``front/`` perspective images (the forward view, that field of
  view, square) and ``manifest-front.csv`` (projection perspective, hfov_deg).

The image is rendered from the noisy pose (``RenderConfig.position_noise_m`` /
``heading_noise_deg``), as ``render_city`` does.
"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import RenderConfig, to_dict

log = logging.getLogger(__name__)


def render_routes(version: Any, out: str | Path, n_routes: int, length: int, cfg: RenderConfig,
                  seed: int = 0, front_hfov_deg: float | None = None, front_size: int = 227,
                  workers: int = 2) -> dict[str, Any]:
    from bsdpipe.evaluate.inputs import draw_test_routes
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.stages.graph import load_graph
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.vision.look import jpeg_quality
    from bsdpipe.vision.panorama import cv_threads, extract_crops
    from bsdpipe.vision.render import prepare_scene, render_panorama
    from bsdpipe.vision.scene import map_features

    if n_routes < 1 or length < 2:
        raise InputError(f"render-routes: need `routes` >= 1 and `length` >= 2, got {n_routes}, "
                         f"{length}.")
    out = Path(out)
    version.require("map", "graph")
    t0 = time.perf_counter()
    ga = load_graph_arrays(version)
    g = load_graph(version.stage_path("graph"))
    routes = draw_test_routes(ga, n_routes, length, seed)
    mapdata = load_map(version.stage_path("map"))
    scene = prepare_scene(mapdata, cfg, map_features(mapdata))
    nodes = g.nodes.sort("node_id")
    ghead = nodes["grid_heading_deg"].to_numpy().astype(np.float64)
    head = nodes["heading_deg"].to_numpy().astype(np.float64)
    locs = g.locations.sort("location_id")
    lx = np.full(int(locs["location_id"].max()) + 1, np.nan)
    ly = lx.copy()
    lid = locs["location_id"].to_numpy()
    lx[lid], ly[lid] = locs["x_m"].to_numpy(), locs["y_m"].to_numpy()
    nloc = ga.node_location
    tmp = out.parent / f".tmp-{out.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    from bsdpipe.core.vision_config import CropConfig

    fcrop = CropConfig(size=front_size, hfov_deg=front_hfov_deg or 90.0)

    def one(job: tuple[int, int]) -> None:
        r, s = job
        nid = int(routes.nodes[r, s])
        rr = np.random.default_rng([cfg.seed, seed, r, s, 17])
        loc = nloc[nid]
        px = lx[loc] + rr.normal(0, cfg.position_noise_m)
        py = ly[loc] + rr.normal(0, cfg.position_noise_m)
        img = render_panorama(scene, px, py, ghead[nid] + rr.normal(0, cfg.heading_noise_deg),
                              cfg, seed=int(nid) * 1000 + s)
        d = tmp / f"route-{r:03d}"
        bgr = img[..., ::-1]
        q = jpeg_quality(cfg, int(nid) * 1000 + s)
        cv2.imwrite(str(d / f"c{s:03d}.jpg"), bgr, [cv2.IMWRITE_JPEG_QUALITY, q])
        if front_hfov_deg:
            f = extract_crops(np.ascontiguousarray(bgr), 0.0, 0.0, fcrop)[0]
            cv2.imwrite(str(d / "front" / f"c{s:03d}.jpg"), f, [cv2.IMWRITE_JPEG_QUALITY, 92])

    for r in range(n_routes):
        (tmp / f"route-{r:03d}" / "front").mkdir(parents=True) if front_hfov_deg else \
            (tmp / f"route-{r:03d}").mkdir(parents=True)
    jobs = [(r, s) for r in range(n_routes) for s in range(length)]
    prog = Progress(len(jobs), "render routes")
    t1 = time.perf_counter()
    try:
        with cv_threads(1), ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
            for _ in ex.map(one, jobs):
                prog.update()
        for r in range(n_routes):
            d = tmp / f"route-{r:03d}"
            nd = routes.nodes[r]
            xy = np.c_[lx[nloc[nd]], ly[nloc[nd]]]
            step = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
            with open(d / "manifest.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["seq", "pano_id", "file", "yaw_deg", "distance_m"])
                for s in range(length):
                    w.writerow([s, f"c{s:03d}", f"c{s:03d}.jpg", f"{head[nd[s]]:.2f}",
                                "" if s == 0 else f"{step[s]:.2f}"])
            if front_hfov_deg:
                with open(d / "manifest-front.csv", "w", newline="") as f:
                    w = csv.writer(f)
                    w.writerow(["seq", "pano_id", "file", "yaw_deg", "distance_m", "projection",
                                "hfov_deg"])
                    for s in range(length):
                        w.writerow([s, f"c{s:03d}", f"front/c{s:03d}.jpg", f"{head[nd[s]]:.2f}",
                                    "" if s == 0 else f"{step[s]:.2f}", "perspective",
                                    f"{front_hfov_deg:g}"])
            with open(d / "truth.csv", "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["capture_id", "node_id", "lon", "lat", "true_bsd"])
                for s in range(length):
                    loc = nloc[nd[s]]
                    w.writerow([f"c{s:03d}", int(nd[s]), f"{ga.loc_lon[loc]:.8f}",
                                f"{ga.loc_lat[loc]:.8f}", format(int(ga.bsd[nd[s]]), "04b")])
        info = {"city": getattr(version, "city", None), "routes": n_routes, "length": length,
                "seed": seed, "panoramas": len(jobs), "front_hfov_deg": front_hfov_deg,
                "render_seconds": round(time.perf_counter() - t1, 2),
                "seconds": round(time.perf_counter() - t0, 2), "config": to_dict(cfg),
                "credit": "map data (c) OpenStreetMap contributors, ODbL 1.0"}
        (tmp / "routes.json").write_text(json.dumps(info, indent=1))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        prog.close()
    if out.exists():
        shutil.rmtree(out)
    os.rename(tmp, out)
    info["out"] = str(out)
    return info
