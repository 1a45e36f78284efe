"""Per-bit classifier quality on rendered route captures (``bsdpipe render-routes``).

usage: python bench/classifier_routes.py --warehouse WH --city C [--model-city C] --model NAME
                                         --routes DIR [--limit N] [--manifest manifest.csv]

For each view bit (F, B, L, R) of the captures of the first N routes: the share of true
positives (prevalence), plain accuracy at p >= 0.5, balanced accuracy, recall of each class
and the mean probability. The crops are cut exactly as ``bsdpipe locate`` cuts them
(``Locator.classify``); the truth is the route's ``truth.csv`` (``true_bsd``, FBLR).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import polars as pl

from bsdpipe.store.warehouse import Warehouse
from bsdpipe.vision.locate import Locator, find_model
from bsdpipe.vision.manifests import read_sequence


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--model-city")
    ap.add_argument("--model")
    ap.add_argument("--routes", required=True, type=Path)
    ap.add_argument("--manifest", default="manifest.csv")
    ap.add_argument("--limit", type=int, default=10)
    a = ap.parse_args()
    wh = Warehouse(a.warehouse)
    loc = Locator(wh.current(a.city), find_model(wh.current(a.model_city or a.city), a.model))
    dirs = sorted(p for p in a.routes.iterdir() if p.name.startswith("route-"))[:a.limit]
    probs, truth = [], []
    for d in dirs:
        caps, p, _seen, _rej, _ = loc.classify(read_sequence(d / a.manifest))
        tt = pl.read_csv(d / "truth.csv", schema_overrides={"true_bsd": pl.Utf8,
                                                             "capture_id": pl.Utf8})
        bits = {c: [int(ch) for ch in b] for c, b in zip(tt["capture_id"], tt["true_bsd"])}
        probs.append(p)
        truth.append(np.array([bits[c.capture_id] for c in caps]).reshape(-1, 4))
    P, T = np.concatenate(probs), np.concatenate(truth)
    out = {"routes": len(dirs), "captures": len(P), "model": loc.classifier.dir.name, "bits": {}}
    for k, name in enumerate("FBLR"):
        seen = P[:, k] != 0.5
        y, hat = T[seen, k] == 1, P[seen, k] >= 0.5
        if not seen.any():
            continue
        r1 = float((hat & y).sum() / max(y.sum(), 1))
        r0 = float((~hat & ~y).sum() / max((~y).sum(), 1))
        out["bits"][name] = {"n": int(seen.sum()), "prevalence": round(float(y.mean()), 3),
                             "accuracy": round(float((hat == y).mean()), 3),
                             "balanced_accuracy": round((r1 + r0) / 2, 3),
                             "recall_1": round(r1, 3), "recall_0": round(r0, 3),
                             "mean_p": round(float(P[seen, k].mean()), 3)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
