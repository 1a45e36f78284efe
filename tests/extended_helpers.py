"""Hand-made street grids for the extended-method tests (issue 8), built the way DESIGN.md
defines the location graph: locations every 10 m along each segment between junctions, half a
spacing from each end, two directed nodes per location, edges between adjacent locations that
continue the direction of travel, turn = heading change >= 60 deg."""

from __future__ import annotations

import numpy as np

from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.store.graph_io import GraphArrays


def street_grid(nx: int = 3, ny: int = 3, block_m: float = 40.0, spacing_m: float = 10.0,
                seed: int = 0, drop_segments: int = 0) -> GraphArrays:
    """nx vertical x ny horizontal streets; random BSDs (seeded)."""
    rng = np.random.default_rng(seed)
    junctions = {(i, j): (i * block_m, j * block_m) for i in range(nx) for j in range(ny)}
    segs = []
    for i in range(nx):
        for j in range(ny):
            if i + 1 < nx:
                segs.append(((i, j), (i + 1, j)))
            if j + 1 < ny:
                segs.append(((i, j), (i, j + 1)))
    if drop_segments:
        keep = rng.permutation(len(segs))[drop_segments:]
        segs = [segs[k] for k in sorted(keep)]
    k = int(round(block_m / spacing_m))
    loc_xy, loc_head, seg_locs = [], [], []
    for a, b in segs:
        (xa, ya), (xb, yb) = junctions[a], junctions[b]
        ids = []
        for m in range(k):
            t = (m + 0.5) / k
            ids.append(len(loc_xy))
            loc_xy.append((xa + t * (xb - xa), ya + t * (yb - ya)))
            loc_head.append(np.degrees(np.arctan2(xb - xa, yb - ya)) % 360)
        seg_locs.append((a, b, ids))
    loc_xy = np.array(loc_xy)
    loc_head = np.array(loc_head)
    # undirected adjacency between locations
    adj = set()
    ends: dict[tuple, list[int]] = {}
    for a, b, ids in seg_locs:
        for u, v in zip(ids[:-1], ids[1:]):
            adj.add((u, v))
        ends.setdefault(a, []).append(ids[0])
        ends.setdefault(b, []).append(ids[-1])
    for lst in ends.values():
        for u in lst:
            for v in lst:
                if u < v:
                    adj.add((u, v))
    L = len(loc_xy)
    node_location = np.repeat(np.arange(L), 2)
    heading = np.stack([loc_head, (loc_head + 180) % 360], axis=1).ravel()
    edges = set()
    for u, v in adj:
        for a, b in ((u, v), (v, u)):
            dx, dy = loc_xy[b] - loc_xy[a]
            bear = np.degrees(np.arctan2(dx, dy)) % 360
            for na in (2 * a, 2 * a + 1):
                if abs(wrap_signed_deg(heading[na] - bear)) < 90:
                    for nb in (2 * b, 2 * b + 1):
                        if abs(wrap_signed_deg(heading[nb] - bear)) < 90:
                            edges.add((na, nb))
    edges = sorted(edges)
    src = np.array([e[0] for e in edges], dtype=np.int64)
    dst = np.array([e[1] for e in edges], dtype=np.int32)
    indptr = np.searchsorted(src, np.arange(2 * L + 1)).astype(np.int64)
    turn = np.abs(wrap_signed_deg(heading[dst] - heading[src])) >= 60
    bsd = rng.integers(0, 16, 2 * L).astype(np.uint8)
    return GraphArrays(node_location=node_location.astype(np.int32), bsd=bsd, indptr=indptr,
                       dst=dst, turn=turn, heading=heading, loc_xy=loc_xy)


def random_walk(ga: GraphArrays, n: int, rng: np.random.Generator, simple: bool = True):
    """A random route of n nodes (no location twice when simple), or None if stuck."""
    for _ in range(200):
        v = [int(rng.integers(ga.n_nodes))]
        seen = {int(ga.node_location[v[0]])}
        while len(v) < n:
            nb = ga.dst[ga.indptr[v[-1]]:ga.indptr[v[-1] + 1]]
            if len(v) >= 2:
                nb = nb[ga.node_location[nb] != ga.node_location[v[-2]]]
            if simple:
                nb = np.array([w for w in nb if int(ga.node_location[w]) not in seen], dtype=int)
            if nb.size == 0:
                break
            w = int(rng.choice(nb))
            v.append(w)
            seen.add(int(ga.node_location[w]))
        if len(v) == n:
            return np.array(v)
    return None


