"""Training, calibrating and running the multi-task model over the pretrained backbone.

Three roles of cities: training cities (the heads and the backbone's tail are fitted on
their captures), a validation city (the epochs are not chosen on it; it fits the heads'
temperatures and gives the confusion saved with the model) and a held-out test city (metrics
only). A capture is a panorama's four crops (FBLR); labels come from the map: the BSD bits
of the node the panorama was snapped to and the map layers' values there
(:func:`bsdpipe.stages.layers.load_layers`).

The model folder (``artifacts/models/<name>/`` of the test city) holds ``multitask.pt``
(``weights_only``-loadable: the heads' and tail's tensors, and a ``meta`` of plain values:
head spec, input size, temperatures, validation confusion, backbone provenance) and
``metrics.json`` (per head on the validation and the test city). The frozen part of the
backbone is never copied: it is the installed wheel's (its SHA-256 is recorded and checked).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.config import DescriptorConfig
from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import TrainConfig, to_dict
from bsdpipe.stages.descriptors import ray_offsets_deg
from bsdpipe.vision import backbone as bb
from bsdpipe.vision import fused
from bsdpipe.vision import multitask as mt
from bsdpipe.vision.panorama import decode_crops, panorama_dir, read_crops, stage_name

log = logging.getLogger(__name__)

MODEL_FILE = "multitask.pt"
CACHE_BLOCKS = 2


def _torch():
    import torch

    return torch


def capture_crops(version: Any, set_name: str | None, size: int
                  ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(crops (n, 4, S, S, 3) uint8 RGB in FBLR order, node ids (n,), pano ids) of every
    panorama of the set with its four crops."""
    tab = read_crops(version, set_name)
    if tab.num_rows == 0:
        raise InputError(f"{version.path}: no crops in stage {stage_name(set_name)}; "
                         "ingest panoramas first.")
    keys, rows, odd = four_view_rows(tab)
    if odd:
        raise InputError(f"{version.path}: stage {stage_name(set_name)} has panoramas whose "
                         "crops are not the four views F, B, L, R; re-run ingest-panoramas.")
    col = tab.column("image")
    blobs = [col[int(r)].as_py() for r in rows.ravel()]
    x = decode_crops(blobs, size).reshape(-1, 4, size, size, 3) if blobs else \
        np.zeros((0, 4, size, size, 3), np.uint8)
    node = tab.column("node_id").to_numpy().astype(np.int64)
    return x, node[rows[:, 0]].copy(), keys


def four_view_rows(tab: Any) -> tuple[list[str], np.ndarray, bool]:
    """(pano ids, (n, 4) row indices of their F, B, L, R crops, whether some panorama has
    four crops that are not the four views) of every panorama of a crops table with exactly
    the four views; panoramas missing a view are left out."""
    pano = np.asarray(tab.column("pano_id").to_pylist(), dtype=object)
    view = tab.column("view").to_numpy().astype(np.int64)
    order = np.lexsort((view, pano))
    keys, start, count = np.unique(pano[order], return_index=True, return_counts=True)
    four = count == 4
    rows = order[start[four][:, None] + np.arange(4)] if four.any() else \
        np.zeros((0, 4), np.int64)
    ok = (view[rows] == np.arange(4)).all(1)
    return [str(k) for k in keys[four][ok]], rows[ok], bool((~ok).any())


