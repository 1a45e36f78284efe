"""Long test routes (100-200 captures and more) for the filters that need no route database.

The route database holds routes of at most M nodes (the paper's M = 40); their descriptors are
packed 4 bits per node into three uint64 words, so M <= 48 is the packing limit (192 bits), and
the evaluation's drawn routes stop at M. The forward filters have no such limit: this module
draws routes of any length.

Rule (:func:`draw_long_routes`): a route starts at a node drawn uniformly; the next node is
drawn uniformly among the current node's out-neighbours whose location the route has not
visited yet (so the route never loops and never turns straight back). When no such neighbour
exists (a dead end, the edge of the map, or a pocket the route has closed itself into), the
route backs up one node and draws another untried neighbour there (depth-first search with a
random branch order): the returned route is a simple path, and the traveller never enters the
dead end. A start whose search spends ``expansions_per_node * length`` node expansions without
reaching ``length`` nodes is given up and a new start is drawn; ``info`` counts back-ups and
abandoned starts. Routes are therefore slightly biased away from dead-end streets.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.evaluate.inputs import TestRoutes
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)


def draw_long_routes(ga: GraphArrays, n_routes: int, length: int, seed: int,
                     expansions_per_node: int = 20, max_starts: int = 1000
                     ) -> tuple[TestRoutes, dict[str, Any]]:
    """``n_routes`` simple routes of ``length`` nodes (see the module docstring)."""
    if n_routes < 1 or length < 1:
        raise InputError(f"long routes: need n_routes >= 1 and length >= 1, got {n_routes}, "
                         f"{length}.")
    rng = np.random.default_rng([int(seed), 0x10C6])
    indptr, dst, loc = ga.indptr, ga.dst, ga.node_location
    out = np.full((n_routes, length), -1, np.int32)
    backups = 0
    abandoned = 0
    budget = expansions_per_node * length
    for r in range(n_routes):
        for _ in range(max_starts):
            start = int(rng.integers(ga.n_nodes))
            path = [start]
            on = {int(loc[start])}
            # per depth: the untried neighbours (shuffled), filled lazily
            todo: list[list[int]] = []
            expansions = 0
            while len(path) < length and expansions < budget:
                if len(todo) < len(path):
                    v = path[-1]
                    nb = [int(w) for w in dst[indptr[v]:indptr[v + 1]]]
                    rng.shuffle(nb)
                    todo.append(nb)
                    expansions += 1
                cand = todo[-1]
                nxt = -1
                while cand:
                    w = cand.pop()
                    if int(loc[w]) not in on:
                        nxt = w
                        break
                if nxt >= 0:
                    path.append(nxt)
                    on.add(int(loc[nxt]))
                    continue
                # dead end here: back up one node
                todo.pop()
                gone = path.pop()
                on.discard(int(loc[gone]))
                backups += 1
                if not path:
                    break
            if len(path) == length:
                out[r] = path
                break
            abandoned += 1
        else:
            raise InputError(f"long routes: no route of {length} nodes found from "
                             f"{max_starts} starts; the graph is too small or too broken for "
                             "routes this long (use a shorter length).")
    info = {"rule": "uniform start; uniform untried unvisited-location neighbour; back up on "
                    "a dead end (depth-first, random order); give up a start after "
                    f"{expansions_per_node} x length expansions",
            "backups": int(backups), "abandoned_starts": int(abandoned), "seed": int(seed)}
    routes = TestRoutes(np.arange(n_routes, dtype=np.int64), out,
                        np.full(n_routes, length, np.int32), source=f"long(seed={seed})")
    return routes, info


def check_simple(ga: GraphArrays, routes: TestRoutes) -> list[str]:
    """Problems of a route batch (consecutive nodes not joined by an edge, a location visited
    twice); empty when every route is a simple path of the graph."""
    problems = []
    src = ga.src.astype(np.int64)
    key = src * ga.n_nodes + ga.dst
    for r in range(routes.n):
        v = routes.nodes[r, :routes.length[r]].astype(np.int64)
        want = v[:-1] * ga.n_nodes + v[1:]
        pos = np.clip(np.searchsorted(key, want), 0, max(key.size - 1, 0))
        if want.size and not np.all(key[pos] == want):
            problems.append(f"route {r}: a step is not an edge")
        locs = ga.node_location[v]
        if np.unique(locs).size != locs.size:
            problems.append(f"route {r}: a location visited twice")
    return problems
