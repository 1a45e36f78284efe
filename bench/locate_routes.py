"""Judge ``bsdpipe locate`` on rendered route sequences (``bsdpipe render-routes``).

usage: python bench/locate_routes.py --warehouse WH --city C --model-city C --model NAME
                                     --routes DIR [--manifest manifest.csv] [--method M]

Per sequence: the final estimate within 15 m of the truth and flagged localised (correct),
flagged localised at the end but > 15 m off (wrong), the first localised step. Beside it the
same routes with simulated estimates: each bit of the true BSD flipped independently with the
per-bit error rate the model showed on these captures (F/B rate for junction bits, L/R rate
for gap bits; unseen views stay unknown), run through the same filter with hard decisions.
Wilson 95 % intervals. Wall time per capture (decode + crops + CNN + filter step): median.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import polars as pl

from bsdpipe.localise.beyond.hmm import Observation
from bsdpipe.localise.beyond.observation import ObservationModel, soft_likelihood
from bsdpipe.localise.beyond.runner import ExtendedContext
from bsdpipe.store.warehouse import Warehouse
from bsdpipe.vision.locate import Locator, _filter_step, _haversine, find_model, read_truth
from bsdpipe.vision.manifests import read_sequence


def wilson(k: int, n: int) -> list[float]:
    if n == 0:
        return [float("nan")] * 2
    z = 1.959964
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return [round(100 * (c - h), 1), round(100 * (c + h), 1)]


def summary(rows: list[dict]) -> dict:
    n = len(rows)
    ok = sum(r["correct"] for r in rows)
    bad = sum(r["wrong"] for r in rows)
    steps = [r["first"] for r in rows if r["first"] is not None]
    return {"sequences": n, "correct_pct": round(100 * ok / n, 1), "correct_ci": wilson(ok, n),
            "wrong_pct": round(100 * bad / n, 1), "wrong_ci": wilson(bad, n),
            "median_localisation_step": float(np.median(steps)) if steps else None,
            "localised_ever": len(steps)}


def judge(final: dict, first: int | None) -> dict:
    err = final["error_m"]
    return {"correct": bool(final["localised"] and err <= 15.0),
            "wrong": bool(final["localised"] and err > 15.0), "first": first, "error_m": err}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--model-city")
    ap.add_argument("--model")
    ap.add_argument("--routes", required=True, type=Path)
    ap.add_argument("--manifest", default="manifest.csv")
    ap.add_argument("--method", default="hmm+heading")
    ap.add_argument("--limit", type=int)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    wh = Warehouse(a.warehouse)
    v = wh.current(a.city)
    loc = Locator(v, find_model(wh.current(a.model_city or a.city), a.model), a.method)
    dirs = sorted(p for p in a.routes.iterdir() if p.name.startswith("route-"))[:a.limit]
    real, per_cap, runs = [], [], []
    bits_ok = np.zeros(4)
    bits_n = np.zeros(4)
    for d in dirs:
        seq = read_sequence(d / a.manifest)
        res = loc.run(seq, read_truth(d / "truth.csv"))
        real.append(judge(res["final"], res["first_localised"]))
        per_cap.append(res["seconds_per_capture"])
        tt = pl.read_csv(d / "truth.csv", schema_overrides={"true_bsd": pl.Utf8})
        truth_bits = np.array([[int(ch) for ch in b] for b in tt["true_bsd"]])  # FBLR
        p = np.array([s["p"] for s in res["steps"]])
        seen = p != 0.5
        bits_ok += (((p >= 0.5) == (truth_bits[: len(p)] == 1)) & seen).sum(0)
        bits_n += seen.sum(0)
        runs.append((d, res, truth_bits, seen))
    acc = bits_ok / np.maximum(bits_n, 1)
    qj = float((bits_ok[:2].sum()) / max(bits_n[:2].sum(), 1))
    qg = float((bits_ok[2:].sum()) / max(bits_n[2:].sum(), 1)) if bits_n[2:].sum() else 0.5
    # simulated: same routes, same headings, flips at the measured per-bit accuracy
    ctx = ExtendedContext.from_version(v, ObservationModel.symmetric(max(qj, 0.5001), max(qg, 0.5001)))
    ff = ctx.forward_filter(loc.ff.cfg.motion, odometry=a.method == "hmm+odometry")
    rng = np.random.default_rng(0)
    sim = []
    q4 = np.array([qj, qj, qg, qg])
    for _d, res, truth_bits, seen in runs:
        flip = rng.random(truth_bits.shape) > q4
        est = np.where(flip, 1 - truth_bits, truth_bits)
        probs = np.where(seen, np.where(est == 1, q4, 1 - q4), 0.5)
        lik = soft_likelihood(probs)
        alpha, first = None, None
        for i, s in enumerate(res["steps"]):
            o = Observation(likelihood=lik[i], heading_change=s["heading_change_deg"],
                            distance_m=None)
            if alpha is None:
                alpha = ff.initial(o)
            else:
                new, lz = _filter_step(ff, alpha, o)
                alpha = new if np.isfinite(lz) else ff.initial(o)
            node, lc, conf = ff.best(alpha)
            if conf >= ff.cfg.localise_threshold and first is None:
                first = i + 1
        err = _haversine(float(ctx.ga.loc_lon[lc]), float(ctx.ga.loc_lat[lc]),
                         res["steps"][-1]["truth_lon"], res["steps"][-1]["truth_lat"])
        sim.append(judge({"localised": conf >= ff.cfg.localise_threshold, "error_m": err}, first))
    out = {"city": a.city, "routes_dir": str(a.routes), "manifest": a.manifest,
           "method": a.method, "model": loc.classifier.dir.name,
           "per_bit_accuracy_FBLR": [round(float(x), 3) for x in acc],
           "seen_share_FBLR": [round(float(x), 3) for x in bits_n / sum(len(r[1]['steps']) for r in runs)],
           "real": summary(real), "simulated_same_accuracy": summary(sim),
           "seconds_per_capture_median_of_sequence_medians": round(float(np.median(per_cap)), 4)}
    print(json.dumps(out, indent=1))
    if a.out:
        a.out.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
