"""``bsdpipe bench search --city NAME``: candidate search latency, engines side by side.

Queries are true route descriptors drawn from the warehouse with each descriptor bit flipped
at rate ``--flip`` (0.25), with the route's true turn pattern (turn-filtered mode) or none.
For every query the engines run back to back (interleaved, so the noise of a shared machine
hits them alike) and their answers are compared. Reported per length and mode: median and
p95 latency of ``search()`` end to end (numpy, duckdb: decoded route nodes in a polars frame),
of the numpy engine's scan alone (``core``: ``search_batch`` of one query, no decoding), and,
on the first ``--bk-queries`` queries, the peers of ``benchmarks.peers`` on the same rows and
queries (the compiled index alone, faiss IndexBinaryFlat / IndexBinaryHash /
IndexBinaryMultiHash, a BK-tree per turn pattern), plus queries/s for a batch of ``--batch``
queries on both engines and of ``--index-batch`` queries on the numpy engine. The floor is the bytes a query must touch (the descriptor words of
every candidate row: all rows of the length, or the rows of its turn pattern) divided by the
memory bandwidth measured in the same run, single thread: the higher of a numpy sum of a
256 MB array and a compiled xor over the very descriptor columns the scan reads.
"""

from __future__ import annotations

import re
import time
from typing import Any

import numpy as np
from numba import njit

from bsdpipe.cli import command

TARGETS = {"duckdb_turns_p50_ms_at_40": 10.0, "numpy_turns_p50_ms_at_40": 1.0,
           "index_turns_p50_ms_at_40": 0.1, "index_batch_turns_qps_at_40": 100_000.0,
           "numpy_any_vs_floor": 2.0}


