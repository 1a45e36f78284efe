"""Perspective images narrower than a view: the front bit with ``narrow_views`` off / pad /
zoom (``bsdpipe.vision.locate.LocateConfig``), on rendered routes with forward images
(``bsdpipe render-routes --front-hfov H``).

usage: python bench/locate_narrow_views.py --warehouse WH --city C --model NAME
                                           --routes DIR [--routes90 DIR] [--limit N]

Per mode: the F bit's plain and balanced accuracy over the captures where it was seen
(unseen: p = 0.5, counted apart), and the sequences whose final estimate is localised
within 15 m of the truth (correct) or localised elsewhere (wrong). ``--routes90``: the
same routes rendered with 90 deg forward images, as the reference.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import polars as pl

from bsdpipe.store.warehouse import Warehouse
from bsdpipe.vision.locate import LocateConfig, Locator, read_truth
from bsdpipe.vision.manifests import read_sequence
from bsdpipe.vision.models import resolve_model


def judge(loc: Locator, dirs: list[Path]) -> dict:
    p_f, y_f, ok, bad = [], [], 0, 0
    for d in dirs:
        res = loc.run(read_sequence(d / "manifest-front.csv"), read_truth(d / "truth.csv"))
        tt = pl.read_csv(d / "truth.csv", schema_overrides={"true_bsd": pl.Utf8,
                                                             "capture_id": pl.Utf8})
        bits = dict(zip(tt["capture_id"], tt["true_bsd"]))
        for s in res["steps"]:
            p_f.append(s["p"][0])
            y_f.append(int(bits[s["capture_id"]][0]))
        f = res["final"]
        ok += bool(f["localised"] and f["error_m"] <= 15.0)
        bad += bool(f["localised"] and f["error_m"] > 15.0)
    p, y = np.array(p_f), np.array(y_f) == 1
    seen = p != 0.5
    hat = p[seen] >= 0.5
    yy = y[seen]
    r1 = float((hat & yy).sum() / max(yy.sum(), 1))
    r0 = float((~hat & ~yy).sum() / max((~yy).sum(), 1))
    return {"captures": int(p.size), "front_seen": int(seen.sum()),
            "front_accuracy": round(float((hat == yy).mean()), 3) if seen.any() else None,
            "front_balanced_accuracy": round((r1 + r0) / 2, 3) if seen.any() else None,
            "sequences": len(dirs), "correct": ok, "wrong": bad}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--model")
    ap.add_argument("--routes", required=True, type=Path)
    ap.add_argument("--routes90", type=Path)
    ap.add_argument("--limit", type=int, default=20)
    a = ap.parse_args()
    wh = Warehouse(a.warehouse)
    v = wh.current(a.city)
    model, _ = resolve_model(wh, a.model, a.city)
    dirs = sorted(p for p in a.routes.iterdir() if p.name.startswith("route-"))[:a.limit]
    out = {}
    for mode in ("off", "pad", "zoom"):
        out[mode] = judge(Locator(v, model, cfg=LocateConfig(narrow_views=mode)), dirs)
    if a.routes90:
        d90 = sorted(p for p in a.routes90.iterdir() if p.name.startswith("route-"))[:a.limit]
        out["reference_90deg"] = judge(Locator(v, model), d90)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
