"""Hand-made graphs and warehouses for the route, search and city-scale tests (route builder,
compiled search index, stitched cities): toy / loop / grid / random graphs and a fixture warehouse."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from bsdpipe.core.config import Config
from bsdpipe.stages import routes
from bsdpipe.stages import routes as R
from bsdpipe.store.warehouse import Version, Warehouse

REPO = Path(__file__).resolve().parents[1]
STEP = {0: (0, 1), 1: (1, 0), 2: (0, -1), 3: (-1, 0)}


def toy_graph() -> R.GraphArrays:
    """A block (loop of 4 locations, both directions), a junction at L2 with a branch
    L2 -> L4 -> L5 ending in a dead end, a one-way edge L3 -> L6 (no way back)."""
    #         node: 0  1  2  3  4  5  6  7  8  9 10 11
    location = [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 6]
    bsd = [0, 15, 1, 2, 8, 4, 3, 12, 5, 10, 7, 9]
    edges = [
        (0, 2, False), (2, 4, False), (4, 6, True), (6, 0, True),  # loop direction a
        (7, 5, False), (5, 3, False), (3, 1, True), (1, 7, True),  # loop direction b
        (4, 8, True), (8, 10, False),  # junction at L2: branch to L4, dead end at L5
        (9, 5, True), (9, 6, False),  # back from L4 into the loop (both ways round)
        (6, 11, True),  # one-way L3 -> L6, node 11 has no out-edges
    ]
    s, d, t = zip(*edges)
    return R.graph_arrays(np.arange(12), location, bsd, s, d, t)


def loop_graph(k: int = 4) -> R.GraphArrays:
    """k locations in a ring, two directions: exactly 2k routes of each length 1..k."""
    loc = np.repeat(np.arange(k), 2)
    src = np.concatenate([2 * np.arange(k), 2 * np.arange(k) + 1])
    dst = np.concatenate([2 * ((np.arange(k) + 1) % k), 2 * ((np.arange(k) - 1) % k) + 1])
    return R.graph_arrays(np.arange(2 * k), loc, np.arange(2 * k) % 16, src, dst,
                          np.zeros(2 * k, bool))


def grid_graph(nx: int = 3, ny: int = 2, k: int = 3, seed: int = 0,
               drop_every: int = 0) -> R.GraphArrays:
    """A street grid: (nx+1)(ny+1) junctions, k locations per street, two nodes per location,
    4-way junctions with turns; every ``drop_every``-th junction edge removed (one-way/banned
    turns). BSD junction bits from the position, gap bits random."""
    rng = np.random.default_rng(seed)

    def jid(i: int, j: int) -> int:
        return i * (ny + 1) + j

    segs = []
    for i in range(nx + 1):
        for j in range(ny + 1):
            if i < nx:
                segs.append((jid(i, j), jid(i + 1, j), 90.0))
            if j < ny:
                segs.append((jid(i, j), jid(i, j + 1), 0.0))
    src, dst, turn = [], [], []
    n_loc = len(segs) * k
    bsd = np.zeros(2 * n_loc, np.int64)
    inc: dict[int, list] = {}
    for s, (a, b, h) in enumerate(segs):
        base = s * k
        for t in range(k - 1):
            u = base + t
            src += [2 * u, 2 * (u + 1) + 1]
            dst += [2 * (u + 1), 2 * u + 1]
            turn += [False, False]
        inc.setdefault(b, []).append((2 * (base + k - 1), 2 * (base + k - 1) + 1, h))
        inc.setdefault(a, []).append((2 * base + 1, 2 * base, (h + 180) % 360))
        for t in range(k):
            u = base + t
            g = int(rng.integers(0, 4))
            bsd[2 * u] = (8 if t == k - 1 else 0) | (4 if t == 0 else 0) | g
            swapped = ((g & 1) << 1) | (g >> 1)  # L <-> R
            bsd[2 * u + 1] = (8 if t == 0 else 0) | (4 if t == k - 1 else 0) | swapped
    cnt = 0
    for lst in inc.values():
        for arr, _, h_in in lst:
            for _, dep, h_back in lst:
                if arr // 2 == dep // 2:
                    continue  # U-turn back onto the same street end (same location)
                cnt += 1
                if drop_every and cnt % drop_every == 0:
                    continue
                ang = abs(((h_back + 180) % 360 - h_in + 180) % 360 - 180)
                src.append(arr)
                dst.append(dep)
                turn.append(ang >= 60)
    return R.graph_arrays(np.arange(2 * n_loc), np.arange(2 * n_loc) // 2, bsd, src, dst, turn)


def random_graph(seed: int, n_loc: int = 14, n_edges: int = 45) -> R.GraphArrays:
    rng = np.random.default_rng(seed)
    n = 2 * n_loc
    loc = np.repeat(np.arange(n_loc), 2)
    e = rng.integers(0, n, size=(n_edges, 2))
    e = e[loc[e[:, 0]] != loc[e[:, 1]]]
    e = np.unique(e, axis=0)
    bsd = rng.integers(0, 16, n)
    perm = rng.permutation(n)  # node rows in any order: the CSR is by node id
    return R.graph_arrays(np.arange(n)[perm], loc[perm], bsd[perm], e[:, 0], e[:, 1],
                          rng.random(len(e)) < 0.4)


def all_rows(ga: R.GraphArrays, m: int, starts=None) -> set[tuple[int, ...]]:
    out = set()
    for b in R.enumerate_routes(ga, m, starts):
        cols = [c.tolist() for c in (b.start, b.path, b.tp, b.d0, b.d1, b.d2)]
        out.update((b.length, *row) for row in zip(*cols))
    return out


def write_graph_stage(version, ga: R.GraphArrays) -> None:
    """A graph stage per CONTRACTS.md from GraphArrays (fake positions on a line)."""
    n = ga.n_nodes
    src = np.repeat(np.arange(n), ga.outdeg).astype(np.int32)
    nl = ga.n_locations
    with version.write_stage("graph", {"nodes": n, "edges": int(ga.dst.size)}) as tmp:
        pq.write_table(pa.table({
            "node_id": np.arange(n, dtype=np.int32), "location_id": ga.node_location,
            "heading_deg": (np.arange(n) % 2) * 180.0, "bsd": ga.bsd}), tmp / "nodes.parquet")
        pq.write_table(pa.table({"src": src, "dst": ga.dst, "turn": ga.turn}),
                       tmp / "edges.parquet")
        pq.write_table(pa.table({
            "location_id": np.arange(nl, dtype=np.int32), "lon": -0.1 + 1e-4 * np.arange(nl),
            "lat": 51.5 + 1e-4 * np.arange(nl)}), tmp / "locations.parquet")


def new_version(tmp_path: Path, ga: R.GraphArrays, city: str = "toy"):
    v = Warehouse(tmp_path / "wh").city(city).build_dir("test")
    write_graph_stage(v, ga)
    return v


def cfg_m(m: int, **kw) -> Config:
    return Config().replace(routes={"max_len": m, **kw})


def stored_rows(version) -> set[tuple[int, ...]]:
    info = R.routes_info(version)
    out = set()
    for k in info["lengths"]:
        t = R.routes_table(version, int(k))
        cols = [t.column(c).to_numpy().tolist() for c in R.COLUMNS]
        out.update((int(k), *row) for row in zip(*cols))
    return out


# -- search fixture (many ties) --
def search_grid(nx: int, ny: int, seed: int, bsd_choices=(0, 5, 10, 15, 3)):
    """Grid of locations, 4 nodes (headings N, E, S, W) each; node (l, h) -> every node of the
    neighbour in direction h except the U-turn; turn = heading changes."""
    rng = np.random.default_rng(seed)
    loc = {(i, j): n for n, (i, j) in enumerate((i, j) for i in range(nx) for j in range(ny))}
    src, dst, turn = [], [], []
    for (i, j), loc_id in loc.items():
        for h in range(4):
            nb = (i + STEP[h][0], j + STEP[h][1])
            if nb in loc:
                for h2 in range(4):
                    if h2 != (h + 2) % 4:
                        src.append(4 * loc_id + h)
                        dst.append(4 * loc[nb] + h2)
                        turn.append(h2 != h)
    nl = len(loc)
    ij = np.array(list(loc), dtype=float)
    nodes = pl.DataFrame({
        "node_id": np.arange(4 * nl, dtype=np.int32),
        "location_id": np.repeat(np.arange(nl, dtype=np.int32), 4),
        "heading_deg": np.tile([0.0, 90.0, 180.0, 270.0], nl),
        "bsd": rng.choice(np.array(bsd_choices, dtype=np.uint8), 4 * nl),
    })
    locations = pl.DataFrame({"location_id": np.arange(nl, dtype=np.int32),
                              "lon": -0.1 + ij[:, 0] * 1e-4, "lat": 51.5 + ij[:, 1] * 1e-4})
    edges = pl.DataFrame({"src": np.array(src, np.int32), "dst": np.array(dst, np.int32),
                          "turn": np.array(turn)}).sort(["src", "dst"])
    return nodes, locations, edges


def write_warehouse(root: Path, city: str, nodes: pl.DataFrame, locations: pl.DataFrame,
                    edges: pl.DataFrame, max_len: int, **routes_cfg) -> Version:
    """A published version with a graph stage (contract columns) and the real routes stage."""
    c = Warehouse(root).city(city)
    v = c.build_dir("fixture")
    with v.write_stage("graph", {"nodes": nodes.height}) as tmp:
        nodes.write_parquet(tmp / "nodes.parquet")
        locations.write_parquet(tmp / "locations.parquet")
        edges.write_parquet(tmp / "edges.parquet")
    ga = routes.graph_arrays(nodes["node_id"], nodes["location_id"], nodes["bsd"],
                             edges["src"], edges["dst"], edges["turn"])
    cfg = Config().replace(routes={"max_len": max_len, **routes_cfg})
    routes.write_routes(v, cfg, graph=ga)
    return c.publish(v)


def file_digests(v) -> dict[str, str]:
    """sha256 of every Parquet file of a version's routes stage, by relative path."""
    import hashlib

    root = v.stage_path("routes")
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*.parquet"))}


