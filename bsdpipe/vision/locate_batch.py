"""``bsdpipe locate`` over a dataset of sequences in one process, and over a stream.

Dataset: a folder of sequence folders (each with a manifest or images) or a manifest with a
sequence column (``manifests.SEQUENCE_COLUMNS``). The model and the map are loaded once by
the parent; the sequences are located in ``workers`` processes forked from it (they share
its loaded model and graph), each sequence exactly as ``bsdpipe locate`` locates it alone
(same code, one capture at a time through the nets), so the results are the same as one
sequence at a time. With ``out``: one output folder per sequence plus ``summary.csv`` and
``summary.json``, all written to a temp folder and renamed into place.

Stream: captures appended to a folder (its manifest's new rows, else new image files) or
JSON lines on stdin (one capture per line, the columns of any manifest convention); each
capture is located as it arrives and its step printed as one JSON line.
"""

from __future__ import annotations

import csv
import json
import logging
import multiprocessing as mp
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from bsdpipe.core.errors import BsdpipeError, InputError
from bsdpipe.vision.manifests import CaptureSequence

log = logging.getLogger(__name__)

SUMMARY_FIELDS = ("sequence", "captures", "rejected", "state", "localised", "localised_at",
                  "first_localised", "confidence", "radius_m", "lon", "lat", "heading_deg",
                  "candidates", "error_m", "seconds", "error")


# ---------------------------------------------------------------------------------------
# reading a dataset
# ---------------------------------------------------------------------------------------

def read_dataset(images: str | Path, convention: str | None = None,
                 hfov_deg: float | None = None, manifest: str | None = None,
                 allow_outside: bool = False
                 ) -> list[tuple[str, CaptureSequence | None, str | None, Path | None]]:
    """[(name, sequence or None, error or None, folder)] of a dataset, or [] when ``images``
    is a single sequence. A sequence that cannot be read is kept with its error (the rest
    are located)."""
    from bsdpipe.vision.manifests import (
        MANIFEST_NAMES,
        find_dataset,
        read_manifest_sequences,
        read_manifest_table,
        read_sequence,
        sequence_column,
    )

    p = Path(images)
    man = p if p.is_file() else next(
        (p / n for n in ((manifest,) if manifest else MANIFEST_NAMES) if (p / n).is_file()), None)
    if man is not None and sequence_column(read_manifest_table(man).columns) is not None:
        seqs = read_manifest_sequences(man, man.parent, convention, hfov_deg, allow_outside)
        return [(n, s, None, man.parent) for n, s in seqs.items()]
    found = find_dataset(p, manifest)
    if not found:
        return []
    out: list[tuple[str, CaptureSequence | None, str | None, Path | None]] = []
    for name, folder in found:
        try:
            out.append((name, read_sequence(folder, convention, hfov_deg, allow_outside,
                                            manifest), None, folder))
        except BsdpipeError as e:
            out.append((name, None, str(e), folder))
    return out


def dataset_truth(truth: str | Path | None, items: list) -> dict[str, list[dict] | None]:
    """Truth per sequence: ``truth`` is a CSV with a sequence column (split by it) or a file
    name looked up in each sequence's folder (missing there: no truth for that one)."""
    from bsdpipe.vision.locate import read_truth
    from bsdpipe.vision.manifests import SEQUENCE_COLUMNS

    names = [n for n, *_ in items]
    if truth is None:
        return {n: None for n in names}
    t = Path(truth)
    if t.is_file():
        import polars as pl

        try:
            cols = pl.read_csv(t, n_rows=1, infer_schema_length=0).columns
        except Exception:  # noqa: BLE001 - read_truth names the problem
            cols = []
        col = next((c for c in SEQUENCE_COLUMNS if c in cols), None)
        if col is None:
            raise InputError(f"`truth` {t}: a dataset needs a sequence column (one of "
                             f"{list(SEQUENCE_COLUMNS)}) in the truth CSV, or a file name found "
                             "in each sequence folder (e.g. `truth` truth.csv).")
        rows = pl.read_csv(t, infer_schema_length=0)
        read_truth(t)  # the same checks as for one sequence
        by: dict[str, list[dict]] = {}
        for r in rows.select(col, "capture_id", "lon", "lat",
                             *[c for c in ("node_id",) if c in rows.columns]).to_dicts():
            by.setdefault(str(r[col]), []).append(r)
        return {n: by.get(n) for n in names}
    if len(t.parts) != 1:
        raise InputError(f"`truth` {t}: file not found (for a dataset: a CSV with a sequence "
                         "column, or a file name found in each sequence folder).")
    out = {}
    for name, _, _, folder in items:
        f = None if folder is None else folder / t.name
        out[name] = read_truth(f) if f is not None and f.is_file() else None
    return out


# ---------------------------------------------------------------------------------------
# locating a dataset
# ---------------------------------------------------------------------------------------

_LOC: Any = None  # the parent's Locator, inherited by forked workers


