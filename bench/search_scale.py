"""Search cost across city sizes, one length, every structure on the same rows and queries.

    python bench/search_scale.py --warehouse DIR --cities london,vancouver,stitched-10x \
        --length 40 --queries 200 --repeats 3 --batch 100000 --bktree --multihash-max 20000000 \
        --json out.json

Per city (loaded one at a time, freed before the next):

- turn-filtered, ``--repeats`` passes of ``--queries`` queries each (every pass its own
  queries, so none finds its pattern's rows in cache from an earlier pass), every structure
  run back to back on each query: the compiled index (``index_turns``),
  faiss IndexBinaryFlat with an IDSelectorRange of the pattern's run (1 thread), the BK-tree
  per turn pattern (``--bktree``, with the share of the run it visits), DuckDB (30 queries);
  p50 over all timings and the p50 of each pass. faiss's selector query scans every row of
  the length, so it leaves the caches cold for the next structure: the index is also timed
  alone over a stream of fresh queries per pass (``index_turns_stream``, how a localiser
  calls it);
- why the cost follows the run (first ``--analyse`` queries): rows of the query's pattern, the
  query's distance to its own route, the k-th best distance in the pattern, the pattern's
  median distance, the share of the run an exact search must still compare at that distance,
  and for multi-index hashing with m = 2, 4, 8 blocks (pigeonhole: a row within distance d of
  the query is within floor(d / m) in some block) the share of the run that passes the block
  filter and the Hamming-ball probes per table;
- batch queries/s (turn-filtered) on 1 and on ``--threads`` threads;
- unfiltered: the index on 1 and ``--threads`` threads, faiss flat (1 thread), faiss
  IndexBinaryMultiHash (``nhash`` x 16 bits, nflip 1; approximate: recall@k and best-distance
  agreement against the exact answer; only up to ``--multihash-max`` rows, its tables hold
  8 bytes a row per table); DuckDB (``--duckdb-any`` queries);
- the floor of the unfiltered scan: the bytes the scan reads (the index's descriptor columns,
  20 B a row at n = 40) / single-thread read bandwidth, measured in the same run two ways: a
  compiled xor over the very columns the scan reads, timed before every unfiltered query (so
  under the same load), and numpy's sum of 256 MB before and after; the floor uses the higher (stricter) of the two medians. Also the median over queries
  of scan time / the xor pass just before it.

``--pair A,B`` runs only the flatness comparison: both cities' indexes loaded in one process,
turn-filtered queries alternating between them (fresh queries every pass), p50 of each and
their ratio per pass.

Queries: true routes of the length with each bit flipped at rate ``--flip`` and their own turn
pattern. Load average at start and end of each city.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import time

import numpy as np


def _p50(ts):
    return round(float(np.median(ts)) * 1000, 4)


def queries(ix, count, flip, rng, with_rows=False):
    from bsdpipe.stages.routes import unpack

    rows = rng.integers(0, ix.rows, count)
    w = ix.n_words
    words = [ix.cols[j][rows].astype(np.uint64) if j < w else np.zeros(count, np.uint64)
             for j in range(3)]
    bsd = unpack(*words, ix.n)
    bits = (bsd[:, :, None] >> np.arange(4)) & 1
    bits ^= (rng.random(bits.shape) < flip).astype(bits.dtype)
    bsd = (bits << np.arange(4)).sum(axis=2).astype(np.uint8)
    run = np.searchsorted(ix.run_lo, rows, side="right") - 1
    if with_rows:
        return bsd, ix.keys[run], rows
    return bsd, ix.keys[run]


def _block_masks(nbits: int, m: int) -> np.ndarray:
    """(m, 3) uint64 masks of m disjoint contiguous blocks of the nbits descriptor bits."""
    masks = np.zeros((m, 3), np.uint64)
    edges = np.linspace(0, nbits, m + 1).round().astype(int)
    for b in range(m):
        for bit in range(edges[b], edges[b + 1]):
            masks[b, bit // 64] |= np.uint64(1) << np.uint64(bit % 64)
    return masks


def analyse(ix, qw, tps, rows, k):
    """Distance distribution inside each query's pattern (see the module docstring)."""
    nbits = 4 * ix.n
    w = ix.n_words
    masks = {m: _block_masks(nbits, m) for m in (2, 4, 8)}
    rec: dict[str, list] = {"run": [], "d_true": [], "d_k": [], "d_median": [],
                            "share_le_dk": []}
    for m in masks:
        rec[f"mih{m}_share"] = []
        rec[f"mih{m}_probes"] = []
    for i in range(len(qw)):
        lo, hi = ix.run(int(tps[i]))
        x = ix.row_words(lo, hi) ^ qw[i, :w][None, :]
        d = np.bitwise_count(x).sum(axis=1, dtype=np.int64)
        dk = int(np.sort(d)[min(k, d.size) - 1])
        rec["run"].append(hi - lo)
        rec["d_true"].append(int(d[rows[i] - lo]))
        rec["d_k"].append(dk)
        rec["d_median"].append(float(np.median(d)))
        rec["share_le_dk"].append(float((d <= dk).mean()))
        for m, mk in masks.items():
            r = dk // m
            bd = np.stack([np.bitwise_count(x & mk[b, :w][None, :]).sum(axis=1) for b in range(m)])
            rec[f"mih{m}_share"].append(float((bd.min(axis=0) <= r).mean()))
            b = nbits // m
            rec[f"mih{m}_probes"].append(sum(math.comb(b, j) for j in range(r + 1)))
    out = {key: round(float(np.median(v)), 3) for key, v in rec.items()}
    out["queries"] = len(qw)
    out["d_k_p10_p90"] = [int(np.percentile(rec["d_k"], 10)), int(np.percentile(rec["d_k"], 90))]
    return out