#: (graph builder, M) pairs small enough for brute force
SMALL_GRAPHS = [(toy_graph, 6), (lambda: loop_graph(5), 5),
                (lambda: grid_graph(3, 2, 3, seed=1), 9), (lambda: random_graph(4), 7)]


def preplan_passes(warehouse: Path, city: str, osm: Path, cfg: Config, bbox, parts: int
                   ) -> int:
    """Map, graph and the pass plan (split into ``parts`` passes or more) of the build folder
    that a build of these inputs uses, so that a flow run with the same inputs (its tasks in
    other processes) finds them and runs several pass tasks; returns the pass count. The
    plan does not change the files (tested in test_passtasks)."""
    from unittest import mock

    from bsdpipe import build
    from bsdpipe.stages import passes, passtasks

    plan = build.plan_build(warehouse, city, osm, cfg, tuple(bbox) if bbox else None)
    build.start(plan)
    build.step_map(plan)
    build.step_graph(plan)
    ga = R.load_graph_arrays(plan.version)
    total = int(passes.count_cells(ga, cfg.routes.max_len,
                                   np.array([0, ga.n_nodes], np.int64)).sum())
    with mock.patch.object(passtasks, "pass_rows_limit", lambda c: max(1, total // parts)):
        return passtasks.pass_count(plan.version, cfg)