def enumerate_routes(ga: GraphArrays, n: int):
    """Every simple route of n nodes as (start, path key, node list) in DFS order (route key:
    mixed-radix choice indices over CSR out-edges, CONTRACTS.md)."""
    out = []

    def rec(seq, key, mult):
        if len(seq) == n:
            out.append((seq[0], key, list(seq)))
            return
        u = seq[-1]
        nb = ga.dst[ga.indptr[u]:ga.indptr[u + 1]]
        deg = len(nb)
        locs = {int(ga.node_location[x]) for x in seq}
        for c, w in enumerate(nb):
            if int(ga.node_location[w]) in locs:
                continue
            rec(seq + [int(w)], key + c * mult, mult * deg)

    for s in range(ga.n_nodes):
        rec([s], 0, 1)
    return out


def route_arrays(ga: GraphArrays, n: int) -> dict[str, np.ndarray]:
    """Route warehouse columns (start, path, tp, d0, d1, d2) of every route of length n."""
    rows = enumerate_routes(ga, n)
    start = np.array([r[0] for r in rows], dtype=np.uint32)
    path = np.array([r[1] for r in rows], dtype=np.uint64)
    tp = np.zeros(len(rows), dtype=np.uint64)
    words = np.zeros((len(rows), 3), dtype=np.uint64)
    src = ga.src
    for k, (_, _, seq) in enumerate(rows):
        big = 0
        for i, v in enumerate(seq):
            big |= int(ga.bsd[v]) << (4 * i)
        t = 0
        for i in range(n - 1):
            e = np.flatnonzero((src == seq[i]) & (ga.dst == seq[i + 1]))[0]
            t |= int(ga.turn[e]) << i
        tp[k] = t
        for w in range(3):
            words[k, w] = (big >> (64 * w)) & 0xFFFF_FFFF_FFFF_FFFF
    order = np.lexsort((path, start, tp))
    return {"start": start[order], "path": path[order], "tp": tp[order],
            "d0": words[order, 0], "d1": words[order, 1], "d2": words[order, 2]}


def unique_on_routes(ctx, routes, length: int = 20):
    """Routes whose (descriptor, signed turns) occurs once among all routes of ``length``."""
    from bsdpipe.localise.beyond.likelihood import signed_pattern
    from bsdpipe.localise.beyond.observation import route_signs

    tab = ctx.table(length)
    rt = tab.signed.rt
    keys = {}
    for i in range(tab.start.size):
        k = (int(tab.tp[i]), int(rt[i]), int(tab.words[0][i]), int(tab.words[1][i]))
        keys[k] = keys.get(k, 0) + 1
    out = []
    for r in range(routes.n):
        v = routes.nodes[r, :length]
        big = 0
        for i, x in enumerate(v):
            big |= int(ctx.ga.bsd[x]) << (4 * i)
        tp, rr = signed_pattern(route_signs(ctx.ga, v))
        k = (tp, rr, big & (2**64 - 1), big >> 64)
        out.append(keys.get(k, 0) == 1)
    return np.array(out)


def walk_likelihood(ga: GraphArrays, est: np.ndarray, first, p_est,
                    by_step: bool = False) -> np.ndarray:
    """Unnormalised P(estimates, last node) by enumerating every walk (advance 1, no
    immediate reversal, uniform choice among the allowed successors, uniform start):
    ``first(true_bsd, est_bsd)`` scores the first capture, ``p_est(est, true, est_prev,
    true_prev)`` every later one (error models that look one capture back; with ``by_step``
    ``p_est(k, est, true, est_prev, true_prev)``, k the capture's index)."""
    post = np.zeros(ga.n_nodes)

    def rec(pred, v, w, k):
        if k == est.size:
            post[v] += w
            return
        nb = ga.dst[ga.indptr[v]:ga.indptr[v + 1]]
        if pred is not None:
            nb = nb[ga.node_location[nb] != ga.node_location[pred]]
        for x in nb:
            args = (int(est[k]), int(ga.bsd[x]), int(est[k - 1]), int(ga.bsd[v]))
            rec(v, int(x), w / nb.size * (p_est(k, *args) if by_step else p_est(*args)), k + 1)

    for v in range(ga.n_nodes):
        rec(None, v, first(ga.bsd[v], est[0]) / ga.n_nodes, 1)
    return post
