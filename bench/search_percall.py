"""Per-call cost of the search API against its kernel, batch throughput, and the one-thread
unfiltered scan against faiss IndexBinaryFlat and the bandwidth floor, at one length.

    python bench/search_percall.py --warehouse DIR --cities london,vancouver --length 40 \
        --queries 300 --repeats 5 --batch 100000 --any-queries 15 --json out.json

Per city (one at a time; numba and faiss on one thread):

- turn-filtered, ``--repeats`` passes; each pass draws two fresh query streams of
  ``--queries`` queries (true routes with each descriptor bit flipped at ``--flip``, their own
  turn pattern) and interleaves ``search()`` on one stream with the index kernel
  (``LengthIndex.query``, what ``search`` calls) on the other, so both meet the same cache
  state and machine load; p50 of each per pass, the ratio per pass, their medians;
- batch: ``search_batch`` of ``--batch`` turn-filtered queries and ``LengthIndex.query_batch``
  of the same queries, queries/s, median of 3;
- unfiltered: per query, a compiled xor over the index's descriptor columns (the bytes the
  scan must read: the floor, timed under the same load), the index scan, faiss flat; p50 of
  each, the median of the per-query ratios index / faiss and index / floor; answers compared.

Load average at the start and end of each city. The script also runs against an older
checkout whose index holds its descriptor words as one (rows, w) array (PYTHONPATH pointing at
it), for before/after figures from the same code.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _cols(ix):
    """The index's descriptor columns (an older index holds words (rows, w): its columns)."""
    if hasattr(ix, "cols"):
        return [c for c in ix.cols if c.size]
    return [np.ascontiguousarray(ix.words[:, j]) for j in range(ix.words.shape[1])]


def draw(ix, count, flip, rng):
    """(Q, n) BSDs of random rows with bits flipped, their turn patterns, packed words."""
    from bsdpipe.search.query import pack_descriptors
    from bsdpipe.stages.routes import unpack, unpack_turns

    rows = rng.integers(0, ix.rows, count)
    cols = _cols(ix)
    words = [cols[j][rows].astype(np.uint64) if j < len(cols) else np.zeros(count, np.uint64)
             for j in range(3)]
    bsd = unpack(*words, ix.n)
    bits = (bsd[:, :, None] >> np.arange(4)) & 1
    bits ^= (rng.random(bits.shape) < flip).astype(bits.dtype)
    bsd = (bits << np.arange(4)).sum(axis=2).astype(np.uint8)
    tps = ix.keys[np.searchsorted(ix.run_lo, rows, side="right") - 1]
    return bsd, unpack_turns(tps, ix.n), tps, pack_descriptors(bsd)


def ms(ts):
    return round(float(np.median(ts)) * 1000, 5)


def one_city(version, a):
    from bsdpipe import search as S
    from bsdpipe.benchmarks.search import xor_all
    from bsdpipe.search import index as X

    X.set_threads(1)
    n, k = a.length, a.k
    stage = S.routes_stage(version)
    ix = X.load_index(stage, n)
    rng = np.random.default_rng(a.seed)
    out = {"load_avg_start": round(os.getloadavg()[0], 2), "rows": ix.rows, "k": k, "n": n}
    bsd, turns, tps, qw = draw(ix, 4, a.flip, rng)
    for i in range(4):  # first calls (kernels from numba's cache, graph, buffers), untimed
        S.search(version, bsd[i], turns[i], k=k)
        ix.query(qw[i], int(tps[i]), k)
    passes = []
    for _ in range(a.repeats):
        sa = draw(ix, a.queries, a.flip, rng)
        sb = draw(ix, a.queries, a.flip, rng)
        t_api, t_ker = [], []
        for i in range(a.queries):
            t0 = time.perf_counter()
            S.search(version, sa[0][i], sa[1][i], k=k)
            t1 = time.perf_counter()
            ix.query(sb[3][i], int(sb[2][i]), k)
            t2 = time.perf_counter()
            t_api.append(t1 - t0)
            t_ker.append(t2 - t1)
        passes.append({"search_p50_ms": ms(t_api), "kernel_p50_ms": ms(t_ker),
                       "ratio": round(ms(t_api) / ms(t_ker), 2)})
    out["turns_passes"] = passes
    out["search_turns_p50_ms"] = float(np.median([p["search_p50_ms"] for p in passes]))
    out["kernel_turns_p50_ms"] = float(np.median([p["kernel_p50_ms"] for p in passes]))
    out["search_over_kernel"] = float(np.median([p["ratio"] for p in passes]))
    # batch, one thread
    bb, bt, btp, bqw = draw(ix, a.batch, a.flip, rng)
    ta, tk = [], []
    same = True
    for _ in range(3):
        t0 = time.perf_counter()
        r = S.search_batch(version, bb, bt, k=k)
        t1 = time.perf_counter()
        s, p, h, c = ix.query_batch(bqw, btp, k)
        t2 = time.perf_counter()
        ta.append(t1 - t0)
        tk.append(t2 - t1)
        same &= bool(np.array_equal(r.hamming, h) and np.array_equal(r.start, s))
    out["search_batch_qps_1t"] = round(a.batch / float(np.median(ta)))
    out["index_batch_qps_1t"] = round(a.batch / float(np.median(tk)))
    out["batch_identical"] = same
    # unfiltered, one thread
    if a.any_queries:
        import faiss

        from bsdpipe.search.peers import FaissFlat

        faiss.omp_set_num_threads(1)
        ff = FaissFlat(ix, threads=1)
        cols = _cols(ix)  # what the scan reads (an older index: its words, timed column-wise)
        if not hasattr(ix, "cols"):
            cols = [np.ascontiguousarray(ix.words).reshape(-1)]
        for c in cols:
            xor_all(c[:8])
        _, _, _, aqw = draw(ix, a.any_queries + 1, a.flip, rng)
        ix.query(aqw[0], None, k)
        ff.query(aqw[0], None, k)
        t_x, t_i, t_f, agree = [], [], [], 0
        for i in range(1, a.any_queries + 1):
            t0 = time.perf_counter()
            for c in cols:
                xor_all(c)
            t1 = time.perf_counter()
            h = ix.query(aqw[i], None, k)[2]
            t2 = time.perf_counter()
            d = ff.query(aqw[i], None, k)
            t3 = time.perf_counter()
            t_x.append(t1 - t0)
            t_i.append(t2 - t1)
            t_f.append(t3 - t2)
            agree += bool(np.array_equal(h, d))
        ti, tf, tx = np.array(t_i), np.array(t_f), np.array(t_x)
        out.update({"scan_bytes": int(sum(c.nbytes for c in cols)), "floor_xor_p50_ms": ms(tx),
                    "index_any_1t_p50_ms": ms(ti), "faiss_flat_any_1t_p50_ms": ms(tf),
                    "index_over_faiss": round(float(np.median(ti / tf)), 3),
                    "index_over_floor": round(float(np.median(ti / tx)), 3),
                    "faiss_agree": f"{agree}/{a.any_queries}"})
        del ff
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    S.clear_cache()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--cities", default="london")
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("-k", type=int, default=10)
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--any-queries", type=int, default=15)
    ap.add_argument("--flip", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    from bsdpipe.store.warehouse import Warehouse

    wh = Warehouse(a.warehouse)
    res = {}
    for city in a.cities.split(","):
        res[city] = one_city(wh.current(city), a)
        print(json.dumps({city: res[city]}, indent=1), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
