"""The paper's methods (turns, bsd, bsd+turns) over a batch of test routes: one search batch per
query length, every consistency criterion from the same searches, then tracking."""

from __future__ import annotations

import time

import numpy as np

from bsdpipe.core.progress import Progress
from bsdpipe.evaluate.inputs import Setting, TestRoutes
from bsdpipe.evaluate.results import MethodRun
from bsdpipe.localise import Criterion, SearchFn, location_share, method_query, summarise
from bsdpipe.store.graph_io import GraphArrays


def run_method(index: GraphArrays, search: SearchFn, routes: TestRoutes, turns: np.ndarray,
                setting: Setting, method: str, criteria: list[Criterion], k: int,
                tracking: bool, prog: Progress | None) -> MethodRun:
    t0 = time.perf_counter()
    n_r, width = routes.nodes.shape
    true = routes.nodes
    true_loc = np.where(true >= 0, index.node_location[np.clip(true, 0, None)], -1)
    st = {
        "found": np.zeros((n_r, width), bool), "h1": np.full((n_r, width), -1, np.int32),
        "h2": np.full((n_r, width), -1, np.int32), "n_best": np.zeros((n_r, width), np.int16),
        "tied": np.zeros((n_r, width), bool), "tied_elsewhere": np.zeros((n_r, width), bool),
        "margin": np.zeros((n_r, width), np.int32),
        "log10_conf": np.full((n_r, width), np.nan),
        "best_start": np.full((n_r, width), -1, np.int64),
        "best_path": np.zeros((n_r, width), np.uint64),
        "end_node": np.full((n_r, width), -1, np.int32),
        "end_loc": np.full((n_r, width), -1, np.int32),
        "share": np.full((n_r, width), np.nan),
        "correct_loc": np.zeros((n_r, width), bool),
        "top1_last5": np.zeros((n_r, width), bool), "top1_end": np.zeros((n_r, width), bool),
    }
    prev = np.full((n_r, 0), -1, np.int32)
    queries = 0
    for n in range(1, width + 1):  # over query lengths; each step is one batch of all routes
        act = np.flatnonzero(routes.length >= n)
        desc, tr = method_query(method, setting.est[act, :n], turns[act, :n - 1])
        c = search(desc, tr, n, k)
        queries += act.size
        s = summarise(c, index, desc, setting.q_junction, setting.q_gap)
        share = location_share(prev[act], s.best_nodes, index.node_location)
        cur = np.full((n_r, n), -1, np.int32)
        cur[act] = np.where(s.found[:, None], s.best_nodes, -1)
        prev = cur
        j = n - 1
        for name, val in (("found", s.found), ("h1", s.h1), ("h2", s.h2), ("n_best", s.n_best),
                          ("tied", s.tied), ("tied_elsewhere", s.tied_elsewhere),
                          ("margin", s.margin), ("log10_conf", s.log10_conf),
                          ("best_start", s.best_start), ("best_path", s.best_path),
                          ("end_node", s.end_node), ("end_loc", s.end_loc), ("share", share)):
            st[name][act, j] = val
        last = min(n, 5)
        st["top1_last5"][act, j] = s.found & (s.best_nodes[:, n - last:] ==
                                              true[act, n - last:n]).all(1)
        st["top1_end"][act, j] = s.found & (s.end_node == true[act, j])
        st["correct_loc"][act, j] = s.found & (s.end_loc == true_loc[act, j])
        if prog is not None:
            prog.update()
    active = np.arange(width)[None, :] < routes.length[:, None]
    first, correct = {}, {}
    rows = np.arange(n_r)
    for crit in criteria:
        good = crit.good(st["share"], st["found"], st["margin"]) & active
        f = crit.first_localised(good, st["margin"])
        first[crit.name] = f
        correct[crit.name] = (f > 0) & st["correct_loc"][rows, np.clip(f - 1, 0, None)]
    track_node = np.full((n_r, width), -1, np.int32)
    track_loc = np.full((n_r, width), -1, np.int32)
    if tracking:
        f = first[criteria[0].name]
        for w in np.unique(f[(f > 0) & (f < routes.length)]):  # one batch per window length
            r = np.flatnonzero(f == w)
            reps = routes.length[r] - w
            rr = np.repeat(r, reps)
            t = (np.arange(reps.sum()) - np.repeat(np.cumsum(reps) - reps, reps)) + w + 1
            cols = (t - w)[:, None] + np.arange(w)[None, :]
            desc, tr = method_query(method, setting.est[rr[:, None], cols],
                                    turns[rr[:, None], cols[:, :-1]])
            c = search(desc, tr, int(w), k)
            queries += rr.size
            s = summarise(c, index, desc, setting.q_junction, setting.q_gap)
            track_node[rr, t - 1] = s.end_node
            track_loc[rr, t - 1] = s.end_loc
    return MethodRun(setting, method, st, first, correct, track_node, track_loc,
                     time.perf_counter() - t0, queries)