def _one(job: tuple[str, CaptureSequence, list[dict] | None, str | None]) -> dict[str, Any]:
    name, seq, truth, out = job
    from bsdpipe.vision.locate_outputs import write_outputs

    t0 = time.perf_counter()
    try:
        res = _LOC.run(seq, truth)
        if out is not None:
            res["outputs"] = write_outputs(res, _LOC, Path(out) / name)
    except BsdpipeError as e:
        return {"sequence": name, "error": str(e), "seconds": round(time.perf_counter() - t0, 3)}
    res["sequence"] = name
    return res


def _init_worker() -> None:
    import torch

    torch.set_num_threads(1)


def summary_row(r: dict[str, Any]) -> dict[str, Any]:
    if r.get("error"):
        return {"sequence": r["sequence"], "error": r["error"], "seconds": r.get("seconds")}
    f = r["final"]
    return {"sequence": r["sequence"], "captures": r["captures"], "rejected": r["rejected"],
            "state": f["state"], "localised": f["localised"], "localised_at": r["localised_at"],
            "first_localised": r["first_localised"], "confidence": f["confidence"],
            "radius_m": f["radius_m"], "lon": f["lon"], "lat": f["lat"],
            "heading_deg": f["heading_deg"], "candidates": f["candidates"],
            "error_m": f.get("error_m"), "seconds": r["seconds"], "error": None}