def one_city(version, a):
    import faiss

    from bsdpipe import search as S
    from bsdpipe.benchmarks.peers import _recall
    from bsdpipe.benchmarks.search import _explain_summary, memory_bandwidth
    from bsdpipe.search import index as X
    from bsdpipe.search import peers as P
    from bsdpipe.search.duckdb_engine import explain
    from bsdpipe.search.query import pack_descriptors
    from bsdpipe.stages.routes import unpack_turns

    n, nq, k = a.length, a.queries, 10
    stage = S.routes_stage(version)
    t = time.perf_counter()
    ix = X.load_index(stage, n)
    out = {"load_avg_start": round(os.getloadavg()[0], 2), "rows": ix.rows,
           "index_load_s": round(time.perf_counter() - t, 2),
           "index_MB": round(ix.nbytes / 1e6, 1), "patterns": int(ix.keys.size)}
    rng = np.random.default_rng(a.seed)
    # every pass draws its own queries (fresh rows, so a pass never finds the previous pass's
    # runs in cache); all structures answer the same queries of a pass
    sets = [queries(ix, nq, a.flip, rng, with_rows=True) for _ in range(a.repeats)]
    streams = [queries(ix, nq, a.flip, rng, with_rows=True) for _ in range(a.repeats)]
    bsd, tps, qrows = sets[0]
    qw = pack_descriptors(bsd)
    runs = np.array([np.subtract(*ix.run(int(tp))[::-1]) for s_ in sets for tp in s_[1]])
    out["rows_with_pattern_median"] = float(np.median(runs))
    bk = P.BKTreeForest(ix) if a.bktree else None
    ff = None if a.no_faiss else P.FaissFlat(ix, threads=1)
    X.set_threads(1)
    faiss.omp_set_num_threads(1)
    names = (["index_turns"] + (["faiss_turns"] if ff is not None else [])
             + (["bk_turns"] if bk is not None else []))
    lat = {nm: [] for nm in names}
    passes = {nm: [] for nm in names}
    agree = {"faiss": 0, "bk": 0}
    visited = []
    for rep in range(a.repeats):
        pb, ptps, _ = sets[rep]
        pqw = pack_descriptors(pb)
        cur = {nm: [] for nm in names}
        for i in range(nq):
            tp = int(ptps[i])
            t0 = time.perf_counter()
            s, p, h = ix.query(pqw[i], tp, k)
            t1 = time.perf_counter()
            cur["index_turns"].append(t1 - t0)
            if ff is not None:
                d = ff.query(pqw[i], tp, k)
                cur["faiss_turns"].append(time.perf_counter() - t1)
                agree["faiss"] += np.array_equal(d, h)
            if bk is not None:
                t3 = time.perf_counter()
                got = bk.query(pqw[i], tp, k)
                cur["bk_turns"].append(time.perf_counter() - t3)
                agree["bk"] += all(np.array_equal(x, y) for x, y in zip(got, (s, p, h)))
                lo, hi = ix.run(tp)
                visited.append(bk.visited / max(1, hi - lo))
        for nm in names:
            lat[nm] += cur[nm]
            passes[nm].append(_p50(cur[nm]))
        # the index alone over a query stream (how a localiser calls it), fresh queries
        sb, stps, _ = streams[rep]
        sqw = pack_descriptors(sb)
        cur = []
        for i in range(nq):
            t0 = time.perf_counter()
            ix.query(sqw[i], int(stps[i]), k)
            cur.append(time.perf_counter() - t0)
        lat.setdefault("index_turns_stream", []).extend(cur)
        passes.setdefault("index_turns_stream", []).append(_p50(cur))
    out.update({nm: _p50(v) for nm, v in lat.items()})
    out["turns_pass_p50s"] = passes
    if ff is not None:
        out["faiss_agree"] = f"{agree['faiss']}/{nq * a.repeats}"
    if bk is not None:
        out["bk_agree"] = f"{agree['bk']}/{nq * a.repeats}"
        out["bk_visited_share_median"] = round(float(np.median(visited)), 3)
    ts = []
    for i in range(min(30, nq)):
        t4 = time.perf_counter()
        S.search(version, bsd[i], unpack_turns(tps[i:i + 1], n)[0], k=k, engine="duckdb")
        ts.append(time.perf_counter() - t4)
    out["duckdb_turns"] = _p50(ts)
    plan = _explain_summary(explain(version, bsd[0], unpack_turns(tps[:1], n)[0]))
    out["duckdb_turns_plan"] = {key: plan[key] for key in ("files", "row_groups", "rows_scanned")}
    if a.analyse:
        m = min(a.analyse, nq)
        out["pattern_distances"] = analyse(ix, qw[:m], tps[:m], qrows[:m], k)
    del bk
    gc.collect()
    # batches
    bb, btp = queries(ix, a.batch, a.flip, rng)
    bqw = pack_descriptors(bb)
    for th in (1, a.threads):
        X.set_threads(th)
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            ix.query_batch(bqw, btp, k)
            ts.append(time.perf_counter() - t0)
        out[f"index_batch_qps_{th}t"] = round(a.batch / float(np.median(ts)))
    # unfiltered; the words' read bandwidth sampled between the queries (same load), numpy's
    # sum of 256 MB before and after
    bw_np = [memory_bandwidth(256, reps=3)["read_GBps_median"]]
    from bsdpipe.benchmarks.search import xor_all

    cols = [c for c in ix.cols if c.size]  # the descriptor columns the scan reads
    for c in cols:
        xor_all(c[:8])
    na = min(nq, a.any_queries)
    lat = {f"index_any_{th}t": [] for th in (1, a.threads)}
    if ff is not None:
        lat["faiss_any_1t"] = []
    xor_s = []
    for i in range(na):
        t0 = time.perf_counter()
        for c in cols:
            xor_all(c)
        xor_s.append(time.perf_counter() - t0)
        for th in (1, a.threads):
            X.set_threads(th)
            old = X.PARALLEL_MIN_ROWS
            X.PARALLEL_MIN_ROWS = 0 if th > 1 else old
            t0 = time.perf_counter()
            ix.query(qw[i], None, k)
            lat[f"index_any_{th}t"].append(time.perf_counter() - t0)
            X.PARALLEL_MIN_ROWS = old
        if ff is not None:
            t0 = time.perf_counter()
            ff.query(qw[i], None, k)
            lat["faiss_any_1t"].append(time.perf_counter() - t0)
    out.update({nm: _p50(v) for nm, v in lat.items()})
    out["index_any_1t_over_xor_pairs_median"] = round(float(np.median(
        np.array(lat["index_any_1t"]) / np.array(xor_s))), 2)
    bw_np.append(memory_bandwidth(256, reps=3)["read_GBps_median"])
    bw_words = [ix.scan_bytes / t / 1e9 for t in xor_s]
    del cols
    X.set_threads(1)
    del ff
    gc.collect()
    if a.multihash_max and ix.rows <= a.multihash_max:
        t0 = time.perf_counter()
        mh = P.FaissHash(ix, b=16, nflip=1, nhash=a.nhash)
        out["multihash_build_s"] = round(time.perf_counter() - t0, 1)
        ts, rec, top1 = [], [], 0
        for i in range(na):
            exact = ix.query(qw[i], None, k)[2]
            t0 = time.perf_counter()
            d = mh.query(qw[i], None, k)
            ts.append(time.perf_counter() - t0)
            rec.append(_recall(d, exact))
            top1 += bool(d.size) and int(d[0]) == int(exact[0])
        out["multihash_any"] = _p50(ts)
        out["multihash_recall_at_10"] = round(float(np.mean(rec)), 3)
        out["multihash_best_found"] = f"{top1}/{na}"
        del mh
        gc.collect()
    if a.duckdb_any:
        ts = []
        for i in range(a.duckdb_any):
            t0 = time.perf_counter()
            S.search(version, bsd[i], None, k=k, engine="duckdb")
            ts.append(time.perf_counter() - t0)
        out["duckdb_any"] = _p50(ts)
    bw = max(float(np.median(bw_np)), float(np.median(bw_words)))
    out["bandwidth_GBps"] = {"numpy_sum_256MB": [round(x, 2) for x in bw_np],
                             "xor_words_median": round(float(np.median(bw_words)), 2),
                             "xor_words_range": [round(min(bw_words), 2), round(max(bw_words), 2)],
                             "used": round(bw, 2)}
    out["scan_bytes"] = ix.scan_bytes
    out["floor_any_ms"] = round(ix.scan_bytes / (bw * 1e9) * 1000, 3)
    for th in (1, a.threads):
        out[f"index_any_{th}t_vs_floor"] = round(out[f"index_any_{th}t"] / out["floor_any_ms"], 2)
    if "faiss_any_1t" in out:
        out["faiss_any_1t_vs_floor"] = round(out["faiss_any_1t"] / out["floor_any_ms"], 2)
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    del ix
    S.clear_cache()
    gc.collect()
    return out


