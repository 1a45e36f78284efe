"""``bsdpipe bench vision``: render, ingest and inference throughput (medians of runs).

- render: ``render_panorama`` at the given size on a city's map (one thread; the scene is
  built once and timed separately), and ``render_city`` with 2 threads (+ JPEG encode).
- views: captures rendered as their four crops (``render_views`` of the crop geometry, JPEG
  encoded as ``render --views`` stores them), 1 thread and 2 threads.
- ingest: 2048 x 1024 JPEG panoramas (rendered at that size) through ``ingest_panoramas``
  end to end: read + decode + snap + 4 crops + encode + write, into a scratch warehouse.
- inference: crops/s of the small net (48 px) and the AlexNet-style net (67 px), batch 256,
  1 and 2 torch threads, random weights (speed does not depend on them); captures/s of the
  pretrained EfficientNet-Lite0 with multi-task heads at 128 px (four crops a capture), the
  training code's path beside the fused inference path, on random heads and pixels or on a
  trained model (``--eyes-model``) and a set of real crops (``--eyes-set``: the two paths'
  probabilities and decisions compared on every capture of it).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.cli import command


def _median_rate(n: int, secs: list[float]) -> float:
    return round(n / statistics.median(secs), 2)


def bench_render(mapdata, graph, cfg, n: int, runs: int) -> dict[str, Any]:
    from bsdpipe.vision import render as R
    from bsdpipe.vision.scene import map_features

    t0 = time.perf_counter()
    scene = R.prepare_scene(mapdata, cfg, map_features(mapdata))
    t_scene = time.perf_counter() - t0
    ids = R.choose_nodes(graph, n * runs, seed=1)
    nd = graph.nodes.join(graph.locations.select("location_id", "x_m", "y_m"), on="location_id")
    nd = nd.filter(nd["node_id"].is_in(ids.tolist()))
    xs, ys, hs = (nd[c].to_numpy() for c in ("x_m", "y_m", "grid_heading_deg"))
    secs = []
    for r in range(runs):
        t = time.perf_counter()
        for i in range(r * n, min((r + 1) * n, len(xs))):
            R.render_panorama(scene, xs[i], ys[i], hs[i], cfg, seed=i)
        secs.append(time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        info = R.render_city(mapdata, graph, Path(d) / "r", cfg, node_ids=ids[:n], workers=2,
                             scene=scene)
        t_city = time.perf_counter() - t
    return {"size": [cfg.width, cfg.height], "scene_seconds": round(t_scene, 2),
            "segments": scene.counts["segments"], "panoramas_per_run": n,
            "render_panoramas_per_s_1thread": _median_rate(n, secs),
            "render_city_panoramas_per_s_2threads_with_jpeg": round(info["panoramas"] / t_city, 2)}


def bench_views(mapdata, graph, cfg, crop, n: int, runs: int) -> dict[str, Any]:
    from concurrent.futures import ThreadPoolExecutor

    from bsdpipe.vision import render as R
    from bsdpipe.vision.ground import spatial_order
    from bsdpipe.vision.panorama import cv_threads
    from bsdpipe.vision.scene import map_features
    from bsdpipe.vision.viewsets import encode_views

    t0 = time.perf_counter()
    scene = R.prepare_scene(mapdata, cfg, map_features(mapdata))
    t_scene = time.perf_counter() - t0
    ids = R.choose_nodes(graph, n * runs, seed=1)
    nd = graph.nodes.join(graph.locations.select("location_id", "x_m", "y_m"), on="location_id")
    nd = nd.filter(nd["node_id"].is_in(ids.tolist())).sort("node_id")
    xs, ys, hs = (nd[c].to_numpy() for c in ("x_m", "y_m", "grid_heading_deg"))
    o = spatial_order(xs, ys)  # as render --views orders them
    xs, ys, hs = xs[o], ys[o], hs[o]

    def one(i: int) -> int:
        v = R.render_views(scene, xs[i], ys[i], hs[i], cfg, crop, seed=i)
        return len(encode_views(v, 90))

    t = time.perf_counter()
    one(0)  # compiles the kernel (cached on disk after the first process)
    t_first = time.perf_counter() - t
    out: dict[str, Any] = {"crop": [crop.size, crop.size, crop.hfov_deg, crop.vfov],
                           "scene_seconds": round(t_scene, 2), "first_capture_seconds":
                           round(t_first, 2), "captures_per_run": n}
    with cv_threads(1):
        for threads in (1, 2):
            secs, cpu = [], []
            for r in range(runs):
                idx = range(r * n, min((r + 1) * n, len(xs)))
                t, c = time.perf_counter(), time.process_time()
                with ThreadPoolExecutor(max_workers=threads) as ex:
                    list(ex.map(one, idx))
                secs.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            out[f"captures_per_s_{threads}thread"] = _median_rate(n, secs)
            # CPU time per capture (both threads counted): what a core spends on one, less
            # sensitive to other load than the wall-clock rate
            out[f"cpu_ms_per_capture_{threads}thread"] = round(1000 * statistics.median(cpu) / n, 2)
    return out


def bench_ingest(mapdata, graph, cfg, n: int, runs: int) -> dict[str, Any]:
    from bsdpipe.core.vision_config import CropConfig
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.panorama import ingest_panoramas
    from bsdpipe.vision.render import choose_nodes, render_city

    big = type(cfg)(**{**cfg.__dict__, "width": 2048, "height": 1024})
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "panos"
        render_city(mapdata, graph, folder, big, node_ids=choose_nodes(graph, n, seed=2))
        sizes = [p.stat().st_size for p in folder.glob("*.jpg")]
        v = Warehouse(Path(d) / "wh").city("bench").build_dir("bench")
        out: dict[str, Any] = {"panorama_size": [2048, 1024], "panoramas": n,
                               "mean_jpeg_kb": round(float(np.mean(sizes)) / 1024, 1)}
        for workers in (1, 2):
            secs = []
            for _ in range(runs):
                t = time.perf_counter()
                ingest_panoramas(v, folder, crop=CropConfig(workers=workers), graph=graph,
                                 set_name="bench")
                secs.append(time.perf_counter() - t)
            out[f"ingest_panoramas_per_s_{workers}worker"] = _median_rate(n, secs)
        secs = []
        for _ in range(runs):
            t = time.perf_counter()
            ingest_panoramas(v, folder, crop=CropConfig(reduced_decode=False, workers=2),
                             graph=graph, set_name="bench")
            secs.append(time.perf_counter() - t)
        out["ingest_panoramas_per_s_2workers_full_decode"] = _median_rate(n, secs)
    return out


def bench_inference(n: int, runs: int, eyes: dict[str, Any]) -> dict[str, Any]:
    import torch

    from bsdpipe.vision.classify import build_net, predict_proba

    out: dict[str, Any] = {"crops": n, "batch": 256}
    rng = np.random.default_rng(0)
    from bsdpipe.core.vision_config import TrainConfig

    for arch in ("small", "alexnet"):
        torch.set_num_threads(1)
        size = TrainConfig(arch=arch).size  # the input size the trained models use
        net = build_net(arch)
        net.eval()
        x = rng.integers(0, 255, (n, size, size, 3), dtype=np.uint8)
        predict_proba(net, x[:256])  # warm up
        for threads in (1, 2):
            torch.set_num_threads(threads)
            secs = []
            for _ in range(runs):
                t = time.perf_counter()
                predict_proba(net, x)
                secs.append(time.perf_counter() - t)
            out[f"{arch}_{size}px_crops_per_s_{threads}thread"] = _median_rate(n, secs)
        out[f"{arch}_params"] = int(sum(p.numel() for p in net.parameters()))
    torch.set_num_threads(1)
    return {**out, **eyes}


def _eyes_model(model: str | None, version: Any | None, size: int):
    """(classifier, what) for the inference benchmark: a trained multi-task model of the
    city, or the pretrained backbone with every head at random weights (speed does not
    depend on them)."""
    from bsdpipe.vision import backbone as bb
    from bsdpipe.vision import fused
    from bsdpipe.vision import multitask as mt

    if model is not None:
        from bsdpipe.vision.eyes import EyesClassifier
        from bsdpipe.vision.models import find_model

        folder, entry = find_model(version, model)
        return EyesClassifier(folder, 1), f"model {entry['name']}"

    class Random:
        """The backbone with random heads, as a classifier with both paths."""

        def __init__(self) -> None:
            import torch

            torch.manual_seed(0)
            self.trunk = bb.load_backbone()
            self.spec = mt.HeadSpec(layers=tuple(mt.CAPTURE_LAYERS) + mt.SIDE_LAYERS, start=14,
                                    trainable=2)
            self.heads = mt.build_heads(self.spec, self.trunk).eval()
            self.size, self.workers, self.precision = size, 1, "fp32"
            self.fused = fused.build(self.trunk, self.heads, self.spec.start, size)

        def logits(self, x):
            return fused.run(self.fused, len(x), lambda i, j: x[i:j], self.size, self.workers,
                             self.precision)

        def logits_reference(self, x):
            acts = mt.trunk_activations(self.trunk, x.reshape(-1, *x.shape[2:]), self.spec.start)
            return mt.predict_logits(self.heads, acts)

    return Random(), "random heads over the pretrained backbone"


def _agreement(ref: dict[str, np.ndarray], got: dict[str, np.ndarray], temps: dict[str, float]
               ) -> dict[str, Any]:
    """Per head: max |difference| of the calibrated probabilities, and whether every decision
    (bits at p >= 0.5, layer values at the arg max) is the same."""
    from bsdpipe.vision import multitask as mt

    out: dict[str, Any] = {}
    for k in ref:
        t = temps.get(k, 1.0)
        multi = k in mt.CAPTURE_LAYERS
        pr, pg = ((mt.softmax(z / t) if multi else mt.sigmoid(z / t)) for z in (ref[k], got[k]))
        dr, dg = (p.argmax(1) if multi else p >= 0.5 for p in (pr, pg))
        out[k] = {"max_abs_prob_diff": float(f"{float(np.abs(pr - pg).max()):.3g}"),
                  "decisions": int(dr.size), "decisions_differing": int((dr != dg).sum())}
    return out


def bench_eyes(captures: int, runs: int, size: int = 128, model: str | None = None,
               version: Any | None = None, crops_set: str | None = None) -> dict[str, Any]:
    """Captures/s of the multi-task model (four crops a capture, every head), the training
    code's path (trunk float16 activations in batches of 128 crops, then the heads; 1 and 2
    torch threads) beside the fused inference path (:mod:`bsdpipe.vision.fused`; 1 and 2
    worker threads of one torch thread; in float32 and under bfloat16 autocast), runs
    interleaved; wall-clock rate, CPU time per
    capture (user + system, all threads) and system time per capture, and the load average.
    With a set of real crops, the two paths' outputs are compared on all of its captures."""
    import os
    import resource

    import torch

    from bsdpipe.vision.panorama import decode_crops, read_crops

    clf, what = _eyes_model(model, version, size)
    size = clf.size
    out: dict[str, Any] = {"eyes_model": what, "eyes_input_px": size, "eyes_captures": captures}
    if crops_set is not None:
        from bsdpipe.vision.eyes import four_view_rows

        tab = read_crops(version, crops_set)
        _, rows, _ = four_view_rows(tab)
        col = tab.column("image")
        x_all = decode_crops([col[int(r)].as_py() for r in rows.ravel()], size)
        x_all = x_all.reshape(-1, 4, size, size, 3)
        out["eyes_crops"] = f"set {crops_set} ({len(x_all)} captures)"
        x = x_all[:captures]
    else:
        x_all = None
        x = np.random.default_rng(1).integers(0, 255, (captures, 4, size, size, 3),
                                              dtype=np.uint8)
        out["eyes_crops"] = "random pixels"

    def reference(threads: int):
        torch.set_num_threads(threads)
        try:
            return clf.logits_reference(x)
        finally:
            torch.set_num_threads(1)

    def fast(workers: int, precision: str = "fp32"):
        clf.workers, clf.precision = workers, precision
        try:
            return clf.logits(x)
        finally:
            clf.precision = "fp32"

    paths = {"reference_1thread": lambda: reference(1), "reference_2threads": lambda: reference(2),
             "fused_1thread": lambda: fast(1), "fused_2threads": lambda: fast(2),
             "fused_bf16_1thread": lambda: fast(1, "bf16"),
             "fused_bf16_2threads": lambda: fast(2, "bf16")}
    torch.set_num_threads(1)
    stats: dict[str, dict[str, list[float]]] = {k: {"wall": [], "cpu": [], "sys": []}
                                                for k in paths}
    out["load_before"] = round(os.getloadavg()[0], 2)
    for f in paths.values():
        f()  # warm up
    for _ in range(runs):
        for k, f in paths.items():
            r0 = resource.getrusage(resource.RUSAGE_SELF)
            t = time.perf_counter()
            f()
            stats[k]["wall"].append(time.perf_counter() - t)
            r1 = resource.getrusage(resource.RUSAGE_SELF)
            stats[k]["cpu"].append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
            stats[k]["sys"].append(r1.ru_stime - r0.ru_stime)
    out["load_after"] = round(os.getloadavg()[0], 2)
    for k, st in stats.items():
        out[f"eyes_{size}px_{k}_captures_per_s"] = _median_rate(captures, st["wall"])
        out[f"eyes_{size}px_{k}_cpu_ms_per_capture"] = \
            round(1000 * statistics.median(st["cpu"]) / captures, 2)
        out[f"eyes_{size}px_{k}_sys_ms_per_capture"] = \
            round(1000 * statistics.median(st["sys"]) / captures, 2)
    out["eyes_fused_speedup_2threads"] = round(statistics.median(stats["reference_2threads"]["wall"])
                                               / statistics.median(stats["fused_2threads"]["wall"]), 2)
    out["eyes_fused_cpu_ratio_1thread"] = round(statistics.median(stats["reference_1thread"]["cpu"])
                                                / statistics.median(stats["fused_1thread"]["cpu"]), 2)
    out["eyes_bf16_speedup_2threads"] = round(statistics.median(stats["fused_2threads"]["wall"])
                                              / statistics.median(stats["fused_bf16_2threads"]["wall"]), 2)
    if x_all is not None:
        x = x_all
        temps = getattr(clf, "temps", {})
        ref = reference(1)
        out["eyes_agreement"] = _agreement(ref, fast(2), temps)
        out["eyes_agreement_bf16"] = _agreement(ref, fast(2, "bf16"), temps)
    out["effnet-lite0_params"] = int(sum(p.numel() for p in clf.trunk.parameters()))
    return out


