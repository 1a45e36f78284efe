"""Estimated observations along a city's evaluation routes: render every capture, classify it.

``estimate_routes`` draws the city-scale evaluation's routes (``bsdpipe.evaluate.longroutes.
draw_long_routes``: the test routes with their seed and the tuning routes with theirs, exactly
as the driver draws them), renders the four views of every route node directly (``shade.render_views``, at the model's
input size and crop geometry, JPEG-compressed as rendered view sets are) from the noisy pose
(``RenderConfig.position_noise_m`` / ``heading_noise_deg``; seeded per route set, route and
step), relative to the travel heading, and classifies them with a multi-task model
(:mod:`bsdpipe.vision.eyes`). Nothing is written per image: the artifact
``artifacts/route-estimates/<name>/estimates.parquet`` of the city keeps, per route set
(``test`` / ``tune``), route and step: the node, the estimated BSD (``bsd``: calibrated
P(bit) >= 0.5), the four probabilities, and each layer head's estimate. The city-scale driver
reads it with ``[experiment.world] observations = "estimated"`` (``bsdpipe.evaluate.
cityscale``).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import CropConfig, RenderConfig, to_dict
from bsdpipe.store import layout

log = logging.getLogger(__name__)

KIND = layout.ROUTE_ESTIMATES
FILE = layout.ROUTE_ESTIMATES_FILE


def _grid_headings(version: Any) -> np.ndarray:
    """(N,) grid heading of every node (the renderer's frame), indexed by node id."""
    from bsdpipe.stages.graph import load_graph

    nodes = load_graph(version.stage_path("graph")).nodes.sort("node_id")
    return nodes["grid_heading_deg"].to_numpy().astype(np.float64)


def estimate_routes(version: Any, model_dir: str | Path, name: str, n_routes: int, length: int,
                    seed: int, n_tune: int, tune_seed: int, cfg: RenderConfig,
                    workers: int = 2, threads: int = 1, batch: int = 32,
                    precision: str = "fp32") -> dict[str, Any]:
    """Render and classify every capture of the test and tuning routes; write the city's
    ``route-estimates`` artifact ``name`` (``precision``: of the model's forward pass)."""
    from bsdpipe.evaluate.longroutes import draw_long_routes
    from bsdpipe.store.artifacts import Artifacts, check_name
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.vision.eyes import EyesClassifier, is_multitask
    from bsdpipe.vision.look import jpeg_quality
    from bsdpipe.vision.panorama import decode_crops
    from bsdpipe.vision.viewsets import encode_views, render_captures, version_scene

    check_name(KIND, name)
    if not is_multitask(model_dir):
        raise InputError(f"{model_dir}: not a multi-task model folder (no multitask.pt); "
                         "estimated route observations need a model trained with "
                         "`bsdpipe train --arch effnet-lite0`.")
    if n_routes < 1 or n_tune < 1 or length < 2:
        raise InputError(f"route estimates: need at least 1 test and 1 tuning route of >= 2 "
                         f"captures, got {n_routes}, {n_tune}, length {length}.")
    version.require("map", "graph")
    t0 = time.perf_counter()
    model = EyesClassifier(model_dir, threads, precision)
    ga = load_graph_arrays(version)
    test, _ = draw_long_routes(ga, n_routes, length, seed)
    tune, _ = draw_long_routes(ga, n_tune, length, tune_seed)
    scene = version_scene(version, cfg)
    ghead = _grid_headings(version)
    ga.require("loc_xy")
    xy = ga.loc_xy[ga.node_location]
    # the views the model was trained on: its crop geometry, at its input size
    g = model.crop
    crop = CropConfig(size=model.size, hfov_deg=g["hfov_deg"], vfov_deg=g["vfov_deg"],
                      centre_el_deg=g["centre_el_deg"])
    t_scene = time.perf_counter() - t0

    def pose(job: tuple[int, int, int, int]) -> tuple[float, float, float, int]:
        """The noisy pose and look seed of a capture (seeded per route set, route, step)."""
        k, r, s, nid = job
        rr = np.random.default_rng([cfg.seed, k, seed if k == 0 else tune_seed, r, s, 23])
        px = xy[nid, 0] + rr.normal(0, cfg.position_noise_m)
        py = xy[nid, 1] + rr.normal(0, cfg.position_noise_m)
        return px, py, ghead[nid] + rr.normal(0, cfg.heading_noise_deg), \
            (int(nid) * 1000 + s) * 2 + k

    frames = []
    t_render = t_class = 0.0
    total = (n_routes + n_tune) * length
    prog = Progress(total, "render + classify route captures")
    for k, (set_name, routes) in enumerate((("test", test), ("tune", tune))):
        jobs = [(k, r, s, int(routes.nodes[r, s])) for r in range(routes.nodes.shape[0])
                for s in range(length)]
        for i in range(0, len(jobs), batch):
            part = jobs[i:i + batch]
            ta = time.perf_counter()
            px, py, ph, seeds = (np.array(c) for c in zip(*map(pose, part), strict=True))
            views = render_captures(scene, px, py, ph, cfg, crop, seeds, workers)
            # the capture system's compression, as the rendered training sets get it
            x = np.stack([decode_crops(encode_views(v, min(jpeg_quality(cfg, int(cs)),
                                                           crop.jpeg_quality), crop.encoding))
                          for v, cs in zip(views, seeds, strict=True)])
            tb = time.perf_counter()
            cal = model.calibrated(model.logits(x))
            t_render += tb - ta
            t_class += time.perf_counter() - tb
            frames.append(_frame(set_name, part, cal, model))
            prog.update(len(part))
    prog.close()
    df = pl.concat(frames)
    secs = time.perf_counter() - t0
    truth = ga.bsd[df["node_id"].to_numpy()]
    est = df["bsd"].to_numpy()
    acc = {v: round(float(np.mean(((truth >> b) & 1) == ((est >> b) & 1))), 4)
           for v, b in zip("FBLR", (3, 2, 1, 0), strict=True)}
    info = {"routes": n_routes, "tuning_routes": n_tune, "length": length, "seed": seed,
            "tune_seed": tune_seed, "captures": total, "model": str(model_dir),
            "layers": list(model.spec.layers), "render": to_dict(cfg),
            "bit_accuracy": acc, "observations": "estimated from rendered images",
            "seconds": {"scene": round(t_scene, 1), "render": round(t_render, 1),
                        "classify": round(t_class, 1), "total": round(secs, 1)},
            "captures_per_s": round(total / secs, 1) if secs > 0 else None,
            "classify_captures_per_s": round(total / t_class, 1) if t_class > 0 else None,
            "credit": "map data (c) OpenStreetMap contributors, ODbL 1.0"}
    area = Artifacts.of(version)
    with area.write(KIND, name, version, {"model": str(model_dir)}, info) as tmp:
        df.write_parquet(tmp / FILE, compression="zstd")
        from bsdpipe.store.integrity import checksum_file

        info["checksum"] = checksum_file(tmp / FILE)
    info["path"] = str(area.path(KIND, name) / FILE)
    info["name"] = name
    return info


def _frame(set_name: str, jobs: list[tuple[int, int, int, int]], cal: dict[str, np.ndarray],
           model: Any) -> pl.DataFrame:
    p = cal["bsd"]
    bits = (p >= 0.5).astype(np.uint8)
    cols: dict[str, Any] = {
        "route_set": [set_name] * len(jobs),
        "route": np.array([j[1] for j in jobs], np.int32),
        "step": np.array([j[2] for j in jobs], np.int32),
        "node_id": np.array([j[3] for j in jobs], np.int32),
        "bsd": (bits[:, 0] << 3 | bits[:, 1] << 2 | bits[:, 2] << 1 | bits[:, 3]).astype(np.uint8),
        "p_front": p[:, 0].astype(np.float32), "p_back": p[:, 1].astype(np.float32),
        "p_left": p[:, 2].astype(np.float32), "p_right": p[:, 3].astype(np.float32)}
    for n in model.spec.capture_layers:
        cols[n] = cal[n].argmax(1).astype(np.uint8)
        cols[f"{n}_p"] = cal[n].max(1).astype(np.float32)
    for n in model.spec.side_layers:
        q = cal[n]
        cols[n] = ((q[:, 0] >= 0.5).astype(np.uint8) | ((q[:, 1] >= 0.5).astype(np.uint8) << 1))
    return pl.DataFrame(cols)