def pair(versions, a):
    """Turn-filtered p50 of two cities' indexes in one process, queries alternating between
    them (A, B, then B, A, ...), fresh queries every pass: the cost ratio B / A measured under
    the same machine load, memory traffic included (``--pair A,B``)."""
    from bsdpipe import search as S
    from bsdpipe.search import index as X
    from bsdpipe.search.query import pack_descriptors

    X.set_threads(1)
    ixs = [X.load_index(S.routes_stage(v), a.length) for v in versions]
    rng = np.random.default_rng(a.seed + 1)
    out = {"load_avg_start": round(os.getloadavg()[0], 2), "rows": [ix.rows for ix in ixs],
           "passes": []}
    alls = ([], [])
    for _ in range(a.repeats):
        qs = []
        for ix in ixs:
            b, t = queries(ix, a.queries, a.flip, rng)
            qs.append((pack_descriptors(b), t))
        ts = ([], [])
        for i in range(a.queries):
            for j in ((0, 1) if i % 2 == 0 else (1, 0)):
                qw, tps = qs[j]
                t0 = time.perf_counter()
                ixs[j].query(qw[i], int(tps[i]), 10)
                ts[j].append(time.perf_counter() - t0)
        p = [_p50(ts[0]), _p50(ts[1])]
        out["passes"].append({"p50_ms": p, "ratio": round(p[1] / p[0], 2),
                              "load_avg": round(os.getloadavg()[0], 2)})
        alls[0].extend(ts[0])
        alls[1].extend(ts[1])
    out["p50_ms"] = [_p50(alls[0]), _p50(alls[1])]
    out["ratio_of_p50s"] = round(out["p50_ms"][1] / out["p50_ms"][0], 2)
    out["median_pass_ratio"] = round(float(np.median([p["ratio"] for p in out["passes"]])), 2)
    out["load_avg_end"] = round(os.getloadavg()[0], 2)
    del ixs
    S.clear_cache()
    gc.collect()
    return out