def _run(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import render_preset
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.stages.graph import load_graph
    from bsdpipe.store.warehouse import Warehouse

    res: dict[str, Any] = {"runs": args.runs, "note": "medians of runs; shared machine, noisy"}
    parts = set(args.only.split(",")) if args.only else {"render", "views", "ingest", "inference"}
    if parts & {"render", "ingest", "views"}:
        v = Warehouse(args.warehouse).current(args.city)
        md = load_map(v.stage_path("map"))
        g = load_graph(v.stage_path("graph"))
        cfg = render_preset(args.preset)
        res["city"] = args.city
        res["preset"] = args.preset
        if "render" in parts:
            res["render"] = bench_render(md, g, cfg, args.n, args.runs)
        if "views" in parts:
            from bsdpipe.core.vision_config import CROP_GEOMETRIES, CropConfig

            crop = CropConfig(size=args.crop_size, **CROP_GEOMETRIES[args.crop_geometry])
            res["views"] = bench_views(md, g, cfg, crop, args.n, args.runs)
        if "ingest" in parts:
            res["ingest"] = bench_ingest(md, g, cfg, args.n_ingest, args.runs)
    if "inference" in parts:
        version = None
        if args.eyes_model or args.eyes_set:
            version = Warehouse(args.warehouse).current(args.city)
        eyes = bench_eyes(max(args.crops // 4, 8), args.runs, model=args.eyes_model,
                          version=version, crops_set=args.eyes_set)
        res["inference"] = eyes if args.eyes_only else bench_inference(args.crops, args.runs,
                                                                       eyes)
    return res


def _text(r: dict[str, Any]) -> str:
    lines = [f"vision benchmark ({r['note']}; {r['runs']} runs)"]
    for part in ("render", "views", "ingest", "inference"):
        if part in r:
            lines.append(f"  {part}:")
            for k, v in r[part].items():
                lines.append(f"    {k:50s} {v}")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "vision", _run, "render / ingest / inference throughput", _text)
    p.add_argument("--city", default="london", help="city whose map is rendered (default london)")
    p.add_argument("--preset", default="default")
    p.add_argument("--n", type=int, default=40, help="panoramas per run (default 40)")
    p.add_argument("--n-ingest", type=int, default=80, help="2048 x 1024 panoramas per ingest run")
    p.add_argument("--crops", type=int, default=1024, help="crops per inference run")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--only", help="comma-separated subset of render,views,ingest,inference")
    p.add_argument("--crop-geometry", default="horizon", help="views: square | horizon")
    p.add_argument("--crop-size", type=int, default=227, help="views: crop size (px)")
    p.add_argument("--eyes-model", help="inference: a multi-task model of --city (default: "
                   "random heads over the pretrained backbone)")
    p.add_argument("--eyes-set", help="inference: classify this panorama set's crops of "
                   "--city (default random pixels) and compare the two paths on all of it")
    p.add_argument("--eyes-only", action="store_true",
                   help="inference: only the multi-task model (not the small nets)")
