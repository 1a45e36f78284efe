"""How much a capture's BSD tells about its node, scored over the 16 BSDs or over the graded
BSDs. Observations: estimated from rendered images (a city's estimates artifact, `bsdpipe
classify`).

    python bench/graded_information.py --warehouse WH --city london --estimates NAME \\
        [--temperatures 1,2,4] [--seed 0] [--json out.json]

The captures are split in two halves at random (``--seed``); each half's model is fitted on
the other (both ways), so no capture scores itself:

- ``soft``: the per-bit probabilities recalibrated per bit type, base rates divided out
  (``calibration.fit_platt`` / ``soft_logliks``: what ``error_model = soft`` scores);
- ``graded``: the logit's histogram per grade of the graded BSD (``graded.fit_graded``:
  what ``error_model = graded`` scores).

Per capture, the information about its node is log2 of its likelihood at the true node over
its mean likelihood over every node of the graph (each node by its BSD or graded BSD); the
likelihoods are taken to the power 1 / T first. Reported: the mean in bits, the share of
captures whose evidence points away from the truth (below 0), and the 5th percentile."""

from __future__ import annotations

import argparse
import json

import numpy as np


def information(ll: np.ndarray, codes: np.ndarray, true_codes: np.ndarray) -> np.ndarray:
    """(n,) bits: log2 of each capture's likelihood ``ll`` (n, K log) at its true code over
    its mean over the nodes (``codes`` (N,))."""
    lt = ll[np.arange(ll.shape[0]), true_codes]
    counts = np.bincount(codes, minlength=ll.shape[1]).astype(np.float64)
    w = counts / counts.sum()
    mx = ll.max(1, keepdims=True)
    lmean = np.log(np.exp(ll - mx) @ w) + mx[:, 0]
    return (lt - lmean) / np.log(2)


def run(warehouse: str, city: str, estimates: str, temperatures: list[float], seed: int
        ) -> dict:
    import polars as pl

    from bsdpipe.localise.beyond.calibration import fit_platt, soft_logliks
    from bsdpipe.localise.beyond.graded import fit_graded
    from bsdpipe.stages.layers import graded_bsd
    from bsdpipe.store.artifacts import Artifacts
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.store.warehouse import Warehouse

    v = Warehouse(warehouse).current(city)
    ga = load_graph_arrays(v)
    graded = graded_bsd(v, ga).astype(np.int64)
    bsd = ga.bsd.astype(np.int64)
    f = Artifacts.of(v).path("estimates", estimates) / "estimates.parquet"
    # each panorama's own node only: its reversed node is the same image, F / B and L / R
    # swapped, and would let a half see the captures of the other
    df = pl.read_parquet(f, columns=["node_id", "source", "p_front", "p_back", "p_left",
                                     "p_right"]).filter(pl.col("source") == "direct")
    nodes = df["node_id"].to_numpy().astype(np.int64)
    p = df.select("p_front", "p_back", "p_left", "p_right").to_numpy().astype(np.float64)
    half = np.random.default_rng(seed).random(nodes.size) < 0.5
    out: dict = {"city": city, "estimates": estimates, "captures": int(nodes.size),
                 "nodes": int(ga.n_nodes), "observations": "estimated from rendered images",
                 "temperatures": {}}
    for t in temperatures:
        row = {}
        for name in ("soft", "graded"):
            bits = []
            for fit in (half, ~half):
                ev = ~fit
                if name == "soft":
                    ll = soft_logliks(fit_platt(p[fit], bsd[nodes[fit]]), p[ev])
                    codes = bsd
                else:
                    ll = fit_graded(p[fit], graded[nodes[fit]]).logliks(p[ev])
                    codes = graded
                bits.append(information(ll / t, codes, codes[nodes[ev]]))
            b = np.concatenate(bits)
            row[name] = {"mean_bits": round(float(b.mean()), 3),
                         "share_against_truth": round(float(np.mean(b < 0)), 3),
                         "p5_bits": round(float(np.percentile(b, 5)), 3)}
        out["temperatures"][str(t)] = row
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--estimates", required=True, help="the city's estimates artifact")
    ap.add_argument("--temperatures", default="1,2,4")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the result here too")
    a = ap.parse_args()
    res = run(a.warehouse, a.city, a.estimates,
              [float(x) for x in a.temperatures.split(",")], a.seed)
    text = json.dumps(res, indent=1)
    print(text)
    if a.json:
        with open(a.json, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