def _ms(x):
    return "-" if x is None else (f"{x:.4f} ms" if x < 0.1 else f"{x:.3g} ms" if x < 10
                                  else f"{x:.0f} ms")


def markdown(res) -> str:
    """The README tables from a run's JSON (``--markdown``; ``--from-json`` renders a saved
    run)."""
    cities = res["cities"]
    lon = cities.get("london")
    rows = ["| city, n = 40 (routes; routes per pattern, median) | index turns: stream / "
            "interleaved (x London) | BK-tree per pattern (visits) | faiss flat turns | DuckDB "
            "turns (files, row groups) | index batch q/s, 1 / 2 threads | index unfiltered, 1 / "
            "2 threads (x floor) | faiss flat unfiltered (x floor) | faiss multihash 4x16 "
            "unfiltered (recall@10) | DuckDB unfiltered | load avg |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for c, x in cities.items():
        rel = ""
        if lon:
            rel = (f" ({x['index_turns_stream'] / lon['index_turns_stream']:.1f}x / "
                   f"{x['index_turns'] / lon['index_turns']:.1f}x)")
        plan = x["duckdb_turns_plan"]
        mh = (f"{_ms(x['multihash_any'])} ({x['multihash_recall_at_10']})"
              if "multihash_any" in x else "not run (memory)")
        rows.append(
            f"| {c} ({x['rows']:,}; {x['rows_with_pattern_median']:g}) | "
            f"{_ms(x['index_turns_stream'])} / {_ms(x['index_turns'])}{rel} | "
            f"{_ms(x.get('bk_turns'))} ({x.get('bk_visited_share_median', 0):.0%}) | "
            f"{_ms(x.get('faiss_turns'))} | {_ms(x['duckdb_turns'])} ({plan['files']}, "
            f"{plan['row_groups'].replace(' ', '')}) | {x['index_batch_qps_1t']:,} / "
            f"{x['index_batch_qps_2t']:,} | {_ms(x['index_any_1t'])} / {_ms(x['index_any_2t'])} "
            f"({x['index_any_1t_vs_floor']}x / {x['index_any_2t_vs_floor']}x of "
            f"{x['floor_any_ms']:.3g} ms) | {_ms(x.get('faiss_any_1t'))} "
            f"({x.get('faiss_any_1t_vs_floor', '-')}x) | {mh} | {_ms(x.get('duckdb_any'))} | "
            f"{x['load_avg_start']}-{x['load_avg_end']} |")
    rows += ["", "| city | rows of the query's pattern | distance to its own route | k-th best "
             "(p10-p90) | pattern median | run within the k-th best | MIH 2 / 4 / 8 blocks: "
             "run to verify | probes per table, 4 / 8 blocks |", "|---|---|---|---|---|---|---|---|"]
    for c, x in cities.items():
        d = x.get("pattern_distances")
        if not d:
            continue
        rows.append(f"| {c} | {d['run']:g} | {d['d_true']:g} | {d['d_k']:g} ({d['d_k_p10_p90'][0]}"
                    f"-{d['d_k_p10_p90'][1]}) | {d['d_median']:g} | {d['share_le_dk']:.1%} | "
                    f"{d['mih2_share']:.0%} / {d['mih4_share']:.0%} / {d['mih8_share']:.0%} | "
                    f"{d['mih4_probes']:.2g} / {d['mih8_probes']:.2g} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--cities", default=None)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3, help="passes over the turn queries")
    ap.add_argument("--any-queries", type=int, default=20, help="unfiltered queries")
    ap.add_argument("--analyse", type=int, default=100,
                    help="queries whose pattern distances are analysed (0: skip)")
    ap.add_argument("--batch", type=int, default=100_000)
    ap.add_argument("--flip", type=float, default=0.25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bktree", action="store_true")
    ap.add_argument("--no-faiss", action="store_true",
                    help="leave faiss flat out (its codes add 20 B a row at n = 40: at 500x "
                    "London run it apart from the BK-tree)")
    ap.add_argument("--multihash-max", type=int, default=20_000_000,
                    help="largest row count for faiss IndexBinaryMultiHash (0: never)")
    ap.add_argument("--nhash", type=int, default=4)
    ap.add_argument("--duckdb-any", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pair", default=None,
                    help="A,B: only the alternating turn-filtered comparison of two cities")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", action="store_true", help="print the README tables at the end")
    ap.add_argument("--from-json", default=None, help="only render the tables of a saved run")
    a = ap.parse_args()
    if a.from_json:
        with open(a.from_json) as f:
            print(markdown(json.load(f)))
        return
    from bsdpipe.store.warehouse import Warehouse

    if a.pair:
        names = a.pair.split(",")
        wh = Warehouse(a.warehouse)
        res = {"pair": names, "length": a.length, "queries": a.queries, "repeats": a.repeats,
               **pair([wh.current(c) for c in names], a)}
        print(json.dumps(res), flush=True)
        if a.json:
            with open(a.json, "w") as f:
                json.dump(res, f, indent=1)
        return
    if not a.cities:
        ap.error("--cities (or --pair) is required")

    res = {"length": a.length, "queries": a.queries, "repeats": a.repeats, "batch": a.batch,
           "flip": a.flip, "load_avg_start": os.getloadavg()[0], "cities": {}}
    for c in a.cities.split(","):
        v = Warehouse(a.warehouse).current(c)
        res["cities"][c] = one_city(v, a)
        print(c, json.dumps(res["cities"][c]), flush=True)
        if a.json:  # written after every city, so a long run keeps what it measured
            with open(a.json, "w") as f:
                json.dump(res, f, indent=1)
    res["load_avg_end"] = os.getloadavg()[0]
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
    if a.markdown:
        print(markdown(res))


if __name__ == "__main__":
    main()
