"""Hand-made maps and graphs shared by several test modules."""

from __future__ import annotations

import numpy as np
import polars as pl

from bsdpipe.localise import Candidates
from bsdpipe.store.graph_io import GraphArrays
from bsdpipe.store.graph_io import from_tables as graph_from_tables


def capture_tables():
    # three locations in a line, north-going and south-going nodes; ids not dense
    nodes = pl.DataFrame({
        "node_id": [100, 101, 102, 103, 104, 105],
        "location_id": [7, 7, 8, 8, 9, 9],
        "lon": [-0.1, -0.1, -0.1, -0.1, -0.0999, -0.0999],
        "lat": [51.5, 51.5, 51.5001, 51.5001, 51.5001, 51.5001],
        "heading_deg": [0.0, 180.0, 0.0, 180.0, 90.0, 270.0],
        "bsd": [0, 15, 5, 10, 2, 3],
    })
    edges = pl.DataFrame({"src": [100, 102, 103, 105], "dst": [102, 104, 101, 103]})
    return nodes, edges


# --------------------------------------------------------------------------------------------
# a tiny graph and an obviously-correct search over all of its routes
# --------------------------------------------------------------------------------------------
def grid_graph(side: int = 4, seed: int = 0) -> GraphArrays:
    """side x side grid of locations, one node each, edges both ways between neighbours,
    random BSDs and random turn flags per edge."""
    rng = np.random.default_rng(seed)
    n = side * side
    src, dst = [], []
    for r in range(side):
        for c in range(side):
            u = r * side + c
            for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < side and 0 <= cc < side:
                    src.append(u)
                    dst.append(rr * side + cc)
    turn = rng.random(len(src)) < 0.4
    bsd = rng.integers(0, 16, n)
    lon = np.arange(n, dtype=float) * 1e-4
    return graph_from_tables(np.arange(n), np.arange(n), bsd, src, dst, turn, lon, lon)


def all_routes(index: GraphArrays, max_len: int) -> list[dict]:
    """Every route (no location twice) of 1..max_len nodes with its key, by recursion."""
    out = []
    ip, dst, loc = index.indptr.tolist(), index.dst.tolist(), index.node_location.tolist()
    turn = [bool(x) for x in index.turn.tolist()]

    def rec(nodes, seen, path, radix, tps):
        out.append({"nodes": list(nodes), "start": nodes[0], "path": path, "turns": list(tps)})
        if len(nodes) == max_len:
            return
        lo = ip[nodes[-1]]
        deg = ip[nodes[-1] + 1] - lo
        for c in range(deg):
            w = dst[lo + c]
            if loc[w] in seen:
                continue
            seen.add(loc[w])
            rec(nodes + [w], seen, path + c * radix, radix * deg, tps + [turn[lo + c]])
            seen.discard(loc[w])

    for s in range(index.n_nodes):
        rec([s], {loc[s]}, 0, 1, [])
    return out


def brute_search(index: GraphArrays, max_len: int):
    """Every route enumerated by recursion; a query scores all routes of its length (numpy
    popcount of the per-step xor) and sorts by (hamming, start, path)."""
    routes = all_routes(index, max_len)
    grouped: dict[int, list[dict]] = {}
    for r in routes:
        grouped.setdefault(len(r["nodes"]), []).append(r)
    by_len: dict[int, dict[str, np.ndarray]] = {}
    for n in range(1, max_len + 1):
        rs = grouped.get(n)
        if not rs:
            continue
        nodes = np.array([r["nodes"] for r in rs], np.int32)
        by_len[n] = {"nodes": nodes, "bsd": index.bsd[nodes],
                     "turns": np.array([r["turns"] for r in rs], bool).reshape(len(rs), n - 1),
                     "start": np.array([r["start"] for r in rs], np.int64),
                     "path": np.array([r["path"] for r in rs], np.uint64)}

    def fn(desc, turns, n, k):
        nq = (desc if desc is not None else turns).shape[0]
        c = Candidates.empty(nq, k, n)
        t = by_len.get(n)
        if t is None:
            return c
        for i in range(nq):
            keep = np.ones(len(t["start"]), bool)
            if turns is not None:
                keep &= (t["turns"] == turns[i][None, :]).all(1)
            h = (np.zeros(len(keep), int) if desc is None else
                 np.bitwise_count(t["bsd"] ^ desc[i][None, :]).sum(1).astype(int))
            rows = np.flatnonzero(keep)
            order = rows[np.lexsort((t["path"][rows], t["start"][rows], h[rows]))][:k]
            j = len(order)
            c.hamming[i, :j] = h[order]
            c.start[i, :j], c.path[i, :j] = t["start"][order], t["path"][order]
            c.nodes[i, :j] = t["nodes"][order]
        return c

    fn.routes = routes  # type: ignore[attr-defined]
    fn.by_len = by_len  # type: ignore[attr-defined]
    return fn