def capture_targets(version: Any, nodes: np.ndarray, spec: mt.HeadSpec) -> mt.Targets:
    """Labels of the captures snapped to ``nodes``: BSD bits (FBLR) and the spec's layers."""
    from bsdpipe.stages.layers import load_layers
    from bsdpipe.store.graph_io import load_graph_arrays

    ga = load_graph_arrays(version)
    if len(nodes) and nodes.max() >= len(ga.bsd):
        raise InputError(f"{version.path}: panoramas snapped to node ids not in the graph; the "
                         "graph was rebuilt after ingest: re-run ingest-panoramas.")
    bsd = ga.bsd[nodes].astype(np.int64)
    y = mt.Targets(np.stack([(bsd >> b) & 1 for b in (3, 2, 1, 0)], 1))
    if spec.junction_bands:
        y.junction_m = capture_junction_m(version, nodes, max(spec.junction_bands),
                                          y.bsd[:, :2].astype(bool))
    if spec.gap_rays:
        y.gap_rays = capture_gap_rays(version, nodes, spec.gap_rays, y.bsd[:, 2:].astype(bool))
    for name, vals, _ in load_layers(version, ga, list(spec.layers)):
        v = np.asarray(vals, np.int64)[nodes]
        if name in mt.SIDE_LAYERS:
            y.side[name] = np.stack([v & 1, (v >> 1) & 1], 1)  # bit 0 left, bit 1 right
        else:
            y.capture[name] = v
    return y


def _node_frame(version: Any):
    """The version's map, its graph nodes' frame and its descriptor config
    (:func:`bsdpipe.stages.layers.node_frame`)."""
    from bsdpipe.stages.layers import node_frame

    return node_frame(version)


def capture_gap_rays(version: Any, nodes: np.ndarray, n_rays: int,
                     lr: np.ndarray | None = None) -> np.ndarray:
    """(n, 2, 2 r - 1) 0/1 gap-ray targets (``Targets.gap_rays``) of the graph nodes
    ``nodes``, left then right: the label's own rays (``ray_offsets_deg``, first hits of the
    map's buildings within ``radius_m``) and neighbouring rays' non-touching buildings
    (``ray_splits``), with the version's descriptor config; checked against the nodes' L / R
    bits ``lr`` (n, 2) when given (the label's rule on the same hits)."""
    from shapely import STRtree

    from bsdpipe.stages.descriptors import (
        first_hits,
        gap_from_hits,
        ray_offsets_deg,
        ray_splits,
        touching_pairs,
    )

    md, x, y, h, _, dcfg = _node_frame(version)
    off = ray_offsets_deg(dcfg)
    if len(off) != n_rays:
        raise InputError(f"{version.path}: its gap rule casts {len(off)} rays a side, the "
                         f"model's gap-ray head {n_rays}; train it with this city's rule.")
    bld = md.building_geoms()
    n = len(nodes)
    if n == 0 or len(bld) == 0:
        return np.zeros((n, 2, 2 * n_rays - 1), np.uint8)
    btree = STRtree(bld)
    centre = np.stack([h[nodes] - 90.0, h[nodes] + 90.0], 1)  # (n, 2): left, right
    ang = (centre[:, :, None] + off[None, None, :]).reshape(-1)
    org = np.repeat(np.stack([x[nodes], y[nodes]], 1), 2 * n_rays, axis=0)
    hit, _ = first_hits(org, ang, bld, dcfg.radius_m, btree)
    hit = hit.reshape(2 * n, n_rays)
    touch = touching_pairs(bld, dcfg.touch_tolerance_m, btree)
    if lr is not None:
        gap = gap_from_hits(hit, touch, len(bld), dcfg.gap_min_open_rays).reshape(n, 2)
        if not np.array_equal(gap, lr):
            bad = int((gap != lr).any(1).sum())
            raise InputError(f"{version.path}: the map's gap rays disagree with the graph's "
                             f"L / R bits at {bad} capture node(s); the map or graph was "
                             "rebuilt apart: rebuild the city.")
    out = np.concatenate([hit >= 0, ray_splits(hit, touch, len(bld))], 1)
    return out.reshape(n, 2, -1).astype(np.uint8)


