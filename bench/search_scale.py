"""Search cost across city sizes, one length, every structure on the same rows and queries.

    python bench/search_scale.py --warehouse DIR --cities london,vancouver,stitched-10x \
        --length 40 --queries 200 --batch 100000 --json out.json

Per city (loaded one at a time, freed before the next): the compiled index (turn-filtered
single query p50, batch queries/s on 1 and on all threads, unfiltered p50 on 1 and on all
threads), faiss IndexBinaryFlat (1 thread; turn filter as an IDSelectorRange), the BK-tree
per turn pattern (``--bktree``), DuckDB (turn-filtered, and ``--duckdb-any`` unfiltered
queries) with the files and row groups its plan read; the memory-bandwidth floor of the
unfiltered scan (descriptor bytes / single-thread read bandwidth, measured in the run).
Queries: true routes of the length with each bit flipped at rate 0.25 and their own turn
pattern. Medians of the per-query times.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import time

import numpy as np


def _p50(ts):
    return round(float(np.median(ts)) * 1000, 4)


def queries(ix, count, flip, rng):
    from bsdpipe.stages.routes import unpack

    rows = rng.integers(0, ix.rows, count)
    w = ix.words.shape[1]
    words = [ix.words[rows, j] if j < w else np.zeros(count, np.uint64) for j in range(3)]
    bsd = unpack(*words, ix.n)
    bits = (bsd[:, :, None] >> np.arange(4)) & 1
    bits ^= (rng.random(bits.shape) < flip).astype(bits.dtype)
    bsd = (bits << np.arange(4)).sum(axis=2).astype(np.uint8)
    run = np.searchsorted(ix.run_lo, rows, side="right") - 1
    return bsd, ix.keys[run]


def one_city(version, n, nq, batch, flip, seed, bktree, duckdb_any, threads):
    import faiss

    from bsdpipe import search as S
    from bsdpipe.benchmarks.search import _explain_summary, memory_bandwidth
    from bsdpipe.search import index as X
    from bsdpipe.search import peers as P
    from bsdpipe.search.duckdb_engine import explain
    from bsdpipe.search.query import pack_descriptors
    from bsdpipe.stages.routes import unpack_turns

    stage = S.routes_stage(version)
    t = time.perf_counter()
    ix = X.load_index(stage, n)
    out = {"rows": ix.rows, "index_load_s": round(time.perf_counter() - t, 2),
           "index_MB": round(ix.nbytes / 1e6, 1), "patterns": int(ix.keys.size)}
    rng = np.random.default_rng(seed)
    bsd, tps = queries(ix, nq, flip, rng)
    qw = pack_descriptors(bsd)
    runs = np.array([np.subtract(*ix.run(int(tp))[::-1]) for tp in tps])
    out["rows_with_pattern_median"] = float(np.median(runs))
    ff = P.FaissFlat(ix, threads=1)
    bk = P.BKTreeForest(ix) if bktree else None
    X.set_threads(1)
    lat = {"index_turns": [], "faiss_turns": [], "bk_turns": [], "duckdb_turns": []}
    agree = 0
    for i in range(nq):
        tp = int(tps[i])
        t0 = time.perf_counter()
        s, p, h = ix.query(qw[i], tp, 10)
        t1 = time.perf_counter()
        d = ff.query(qw[i], tp, 10)
        t2 = time.perf_counter()
        lat["index_turns"].append(t1 - t0)
        lat["faiss_turns"].append(t2 - t1)
        agree += np.array_equal(d, h)
        if bk is not None:
            t3 = time.perf_counter()
            bk.query(qw[i], tp, 10)
            lat["bk_turns"].append(time.perf_counter() - t3)
        if i < 30:
            t4 = time.perf_counter()
            S.search(version, bsd[i], unpack_turns(tps[i:i + 1], n)[0], k=10, engine="duckdb")
            lat["duckdb_turns"].append(time.perf_counter() - t4)
    out.update({k: _p50(v) for k, v in lat.items() if v})
    out["faiss_agree"] = f"{agree}/{nq}"
    plan = _explain_summary(explain(version, bsd[0], unpack_turns(tps[:1], n)[0]))
    out["duckdb_turns_plan"] = {k: plan[k] for k in ("files", "row_groups", "rows_scanned")}
    # batches
    bb, btp = queries(ix, batch, flip, rng)
    bqw = pack_descriptors(bb)
    for th in (1, threads):
        X.set_threads(th)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            ix.query_batch(bqw, btp, 10)
            ts.append(time.perf_counter() - t0)
        out[f"index_batch_qps_{th}t"] = round(batch / float(np.median(ts)))
    # unfiltered
    na = min(nq, 20)
    for th in (1, threads):
        X.set_threads(th)
        old = X.PARALLEL_MIN_ROWS
        X.PARALLEL_MIN_ROWS = 0 if th > 1 else old
        ts = []
        for i in range(na):
            t0 = time.perf_counter()
            ix.query(qw[i], None, 10)
            ts.append(time.perf_counter() - t0)
        X.PARALLEL_MIN_ROWS = old
        out[f"index_any_{th}t"] = _p50(ts)
    faiss.omp_set_num_threads(1)
    ts = []
    for i in range(na):
        t0 = time.perf_counter()
        ff.query(qw[i], None, 10)
        ts.append(time.perf_counter() - t0)
    out["faiss_any_1t"] = _p50(ts)
    if duckdb_any:
        ts = []
        for i in range(duckdb_any):
            t0 = time.perf_counter()
            S.search(version, bsd[i], None, k=10, engine="duckdb")
            ts.append(time.perf_counter() - t0)
        out["duckdb_any"] = _p50(ts)
    bw = memory_bandwidth(256, reps=3)["read_GBps_median"]
    out["bandwidth_GBps"] = round(bw, 2)
    out["floor_any_ms"] = round(ix.words.nbytes / (bw * 1e9) * 1000, 3)
    out["index_any_1t_vs_floor"] = round(out["index_any_1t"] / out["floor_any_ms"], 2)
    out[f"index_any_{threads}t_vs_floor"] = round(out[f"index_any_{threads}t"] / out["floor_any_ms"], 2)
    del ix, ff, bk
    S.clear_cache()
    gc.collect()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--cities", required=True)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--flip", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bktree", action="store_true")
    ap.add_argument("--duckdb-any", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from bsdpipe.store.warehouse import Warehouse

    res = {"length": a.length, "queries": a.queries, "batch": a.batch, "flip": a.flip,
           "load_avg_start": os.getloadavg()[0], "cities": {}}
    for c in a.cities.split(","):
        v = Warehouse(a.warehouse).current(c)
        res["cities"][c] = one_city(v, a.length, a.queries, a.batch, a.flip, a.seed, a.bktree,
                                    a.duckdb_any, a.threads)
        print(c, json.dumps(res["cities"][c]), flush=True)
    res["load_avg_end"] = os.getloadavg()[0]
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
