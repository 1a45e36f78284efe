"""CNN classifiers DETECT_JUNC (front/back crops) and DETECT_BGAP (left/right crops).

Labels come from the map: a crop of view V of a panorama snapped to node n is positive for
its task when the ground-truth BSD bit of V is set (F bit 3, B bit 2, L bit 1, R bit 0).
Training is balanced (equal positives and negatives, sampled from the training cities),
a validation split of the training cities picks the epoch, and the test is a city not used
in training: metrics on a balanced test subset (the paper's protocol) and on all its crops.

Two networks in plain torch (torchvision does not import beside this torch build):

- ``small``: 4 conv blocks (conv3x3-BN-ReLU, the first with stride 2, the others followed
  by a 2x2 max-pool; 16/32/64/128 x width channels) -> 2x2 average pool -> dropout ->
  linear; default input 48 px. Fast on CPU.
- ``alexnet``: the AlexNet layout (conv 11/4, 5, 3, 3, 3 with max-pools, then 3 fully
  connected layers) at half width, BatchNorm in place of LRN, no pre-training (Places205
  weights are not reachable here); default input 67 px (the paper: 227; CPU-sized here).

Models: the test city's artifact ``artifacts/models/<name>/`` with ``{junc,bgap}.pt``
(state_dict + meta) and ``metrics.json`` (:mod:`bsdpipe.vision.models`). Estimates: the
city's artifact ``artifacts/estimates/<name>/estimates.parquet`` (node_id, bsd, p_front,
p_back, p_left, p_right, pano_id, source); the reverse-direction node of each snapped location gets
the swapped estimate (F<->B, L<->R) unless it has a panorama of its own.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import ARCHS, VIEW_BIT, VIEWS, TrainConfig, to_dict
from bsdpipe.store import parquet_meta
from bsdpipe.store.layout import ESTIMATES_FILE
from bsdpipe.vision.panorama import (
    decode_crops,
    panorama_dir,
    read_crops,
    read_index,
    stage_name,
)

log = logging.getLogger(__name__)

TASKS: dict[str, tuple[int, int]] = {"junc": (0, 1), "bgap": (2, 3)}  # view indices
MEAN, STD = 0.45, 0.25


def _torch():
    import torch

    return torch


# ---------------------------------------------------------------------------------------
# networks
# ---------------------------------------------------------------------------------------

def build_net(arch: str, width: float = 1.0):
    torch = _torch()
    nn = torch.nn

    def ch(c: int) -> int:
        return max(4, round(c * width))

    if arch == "small":
        # first block downsamples with a stride-2 conv (cheaper than conv + pool at full size)
        layers: list[Any] = [nn.Conv2d(3, ch(16), 3, stride=2, padding=1, bias=False),
                             nn.BatchNorm2d(ch(16)), nn.ReLU(inplace=True)]
        cin = ch(16)
        for c in (32, 64, 128):
            layers += [nn.Conv2d(cin, ch(c), 3, padding=1, bias=False), nn.BatchNorm2d(ch(c)),
                       nn.ReLU(inplace=True), nn.MaxPool2d(2)]
            cin = ch(c)
        return nn.Sequential(*layers, nn.AdaptiveAvgPool2d(2), nn.Flatten(), nn.Dropout(0.3),
                             nn.Linear(cin * 4, 1))
    if arch == "alexnet":
        c1, c2, c3, c4, c5 = ch(48), ch(128), ch(192), ch(192), ch(128)
        f = ch(1024)
        return nn.Sequential(
            nn.Conv2d(3, c1, 11, stride=4, padding=2), nn.BatchNorm2d(c1), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2),
            nn.Conv2d(c1, c2, 5, padding=2), nn.BatchNorm2d(c2), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2),
            nn.Conv2d(c2, c3, 3, padding=1), nn.BatchNorm2d(c3), nn.ReLU(inplace=True),
            nn.Conv2d(c3, c4, 3, padding=1), nn.BatchNorm2d(c4), nn.ReLU(inplace=True),
            nn.Conv2d(c4, c5, 3, padding=1), nn.BatchNorm2d(c5), nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2), nn.AdaptiveAvgPool2d(3), nn.Flatten(),
            nn.Dropout(0.5), nn.Linear(c5 * 9, f), nn.ReLU(inplace=True),
            nn.Dropout(0.5), nn.Linear(f, f), nn.ReLU(inplace=True),
            nn.Linear(f, 1),
        )
    raise InputError(f"unknown network {arch!r}; choose small or alexnet.")


def to_tensor(x: np.ndarray):
    """(N, S, S, 3) uint8 RGB -> normalised float tensor (N, 3, S, S)."""
    torch = _torch()
    t = torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2).float()
    return (t / 255.0 - MEAN) / STD


def predict_proba(model, x: np.ndarray, batch: int = 256) -> np.ndarray:
    """P(feature present) for each crop; float32 (N,)."""
    torch = _torch()
    model.eval()
    out = np.empty(len(x), np.float32)
    with torch.inference_mode():
        for i in range(0, len(x), batch):
            out[i:i + batch] = torch.sigmoid(model(to_tensor(x[i:i + batch]))[:, 0]).numpy()
    return out


def _augment(xb, gen):
    torch = _torch()
    n = xb.shape[0]
    flip = torch.rand(n, generator=gen) < 0.5
    xb = torch.where(flip[:, None, None, None], xb.flip(3), xb)
    gain = 1.0 + 0.25 * (torch.rand(n, 1, 1, 1, generator=gen) * 2 - 1)
    bias = 0.3 * (torch.rand(n, 1, 1, 1, generator=gen) * 2 - 1)
    return xb * gain + bias


def train_binary(x: np.ndarray, y: np.ndarray, cfg: TrainConfig,
                 x_val: np.ndarray | None = None, y_val: np.ndarray | None = None,
                 desc: str = "train") -> tuple[Any, list[dict[str, float]]]:
    """Train one binary classifier; returns (model with the best-validation-loss weights,
    per-epoch history of train loss / val loss / val accuracy)."""
    torch = _torch()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    model = build_net(cfg.arch, cfg.width)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = cfg.epochs * int(np.ceil(len(x) / cfg.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=max(steps, 1))
    lossf = torch.nn.BCEWithLogitsLoss()
    xt = to_tensor(x)
    yt = torch.from_numpy(np.asarray(y, np.float32))
    hist: list[dict[str, float]] = []
    best, best_state = float("inf"), None
    prog = Progress(steps, desc)
    for ep in range(cfg.epochs):
        model.train()
        perm = torch.randperm(len(xt), generator=gen)
        tot, cnt = 0.0, 0
        for i in range(0, len(xt), cfg.batch_size):
            idx = perm[i:i + cfg.batch_size]
            if len(idx) < 2:
                continue
            xb = xt[idx]
            if cfg.augment:
                xb = _augment(xb, gen)
            loss = lossf(model(xb)[:, 0], yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
            cnt += len(idx)
            prog.update()
        rec = {"epoch": ep + 1, "train_loss": tot / max(cnt, 1)}
        if x_val is not None and len(x_val):
            p = predict_proba(model, x_val)
            pv = np.clip(p, 1e-6, 1 - 1e-6)
            rec["val_loss"] = float(-np.mean(y_val * np.log(pv) + (1 - y_val) * np.log(1 - pv)))
            rec["val_accuracy"] = float(np.mean((p >= 0.5) == (y_val == 1)))
            if rec["val_loss"] < best:
                best = rec["val_loss"]
                best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        hist.append(rec)
        log.info("%s epoch %d: %s", desc, ep + 1, rec)
    prog.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return model, hist


def binary_metrics(y: np.ndarray, p: np.ndarray, thr: float = 0.5) -> dict[str, Any]:
    """Accuracy and per-class precision / recall (class 1 = feature present)."""
    y = np.asarray(y).astype(bool)
    yh = np.asarray(p) >= thr
    tp = int((y & yh).sum())
    tn = int((~y & ~yh).sum())
    fp = int((~y & yh).sum())
    fn = int((y & ~yh).sum())
    n = len(y)

    def div(a: int, b: int) -> float:
        return float(a / b) if b else float("nan")

    return {"n": n, "positives": int(y.sum()), "negatives": int((~y).sum()),
            "accuracy": div(tp + tn, n), "precision_1": div(tp, tp + fp), "recall_1": div(tp, tp + fn),
            "precision_0": div(tn, tn + fn), "recall_0": div(tn, tn + fp),
            "tp": tp, "fp": fp, "tn": tn, "fn": fn}


# ---------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------

def _graph_bsd(version: Any) -> np.ndarray:
    from bsdpipe.stages.graph import load_graph

    version.require("graph")
    g = load_graph(version.stage_path("graph"))
    nid = g.nodes["node_id"].to_numpy().astype(np.int64)
    out = np.zeros(int(nid.max()) + 1 if len(nid) else 0, np.int16)
    out[nid] = g.nodes["bsd"].to_numpy().astype(np.int16)
    return out


def labelled_crops(version: Any, set_name: str | None, task: str) -> dict[str, Any]:
    """Encoded crops of a task's views with their labels from the ground-truth BSD."""
    views = TASKS[task]
    tab = read_crops(version, set_name, views)
    if tab.num_rows == 0:
        raise InputError(f"{version.path}: no crops in stage {stage_name(set_name)}; "
                         "ingest panoramas first.")
    bsd = _graph_bsd(version)
    node = tab.column("node_id").to_numpy().astype(np.int64)
    view = tab.column("view").to_numpy().astype(np.int64)
    if node.max() >= len(bsd):
        raise WarehouseError(f"{version.path}: crops reference node ids not in the graph; the "
                             "graph was rebuilt after ingest: re-run ingest-panoramas.")
    bits = np.array([VIEW_BIT[v] for v in VIEWS])[view]
    label = ((bsd[node] >> bits) & 1).astype(np.int64)
    return {"blobs": tab.column("image").to_pylist(), "label": label, "node": node, "view": view}


