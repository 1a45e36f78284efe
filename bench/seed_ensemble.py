"""Balanced accuracy and ECE of the BSD bits of several estimates artifacts of one city's
panoramas (models of different training seeds, `bsdpipe classify`), each alone and averaged
in log-odds (an ensemble of the seeds). Observations: estimated from rendered images.

    python bench/seed_ensemble.py --warehouse WH --city london \\
        --estimates m224g-s0-lh,m224g-s1-lh,m224g-s2-lh [--json out.json]

Each panorama's own node only (``source = direct``); junction = its F and B bits, gap = its L
and R bits, against the graph's BSDs; ECE over 15 equal-width confidence bins
(``multitask.expected_calibration_error``)."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

BITS = {"junction": (("p_front", 3), ("p_back", 2)), "gap": (("p_left", 1), ("p_right", 0))}


def scores(p: dict[str, np.ndarray], bsd: np.ndarray) -> dict[str, dict[str, float]]:
    """Per bit type: balanced accuracy and ECE of the probabilities ``p`` (column -> (n,))
    against the true BSDs ``bsd`` (n,)."""
    from bsdpipe.vision.multitask import balanced_accuracy, expected_calibration_error

    out = {}
    for kind, cols in BITS.items():
        prob = np.concatenate([p[c] for c, _ in cols])
        y = np.concatenate([(bsd >> s) & 1 for _, s in cols])
        out[kind] = {"balanced_accuracy": round(balanced_accuracy(y, prob >= 0.5), 4),
                     "ece": round(expected_calibration_error(prob, y), 4)}
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--estimates", required=True, help="comma-separated estimates names")
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    import polars as pl

    from bsdpipe.store.artifacts import Artifacts
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.store.warehouse import Warehouse

    v = Warehouse(a.warehouse).current(a.city)
    ga = load_graph_arrays(v)
    cols = [c for cs in BITS.values() for c, _ in cs]
    probs, nodes = {}, None
    for name in a.estimates.split(","):
        df = pl.read_parquet(Artifacts.of(v).path("estimates", name) / "estimates.parquet",
                             columns=["node_id", "source", *cols]
                             ).filter(pl.col("source") == "direct").sort("node_id")
        n = df["node_id"].to_numpy()
        if nodes is not None and not np.array_equal(n, nodes):
            print(f"{name}: not the same panoramas as the first estimates", file=sys.stderr)
            return 2
        nodes = n
        probs[name] = {c: df[c].to_numpy().astype(np.float64) for c in cols}
    bsd = ga.bsd[nodes].astype(np.int64)

    def logit(x: np.ndarray) -> np.ndarray:
        x = np.clip(x, 1e-6, 1 - 1e-6)
        return np.log(x / (1 - x))

    mean = {c: 1 / (1 + np.exp(-np.mean([logit(p[c]) for p in probs.values()], 0)))
            for c in cols}
    out = {"city": a.city, "captures": int(nodes.size),
           "observations": "estimated from rendered images",
           "each": {k: scores(p, bsd) for k, p in probs.items()},
           "ensemble": scores(mean, bsd), "ensemble_of": list(probs)}
    for k, r in [*out["each"].items(), ("ensemble (mean log-odds)", out["ensemble"])]:
        print(f"{k:28s} junction {r['junction']['balanced_accuracy']:.3f} (ECE "
              f"{r['junction']['ece']:.3f})  gap {r['gap']['balanced_accuracy']:.3f} (ECE "
              f"{r['gap']['ece']:.3f})")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
