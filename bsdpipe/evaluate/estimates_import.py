"""Import an outside estimates table (Parquet or CSV: ``node_id, bsd`` and optionally the
per-bit probabilities ``p_front, p_back, p_left, p_right``) as a city's estimates artifact.

The file's ``node_id`` are the graph's *input* ids: for a capture graph (imported with
``bsdpipe graph import``) the ids of the nodes file (``source_node_id``), which are renumbered
densely on import; for a graph built from OSM, the graph's own node ids. They are mapped to
the current version's node ids; an id the graph does not have is one clear error naming the
file, how many ids are unknown and a few of them. ``bsd`` is an integer 0..15 or a
four-character FBLR string (``"1010"``).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError
from bsdpipe.store import parquet_meta
from bsdpipe.store.artifacts import Artifacts, check_name
from bsdpipe.store.layout import ESTIMATES_FILE
from bsdpipe.store.warehouse import Version, sha256_file

PROB_COLUMNS = ("p_front", "p_back", "p_left", "p_right")


def _read(path: Path) -> pl.DataFrame:
    if not path.is_file():
        raise InputError(f"estimates file {path}: no such file.")
    try:
        if path.suffix.lower() in (".csv", ".tsv", ".txt"):
            return pl.read_csv(path, separator="\t" if path.suffix.lower() == ".tsv" else ",",
                               schema_overrides={"bsd": pl.Utf8})
        return pl.read_parquet(path)
    except Exception as e:  # noqa: BLE001 - polars raises ComputeError, OSError, ...
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InputError(f"estimates file {path}: not a readable Parquet/CSV table "
                         f"({first[:160]}).") from None


def _bsd_column(frame: pl.DataFrame, path: Path) -> np.ndarray:
    col = frame["bsd"]
    if col.null_count():
        raise InputError(f"estimates file {path}: column bsd has {col.null_count()} null(s).")
    if col.dtype == pl.Utf8:
        txt = col.to_list()
        if all(re.fullmatch(r"[01]{4}", t) for t in txt):
            return np.array([int(t, 2) for t in txt], np.int64)
        if all(re.fullmatch(r"\d{1,2}", t) for t in txt):
            vals = np.array([int(t) for t in txt], np.int64)
        else:
            bad = next(t for t in txt if not re.fullmatch(r"[01]{4}|\d{1,2}", t))
            raise InputError(f"estimates file {path}: bsd value {bad!r} is neither 0..15 nor "
                             "a four-bit FBLR string like '1010'.")
    elif col.dtype.is_integer():
        vals = col.to_numpy().astype(np.int64)
    else:
        raise InputError(f"estimates file {path}: column bsd must be integers 0..15 or FBLR "
                         f"strings, got {col.dtype}.")
    if ((vals < 0) | (vals > 15)).any():
        raise InputError(f"estimates file {path}: bsd values outside 0..15 (a BSD has 4 bits).")
    return vals


def import_estimates(version: Version, file: str | Path, name: str | None = None
                     ) -> dict[str, Any]:
    """Map ``file``'s node ids through the graph of ``version`` and write it as the city's
    estimates artifact ``name`` (default: the file's stem). Returns a summary."""
    from bsdpipe.stages.graph import load_graph

    path = Path(file)
    name = check_name("estimates", name or re.sub(r"[^A-Za-z0-9._=+-]", "-", path.stem))
    frame = _read(path)
    missing = [c for c in ("node_id", "bsd") if c not in frame.columns]
    if missing:
        raise InputError(f"estimates file {path}: missing column(s) {missing}; an estimates "
                         "table has node_id (the graph's input ids) and bsd.")
    if not frame["node_id"].dtype.is_integer() or frame["node_id"].null_count():
        raise InputError(f"estimates file {path}: column node_id must be integers without "
                         f"nulls, got {frame['node_id'].dtype} with "
                         f"{frame['node_id'].null_count()} null(s).")
    version.require("graph")
    nodes = load_graph(version.stage_path("graph")).nodes
    id_col = "source_node_id" if "source_node_id" in nodes.columns else "node_id"
    src = nodes[id_col].to_numpy().astype(np.int64)
    dense = nodes["node_id"].to_numpy().astype(np.int64)
    order = np.argsort(src, kind="stable")
    src_sorted, dense_sorted = src[order], dense[order]
    ids = frame["node_id"].to_numpy().astype(np.int64)
    pos = np.clip(np.searchsorted(src_sorted, ids), 0, max(len(src_sorted) - 1, 0))
    known = (src_sorted[pos] == ids) if len(src_sorted) else np.zeros(len(ids), bool)
    city = version.path.parent.name
    if not known.all():
        bad = np.unique(ids[~known])
        raise InputError(
            f"estimates file {path}: {len(bad)} node id(s) not in the graph of {city} "
            f"{version.name} (e.g. {bad[:5].tolist()}); node_id must be the graph's input ids "
            f"({id_col}, {src.min() if len(src) else '-'}..{src.max() if len(src) else '-'}): "
            "estimates of another city or build?")
    uniq, cnt = np.unique(ids, return_counts=True)
    if (cnt > 1).any():
        raise InputError(f"estimates file {path}: duplicate node_id(s) (e.g. "
                         f"{uniq[cnt > 1][:5].tolist()}); give one estimate per node.")
    bsd = _bsd_column(frame, path)
    out = pl.DataFrame({"node_id": pl.Series(dense_sorted[pos], dtype=pl.Int32),
                        "bsd": pl.Series(bsd, dtype=pl.UInt8)})
    probs = [c for c in PROB_COLUMNS if c in frame.columns]
    if probs and len(probs) != len(PROB_COLUMNS):
        raise InputError(f"estimates file {path}: has {probs} but not all of "
                         f"{list(PROB_COLUMNS)}; give all four per-bit probabilities or none.")
    for c in probs:
        p = frame[c].cast(pl.Float64, strict=False)
        arr = p.fill_null(np.nan).to_numpy()
        if not (np.isfinite(arr) & (arr >= 0) & (arr <= 1)).all():
            raise InputError(f"estimates file {path}: column {c} has values missing or outside "
                             "[0, 1].")
        out = out.with_columns(p.cast(pl.Float32).alias(c))
    out = out.with_columns(pl.lit("imported").alias("source")).sort("node_id")
    area = Artifacts.of(version)
    inputs = {"file": str(path.resolve()), "sha256": sha256_file(path), "id_column": id_col}
    info = {"source": "import", "nodes": out.height, "nodes_in_graph": len(dense),
            "probabilities": bool(probs)}
    with area.write("estimates", name, version, inputs, info) as tmp:
        parquet_meta.write_polars(out, tmp / ESTIMATES_FILE, "estimates",
                                  manifest=version.manifest(), extra={"imported_from": str(path)})
    return {"city": city, "version": version.name, "name": name,
            "path": str(area.path("estimates", name) / ESTIMATES_FILE), "rows": out.height,
            "nodes_in_graph": len(dense), "id_column": id_col, "probabilities": bool(probs)}