def capture_junction_m(version: Any, nodes: np.ndarray, max_m: float,
                       fb: np.ndarray | None = None) -> np.ndarray:
    """(n, 2) metres to the nearest junction ahead / behind of the graph nodes ``nodes`` by
    the F / B rule widened to ``max_m`` (:func:`bsdpipe.stages.descriptors.junction_distances`),
    with the version's descriptor config and layer rule; checked against the nodes' F / B
    bits ``fb`` (n, 2) when given."""
    from bsdpipe.stages.descriptors import junction_distances

    md, x, y, h, seg, dcfg = _node_frame(version)
    d = junction_distances(x[nodes], y[nodes], h[nodes], md.junctions_xy(),
                           md.building_geoms(), dcfg, max_m=max_m,
                           node_layer=md.roads["layer"].to_numpy()[seg][nodes],
                           junction_layers=md.junctions["layers"].to_list())
    if fb is not None and not np.array_equal(d <= dcfg.radius_m, fb):
        bad = int((~((d <= dcfg.radius_m) == fb)).any(1).sum())
        raise InputError(f"{version.path}: the map's junction distances disagree with the "
                         f"graph's F / B bits at {bad} capture node(s); the map or graph "
                         "was rebuilt apart: rebuild the city.")
    return d


def crop_geometry(version: Any, set_name: str | None) -> dict[str, float]:
    """The crops' field of view of a panorama set: hfov, vfov (0: square) and centre
    elevation in degrees, from its ``artifact.json`` (90 x 90 deg square when unrecorded)."""
    from bsdpipe.store.artifacts import resolve
    from bsdpipe.vision.panorama import set_key

    _, meta = resolve(version, "panoramas", set_key(set_name))
    crop = ((meta or {}).get("info") or {}).get("crop") or {}
    hf = float(crop.get("hfov_deg") or 90.0)
    vf = float(crop.get("vfov_deg") or 0.0)
    return {"hfov_deg": hf, "vfov_deg": 0.0 if vf in (0.0, hf) else vf,
            "centre_el_deg": float(crop.get("centre_el_deg") or 0.0)}


def spec_of(cfg: TrainConfig) -> mt.HeadSpec:
    # the cache is taken two blocks before the end at least, so that frozen and fine-tuned
    # runs of up to two blocks share one cache
    spec = mt.HeadSpec(layers=tuple(cfg.layers),
                       start=bb.N_BLOCKS - max(cfg.finetune_blocks, CACHE_BLOCKS),
                       hidden=cfg.hidden, dropout=cfg.dropout, trainable=cfg.finetune_blocks,
                       junction_bands=tuple(cfg.junction_bands), context=cfg.context,
                       gap_rays=len(ray_offsets_deg(DescriptorConfig())) if cfg.gap_rays else 0,
                       pool_grid=tuple(cfg.pool_grid))
    spec.check()
    return spec


def _city_data(wh: Any, city: str, set_name: str | None, cfg: TrainConfig, spec: mt.HeadSpec,
               net: Any, limit: int | None = None, seed: int = 0, flip: bool = False
               ) -> dict[str, Any]:
    """A city's cached activations and labels (``acts_flip``: of the mirrored crops, or
    None), at most ``limit`` captures drawn with ``seed``."""
    v = wh.current(city)
    acts, nodes, panos = cached_activations(v, set_name, cfg.size, spec.start, net)
    acts_f = cached_activations(v, set_name, cfg.size, spec.start, net, flip=True)[0] \
        if flip else None
    if limit is not None and len(nodes) > limit:
        keep = np.sort(np.random.default_rng(seed).choice(len(nodes), limit, replace=False))

        def take(a: np.ndarray) -> np.ndarray:
            a4 = a.reshape(len(nodes), 4, *a.shape[1:])
            return np.ascontiguousarray(a4[keep]).reshape(-1, *a.shape[1:])

        acts, acts_f = take(acts), None if acts_f is None else take(acts_f)
        nodes, panos = nodes[keep], [panos[i] for i in keep]
    y = capture_targets(v, nodes, spec)
    return {"version": v, "acts": acts, "acts_flip": acts_f, "y": y, "nodes": nodes,
            "panos": panos}


