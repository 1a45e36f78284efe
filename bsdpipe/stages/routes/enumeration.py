"""Streamed enumeration of every non-looping route of 1..M nodes (route keys, turn patterns,
packed descriptors), a brute-force reference, and recomputation of a route's columns from its
nodes (for checks)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from bsdpipe.core.errors import InputError
from bsdpipe.stages.routes.pack import SCHEMA, U64_MAX, check_max_len, pack
from bsdpipe.store.graph_io import (  # noqa: F401 (the route-key view of the graph)
    GraphArrays,
    decode,
    decode_batch,
    from_graph,
    graph_arrays,
    load_graph_arrays,
    require_columns,
)


# --------------------------------------------------------------------------------------
# enumeration
# --------------------------------------------------------------------------------------
@dataclass
class RouteBatch:
    """All routes of one ``length`` from a range of start nodes, in (start, choices) order."""

    length: int
    start: np.ndarray  # uint32
    path: np.ndarray  # uint64
    tp: np.ndarray  # uint64
    d0: np.ndarray  # uint64
    d1: np.ndarray
    d2: np.ndarray
    radix: np.ndarray  # uint64: prod of out-degrees of v_0..v_{n-2} (path < radix)

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def table(self) -> pa.Table:
        return pa.table([self.start, self.path, self.tp, self.d0, self.d1, self.d2],
                        schema=SCHEMA)


@dataclass
class Frontier:
    """Partial routes of one length, in (start, choice sequence) order."""

    cur: np.ndarray  # int32 current node
    start: np.ndarray  # uint32
    path: np.ndarray  # uint64
    radix: np.ndarray  # uint64
    ovf: np.ndarray  # bool: radix overflowed (the route must not be extended)
    tp: np.ndarray  # uint64
    d: list[np.ndarray]  # d0, d1, d2 uint64
    hist: np.ndarray  # (P, n) locations visited

    def __len__(self) -> int:
        return int(self.cur.shape[0])

    def piece(self, lo: int, hi: int) -> Frontier:
        return Frontier(self.cur[lo:hi], self.start[lo:hi], self.path[lo:hi],
                         self.radix[lo:hi], self.ovf[lo:hi], self.tp[lo:hi],
                         [w[lo:hi] for w in self.d], self.hist[lo:hi])

    def batch(self, n: int) -> RouteBatch:
        return RouteBatch(n, self.start, self.path, self.tp, self.d[0], self.d[1], self.d[2],
                          np.where(self.ovf, U64_MAX, self.radix))


def enumerate_routes(ga: GraphArrays, max_len: int, starts: Any = None,
                     max_frontier: int = 262144) -> Iterator[RouteBatch]:
    """Yield RouteBatches of every route of 1..max_len nodes starting at ``starts``.

    Level-synchronous expansion, split depth-first into pieces of at most ``max_frontier``
    partial routes, so memory stays bounded (about max_frontier x (2M + 60) bytes per level
    in flight) however dense the graph. Batches of one length come out in
    (start, choice sequence) order; a length may come in several batches.
    Raises InputError if a route key would overflow uint64 (product of out-degrees > 2^64-1).
    """
    m = check_max_len(max_len)
    if max_frontier < 1:
        raise InputError(f"enumerate_routes: max_frontier must be >= 1, got {max_frontier}.")
    n_nodes = ga.n_nodes
    if starts is None:
        starts = np.arange(n_nodes)
    starts = np.asarray(starts, dtype=np.int64)
    if starts.size and (starts.min() < 0 or starts.max() >= n_nodes):
        raise InputError(f"enumerate_routes: start nodes must be in 0..{n_nodes - 1}.")
    if starts.size > 1 and np.any(np.diff(starts) <= 0):
        starts = np.unique(starts)
    loc_dtype = np.uint16 if ga.n_locations <= np.iinfo(np.uint16).max else np.int32
    ctx = (ga.node_location.astype(loc_dtype), ga.bsd.astype(np.uint64), ga.indptr, ga.dst,
           ga.turn, np.diff(ga.indptr).astype(np.int64), m)
    loc, bsd = ctx[0], ctx[1]
    p = starts.size
    cur = starts.astype(np.int32)
    root = Frontier(cur, starts.astype(np.uint32), np.zeros(p, np.uint64), np.ones(p, np.uint64),
                     np.zeros(p, bool), np.zeros(p, np.uint64),
                     [bsd[cur], np.zeros(p, np.uint64), np.zeros(p, np.uint64)],
                     loc[cur][:, None])
    stack = [(root.piece(lo, lo + max_frontier), 1)
             for lo in range(0, max(len(root), 1), max_frontier)][::-1]
    while stack:
        fr, n = stack.pop()
        if len(fr) == 0:
            continue
        yield fr.batch(n)
        if n == m:
            continue
        child = expand(ctx, fr, n + 1)
        if child is None:
            continue
        k = len(child)
        stack.extend((child.piece(lo, lo + max_frontier), n + 1)
                     for lo in reversed(range(0, k, max_frontier)))


def expand(ctx: tuple, fr: Frontier, n: int) -> Frontier | None:
    """Children (routes of n nodes) of the routes of n-1 nodes in ``fr``, in choice order."""
    loc, bsd, indptr, dst, turn, outdeg, m = ctx
    cur = fr.cur
    deg = outdeg[cur]
    total = int(deg.sum())
    if total == 0:
        return None
    parent = np.repeat(np.arange(cur.size, dtype=np.int64), deg)
    first = np.cumsum(deg) - deg  # index in `parent` of each route's first child
    choice = np.arange(total, dtype=np.int64) - np.repeat(first, deg)
    eidx = indptr[cur][parent] + choice
    nxt = dst[eidx]
    nloc = loc[nxt]
    hp = fr.hist[parent]
    keep = ~(hp == nloc[:, None]).any(axis=1)
    parent, choice, eidx, nxt = parent[keep], choice[keep], eidx[keep], nxt[keep]
    if parent.size == 0:
        return None
    if fr.ovf.any() and fr.ovf[parent].any():
        i = int(parent[fr.ovf[parent]][0])
        raise InputError(
            f"route key overflow: the product of out-degrees along a route from start node "
            f"{int(fr.start[i])} exceeds 2^64 at length {n}, so its path code does not fit "
            f"uint64. Lower routes.max_len (now {m}) or simplify the graph.")
    hist = np.empty((parent.size, n), dtype=hp.dtype)
    hist[:, :-1] = hp[keep]
    hist[:, -1] = nloc[keep]
    r = fr.radix[parent]
    ch = choice.astype(np.uint64)
    with np.errstate(over="ignore"):
        path = fr.path[parent] + ch * r
    # this route's own key wrapped (checked here, not only when it is extended, so a route of
    # exactly max_len nodes is caught too)
    wrapped = (ch > U64_MAX // np.maximum(r, np.uint64(1))) | (path < fr.path[parent])
    if wrapped.any():
        i = int(np.flatnonzero(wrapped)[0])
        raise InputError(
            f"route key overflow: the product of out-degrees along a route from start node "
            f"{int(fr.start[parent[i]])} exceeds 2^64 at length {n}, so its path code does not "
            f"fit uint64. Lower routes.max_len (now {m}) or simplify the graph.")
    pdeg = deg[parent].astype(np.uint64)
    ovf = r > (U64_MAX // np.maximum(pdeg, np.uint64(1)))
    with np.errstate(over="ignore"):
        radix = r * pdeg
    tp = fr.tp[parent] | (turn[eidx].astype(np.uint64) << np.uint64(n - 2))  # edge n-2
    d = [w[parent] for w in fr.d]
    step = n - 1
    d[step // 16] |= bsd[nxt] << np.uint64(4 * (step % 16))
    return Frontier(nxt, fr.start[parent], path, radix, ovf, tp, d, hist)


def brute_force_routes(ga: GraphArrays, max_len: int, starts: Any = None
                       ) -> set[tuple[int, int, int, int, int, int, int]]:
    """Obviously-correct recursive enumeration (tests only): {(n, start, path, tp, d0, d1, d2)}."""
    out: set[tuple[int, ...]] = set()
    loc = ga.node_location.tolist()
    bsd = ga.bsd.tolist()
    indptr, dst, turn = ga.indptr.tolist(), ga.dst.tolist(), ga.turn.tolist()

    def rec(nodes: list[int], locs: set[int], path: int, radix: int, tp: int, desc: int) -> None:
        n = len(nodes)
        mask = 2**64 - 1
        out.add((n, nodes[0], path, tp, desc & mask, (desc >> 64) & mask, desc >> 128))
        if n == max_len:
            return
        v = nodes[-1]
        deg = indptr[v + 1] - indptr[v]
        for c in range(deg):
            e = indptr[v] + c
            w = dst[e]
            if loc[w] in locs:
                continue
            rec(nodes + [w], locs | {loc[w]}, path + c * radix, radix * deg,
                tp | (int(turn[e]) << (n - 1)), desc | (bsd[w] << (4 * n)))

    for s in (range(ga.n_nodes) if starts is None else [int(x) for x in starts]):
        rec([s], {loc[s]}, 0, 1, 0, bsd[s])
    return out


# --------------------------------------------------------------------------------------
# decoding
# --------------------------------------------------------------------------------------
def describe_routes(ga: GraphArrays, nodes: np.ndarray, lengths: Any) -> dict[str, np.ndarray]:
    """Recompute (tp, d0, d1, d2, adjacent, simple) from decoded node matrices (for checks)."""
    nodes = np.asarray(nodes)
    lens = np.broadcast_to(np.atleast_1d(np.asarray(lengths, dtype=np.int64)), nodes.shape[:1])
    b, w = nodes.shape
    valid = np.arange(w)[None, :] < lens[:, None]
    safe = np.where(valid, nodes, 0)
    bsd = np.where(valid, ga.bsd[safe], 0)
    d0, d1, d2 = pack(bsd)
    tp = np.zeros(b, np.uint64)
    adjacent = np.ones(b, bool)
    n_nodes = np.int64(ga.n_nodes)
    ekey = np.repeat(np.arange(ga.n_nodes, dtype=np.int64), ga.outdeg) * n_nodes + ga.dst
    for i in range(w - 1):
        act = lens > i + 1
        q = safe[:, i].astype(np.int64) * n_nodes + safe[:, i + 1]
        pos = np.minimum(np.searchsorted(ekey, q), max(ekey.size - 1, 0))
        found = ekey[pos] == q if ekey.size else np.zeros(b, bool)
        adjacent &= ~act | found
        t = act & found & ga.turn[pos] if ekey.size else np.zeros(b, bool)
        tp |= t.astype(np.uint64) << np.uint64(i)
    locs = np.where(valid, ga.node_location[safe], -1 - np.arange(w)[None, :])
    srt = np.sort(locs, axis=1)
    simple = ~(srt[:, 1:] == srt[:, :-1]).any(axis=1) if w > 1 else np.ones(b, bool)
    return {"tp": tp, "d0": d0, "d1": d1, "d2": d2, "adjacent": adjacent, "simple": simple}