def _balanced(label: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    pos, neg = np.flatnonzero(label == 1), np.flatnonzero(label == 0)
    m = min(len(pos), len(neg), k)
    return np.sort(np.r_[rng.choice(pos, m, replace=False), rng.choice(neg, m, replace=False)])


def _save_model(model, path: Path, meta: dict[str, Any]) -> None:
    torch = _torch()
    torch.save({"state_dict": model.state_dict(), "meta": meta}, path)


def load_model(folder: str | Path, task: str):
    """(model in eval mode, meta) from ``<folder>/<task>.pt``."""
    torch = _torch()
    p = Path(folder) / f"{task}.pt"
    if not p.is_file():
        raise InputError(f"model file {p} not found; train one with `bsdpipe train`.")
    try:  # weights_only: tensors and plain containers only, never arbitrary objects / code
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, ...
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(f"model file {p}: not a bsdpipe model (refused to load: {first[:200]}); "
                         "retrain it with `bsdpipe train`.") from None
    meta = _check_model_meta(p, ck)
    model = build_net(meta["arch"], meta["width"])
    try:
        model.load_state_dict(ck["state_dict"])
    except (RuntimeError, KeyError, TypeError) as e:
        first = str(e).strip().splitlines()[0]
        raise InputError(f"model file {p}: weights do not fit a {meta['arch']!r} net "
                         f"({first[:200]}); retrain it with `bsdpipe train`.") from None
    model.eval()
    return model, meta


#: the model file's ``meta`` schema: key -> accepted types (required keys)
MODEL_META = {"arch": (str,), "width": (int, float), "input_size": (int,)}
#: optional keys: key -> accepted types
MODEL_META_OPTIONAL = {"mean": (int, float, list, tuple), "std": (int, float, list, tuple),
                       "task": (str,), "views": (list, tuple, str)}


def _check_model_meta(p: Path, ck: Any) -> dict[str, Any]:
    if not isinstance(ck, dict) or not isinstance(ck.get("meta"), dict) or \
            not isinstance(ck.get("state_dict"), dict):
        raise InputError(f"model file {p}: not a bsdpipe model (want a dict with 'meta' and "
                         "'state_dict'); retrain it with `bsdpipe train`.")
    meta = ck["meta"]
    bad = [k for k, t in MODEL_META.items()
           if not isinstance(meta.get(k), t) or isinstance(meta.get(k), bool)]
    bad += [k for k, t in MODEL_META_OPTIONAL.items()
            if k in meta and (not isinstance(meta[k], t) or isinstance(meta[k], bool))]
    if not bad and meta["arch"] not in ARCHS:
        bad.append(f"arch={meta['arch']!r} (known: {sorted(ARCHS)})")
    if not bad and not (0 < float(meta["width"]) <= 8 and 8 <= meta["input_size"] <= 1024):
        bad.append("width / input_size out of range")
    if bad:
        raise InputError(f"model file {p}: bad metadata {bad}; retrain it with `bsdpipe train`.")
    return meta


def train_classifiers(warehouse: str | Path, train_cities: Sequence[str], test_city: str,
                      set_name: str | None = None, cfg: TrainConfig | None = None,
                      name: str | None = None, test_set: str | None = None) -> dict[str, Any]:
    """Train JUNC + BGAP on ``train_cities``, test on ``test_city`` (panorama set
    ``test_set``, default ``set_name``); write the test city's model artifact ``<name>``
    (recording the versions it was made from). Returns the metrics."""
    cfg = cfg or TrainConfig()
    from bsdpipe.store.warehouse import Warehouse

    torch = _torch()
    torch.set_num_threads(cfg.threads)
    if test_city in train_cities:
        raise InputError(f"test city {test_city!r} is also a training city; hold it out.")
    if not train_cities:
        raise InputError("train: name at least one training city.")
    wh = Warehouse(warehouse)
    name = name or f"{cfg.arch}-{(set_name or 'panoramas')}"
    from bsdpipe.store.artifacts import check_name

    check_name("models", name)
    tv = wh.current(test_city)
    # every check that can fail, before any training: each city's panorama set is there
    test_set = set_name if test_set is None else test_set
    for c in [*train_cities, test_city]:
        panorama_dir(wh.current(c), test_set if c == test_city else set_name)
    rng = np.random.default_rng(cfg.seed)
    S = cfg.size
    result: dict[str, Any] = {"name": name, "arch": cfg.arch, "input_size": S,
                              "train_cities": list(train_cities), "test_city": test_city,
                              "set": stage_name(set_name), "config": to_dict(cfg), "metrics": {}}
    models, trained = {}, {}
    for task in TASKS:  # train both first: the test city is read only at the end
        t0 = time.perf_counter()
        blobs: list[bytes] = []
        labels = []
        per_city: dict[str, dict[str, int]] = {}
        for c in train_cities:
            d = labelled_crops(wh.current(c), set_name, task)
            blobs += d["blobs"]
            labels.append(d["label"])
            per_city[c] = {"crops": len(d["label"]), "positives": int(d["label"].sum())}
        label = np.concatenate(labels)
        sel = _balanced(label, cfg.max_per_class, rng)
        nval = round(len(sel) * cfg.val_fraction)
        perm = rng.permutation(sel)
        val_i, tr_i = np.sort(perm[:nval]), np.sort(perm[nval:])
        x_tr = decode_crops([blobs[i] for i in tr_i], S)
        x_va = decode_crops([blobs[i] for i in val_i], S)
        y_tr, y_va = label[tr_i], label[val_i]
        del blobs
        model, hist = train_binary(x_tr, y_tr, cfg, x_va, y_va, desc=f"train {task}")
        models[task] = model
        trained[task] = {
            "train": {"n": len(tr_i), "positives": int(y_tr.sum()), "per_city": per_city},
            "val": {"n": len(val_i), **({k: v for k, v in hist[-1].items() if k != "epoch"}
                                        if hist else {})},
            "history": hist, "train_seconds": round(time.perf_counter() - t0, 1),
        }
    for task, model in models.items():  # held-out city
        d = labelled_crops(tv, test_set, task)
        x_te = decode_crops(d["blobs"], S)
        t1 = time.perf_counter()
        p_te = predict_proba(model, x_te)
        t_inf = time.perf_counter() - t1
        bal = _balanced(d["label"], len(d["label"]), np.random.default_rng(cfg.seed + 1))
        m = {
            **trained[task],
            "test_balanced": binary_metrics(d["label"][bal], p_te[bal]),
            "test_all": binary_metrics(d["label"], p_te),
            "test_crops_per_s": round(len(x_te) / t_inf, 1) if t_inf > 0 else None,
        }
        result["metrics"][task] = m
        log.info("%s %s: balanced test accuracy %.3f", name, task, m["test_balanced"]["accuracy"])
    from bsdpipe.store.artifacts import Artifacts
    from bsdpipe.vision.models import training_record

    inputs, info = training_record({c: wh.current(c) for c in train_cities}, tv, result)
    meta = {"arch": cfg.arch, "width": cfg.width, "input_size": S, "mean": MEAN, "std": STD,
            "train_cities": list(train_cities), "test_city": test_city, "set": stage_name(set_name),
            "train_versions": inputs["train_cities"], "test_version": inputs["test_city"],
            "held_out_balanced_accuracy": info["held_out_balanced_accuracy"],
            "software": info["software"]}
    result.update(held_out_balanced_accuracy=info["held_out_balanced_accuracy"],
                  software=info["software"], train_versions=inputs["train_cities"])
    area = Artifacts.of(tv)
    with area.write("models", name, tv, inputs, info) as tmp:
        for task, model in models.items():
            _save_model(model, tmp / f"{task}.pt", {**meta, "task": task, "views": TASKS[task]})
        (tmp / "metrics.json").write_text(json.dumps(result, indent=2, default=float))
    result["path"] = str(area.path("models", name))
    return result


# ---------------------------------------------------------------------------------------
# estimates
# ---------------------------------------------------------------------------------------

def _reverse_bits(b: np.ndarray) -> np.ndarray:
    b = b.astype(np.uint8)
    return (((b >> 3) & 1) << 2 | ((b >> 2) & 1) << 3 | ((b >> 1) & 1) | (b & 1) << 1).astype(np.uint8)


def _with_layers(est: pl.DataFrame, layer_est: dict[str, Any]) -> pl.DataFrame:
    """The layer heads' estimates joined to each node's panorama: ``<layer>`` the value with
    the highest calibrated probability and ``<layer>_p`` that probability; side layers as
    ``<layer>`` bits (left bit 0, right bit 1) from P(L), P(R) >= 0.5 (swapped on reversed
    nodes) and ``<layer>_p_left`` / ``<layer>_p_right``."""
    cols: dict[str, Any] = {"pano_id": layer_est["pano_id"]}
    side = []
    for n, v in layer_est.items():
        if n == "pano_id":
            continue
        v = np.asarray(v)
        if v.ndim == 2 and n == "open":
            cols[f"{n}_p_left"] = v[:, 0].astype(np.float32)
            cols[f"{n}_p_right"] = v[:, 1].astype(np.float32)
            side.append(n)
        else:
            cols[n] = v.argmax(1).astype(np.uint8)
            cols[f"{n}_p"] = v.max(1).astype(np.float32)
    out = est.join(pl.DataFrame(cols), on="pano_id", how="left")
    rev = pl.col("source") == "reversed"
    for n in side:
        left = pl.when(rev).then(pl.col(f"{n}_p_right")).otherwise(pl.col(f"{n}_p_left"))
        right = pl.when(rev).then(pl.col(f"{n}_p_left")).otherwise(pl.col(f"{n}_p_right"))
        out = out.with_columns(left.alias(f"{n}_p_left"), right.alias(f"{n}_p_right"))
        out = out.with_columns(((pl.col(f"{n}_p_left") >= 0.5).cast(pl.UInt8)
                                | ((pl.col(f"{n}_p_right") >= 0.5).cast(pl.UInt8) * 2)).alias(n))
    return out


def classify_city(warehouse: str | Path, city: str, model: str, set_name: str | None = None,
                  model_city: str | None = None, model_dir: str | Path | None = None,
                  name: str | None = None, threads: int = 1,
                  precision: str = "fp32") -> dict[str, Any]:
    """Classify every ingested panorama of ``city`` into its estimates artifact ``<name>``;
    ``model`` is a model name of ``model_city`` (or ``best``); ``precision`` of a multi-task
    model's forward pass (``fused.PRECISIONS``)."""
    from bsdpipe.stages.graph import load_graph
    from bsdpipe.store.warehouse import Warehouse

    torch = _torch()
    torch.set_num_threads(threads)
    from bsdpipe.store.artifacts import Artifacts
    from bsdpipe.vision.models import find_model
    from bsdpipe.vision.panorama import panorama_staleness, set_key

    wh = Warehouse(warehouse)
    v = wh.current(city)
    warnings = []
    if model_dir is None:
        model_dir, entry = find_model(wh.current(model_city or city), model)
        model = entry["name"]  # "best" -> the model it resolved to
        warnings.append(entry["stale"])
    warnings.append(panorama_staleness(v, set_name))
    warnings = [w for w in warnings if w is not None]
    name = name or model
    idx = read_index(v, set_name)
    tab = read_crops(v, set_name)
    pano = np.asarray(tab.column("pano_id").to_pylist(), dtype=object)
    view = tab.column("view").to_numpy().astype(np.int64)
    probs = np.full(len(view), np.nan, np.float32)
    t0 = time.perf_counter()
    n_crops = 0
    from bsdpipe.vision.eyes import EyesClassifier, classify_table, is_multitask

    layer_est: dict[str, Any] = {}
    if is_multitask(model_dir):
        probs, layer_est = classify_table(EyesClassifier(model_dir, threads, precision), tab)
        n_crops = int(np.isfinite(probs).sum())
    elif precision != "fp32":
        raise InputError(f"{model_dir}: precision {precision} needs a multi-task model "
                         "(`bsdpipe train --arch effnet-lite0`); this one runs in fp32.")
    for task, views in ({} if layer_est else TASKS).items():
        net, meta = load_model(model_dir, task)
        sel = np.flatnonzero(np.isin(view, views))
        blobs = tab.column("image").take(sel).to_pylist()
        prog = Progress(len(sel), f"classify {task}")
        for i in range(0, len(sel), 1024):
            x = decode_crops(blobs[i:i + 1024], meta["input_size"])
            probs[sel[i:i + 1024]] = predict_proba(net, x)
            prog.update(len(x))
        prog.close()
        n_crops += len(sel)
    secs = time.perf_counter() - t0
    # crop-level metrics against the map's labels (same protocol as the train command's test)
    bsd_gt = _graph_bsd(v)
    node_c = tab.column("node_id").to_numpy().astype(np.int64)
    bits = np.array([VIEW_BIT[x] for x in VIEWS])[view]
    lab = (bsd_gt[node_c] >> bits) & 1
    crop_metrics = {}
    for task, views in TASKS.items():
        sel = np.flatnonzero(np.isin(view, views))
        bal = sel[_balanced(lab[sel], len(sel), np.random.default_rng(1))]
        crop_metrics[task] = {"test_balanced": binary_metrics(lab[bal], probs[bal]),
                              "test_all": binary_metrics(lab[sel], probs[sel])}
    frame = pl.DataFrame({"pano_id": pano.tolist(), "view": view, "p": probs})
    wide = frame.pivot(on="view", index="pano_id", values="p")
    names = {str(i): f"p_{n}" for i, n in enumerate(("front", "back", "left", "right"))}
    wide = wide.rename({k: v for k, v in names.items() if k in wide.columns})
    direct = idx.select("pano_id", "node_id", "location_id", "snap_m").join(wide, on="pano_id")
    # one estimate per node: the nearest panorama
    direct = direct.sort("node_id", "snap_m", "pano_id").unique("node_id", keep="first",
                                                                 maintain_order=True)
    pf, pb, pl_, pr = (direct[c].to_numpy() for c in ("p_front", "p_back", "p_left", "p_right"))
    bsd = ((pf >= 0.5).astype(np.uint8) << 3 | (pb >= 0.5).astype(np.uint8) << 2
           | (pl_ >= 0.5).astype(np.uint8) << 1 | (pr >= 0.5).astype(np.uint8))
    g = load_graph(v.stage_path("graph"))
    nodes = g.nodes.select("node_id", "location_id", "heading_deg", "bsd")
    # reverse twins: the other node of the same location, heading ~ opposite
    twin = (direct.select("node_id", "location_id", "pano_id")
            .join(nodes.select("node_id", "heading_deg"), on="node_id")
            .join(nodes.select(pl.col("node_id").alias("twin"), "location_id",
                               pl.col("heading_deg").alias("twin_heading")), on="location_id")
            .filter(pl.col("twin") != pl.col("node_id"))
            .filter(((pl.col("twin_heading") - pl.col("heading_deg")).abs() % 360 - 180).abs() < 90))
    est = pl.DataFrame({
        "node_id": direct["node_id"].cast(pl.Int32), "bsd": pl.Series(bsd, dtype=pl.UInt8),
        "p_front": pf, "p_back": pb, "p_left": pl_, "p_right": pr,
        "pano_id": direct["pano_id"], "source": ["direct"] * direct.height,
    })
    tw = twin.join(est.select("node_id", "bsd", "p_front", "p_back", "p_left", "p_right"),
                   on="node_id")
    tw = tw.filter(~pl.col("twin").is_in(est["node_id"].implode()))
    tw = tw.sort("twin", "pano_id").unique("twin", keep="first", maintain_order=True)
    rev = pl.DataFrame({
        "node_id": tw["twin"].cast(pl.Int32),
        "bsd": pl.Series(_reverse_bits(tw["bsd"].to_numpy()), dtype=pl.UInt8),
        "p_front": tw["p_back"], "p_back": tw["p_front"], "p_left": tw["p_right"],
        "p_right": tw["p_left"], "pano_id": tw["pano_id"], "source": ["reversed"] * tw.height,
    })
    est = pl.concat([est, rev.cast(est.schema)]).sort("node_id")
    for c in ("p_front", "p_back", "p_left", "p_right"):
        est = est.with_columns(pl.col(c).cast(pl.Float32))
    if layer_est:
        est = _with_layers(est, layer_est)
    # bit accuracy against the ground truth
    truth = est.join(nodes.select("node_id", pl.col("bsd").alias("true")), on="node_id")
    tb = truth["true"].to_numpy().astype(np.uint8)
    eb = truth["bsd"].to_numpy().astype(np.uint8)
    acc = {vname: round(float(np.mean(((tb >> VIEW_BIT[vname]) & 1) == ((eb >> VIEW_BIT[vname]) & 1))), 4)
           for vname in VIEWS}
    area = Artifacts.of(v)
    info = {"model": str(model_dir), "set": stage_name(set_name), "nodes": est.height,
            "bit_accuracy": acc, "source": "classify",
            "test_balanced_accuracy": {t: m["test_balanced"]["accuracy"]
                                       for t, m in crop_metrics.items()}}
    with area.write("estimates", name, v, {"model": model, "model_dir": str(model_dir),
                                           "panoramas": set_key(set_name)}, info) as tmp:
        parquet_meta.write_polars(est, tmp / ESTIMATES_FILE, "estimates", manifest=v.manifest(),
                                  extra={"model": model})
    return {"city": city, "model": model, "name": name,
            "path": str(area.path("estimates", name) / ESTIMATES_FILE),
            "artifact_warnings": warnings,
            "panoramas": direct.height, "nodes": est.height,
            "nodes_in_graph": nodes.height, "reversed": rev.height,
            "crops": n_crops, "crops_per_s": round(n_crops / secs, 1) if secs > 0 else None,
            "captures_per_s": round(n_crops / 4 / secs, 1) if secs > 0 and layer_est else None,
            "bit_accuracy": acc, "crop_metrics": crop_metrics}