def cached_activations(version: Any, set_name: str | None, size: int, start: int, net: Any,
                       flip: bool = False) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The frozen trunk's activations of every capture of a panorama set (4n, C, h, w)
    float16, with the captures' nodes and pano ids: computed once per (set as written, input
    size, start block, backbone file) and kept as the city's derived artifact
    ``trunk-<set>-<digest>`` (what a retraining of the heads reuses). ``flip``: of the
    crops mirrored left to right, in the same order (artifact ``trunk-<set>-flip-<digest>``;
    the trunk's padding is not symmetric, so these are computed, not mirrored activations)."""
    import hashlib

    from bsdpipe.store.artifacts import Artifacts, resolve
    from bsdpipe.vision.panorama import set_key

    _, meta = resolve(version, "panoramas", set_key(set_name))
    key = json.dumps({"set": set_key(set_name), "created": (meta or {}).get("created"),
                      "size": size, "start": start, "backbone": bb.WEIGHTS_SHA256,
                      "version": version.name, **({"flip": True} if flip else {})},
                     sort_keys=True)
    name = (f"trunk-{set_key(set_name)}-{'flip-' if flip else ''}"
            f"{hashlib.sha256(key.encode()).hexdigest()[:12]}")
    area = Artifacts.of(version)
    folder = area.path("derived", name)
    if (folder / "acts.npy").is_file() and (folder / "panos.json").is_file():
        try:
            return (np.load(folder / "acts.npy"), np.load(folder / "nodes.npy"),
                    json.loads((folder / "panos.json").read_text()))
        except (OSError, ValueError):  # a damaged cache is recomputed
            log.warning("%s: unreadable, recomputing it", folder)
    x, nodes, panos = capture_crops(version, set_name, size)
    if flip:
        x = mirrored(x)
    prog = Progress(len(x) * 4, f"backbone {set_key(set_name)}{' mirrored' if flip else ''}")
    acts = mt.trunk_activations(net, x.reshape(-1, *x.shape[2:]), start, progress=prog)
    prog.close()
    with area.write("derived", name, version, {"panoramas": set_key(set_name)},
                    {"what": "backbone trunk activations", "size": size, "start": start,
                     "captures": int(len(nodes)), "mirrored": flip}) as tmp:
        np.save(tmp / "acts.npy", acts)
        np.save(tmp / "nodes.npy", nodes)
        (tmp / "panos.json").write_text(json.dumps(panos))
    return acts, nodes, panos


def train_eyes(warehouse: str | Path, train_cities: Sequence[str], val_city: str,
               test_city: str, set_name: str | None = None, cfg: TrainConfig | None = None,
               name: str | None = None, test_set: str | None = None,
               train_sets: Sequence[str] | None = None) -> dict[str, Any]:
    """Train the multi-task model on ``train_cities``, calibrate on ``val_city`` (panorama
    set ``set_name`` for both), test on ``test_city`` (set ``test_set``, default the same:
    e.g. a set rendered with an appearance kept out of training); write the test city's model
    artifact ``<name>``. ``train_sets``: the training cities' panorama sets, pooled (default
    ``[set_name]``; e.g. the same locations rendered again with other appearance seeds)."""
    from bsdpipe.store.artifacts import Artifacts, check_name
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.models import software_versions

    cfg = cfg or TrainConfig(arch=mt.ARCH)
    torch = _torch()
    torch.set_num_threads(cfg.threads)
    roles = [*train_cities, val_city, test_city]
    if len(set(roles)) != len(roles):
        raise InputError(f"train: training cities {list(train_cities)}, validation city "
                         f"{val_city!r} and test city {test_city!r} must all differ.")
    if not train_cities:
        raise InputError("train: name at least one training city.")
    spec = spec_of(cfg)
    wh = Warehouse(warehouse)
    name = name or f"{mt.ARCH}-{(set_name or 'panoramas')}"
    check_name("models", name)
    test_set = set_name if test_set is None else test_set
    train_sets = list(train_sets) if train_sets else [set_name]
    geos = {}
    for c in roles:  # every check that can fail, before any work
        for s in (train_sets if c in train_cities else
                  [test_set if c == test_city else set_name]):
            panorama_dir(wh.current(c), s)
            geos[f"{c}/{stage_name(s)}"] = crop_geometry(wh.current(c), s)
    if len({json.dumps(g, sort_keys=True) for g in geos.values()}) > 1:
        raise InputError(f"train: the cities' panorama sets were cut at different crop "
                         f"geometries {geos}; render or ingest them with one geometry.")
    geo = geos[f"{test_city}/{stage_name(test_set)}"]
    t0 = time.perf_counter()
    net = bb.load_backbone()
    prov = bb.provenance()
    train = [_city_data(wh, c, s, cfg, spec, net, cfg.max_per_class, cfg.seed, cfg.flip_train)
             for c in train_cities for s in train_sets]
    acts = np.concatenate([d["acts"] for d in train])
    acts_f = np.concatenate([d["acts_flip"] for d in train]) if cfg.flip_train else None
    y = _concat_targets([d["y"] for d in train])
    val = _city_data(wh, val_city, set_name, cfg, spec, net, flip=cfg.flip_test)
    t_feat = time.perf_counter() - t0

    def val_score(m: Any) -> float:
        r = mt.head_report(mt.predict_logits(m, val["acts"], acts_flip=val["acts_flip"]),
                           val["y"], {})
        return r["junc"]["balanced_accuracy"] + r["gap"]["balanced_accuracy"]

    prog = Progress(len(y.bsd) * cfg.epochs, "train heads")
    model, hist, scores = mt.train_heads(
        acts, y, spec, net, epochs=cfg.epochs, batch_captures=cfg.batch_size, lr=cfg.lr,
        weight_decay=cfg.weight_decay, seed=cfg.seed, progress=prog, acts_flip=acts_f,
        score=val_score, keep_best=cfg.epoch_rule == "best-val")
    prog.close()
    del acts, acts_f
    t_train = time.perf_counter() - t0
    z_val = mt.predict_logits(model, val["acts"], acts_flip=val["acts_flip"])
    temps = mt.fit_temperatures(z_val, val["y"])
    rep_val = mt.head_report(z_val, val["y"], temps)
    test = _city_data(wh, test_city, test_set, cfg, spec, net, flip=cfg.flip_test)
    t1 = time.perf_counter()
    z_te = mt.predict_logits(model, test["acts"], acts_flip=test["acts_flip"])
    rep_te = mt.head_report(z_te, test["y"], temps)
    secs = time.perf_counter() - t0
    result: dict[str, Any] = {
        "name": name, "arch": mt.ARCH, "input_size": cfg.size, "set": stage_name(set_name),
        "train_sets": [stage_name(s) for s in train_sets],
        "test_set": stage_name(test_set), "crop": geo,
        "train_cities": list(train_cities), "val_city": val_city, "test_city": test_city,
        "config": to_dict(cfg), "spec": spec.to_meta(), "backbone": prov,
        "train_captures": int(len(y.bsd)), "loss_history": [round(h, 5) for h in hist],
        # per epoch: the validation city's junction + gap balanced accuracy (sum), and the
        # epoch kept by ``epoch_rule`` (1-based)
        "val_score_history": [round(v, 5) for v in scores],
        "epoch_kept": (int(np.argmax(scores)) + 1 if cfg.epoch_rule == "best-val"
                       else cfg.epochs),
        "temperatures": temps, "validation": rep_val, "test": rep_te,
        "seconds": {"features": round(t_feat, 1), "train": round(t_train - t_feat, 1),
                    "total": round(secs, 1), "test_heads": round(time.perf_counter() - t1, 2)},
        # the two tasks' held-out balanced accuracies in the shape the ``best`` rule reads
        "metrics": {"junc": {"test_balanced": {"accuracy": rep_te["junc"]["balanced_accuracy"]}},
                    "bgap": {"test_balanced": {"accuracy": rep_te["gap"]["balanced_accuracy"]}}},
    }
    held = round(0.5 * (rep_te["junc"]["balanced_accuracy"] + rep_te["gap"]["balanced_accuracy"]), 6)
    meta = {"arch": mt.ARCH, "width": 1.0, "input_size": cfg.size, "spec": spec.to_meta(),
            "crop": geo, "flip_test": bool(cfg.flip_test),
            "temperatures": temps, "confusion": _confusion_meta(rep_val),
            "backbone_sha256": prov["sha256"], "train_cities": list(train_cities),
            "val_city": val_city, "test_city": test_city, "set": stage_name(set_name),
            "held_out_balanced_accuracy": held, "software": software_versions()}
    trainable = {k: v for k, v in model.state_dict().items()}
    tv = wh.current(test_city)
    from bsdpipe.store.artifacts import origin

    inputs = {"train_cities": {c: origin(wh.current(c)) for c in train_cities},
              "val_city": {val_city: origin(wh.current(val_city))},
              "test_city": {test_city: origin(tv)}, "set": stage_name(set_name),
              "train_sets": [stage_name(s) for s in train_sets],
              "backbone": {k: prov[k] for k in ("package", "package_version", "sha256")}}
    info = {"arch": mt.ARCH, "input_size": cfg.size, "set": stage_name(set_name),
            "train_cities": list(train_cities), "val_city": val_city, "test_city": test_city,
            "held_out_balanced_accuracy": held, "layers": list(spec.layers),
            "test_balanced_accuracy": {"junc": rep_te["junc"]["balanced_accuracy"],
                                       "bgap": rep_te["gap"]["balanced_accuracy"]},
            "software": software_versions()}
    result["held_out_balanced_accuracy"] = held
    area = Artifacts.of(tv)
    with area.write("models", name, tv, inputs, info) as tmp:
        torch.save({"state_dict": trainable, "meta": meta}, tmp / MODEL_FILE)
        (tmp / "metrics.json").write_text(json.dumps(result, indent=2, default=float))
        from bsdpipe.vision.figures import reliability_figure

        pb = mt.sigmoid(z_te["bsd"] / temps["bsd"])
        curves = {k: {"p": pb[:, sl], "y": test["y"].bsd[:, sl], **rep_te[k]}
                  for k, sl in (("junc", slice(0, 2)), ("gap", slice(2, 4)))}
        for n in spec.side_layers:
            curves[n] = {"p": mt.sigmoid(z_te[n] / temps[n]), "y": test["y"].side[n], **rep_te[n]}
        reliability_figure(tmp / "reliability.png", curves,
                           f"{name}: held-out {test_city} ({stage_name(test_set)}), "
                           f"temperatures fitted on {val_city}")
    result["path"] = str(area.path("models", name))
    result["model_bytes"] = (Path(result["path"]) / MODEL_FILE).stat().st_size
    return result


def _concat_targets(ts: list[mt.Targets]) -> mt.Targets:
    jm, gr = [t.junction_m for t in ts], [t.gap_rays for t in ts]
    return mt.Targets(np.concatenate([t.bsd for t in ts]),
                      {k: np.concatenate([t.side[k] for t in ts]) for k in ts[0].side},
                      {k: np.concatenate([t.capture[k] for t in ts]) for k in ts[0].capture},
                      None if any(m is None for m in jm) else np.concatenate(jm),
                      None if any(g is None for g in gr) else np.concatenate(gr))


def _confusion_meta(rep: dict[str, Any]) -> dict[str, Any]:
    """Per BSD bit and side layer: P(est 1 | true 0), P(est 0 | true 1) on validation."""
    out = {}
    for k, r in rep.items():
        if "p_est1_true0" in r:
            out[k] = {"p_est1_true0": r["p_est1_true0"], "p_est0_true1": r["p_est0_true1"],
                      "n": r["n"]}
        elif "confusion" in r:
            out[k] = {"confusion": r["confusion"]}
    return out


class EyesClassifier:
    """A trained multi-task model, ready to classify captures: ``logits`` gives every
    head's logits of captures' crops, ``calibrated`` their calibrated probabilities,
    ``probs_batch`` the calibrated P(bit) of each capture's four crops (FBLR). A model
    trained with ``flip_test`` (its meta) averages the logits of each crop and of its
    mirror image (twice the cost).

    Classification runs the model fused for inference (:mod:`bsdpipe.vision.fused`) on
    ``threads`` worker threads, each running torch on one thread; ``logits_reference`` is
    the training code's path (trunk activations, then the heads), kept as its reference."""

    def __init__(self, model_dir: str | Path, threads: int = 1, precision: str = "fp32"):
        torch = _torch()
        torch.set_num_threads(1)
        fused.check_precision(precision)
        self.workers = max(int(threads), 1)
        self.precision = precision
        p = Path(model_dir) / MODEL_FILE
        if not p.is_file():
            raise InputError(f"model file {p} not found; train one with `bsdpipe train`.")
        try:
            ck = torch.load(p, map_location="cpu", weights_only=True)
            meta = ck["meta"]
            spec = mt.HeadSpec(layers=tuple(meta["spec"]["layers"]), start=int(meta["spec"]["start"]),
                               hidden=int(meta["spec"]["hidden"]),
                               dropout=float(meta["spec"]["dropout"]),
                               trainable=meta["spec"].get("trainable"),
                               junction_bands=tuple(meta["spec"].get("junction_bands") or ()),
                               context=bool(meta["spec"].get("context", False)),
                               gap_rays=int(meta["spec"].get("gap_rays") or 0),
                               pool_grid=tuple(meta["spec"].get("pool_grid") or mt.POOL_GRID))
        except Exception as e:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, ...
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(f"model file {p}: not a bsdpipe multi-task model ({first[:200]}); "
                             "retrain it with `bsdpipe train`.") from None
        net = bb.load_backbone()
        if meta.get("backbone_sha256") != bb.WEIGHTS_SHA256:
            raise InputError(f"model file {p} was trained on another backbone file "
                             f"({str(meta.get('backbone_sha256'))[:16]}...); retrain it.")
        self.heads = mt.build_heads(spec, net)
        try:
            self.heads.load_state_dict(ck["state_dict"])
        except (RuntimeError, KeyError, TypeError) as e:
            raise InputError(f"model file {p}: weights do not fit its head spec "
                             f"({str(e).splitlines()[0][:200]}); retrain it.") from None
        self.heads.eval()
        self.trunk = net
        self.spec = spec
        self.meta = meta
        self.size = int(meta["input_size"])
        self.temps = {k: float(v) for k, v in meta["temperatures"].items()}
        self.crop = dict(meta.get("crop") or {"hfov_deg": 90.0, "vfov_deg": 0.0,
                                               "centre_el_deg": 0.0})
        self.dir = Path(model_dir)
        self.flip_test = bool(meta.get("flip_test", False))
        self.fused = fused.build(net, self.heads, spec.start, self.size)

    def _run(self, n: int, load: Any) -> dict[str, np.ndarray]:
        z = fused.run(self.fused, n, load, self.size, self.workers, self.precision)
        if not self.flip_test:
            return z
        zf = fused.run(self.fused, n, lambda i, j: mirrored(load(i, j)), self.size,
                       self.workers, self.precision)
        return {k: 0.5 * (z[k] + zf[k]) for k in z}

    def logits(self, crops_rgb: np.ndarray) -> dict[str, np.ndarray]:
        """Every head's logits of n captures' crops (n, 4, S, S, 3) uint8 RGB (S the
        model's input size); a capture's numbers do not depend on the others."""
        x = np.asarray(crops_rgb)
        if x.shape[1:] != (4, self.size, self.size, 3):
            raise InputError(f"classify: captures of shape {x.shape[1:]}, the model takes "
                             f"(4, {self.size}, {self.size}, 3) crops; resize them first.")
        return self._run(len(x), lambda i, j: x[i:j])

    def logits_encoded(self, blobs: list[bytes]) -> dict[str, np.ndarray]:
        """``logits`` of the captures whose encoded crops are ``blobs`` (4 per capture, FBLR
        order), decoded in the worker threads."""
        if len(blobs) % 4:
            raise InputError(f"classify: {len(blobs)} crops are not whole captures of 4.")

        def load(i: int, j: int) -> np.ndarray:
            return decode_crops(blobs[4 * i:4 * j], self.size).reshape(j - i, 4, self.size,
                                                                         self.size, 3)

        return self._run(len(blobs) // 4, load)

    def logits_reference(self, crops_rgb: np.ndarray) -> dict[str, np.ndarray]:
        """``logits`` the training code's way: the trunk's float16 activations in batches
        of 128 crops, then the heads (the reference of the fused path; slower)."""
        n = len(crops_rgb)
        flat = crops_rgb.reshape(n * 4, *crops_rgb.shape[2:])
        acts = mt.trunk_activations(self.trunk, flat, self.spec.start)
        acts_f = mt.trunk_activations(self.trunk, mirrored(flat), self.spec.start) \
            if self.flip_test else None
        return mt.predict_logits(self.heads, acts, acts_flip=acts_f)

    def calibrated(self, z: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for k, v in z.items():
            t = self.temps.get(k, 1.0)
            out[k] = mt.softmax(v / t) if k in mt.CAPTURE_LAYERS else mt.sigmoid(v / t)
        return out

    def probs_batch(self, crops_bgr: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """(n, 4) calibrated P(bit) in FBLR order of n captures' crops (n, 4, s, s, 3) BGR
        of any size, with their (n, 4) seen flags (an unseen view: 0.5). A capture's
        numbers never depend on the batch (``logits``)."""
        import cv2

        seen = np.asarray(seen, bool)
        p = np.full((len(crops_bgr), 4), 0.5)
        idx = np.flatnonzero(seen.any(1))
        if len(idx):
            x = np.stack([[cv2.resize(c, (self.size, self.size), interpolation=cv2.INTER_AREA)
                           [..., ::-1] for c in crops_bgr[i]] for i in idx])
            p[idx] = self.calibrated(self.logits(x))["bsd"]
        return np.where(seen, p, 0.5)

    def probs(self, crops_bgr: np.ndarray, seen: np.ndarray) -> np.ndarray:
        return self.probs_batch(crops_bgr[None], np.asarray(seen)[None])[0]


def mirrored(crops: np.ndarray) -> np.ndarray:
    """Crops (..., S, S, 3) mirrored left to right (contiguous)."""
    return np.ascontiguousarray(np.asarray(crops)[..., ::-1, :])


def is_multitask(model_dir: str | Path) -> bool:
    return (Path(model_dir) / MODEL_FILE).is_file()


def classify_table(model: EyesClassifier, tab: Any, batch: int = 64
                   ) -> tuple[np.ndarray, dict[str, Any]]:
    """Calibrated P(bit) of every crop row of a crops table (NaN where the panorama lacks a
    view), and per panorama (``pano_id`` key) the layer heads' estimates: {layer: (value,
    probability of that value)} for capture layers, {side layer: (n, 2) P(L), P(R)}."""
    keys, rows4, _ = four_view_rows(tab)
    probs = np.full(tab.num_rows, np.nan, np.float32)
    layers: dict[str, Any] = {"pano_id": []}
    col = tab.column("image")
    full = list(zip(keys, rows4, strict=True))
    prog = Progress(len(full), "classify captures")
    for i in range(0, len(full), batch):
        part = full[i:i + batch]
        rows = np.concatenate([r for _, r in part])
        z = model.logits_encoded([col[int(r)].as_py() for r in rows])
        cal = model.calibrated(z)
        probs[rows] = cal["bsd"].ravel()
        layers["pano_id"] += [str(k) for k, _ in part]
        for n in model.spec.capture_layers:
            layers.setdefault(n, []).append(cal[n])
        for n in model.spec.side_layers:
            layers.setdefault(n, []).append(cal[n])
        prog.update(len(part))
    prog.close()
    for n in [*model.spec.capture_layers, *model.spec.side_layers]:
        layers[n] = np.concatenate(layers[n]) if layers.get(n) else np.zeros((0, 2))
    return probs, layers
