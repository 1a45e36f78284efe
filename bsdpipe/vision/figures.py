"""Figures of ingested panoramas: the panorama with its four view directions marked, the four
crops below it, each labelled with the ground-truth bit of its view (and the classifier's
probability when an estimates table is given). Matplotlib, Agg backend."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError
from bsdpipe.core.vision_config import VIEW_BIT, VIEW_OFFSETS_DEG, VIEWS
from bsdpipe.vision.panorama import decode_crops, read_crops, read_index, stage_name

CREDIT = "map data (c) OpenStreetMap contributors, ODbL 1.0"
VIEW_NAMES = {"F": "front (JUNC)", "B": "back (JUNC)", "L": "left (BGAP)", "R": "right (BGAP)"}


def _bsd_str(b: int) -> str:
    return format(int(b), "04b")


def pick_examples(index: pl.DataFrame, bsd_by_node: np.ndarray, patterns: Sequence[int],
                  seed: int = 0) -> list[str]:
    """One panorama id per requested BSD pattern (seeded choice among those that have it)."""
    rng = np.random.default_rng(seed)
    node = index["node_id"].to_numpy()
    b = bsd_by_node[node]
    out = []
    for p in patterns:
        cand = np.flatnonzero(b == p)
        if len(cand):
            out.append(index["pano_id"][int(rng.choice(cand))])
    return out


def example_figure(version: Any, out_path: str | Path, set_name: str | None = None,
                   pano_ids: Sequence[str] | None = None,
                   patterns: Sequence[int] = (0b1010, 0b1001, 0b0110, 0b0000),
                   estimates: pl.DataFrame | None = None, title: str = "",
                   seed: int = 0) -> list[dict[str, Any]]:
    """Write one PNG with a row block per panorama; returns what it shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bsdpipe.stages.graph import load_graph

    idx = read_index(version, set_name)
    g = load_graph(version.stage_path("graph"))
    nid = g.nodes["node_id"].to_numpy()
    bsd = np.zeros(int(nid.max()) + 1, np.int64)
    bsd[nid] = g.nodes["bsd"].to_numpy()
    if pano_ids is None:
        pano_ids = pick_examples(idx, bsd, patterns, seed)
    if not pano_ids:
        raise InputError(f"{version.path}/{stage_name(set_name)}: no panorama to show.")
    crops = read_crops(version, set_name)
    cp = np.asarray(crops.column("pano_id").to_pylist(), dtype=object)
    shown = []
    fig = plt.figure(figsize=(12, 9.4 * len(pano_ids)))
    outer = fig.add_gridspec(len(pano_ids), 1, hspace=0.12)
    for r, pid in enumerate(pano_ids):
        row = idx.filter(pl.col("pano_id") == pid).row(0, named=True)
        b = int(bsd[row["node_id"]])
        img = cv2.imread(row["path"], cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"panorama file {row['path']} unreadable; re-render or re-ingest.")
        img = img[..., ::-1]
        sel = np.flatnonzero(cp == pid)
        views = crops.column("view").take(sel).to_numpy()
        ims = decode_crops(crops.column("image").take(sel).to_pylist())
        inner = outer[r].subgridspec(2, 4, height_ratios=[2.0, 1.0], hspace=0.12, wspace=0.05)
        ax = fig.add_subplot(inner[0, :])
        ax.imshow(img)
        w = img.shape[1]
        for v, off in zip(VIEWS, VIEW_OFFSETS_DEG):
            rel = (row["heading_deg"] + off - row["yaw_deg"] + 180.0) % 360.0
            u = rel / 360.0 * w
            ax.axvline(u, color="yellow", lw=1.2, ls="--")
            ax.text(u, 18, v, color="black", fontsize=11, ha="center", va="top",
                    bbox={"facecolor": "yellow", "alpha": 0.8, "pad": 1.5})
        est_txt = ""
        if estimates is not None:
            e = estimates.filter(pl.col("node_id") == row["node_id"])
            if e.height:
                est_txt = f"   estimated BSD {_bsd_str(int(e['bsd'][0]))}"
        ax.set_title(f"{pid}  node {row['node_id']}  heading {row['heading_deg']:.0f} deg   "
                     f"ground-truth BSD (FBLR) {_bsd_str(b)}{est_txt}", fontsize=11)
        ax.axis("off")
        for k, v in enumerate(VIEWS):
            j = int(np.flatnonzero(views == k)[0])
            a = fig.add_subplot(inner[1, k])
            a.imshow(ims[j])
            bit = (b >> VIEW_BIT[v]) & 1
            feat = "junction" if v in "FB" else "gap"
            txt = f"{VIEW_NAMES[v]}: {feat} {'YES' if bit else 'no'}"
            if estimates is not None:
                e = estimates.filter(pl.col("node_id") == row["node_id"])
                if e.height:
                    col = {"F": "p_front", "B": "p_back", "L": "p_left", "R": "p_right"}[v]
                    txt += f"  p={float(e[col][0]):.2f}"
            a.set_title(txt, fontsize=10, color="darkgreen" if bit else "black")
            a.axis("off")
        shown.append({"pano_id": pid, "node_id": int(row["node_id"]), "bsd": _bsd_str(b)})
    top = max(a.get_position().y1 for a in fig.axes)
    fig.text(0.5, top + 0.03 / len(pano_ids), (title + "\n" if title else "") + CREDIT,
             fontsize=10, ha="center", va="bottom")
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path, dpi=80, bbox_inches="tight")
    plt.close(fig)
    return shown


def reliability_figure(path: str | Path, curves: dict[str, dict[str, Any]], title: str) -> None:
    """Reliability diagrams of binary heads: per head, the share of positives against the mean
    calibrated probability in 10 equal-width bins (the diagonal is perfect calibration), with
    the head's ECE and balanced accuracy in the legend. ``curves``: head -> {"p", "y",
    "ece", "balanced_accuracy"}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 5.6), dpi=110)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfectly calibrated")
    edges = np.linspace(0, 1, 11)
    for name, c in curves.items():
        p, y = np.asarray(c["p"], float).ravel(), np.asarray(c["y"], float).ravel()
        idx = np.clip(np.digitize(p, edges) - 1, 0, 9)
        xs = [p[idx == b].mean() for b in range(10) if (idx == b).sum() >= 5]
        ys = [y[idx == b].mean() for b in range(10) if (idx == b).sum() >= 5]
        ax.plot(xs, ys, marker="o", lw=1.5,
                label=f"{name}: ECE {c['ece']:.3f}, bal. acc. {c['balanced_accuracy']:.3f}")
    ax.set_xlabel("calibrated P(bit set)")
    ax.set_ylabel("share of views with the bit set")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="upper left")
    ax.text(0.99, 0.01, "estimated from rendered images; " + CREDIT, fontsize=6,
            ha="right", va="bottom", transform=ax.transAxes, color="0.4")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