def memory_bandwidth(mbytes: int = 256, reps: int = 5) -> dict[str, float]:
    """Single-thread read (sum) and copy bandwidth in GB/s, best and median of ``reps``."""
    a = np.ones(mbytes * (1 << 20) // 8, dtype=np.uint64)
    b = np.empty_like(a)
    reads, copies = [], []
    for _ in range(reps):
        t = time.perf_counter()
        a.sum()
        reads.append(time.perf_counter() - t)
        t = time.perf_counter()
        np.copyto(b, a)
        copies.append(time.perf_counter() - t)
    gb = a.nbytes / 1e9
    return {"read_GBps_median": gb / float(np.median(reads)), "read_GBps_best": gb / min(reads),
            "copy_GBps_median": 2 * gb / float(np.median(copies))}


@njit(nogil=True, cache=True)
def xor_all(flat):
    s = np.uint64(0)
    for i in range(flat.size):
        s ^= flat[i]
    return s


def words_read_bandwidth(words: Any, reps: int = 3) -> float:
    """Single-thread read bandwidth (GB/s, median of ``reps``) of a compiled loop that xors
    every word of ``words``: one array, or the index's descriptor columns (a tuple: the very
    arrays a full scan reads; one xor a word)."""
    parts = [np.ascontiguousarray(a).reshape(-1) for a in
             (words if isinstance(words, tuple) else (words,)) if np.size(a)]
    for f in parts:
        xor_all(f[:8])
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        for f in parts:
            xor_all(f)
        ts.append(time.perf_counter() - t)
    return sum(f.nbytes for f in parts) / float(np.median(ts)) / 1e9


def _stats(ts: list[float]) -> dict[str, float]:
    if not ts:
        return {}
    a = np.asarray(ts) * 1000
    return {"p50_ms": round(float(np.median(a)), 4), "p95_ms": round(float(np.percentile(a, 95)), 4),
            "n": int(a.size)}


def draw_queries(arr, count: int, flip: float, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(Q, n) BSDs of random true routes with bits flipped at rate ``flip``, (Q, n-1) turns."""
    from bsdpipe.stages.routes import unpack, unpack_turns

    n = arr.n
    rows = rng.integers(0, arr.rows, count)
    words = [arr.words[j][rows] if j < arr.words.shape[0] else np.zeros(count, np.uint64)
             for j in range(3)]
    bsd = unpack(*words, n)
    bits = (bsd[:, :, None] >> np.arange(4)) & 1
    bits ^= (rng.random(bits.shape) < flip).astype(bits.dtype)
    bsd = (bits << np.arange(4)).sum(axis=2).astype(np.uint8)
    tp_of_row = np.empty(arr.rows, dtype=np.uint64)
    tp_of_row[arr.tp_perm] = arr.tp_sorted
    return bsd, unpack_turns(tp_of_row[rows], n)


def _explain_summary(text: str) -> dict[str, Any]:
    def grab(pattern: str) -> str | None:
        m = re.search(pattern, text)
        return m.group(1).strip() if m else None

    scan = text[text.find("READ_PARQUET"):] if "READ_PARQUET" in text else text
    rows = re.findall(r"([\d,]+) rows", scan)
    files = grab(r"Scanning Files:\s*([\d/ ]+)")
    total = grab(r"Total Files Read:\s*(\d+)")
    if files is None and total:
        files = f"{total}/{total}"  # DuckDB prints no "Scanning Files" when none was pruned
    return {"files": files,
            "row_groups": grab(r"Row Groups Scanned:\s*([\d/ ]+)"),
            "rows_scanned": int(rows[0].replace(",", "")) if rows else None,
            "data_read": grab(r"Data Read:\s*([^\n│]+)")}


def run_benchmark(version, lengths: list[int], queries: int = 200, bk_queries: int = 20,
                  batch: int = 1000, k: int = 10, flip: float = 0.25, seed: int = 0,
                  peers: bool = True, bandwidth_mb: int = 256,
                  index_batch: int = 100_000) -> dict[str, Any]:
    from bsdpipe import search as S
    from bsdpipe.benchmarks import peers as PEERS
    from bsdpipe.core.progress import Progress
    from bsdpipe.search import index as X

    stage = S.routes_stage(version)
    for n in lengths:
        stage.check_length(n)
    rng = np.random.default_rng(seed)
    bw0 = memory_bandwidth(bandwidth_mb)
    out: dict[str, Any] = {"version": str(stage.version.path), "k": k, "flip": flip,
                           "seed": seed, "queries": queries, "bk_queries": bk_queries,
                           "batch": batch, "lengths": {}}
    threads = X.set_threads(None)
    out["threads"] = threads
    bws = [bw0["read_GBps_median"]]
    for n in lengths:
        t0 = time.perf_counter()
        arr = S.load_length(stage, n)
        load_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        ix = X.load_index(stage, n)
        index_load_s = time.perf_counter() - t0
        bsd, turns = draw_queries(arr, queries, flip, rng)
        w = arr.words.shape[0]
        res_n: dict[str, Any] = {"rows": arr.rows, "descriptor_words": w,
                                 "numpy_load_s": round(load_s, 3),
                                 "numpy_resident_MB": round(arr.nbytes / 1e6, 1),
                                 "index_load_s": round(index_load_s, 3),
                                 "index_resident_MB": round(ix.nbytes / 1e6, 1)}
        for mode in ("turns", "any"):
            lat: dict[str, list[float]] = {"numpy": [], "numpy_core": [], "duckdb": []}
            mism = 0
            slice_rows = []
            prog = Progress(queries, f"bench search n={n} {mode}")
            for eng in S.ENGINES:  # warm-up (first-call costs: metadata, buffers), untimed
                S.search(stage.version, bsd[0], None if mode == "any" else turns[0], k=k,
                         engine=eng)
            for i in range(queries):
                t = None if mode == "any" else turns[i]
                if t is not None:
                    tp = int(S.pack_turns(t[None, :])[0])
                    slice_rows.append(int(np.searchsorted(arr.tp_sorted, tp, "right")
                                          - np.searchsorted(arr.tp_sorted, tp, "left")))
                t1 = time.perf_counter()
                r_np = S.search(stage.version, bsd[i], t, k=k, engine="numpy")
                t2 = time.perf_counter()
                r_db = S.search(stage.version, bsd[i], t, k=k, engine="duckdb")
                t3 = time.perf_counter()
                core = S.search_batch(stage.version, bsd[i:i + 1],
                                      None if t is None else t[None, :], k=k)
                t4 = time.perf_counter()
                lat["numpy"].append(t2 - t1)
                lat["duckdb"].append(t3 - t2)
                lat["numpy_core"].append(t4 - t3)
                a = list(zip(r_np["start"], r_np["path"], r_np["hamming"]))
                if a != list(zip(r_db["start"], r_db["path"], r_db["hamming"])) or \
                        a != list(zip(core.start[0, :core.count[0]], core.path[0, :core.count[0]],
                                      core.hamming[0, :core.count[0]])):
                    mism += 1
                prog.update()
            prog.close()
            m: dict[str, Any] = {e: _stats(v) for e, v in lat.items()}
            m["engine_mismatches"] = mism
            # peers on the first bk_queries queries, the same rows and queries
            nbk = min(bk_queries, queries)
            if peers and nbk:
                pe, pbuild = PEERS.build_peers(ix, mode)
                qw = S.pack_descriptors(bsd[:nbk])
                tps = None if mode == "any" else S.pack_turns(turns[:nbk])
                m["peers"] = PEERS.measure(ix, qw, tps, k, nbk, pe, threads)
                m["peers_build_s"] = pbuild
                del pe
            bw_np = memory_bandwidth(bandwidth_mb, reps=3)["read_GBps_median"]
            bw_words = words_read_bandwidth(ix.cols)
            bw = max(bw_np, bw_words)  # the higher bandwidth: the stricter floor
            bws.append(bw)
            m["bandwidth_numpy_sum_GBps"] = round(bw_np, 2)
            m["bandwidth_xor_words_GBps"] = round(bw_words, 2)
            row_bytes = ix.scan_bytes / max(1, ix.rows)  # the index's descriptor columns
            touched = (float(np.median(slice_rows)) if mode == "turns" else arr.rows) * row_bytes
            m["bytes_touched"] = int(touched)
            m["floor_ms"] = float(f"{touched / (bw * 1e9) * 1000:.4g}")  # 4 significant digits
            m["bandwidth_GBps"] = round(bw, 2)
            if mode == "turns":
                m["median_rows_with_pattern"] = float(np.median(slice_rows))
            if m["floor_ms"] > 0:
                m["numpy_core_vs_floor"] = round(m["numpy_core"]["p50_ms"] / m["floor_ms"], 2)
                if "peers" in m:
                    for name in ("index", "index 1 thread"):
                        if name in m["peers"]:
                            m["peers"][name]["vs_floor"] = round(
                                m["peers"][name]["p50_ms"] / m["floor_ms"], 2)
            # EXPLAIN ANALYZE of the first queries: files, row groups, rows (typical = median)
            plans = [_explain_summary(S.explain(stage.version, bsd[i],
                                                None if mode == "any" else turns[i], k=k))
                     for i in range(min(queries, 20 if mode == "turns" else 3))]
            rows_scanned = [p["rows_scanned"] for p in plans if p["rows_scanned"] is not None]
            m["duckdb_explain"] = {
                "queries": len(plans),
                "files": max({p["files"] for p in plans}, key=[p["files"] for p in plans].count),
                "row_groups": max({p["row_groups"] for p in plans},
                                  key=[p["row_groups"] for p in plans].count),
                "rows_scanned": float(np.median(rows_scanned)) if rows_scanned else None,
                "rows_scanned_max": max(rows_scanned) if rows_scanned else None,
                "first_plan": plans[0] if plans else None}
            # batch throughput
            if batch:
                bb, bt = draw_queries(arr, batch, flip, rng)
                tb_arg = None if mode == "any" else bt
                thr: dict[str, Any] = {}
                results = {}
                for eng in ("numpy", "duckdb"):
                    t1 = time.perf_counter()
                    results[eng] = S.search_batch(stage.version, bb, tb_arg, k=k, engine=eng)
                    dt = time.perf_counter() - t1
                    thr[eng] = {"seconds": round(dt, 3), "queries_per_s": round(batch / dt, 1)}
                same = all(np.array_equal(getattr(results["numpy"], f), getattr(results["duckdb"], f))
                           for f in ("start", "path", "hamming", "count"))
                thr["identical"] = bool(same)
                if index_batch:
                    ib, it = draw_queries(arr, index_batch, flip, rng)
                    ibq = S.pack_descriptors(ib)
                    itp = None if mode == "any" else S.pack_turns(it)
                    if mode == "any":  # a full scan per query: a smaller batch
                        ibq = ibq[: max(1, min(index_batch, batch))]
                    ts = []
                    for _ in range(3):
                        t1 = time.perf_counter()
                        ix.query_batch(ibq, itp, k)
                        ts.append(time.perf_counter() - t1)
                    dt = float(np.median(ts))
                    thr["index"] = {"queries": len(ibq), "seconds": round(dt, 4),
                                    "queries_per_s": round(len(ibq) / dt, 1)}
                m["batch"] = thr
            res_n[mode] = m
        out["lengths"][str(n)] = res_n
    out["bandwidth"] = {**{k2: round(v, 2) for k2, v in bw0.items()},
                        "read_GBps_median_over_run": round(float(np.median(bws)), 2)}
    out["targets"] = _targets(out)
    return out


def _targets(out: dict[str, Any]) -> dict[str, Any]:
    t: dict[str, Any] = {}
    L = out["lengths"].get("40")
    if L:
        t["duckdb_turns_p50_ms_at_40"] = {"value": L["turns"]["duckdb"]["p50_ms"],
                                          "target": TARGETS["duckdb_turns_p50_ms_at_40"]}
        t["numpy_turns_p50_ms_at_40"] = {"value": L["turns"]["numpy"]["p50_ms"],
                                         "core": L["turns"]["numpy_core"]["p50_ms"],
                                         "target": TARGETS["numpy_turns_p50_ms_at_40"]}
        if "peers" in L["turns"]:
            t["index_turns_p50_ms_at_40"] = {"value": L["turns"]["peers"]["index"]["p50_ms"],
                                             "target": TARGETS["index_turns_p50_ms_at_40"]}
        ib = (L["turns"].get("batch") or {}).get("index")
        if ib:
            t["index_batch_turns_qps_at_40"] = {"value": ib["queries_per_s"], "at_least": True,
                                                "target": TARGETS["index_batch_turns_qps_at_40"]}
    for n, L in out["lengths"].items():
        if "numpy_core_vs_floor" in L["any"]:
            v = L["any"].get("peers", {}).get("index", {}).get("vs_floor",
                                                                L["any"]["numpy_core_vs_floor"])
            t[f"numpy_any_vs_floor_at_{n}"] = {"value": v, "rows": L["rows"],
                                               "target": TARGETS["numpy_any_vs_floor"]}
    for v in t.values():
        v["met"] = bool(v["value"] >= v["target"] if v.get("at_least") else
                        v["value"] <= v["target"])
    return t


def _handler(args) -> dict[str, Any]:
    from bsdpipe.core.errors import InputError
    from bsdpipe.store.warehouse import Warehouse

    try:
        lengths = [int(x) for x in args.lengths.split(",") if x]
    except ValueError:
        raise InputError(f"`lengths` {args.lengths!r}: expected comma separated integers, "
                         "e.g. 10,20,40.") from None
    if not lengths or min(lengths) < 1:
        raise InputError(f"`lengths` {args.lengths!r}: route lengths must be integers >= 1.")
    for flag, val, lo in (("--queries", args.queries, 1), ("--bk-queries", args.bk_queries, 0),
                          ("--batch", args.batch, 0), ("-k", args.k, 1),
                          ("--index-batch", args.index_batch, 0),
                          ("--bandwidth-mb", args.bandwidth_mb, 1)):
        if val < lo:
            raise InputError(f"{flag} must be an integer >= {lo}, got {val}.")
    if not 0.0 <= args.flip <= 1.0:
        raise InputError(f"`flip` must be a bit flip rate in [0, 1], got {args.flip}.")
    v = Warehouse(args.warehouse).current(args.city)
    res = run_benchmark(v, lengths, args.queries, args.bk_queries, args.batch, args.k,
                        args.flip, args.seed, peers=not args.no_peers,
                        bandwidth_mb=args.bandwidth_mb, index_batch=args.index_batch)
    res["city"] = args.city
    return res


def _fmt(s: dict[str, Any]) -> str:
    return f"{s['p50_ms']:9.3f} {s['p95_ms']:9.3f}" if s else f"{'-':>9} {'-':>9}"


def _render(out: dict[str, Any]) -> str:
    bw = out["bandwidth"]
    lines = [(f"search benchmark: {out.get('city')} ({out['version']}), k={out['k']}, "
              f"{out['queries']} queries per cell (peers {out['bk_queries']}), flip rate "
              f"{out['flip']}, seed {out['seed']}, {out.get('threads')} search threads"),
             (f"memory bandwidth (1 thread): read {bw['read_GBps_median']} GB/s (median over "
              f"run {bw['read_GBps_median_over_run']}), copy {bw['copy_GBps_median']} GB/s"),
             "",
             f"{'n':>3} {'mode':<6} {'engine':<18} {'p50 ms':>9} {'p95 ms':>9}  notes"]
    for n, L in out["lengths"].items():
        for mode in ("turns", "any"):
            m = L[mode]
            note_floor = (f"floor {m['floor_ms']:.4f} ms ({m['bytes_touched'] / 1e6:.2f} MB), "
                          f"core/floor {m.get('numpy_core_vs_floor', '-')}")
            rows = [("numpy", m["numpy"], f"rows {L['rows']}, {note_floor}"),
                    ("numpy core", m["numpy_core"], "scan only, no decode/frame"),
                    ("duckdb", m["duckdb"],
                     (f"files {m['duckdb_explain']['files']}, row groups "
                      f"{m['duckdb_explain']['row_groups']} (most common), rows scanned median "
                      f"{m['duckdb_explain']['rows_scanned']:.0f} max "
                      f"{m['duckdb_explain']['rows_scanned_max']}"))]
            for name, b in (m.get("peers") or {}).items():
                note = f"agree {b['agree']}"
                if "recall_at_k" in b:
                    note += f", recall@k {b['recall_at_k']}"
                if "vs_floor" in b:
                    note += f", /floor {b['vs_floor']}"
                if "visited_share_median" in b:
                    note += f", visits {b['visited_share_median']:.0%} of the pattern's rows"
                if name in (m.get("peers_build_s") or {}):
                    note += f", build {m['peers_build_s'][name]} s"
                rows.append((name, b, note))
            for eng, s, note in rows:
                lines.append(f"{n:>3} {mode:<6} {eng:<18} {_fmt(s)}  {note}")
            if "batch" in m:
                b = m["batch"]
                lines.append(f"{'':>3} {'':<6} {'batch ' + str(out['batch']):<18} numpy "
                             f"{b['numpy']['queries_per_s']:.0f} q/s, duckdb "
                             f"{b['duckdb']['queries_per_s']:.0f} q/s, identical {b['identical']}"
                             + (f"; index {b['index']['queries_per_s']:.0f} q/s over "
                                f"{b['index']['queries']} queries" if "index" in b else ""))
            lines.append(f"{'':>3} {'':<6} engines disagree on {m['engine_mismatches']} queries")
    lines += ["", "targets:"]
    for name, t in out["targets"].items():
        lines.append(f"  {name}: {t} ")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "search", _handler,
                "candidate search latency: duckdb vs numpy, and the peers (faiss flat / hash / "
                "multihash, BK-tree per turn pattern) on the same rows and queries, with and "
                "without the turn filter, plus batch throughput and the memory-bandwidth floor",
                _render)
    p.add_argument("--city", required=True)
    p.add_argument("--lengths", default="10,20,40", help="route lengths (default 10,20,40)")
    p.add_argument("--queries", type=int, default=200, help="queries per length and mode")
    p.add_argument("--bk-queries", type=int, default=20,
                   help="of which run on the peers (faiss, BK-tree per pattern)")
    p.add_argument("--index-batch", type=int, default=100_000,
                   help="turn-filtered batch for the numpy engine's queries/s (0: skip)")
    p.add_argument("--batch", type=int, default=1000, help="batch size for queries/s (0: skip)")
    p.add_argument("-k", type=int, default=10)
    p.add_argument("--flip", type=float, default=0.25, help="bit flip rate of the queries")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-peers", action="store_true", help="skip faiss and the BK-tree")
    p.add_argument("--bandwidth-mb", type=int, default=256,
                   help="array size for the memory-bandwidth measurement (default 256 MB)")