def locate_dataset(loc: Any, items: list, truths: dict[str, list[dict] | None],
                   out: str | Path | None = None, workers: int = 1) -> dict[str, Any]:
    """Locate every sequence of ``items`` (:func:`read_dataset`) with one Locator."""
    from bsdpipe.core.progress import Progress

    global _LOC
    t0 = time.perf_counter()
    out_p = None if out is None else Path(out)
    tmp = None
    if out_p is not None:
        out_p.parent.mkdir(parents=True, exist_ok=True)
        tmp = out_p.parent / f".tmp-{out_p.name}-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        loc.base_map()  # loaded once, before the workers fork, as are the writers' libraries
        import geopandas  # noqa: F401
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
    jobs = [(n, s, truths.get(n), None if tmp is None else str(tmp))
            for n, s, err, _ in items if s is not None]
    failed = [{"sequence": n, "error": err, "seconds": 0.0} for n, s, err, _ in items
              if s is None]
    results: list[dict[str, Any]] = []
    prog = Progress(len(jobs), "locate sequences")
    _LOC = loc
    try:
        if workers > 1 and len(jobs) > 1:
            ctx = mp.get_context("fork")
            with ctx.Pool(min(workers, len(jobs)), initializer=_init_worker) as pool:
                for r in pool.imap(_one, jobs):
                    results.append(r)
                    prog.update()
        else:
            for j in jobs:
                results.append(_one(j))
                prog.update()
        order = {n: i for i, (n, *_) in enumerate(items)}
        results = sorted(results + failed, key=lambda r: order[r["sequence"]])
        rows = [summary_row(r) for r in results]
        wall = time.perf_counter() - t0
        captures = sum(r.get("captures", 0) for r in results)
        from bsdpipe.vision.locate import radius_coverage

        ok = [r for r in results if not r.get("error")]
        summary = {
            "city": ok[0]["city"] if ok else None, "method": loc.method,
            "model": loc.classifier.dir.name, "sequences": len(results),
            "located": len(ok), "failed": len(results) - len(ok),
            "localised_at_end": sum(bool(r["final"]["localised"]) for r in ok),
            "captures": captures, "workers": workers, "wall_seconds": round(wall, 2),
            "captures_per_s": round(captures / wall, 1) if wall > 0 else None,
            "radius": ok[0]["radius"] if ok else None,
            "radius_coverage": radius_coverage(ok) if any(
                "error_m" in s for r in ok for s in r["steps"]) else None,
            "rows": rows, "credit": ok[0]["credit"] if ok else None,
        }
        if tmp is not None:
            with open(tmp / "summary.csv", "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
                w.writeheader()
                w.writerows(rows)
            (tmp / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
            if out_p.exists():
                shutil.rmtree(out_p)
            os.rename(tmp, out_p)
            summary["out"] = str(out_p)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        _LOC = None
    summary["results"] = results
    return summary


# ---------------------------------------------------------------------------------------
# streaming
# ---------------------------------------------------------------------------------------

def _caps_of_rows(rows: list[dict[str, Any]], folder: Path, convention: str | None,
                  hfov_deg: float | None, allow_outside: bool) -> CaptureSequence:
    import polars as pl

    from bsdpipe.vision.manifests import read_manifest_sequence

    keys = list(dict.fromkeys(k for r in rows for k in r))
    df = pl.DataFrame([{k: (None if r.get(k) is None else str(r[k])) for k in keys}
                       for r in rows], schema={k: pl.Utf8 for k in keys})
    return read_manifest_sequence(folder / "stream", folder, convention, hfov_deg,
                                  allow_outside=allow_outside, table=df, source="stream")


def stream(loc: Any, source: str | Path, emit: TextIO | None = None,
           convention: str | None = None, hfov_deg: float | None = None,
           allow_outside: bool = False, idle_timeout_s: float = 30.0, poll_s: float = 0.2,
           truth: list[dict] | None = None, max_captures: int | None = None,
           stdin: TextIO | None = None) -> dict[str, Any]:
    """Locate captures as they arrive; one JSON line per capture on ``emit`` (a step, or
    ``{"capture_id", "rejected": reason}``). ``source`` ``-``: JSON lines on ``stdin``
    (paths relative to the current folder); else a folder watched until ``idle_timeout_s``
    passes without a new capture. Returns the whole run (as ``Locator.run``)."""
    import cv2

    from bsdpipe.core.vision_config import VIEWS
    from bsdpipe.vision.locate import Track, summarise
    from bsdpipe.vision.manifests import MANIFEST_NAMES, read_exif_folder

    emit = emit or sys.stdout
    track = Track(loc, truth)
    steps: list[dict[str, Any]] = []
    rejects: list[dict[str, Any]] = []
    state = {"conv": convention}

    def handle(seq: CaptureSequence) -> None:
        state["conv"] = state["conv"] or seq.convention
        for j in seq.rejects:
            rejects.append(j)
            emit.write(json.dumps({"capture_id": j["capture_id"], "rejected": j["reason"]}) + "\n")
        for cap in seq.captures:
            try:
                crops, seen = loc.views(cap)
            except (OSError, ValueError, cv2.error) as e:
                j = {"capture_id": cap.capture_id, "file": str(cap.file),
                     "reason": f"unreadable image ({e})"}
                rejects.append(j)
                emit.write(json.dumps({"capture_id": cap.capture_id,
                                       "rejected": j["reason"]}) + "\n")
                continue
            p = loc.classifier.probs(crops, seen)
            rec = track.push(cap, p, "".join(v for v, ok in zip(VIEWS, seen) if ok))
            steps.append(rec)
            emit.write(json.dumps(rec) + "\n")
        emit.flush()

    t0 = time.perf_counter()
    if str(source) == "-":
        inp = stdin or sys.stdin
        for n, line in enumerate(inp, 1):
            line = line.strip()
            if not line:
                continue
            try:
                row = json.loads(line)
                if not isinstance(row, dict):
                    raise ValueError("not a JSON object")
            except ValueError as e:
                j = {"capture_id": f"line {n}", "file": "", "reason": f"bad JSON line ({e})"}
                rejects.append(j)
                emit.write(json.dumps({"capture_id": j["capture_id"],
                                       "rejected": j["reason"]}) + "\n")
                continue
            handle(_caps_of_rows([row], Path.cwd(), state["conv"], hfov_deg, allow_outside))
            if max_captures and len(steps) >= max_captures:
                break
    else:
        folder = Path(source)
        if not folder.is_dir():
            raise InputError(f"`images` {folder}: `follow` watches a folder; no such folder.")
        done: set[str] = set()
        last = time.monotonic()
        while True:
            man = next((folder / m for m in MANIFEST_NAMES if (folder / m).is_file()), None)
            new = []
            if man is not None:
                from bsdpipe.vision.manifests import read_manifest_table

                try:
                    rows = read_manifest_table(man).to_dicts()
                except InputError:  # a row being written: read it next time
                    rows = []
                new_rows = []
                for i, r in enumerate(rows):
                    if f"row{i}" not in done:
                        new_rows.append(r)
                        done.add(f"row{i}")
                if new_rows:
                    handle(_caps_of_rows(new_rows, folder, state["conv"], hfov_deg,
                                         allow_outside))
                    new = new_rows
            else:
                seq = read_exif_folder(folder, hfov_deg)
                caps = [c for c in seq.captures if c.capture_id not in done]
                for c in caps:
                    done.add(c.capture_id)
                if caps:
                    seq.captures = caps
                    seq.rejects = [j for j in seq.rejects if j["capture_id"] not in done]
                    for j in seq.rejects:
                        done.add(j["capture_id"])
                    handle(seq)
                    new = caps
            if new:
                last = time.monotonic()
            elif time.monotonic() - last > idle_timeout_s:
                break
            if max_captures and len(steps) >= max_captures:
                break
            time.sleep(poll_s)
    if not steps:
        raise InputError(f"`images` {source}: no usable capture arrived"
                         + (f" ({len(rejects)} rejected)" if rejects else "") + ".")
    seq = CaptureSequence(state["conv"] or "stream", str(source), [], rows=len(steps) +
                          len(rejects))
    res = loc.header(seq)
    res.update({"captures": len(steps), "rejected": len(rejects), "rejects": rejects,
                "headings": all(s["heading_change_deg"] is not None for s in steps[1:]),
                **summarise(steps, track), "steps": steps,
                "seconds": round(time.perf_counter() - t0, 3)})
    return res
