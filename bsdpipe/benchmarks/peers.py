"""Search peers measured side by side on the same rows and queries (used by ``bench search``).

For one length and mode (turn-filtered or not) and a set of queries, each query runs on every
structure back to back (interleaved, so a shared machine's noise hits them alike):

- ``index``: ``search_index.LengthIndex.query`` (the numpy engine's kernels; unfiltered with
  the default threads, and with 1 thread);
- ``faiss flat``: ``IndexBinaryFlat``, 1 thread (unfiltered also with all threads); turn
  filter through an ``IDSelectorRange`` over the pattern's rows;
- ``faiss hash`` (``IndexBinaryHash``, b bits, nflip) and ``faiss multihash``
  (``IndexBinaryMultiHash``, nhash tables): unfiltered only; approximate, so their agreement
  with the exact top-k is reported (``top1``: same best distance; ``recall``: share of the
  exact k distances returned);
- ``bktree per pattern``: ``search_peers.BKTreeForest`` (numba), turn-filtered only, with the
  share of the pattern's rows it visited.

Medians (p50) and p95 in ms; build seconds per structure.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def _stats(ts: list[float]) -> dict[str, float]:
    a = np.asarray(ts) * 1000
    return {"p50_ms": round(float(np.median(a)), 4), "p95_ms": round(float(np.percentile(a, 95)), 4),
            "n": int(a.size)}


def _recall(got: np.ndarray, want: np.ndarray) -> float:
    """Share of the exact distance list matched (multiset intersection)."""
    if want.size == 0:
        return 1.0
    a = np.bincount(got, minlength=256)[:256] if got.size else np.zeros(256, int)
    b = np.bincount(want, minlength=256)[:256]
    return float(np.minimum(a, b).sum() / want.size)


def build_peers(ix, mode: str, hash_bits: int = 16, nflip: int = 2, nhash: int = 4
                ) -> tuple[dict[str, Any], dict[str, float]]:
    from bsdpipe.search import peers as P

    peers: dict[str, Any] = {}
    build: dict[str, float] = {}

    def timed(name, fn):
        t = time.perf_counter()
        peers[name] = fn()
        build[name] = round(time.perf_counter() - t, 3)

    timed("faiss flat", lambda: P.FaissFlat(ix, threads=1))
    if mode == "any":
        timed("faiss hash", lambda: P.FaissHash(ix, b=hash_bits, nflip=nflip))
        timed("faiss multihash", lambda: P.FaissHash(ix, b=hash_bits, nflip=max(0, nflip - 1),
                                                     nhash=nhash))
    else:
        timed("bktree per pattern", lambda: P.BKTreeForest(ix))
    return peers, build


def measure(ix, qw: np.ndarray, tps: np.ndarray | None, k: int, queries: int,
            peers: dict[str, Any], threads: int) -> dict[str, Any]:
    """Latency of every structure on the same queries; agreement with ``index``."""
    from bsdpipe.search import index as X

    mode = "any" if tps is None else "turns"
    lat: dict[str, list[float]] = {"index": []}
    if mode == "any":
        lat["index 1 thread"] = []
        lat[f"faiss flat {threads} threads"] = []
    lat.update({name: [] for name in peers})
    agree = {name: 0 for name in lat}
    recall = {name: [] for name in lat}
    visited = []
    faiss_flat = peers.get("faiss flat")
    import faiss

    nq = min(queries, len(qw))
    for i in range(nq):
        q = qw[i]
        tp = None if tps is None else int(tps[i])
        t = time.perf_counter()
        s, p, h = ix.query(q, tp, k)
        lat["index"].append(time.perf_counter() - t)
        exact = h
        if mode == "any":
            X.set_threads(1)
            t = time.perf_counter()
            r1 = ix.query(q, None, k)
            lat["index 1 thread"].append(time.perf_counter() - t)
            X.set_threads(threads)
            agree["index 1 thread"] += np.array_equal(r1[2], exact)
            faiss.omp_set_num_threads(threads)
            t = time.perf_counter()
            d = faiss_flat.query(q, None, k)
            lat[f"faiss flat {threads} threads"].append(time.perf_counter() - t)
            agree[f"faiss flat {threads} threads"] += np.array_equal(d, exact)
            faiss.omp_set_num_threads(1)
        for name, peer in peers.items():
            t = time.perf_counter()
            got = peer.query(q, tp, k)
            lat[name].append(time.perf_counter() - t)
            d = got[2] if isinstance(got, tuple) else got
            if name == "bktree per pattern":
                lo, hi = ix.run(tp)
                visited.append(peer.visited / max(1, hi - lo))
                agree[name] += (np.array_equal(got[0], s) and np.array_equal(got[1], p)
                                and np.array_equal(d, exact))
            else:
                agree[name] += np.array_equal(d, exact)
                recall[name].append(_recall(d, exact))
        agree["index"] += 1
    out: dict[str, Any] = {}
    for name, ts in lat.items():
        out[name] = {**_stats(ts), "agree": f"{agree[name]}/{nq}"}
        if recall.get(name):
            out[name]["recall_at_k"] = round(float(np.mean(recall[name])), 3)
    if visited:
        out["bktree per pattern"]["visited_share_median"] = round(float(np.median(visited)), 3)
    return out
