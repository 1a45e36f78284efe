"""Batch evaluation of the localiser on test routes (paper section "Experiments").

Inputs
------
- Test routes: N routes of ``route_len`` (M = 40) nodes drawn by :func:`draw_test_routes`
  (seeded; start node uniform over all nodes; a random walk along graph edges that never
  visits a location twice; a walk that dead-ends before M nodes is redrawn from a new
  uniformly drawn start), or a user table (route_id, step, node_id) checked by
  :func:`validate_test_routes` (consecutive nodes must be graph edges, no location twice).
- Estimated BSDs: from ``estimates/<name>.parquet`` (node_id, bsd), or simulated: every bit
  of the true BSD flipped independently with probability 1 - q (``q_junction`` for the F/B
  bits, ``q_gap`` for L/R). One uniform draw per (route, step, bit) is shared by all values
  of q (common random numbers), so a q sweep differs only by q.
- Observed turns are the true edge turn flags.

Per step n = 1..M every route's query of length n goes into one ``search_batch`` call (the
same query the online :class:`~bsdpipe.localise.Localiser` makes in its bootstrap phase);
the consistency criteria are then evaluated on the sequences of best routes (all criteria
from the same searches), and tracking (fixed window of the localisation length) is searched
in one batch per window length.

Methods: the paper's (``turns``, ``bsd``, ``bsd+turns``, searched as above) and the extended
ones beyond the paper (``ll+signed``, ``ll+turns``, ``hmm``, ``hmm+heading``, ``hmm+viterbi``,
``hmm+odometry``; :class:`ExtendedRunner`), side by side on the same routes and estimates.
An extended method runs ``bsdpipe.extended_methods.run_routes`` with the setting's known q as
its observation model (or the estimates table's per-bit probabilities), signed turns from the
graph and simulated heading-change / odometry noise (seeded by the run's seed); its own
localisation rule stands in for every criterion, and its tracking numbers are its own
estimates at the steps after localisation.

Metrics per method and q (and criterion)
----------------------------------------
- ``within[L]``: % of routes correctly localised within L nodes: the criterion first holds at
  a step n <= L and at that step the best route's current location is the true one.
- ``false``: % of routes whose criterion held (at some n <= M) on a wrong current location.
- ``top1_last5[n]`` / ``top1_end[n]``: % of routes whose best route of length n ends with the
  true last 5 nodes / on the true node (growing query, whatever the criterion says).
- ``tracking``: % of tracking steps (after a localisation) with the true current location.

Output ``eval/<run>/`` (written atomically by ``Version.write_stage``)
---------------------------------------------------------------------
- ``test_routes.parquet``: route_id, step (0-based), node_id.
- ``results.parquet``: one row per route x method x setting (q) x step: route_id, method,
  setting, q, q_junction, q_gap, step (1-based), true_node, true_location, true_bsd, est_bsd;
  the bootstrap search at that step (query = first ``step`` observations): found, hamming,
  second_hamming, n_best, tied, tied_elsewhere, margin, log10_confidence, best_start,
  best_path, best_node, best_location, correct_location, top1_last5, top1_end, share;
  for the run's criterion: localised (criterion held at or before this step), phase, and
  the tracking search (window = localisation length): track_node, track_location,
  track_correct (null before localisation). Every criterion can be recomputed from
  share, found and margin.
- ``localisation.parquet``: one row per route x method x setting x criterion: localised_at
  (null: never), correct, false, tied_elsewhere_at, margin_at.
- ``summary.json`` (what ``--json`` prints), ``report.md`` (tables), PNG figures
  (``bsdpipe.figures``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from .config import LOCALISE_METHODS, Config, LocaliseConfig, known_methods
from .errors import ConfigError, InputError, SchemaError, raise_all
from .localise import (
    Criterion,
    GraphIndex,
    SearchFn,
    location_share,
    method_query,
    summarise,
    version_search,
)
from .progress import Progress
from .warehouse import Version, now_iso

log = logging.getLogger(__name__)

BOUNDS = (5, 10, 15, 20, 25, 30, 35, 40)
#: criteria always measured side by side with the configured one
COMPARE_CRITERIA = ("paper", "untied", "margin:2", "margin:3", "confident:3")
OSM_CREDIT = "Map data (c) OpenStreetMap contributors, ODbL 1.0"


# --------------------------------------------------------------------------------------------
# test routes
# --------------------------------------------------------------------------------------------
@dataclass
class TestRoutes:
    route_id: np.ndarray  # (N,) int64
    nodes: np.ndarray  # (N, W) int32, -1 after a route's end
    length: np.ndarray  # (N,) int32
    source: str = "drawn"

    __test__ = False  # not a pytest class

    @property
    def n(self) -> int:
        return int(self.route_id.shape[0])

    @property
    def width(self) -> int:
        return int(self.nodes.shape[1])

    def table(self) -> pl.DataFrame:
        r, s = np.nonzero(self.nodes >= 0)
        return pl.DataFrame({
            "route_id": pl.Series(self.route_id[r], dtype=pl.Int64),
            "step": pl.Series(s.astype(np.int32)),
            "node_id": pl.Series(self.nodes[r, s].astype(np.int32)),
        })

    def digest(self) -> str:
        h = hashlib.sha256(np.ascontiguousarray(self.nodes).tobytes())
        h.update(np.ascontiguousarray(self.route_id).tobytes())
        return h.hexdigest()[:12]


def _neighbour_matrix(index: GraphIndex) -> np.ndarray:
    """(N, max out-degree) out-neighbours of each node, -1 padded."""
    deg = np.diff(index.indptr)
    width = int(deg.max()) if deg.size else 0
    nb = np.full((index.n_nodes, max(width, 1)), -1, np.int32)
    if index.dst.size:
        src = np.repeat(np.arange(index.n_nodes), deg)
        col = np.arange(index.dst.size) - index.indptr[src]
        nb[src, col] = index.dst
    return nb


def draw_test_routes(index: GraphIndex, n_routes: int, length: int, seed: int,
                     max_rounds: int = 200) -> TestRoutes:
    """``n_routes`` random routes of ``length`` nodes (see the module docstring)."""
    if n_routes < 1 or length < 1:
        raise InputError(f"test routes: need n_routes >= 1 and length >= 1, got {n_routes}, "
                         f"{length}.")
    rng = np.random.default_rng([int(seed), 0x7E57])
    nb = _neighbour_matrix(index)
    loc = index.node_location
    n_loc = int(loc.max()) + 1
    out = np.full((n_routes, length), -1, np.int32)
    todo = np.arange(n_routes)
    for _ in range(max_rounds):
        b = todo.size
        cur = rng.integers(0, index.n_nodes, size=b).astype(np.int32)
        walk = np.full((b, length), -1, np.int32)
        walk[:, 0] = cur
        visited = np.zeros((b, n_loc), bool)
        visited[np.arange(b), loc[cur]] = True
        alive = np.ones(b, bool)
        for i in range(1, length):  # over steps, vectorised over routes
            cand = nb[cur]
            ok = (cand >= 0) & alive[:, None]
            ok &= ~visited[np.arange(b)[:, None], loc[np.clip(cand, 0, None)]]
            keys = np.where(ok, rng.random(cand.shape), -1.0)
            j = keys.argmax(1)
            alive &= ok.any(1)
            cur = np.where(alive, cand[np.arange(b), j], cur)
            walk[:, i] = np.where(alive, cur, -1)
            visited[np.arange(b)[alive], loc[cur[alive]]] = True
        done = alive
        out[todo[done]] = walk[done]
        todo = todo[~done]
        if todo.size == 0:
            break
    else:
        raise InputError(f"test routes: after {max_rounds} rounds {todo.size} of {n_routes} "
                         f"random walks still dead-ended before {length} nodes; the graph has "
                         "too few long routes (use a shorter --route-len or a larger area).")
    return TestRoutes(np.arange(n_routes, dtype=np.int64), out,
                      np.full(n_routes, length, np.int32), source=f"drawn(seed={seed})")


def validate_test_routes(frame: pl.DataFrame, index: GraphIndex, max_len: int,
                         name: str = "test routes") -> TestRoutes:
    """A user table (route_id, step, node_id) -> TestRoutes; every problem reported at once."""
    need = ("route_id", "step", "node_id")
    missing = [c for c in need if c not in frame.columns]
    if missing:
        raise SchemaError(f"{name}: missing column(s) {missing}; a test-route table needs "
                          "route_id, step (0-based) and node_id.")
    problems: list[str] = []
    for c in need:
        if not frame[c].dtype.is_integer():
            problems.append(f"column {c} must be integers, got {frame[c].dtype}")
        elif frame[c].null_count():
            problems.append(f"column {c} has {frame[c].null_count()} null(s)")
    raise_all(problems, SchemaError, name)
    if frame.height == 0:
        raise InputError(f"{name}: the table is empty.")
    f = frame.select(need).sort("route_id", "step")
    rid = f["route_id"].to_numpy().astype(np.int64)
    step = f["step"].to_numpy().astype(np.int64)
    node = f["node_id"].to_numpy().astype(np.int64)
    ids, first, counts = np.unique(rid, return_index=True, return_counts=True)
    expect = np.arange(rid.size) - np.repeat(first, counts)
    bad = np.unique(rid[step != expect])
    if bad.size:
        problems.append(f"{bad.size} route(s) whose steps are not 0, 1, 2, ... without gaps or "
                        f"repeats (e.g. route_id {bad[:5].tolist()})")
    unknown = (node < 0) | (node >= index.n_nodes)
    if unknown.any():
        problems.append(f"{int(unknown.sum())} node_id(s) not in the graph (e.g. "
                        f"{np.unique(node[unknown])[:5].tolist()}; the graph has nodes "
                        f"0..{index.n_nodes - 1})")
    raise_all(problems, InputError, name)
    long_ = ids[counts > max_len]
    if long_.size:
        problems.append(f"{long_.size} route(s) longer than the warehouse's M = {max_len} "
                        f"(e.g. route_id {long_[:5].tolist()})")
    short = ids[counts < 2]
    if short.size:
        problems.append(f"{short.size} route(s) with fewer than 2 nodes (e.g. route_id "
                        f"{short[:5].tolist()})")
    width = int(counts.max())
    nodes = np.full((ids.size, width), -1, np.int32)
    row = np.repeat(np.arange(ids.size), counts)
    nodes[row, step] = node
    # consecutive nodes must be edges
    a, b = nodes[:, :-1], nodes[:, 1:]
    pair = (a >= 0) & (b >= 0)
    eid = index.edge_ids(a[pair], b[pair])
    if (eid < 0).any():
        rr = np.nonzero(pair)[0][eid < 0]
        k = int(np.flatnonzero(eid < 0)[0])
        problems.append(f"{np.unique(rr).size} route(s) are not paths in the graph: e.g. "
                        f"route_id {int(ids[rr[0]])} steps from node {int(a[pair][k])} to node "
                        f"{int(b[pair][k])}, which is not an edge")
    locs = np.where(nodes >= 0, index.node_location[np.clip(nodes, 0, None)],
                    -1 - np.arange(width)[None, :])
    srt = np.sort(locs, axis=1)
    rep = (srt[:, 1:] == srt[:, :-1]).any(1)
    if rep.any():
        problems.append(f"{int(rep.sum())} route(s) visit a location twice (e.g. route_id "
                        f"{ids[rep][:5].tolist()}); routes repeat no location")
    raise_all(problems, InputError, name)
    return TestRoutes(ids, nodes, counts.astype(np.int32), source=name)


def read_test_routes(path: str | Path, index: GraphIndex, max_len: int) -> TestRoutes:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"test routes {p}: no such file (a Parquet or CSV table with columns "
                         "route_id, step, node_id).")
    try:
        frame = pl.read_csv(p) if p.suffix.lower() == ".csv" else pl.read_parquet(p)
    except Exception as e:  # noqa: BLE001 - any read failure is a bad input file
        kind = "CSV" if p.suffix.lower() == ".csv" else "Parquet"
        raise InputError(f"test routes {p}: cannot read it as {kind} ({e}).") from None
    return validate_test_routes(frame, index, max_len, name=f"test routes {p}")


def route_turns(index: GraphIndex, routes: TestRoutes) -> np.ndarray:
    """(N, W-1) turn flag of each move along the routes (False after a route's end)."""
    a, b = routes.nodes[:, :-1], routes.nodes[:, 1:]
    pair = (a >= 0) & (b >= 0)
    out = np.zeros(a.shape, bool)
    eid = index.edge_ids(a[pair], b[pair])
    if (eid < 0).any():
        raise InputError("test routes: a step is not an edge of the graph.")
    out[pair] = index.turn[eid]
    return out


# --------------------------------------------------------------------------------------------
# estimated BSDs
# --------------------------------------------------------------------------------------------
def check_q(q: float, what: str = "q") -> float:
    if isinstance(q, bool) or not isinstance(q, (int, float, np.floating)) or not (0.0 <= q <= 1.0):
        raise ConfigError(f"{what} = {q!r}: a classifier accuracy is a probability in [0, 1] "
                          "(e.g. 0.75).")
    return float(q)


def flip_uniforms(shape: tuple[int, int], seed: int) -> np.ndarray:
    """(N, W, 4) uniforms, one per (route, step, bit) (bit 0 = R ... bit 3 = F)."""
    return np.random.default_rng([int(seed), 0xF11B]).random((*shape, 4))


def simulate_estimates(true_bsd: np.ndarray, q_junction: float, q_gap: float,
                       u: np.ndarray) -> np.ndarray:
    """Flip each bit of ``true_bsd`` (uint8) where its uniform is < 1 - q of its type."""
    qj, qg = check_q(q_junction, "q_junction"), check_q(q_gap, "q_gap")
    p = np.array([1 - qg, 1 - qg, 1 - qj, 1 - qj])  # bits 0 (R), 1 (L), 2 (B), 3 (F)
    flips = (u < p).astype(np.uint8) << np.arange(4, dtype=np.uint8)
    return (np.asarray(true_bsd, np.uint8) ^ flips.sum(-1).astype(np.uint8)).astype(np.uint8)


def estimates_path(version: Version, name: str) -> Path:
    return version.stage_path("estimates") / f"{name}.parquet"


def load_estimates(version: Version, name: str, index: GraphIndex) -> np.ndarray:
    """``estimates/<name>.parquet`` -> (n_nodes,) int16 estimated BSD per node (-1: none)."""
    p = estimates_path(version, name)
    if not p.is_file():
        have = sorted(x.stem for x in p.parent.glob("*.parquet")) if p.parent.is_dir() else []
        raise InputError(f"estimates {name!r}: no {p}; available: {have or 'none'} (create one "
                         "with the vision stage, or drop --estimates to simulate with --q).")
    return estimates_from_frame(pl.read_parquet(p), index, name=str(p))


def estimates_from_frame(frame: pl.DataFrame, index: GraphIndex, name: str = "estimates"
                         ) -> np.ndarray:
    missing = [c for c in ("node_id", "bsd") if c not in frame.columns]
    if missing:
        raise SchemaError(f"{name}: missing column(s) {missing}; an estimates table has "
                          "node_id and bsd (uint8, FBLR).")
    problems: list[str] = []
    for c in ("node_id", "bsd"):
        if not frame[c].dtype.is_integer():
            problems.append(f"column {c} must be integers, got {frame[c].dtype}")
        elif frame[c].null_count():
            problems.append(f"column {c} has {frame[c].null_count()} null(s)")
    raise_all(problems, SchemaError, name)
    node = frame["node_id"].to_numpy().astype(np.int64)
    bsd = frame["bsd"].to_numpy().astype(np.int64)
    unknown = (node < 0) | (node >= index.n_nodes)
    if unknown.any():
        problems.append(f"{int(unknown.sum())} estimate(s) for node ids not in the graph (e.g. "
                        f"{np.unique(node[unknown])[:5].tolist()}; the graph has nodes "
                        f"0..{index.n_nodes - 1}): estimates from another city or build?")
    if ((bsd < 0) | (bsd > 15)).any():
        problems.append("bsd values outside 0..15 (a BSD has 4 bits)")
    uniq, cnt = np.unique(node, return_counts=True)
    if (cnt > 1).any():
        problems.append(f"duplicate node_id(s) (e.g. {uniq[cnt > 1][:5].tolist()})")
    raise_all(problems, InputError, name)
    out = np.full(index.n_nodes, -1, np.int16)
    out[node] = bsd
    return out




def estimate_probs(version: Version, name: str, index: GraphIndex) -> np.ndarray | None:
    """``estimates/<name>.parquet``'s per-bit probabilities -> (n_nodes, 4) float64 FBLR
    (nan where a node has no estimate), or None when the table has no probability columns."""
    frame = pl.read_parquet(estimates_path(version, name))
    from .observation import PROB_COLUMN_NAMES

    cols = next((c for c in PROB_COLUMN_NAMES if all(x in frame.columns for x in c)), None)
    if cols is None:
        return None
    p = np.column_stack([frame[c].cast(pl.Float64).fill_null(np.nan).to_numpy() for c in cols])
    bad = ~np.isfinite(p).all(1) | (p < 0).any(1) | (p > 1).any(1)
    if bad.any():
        raise InputError(f"estimates {name!r}: {int(bad.sum())} row(s) with per-bit "
                         f"probabilities ({', '.join(cols)}) missing or outside [0, 1]; "
                         "fix the table or drop those columns.")
    out = np.full((index.n_nodes, 4), np.nan)
    out[frame["node_id"].to_numpy().astype(np.int64)] = p
    return out


def estimates_for_routes(est_by_node: np.ndarray, routes: TestRoutes, name: str = "estimates"
                         ) -> np.ndarray:
    valid = routes.nodes >= 0
    est = np.where(valid, est_by_node[np.clip(routes.nodes, 0, None)], 0)
    lack = valid & (est < 0)
    if lack.any():
        nodes = np.unique(routes.nodes[lack])
        raise InputError(f"{name}: no estimate for {nodes.size} node(s) on the test routes (e.g. "
                         f"{nodes[:5].tolist()}); estimate every node or pass test routes that "
                         "avoid them.")
    return est.astype(np.uint8)


@dataclass
class Setting:
    """One estimate source: simulated at (q_junction, q_gap), or an estimates table."""

    label: str
    est: np.ndarray  # (N, W) uint8
    q: float | None  # nominal q (None for an estimates table)
    q_junction: float  # used by the likelihood ratio
    q_gap: float
    source: str = "simulated"
    #: (N, W, 4) per-bit P(bit = 1), FBLR, from an estimates table that carries them
    #: (p_front, p_back, p_left, p_right); the extended methods use them (soft likelihoods),
    #: the paper's methods use ``est``
    probs: np.ndarray | None = None


def simulated_settings(true_bsd: np.ndarray, cfg: LocaliseConfig, sweep: bool,
                       u: np.ndarray) -> list[Setting]:
    if sweep:
        pairs = [(q, q, q) for q in cfg.q_sweep]
        if cfg.q_junction is not None or cfg.q_gap is not None:
            raise ConfigError("a q sweep uses the same q for junction and gap bits; drop "
                              "--q-junction / --q-gap or the sweep.")
    else:
        qj = cfg.q if cfg.q_junction is None else cfg.q_junction
        qg = cfg.q if cfg.q_gap is None else cfg.q_gap
        pairs = [(cfg.q, qj, qg)]
    out = []
    for q, qj, qg in pairs:
        label = f"q={q:.2f}" if qj == qg else f"qj={qj:.2f},qg={qg:.2f}"
        out.append(Setting(label, simulate_estimates(true_bsd, qj, qg, u), float(q) if qj == qg
                           else None, float(qj), float(qg)))
    return out


# --------------------------------------------------------------------------------------------
# the batch evaluation
# --------------------------------------------------------------------------------------------
_STEP_FIELDS = ("found", "h1", "h2", "n_best", "tied", "tied_elsewhere", "margin",
                "log10_conf", "best_start", "best_path", "end_node", "end_loc", "share",
                "correct_loc", "top1_last5", "top1_end")


@dataclass
class MethodRun:
    """Per-step arrays (N, W) of one (setting, method) and the localisation per criterion."""

    setting: Setting
    method: str
    steps: dict[str, np.ndarray]
    first: dict[str, np.ndarray]  # criterion -> (N,) first localised step (0 = never)
    correct: dict[str, np.ndarray]  # criterion -> (N,) bool
    track_node: np.ndarray  # (N, W) int32, -1 where no tracking
    track_loc: np.ndarray
    seconds: float
    queries: int


@dataclass
class EvalResult:
    routes: TestRoutes
    criteria: list[Criterion]
    runs: list[MethodRun]
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def primary(self) -> Criterion:
        return self.criteria[0]


def _run_method(index: GraphIndex, search: SearchFn, routes: TestRoutes, turns: np.ndarray,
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


def check_methods(methods: Sequence[str], what: str = "methods") -> list[str]:
    """The method names, or one ConfigError naming the unknown ones and listing the known."""
    methods = list(methods)
    known = known_methods()
    bad = [m for m in methods if m not in known]
    if bad or not methods:
        ext = [m for m in known if m not in LOCALISE_METHODS]
        raise ConfigError(f"{what}: unknown method(s) {bad or '(none given)'}; known methods: "
                          f"paper {list(LOCALISE_METHODS)}, extended {ext} (e.g. --methods "
                          "bsd+turns,ll+signed,hmm+heading).")
    return methods


def is_extended(method: str) -> bool:
    return method not in LOCALISE_METHODS


class ExtendedRunner:
    """Runs the extended methods (``bsdpipe.extended_methods``) over the evaluation's test
    routes, with the same estimates as the paper's methods: per setting an observation model
    ``ObservationModel.symmetric(q_junction, q_gap)`` (the known simulated accuracy, as the
    paper's confidence uses), observed signed turns from the graph, heading changes with
    ``heading_noise_deg`` noise and odometry with ``odometry_noise_m`` noise drawn from
    ``seed`` (shared by every setting and method: common random numbers). Each method's own
    localisation rule (thresholds in ``ExtendedConfig``) stands in for every criterion."""

    def __init__(self, version: Any, seed: int = 0, cfg: Any = None):
        from .extended_methods import ExtendedContext
        from .observation import ObservationModel

        self.seed = int(seed)
        self.base = ExtendedContext.from_version(version, ObservationModel.symmetric(1.0), cfg)
        self._ctx: dict[tuple[float, float], Any] = {}
        self._motion: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    @property
    def cfg(self) -> Any:
        return self.base.cfg

    def context(self, setting: Setting) -> Any:
        from .extended_methods import ExtendedContext
        from .observation import ObservationModel

        key = (float(setting.q_junction), float(setting.q_gap))
        if key not in self._ctx:
            model = ObservationModel.symmetric(key[0], key[1])
            ctx = ExtendedContext(self.base.ga, model, self.base.cfg, version=self.base.version)
            ctx._tables = self.base._tables  # route tables do not depend on the model
            self._ctx[key] = ctx
        return self._ctx[key]

    def motion(self, routes: TestRoutes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signs, heading changes, distances) of the routes' moves, cached per routes."""
        from .extended_methods import route_distances, route_motion

        key = routes.digest()
        if key not in self._motion:
            ga = self.base.ga
            signs, heads = route_motion(ga, routes.nodes, routes.length,
                                        self.cfg.heading_noise_deg, self.seed)
            dists = route_distances(ga, routes.nodes, routes.length, self.cfg.odometry_noise_m,
                                    self.seed)
            self._motion[key] = (signs, heads, dists)
        return self._motion[key]

    def run(self, method: str, routes: TestRoutes, setting: Setting,
            criteria: Sequence[Criterion], show_progress: bool = False) -> MethodRun:
        from .extended_methods import method_run, run_routes

        signs, heads, dists = self.motion(routes)
        rr = run_routes(method, self.context(setting), routes.nodes, routes.length,
                        setting.est, signs, heads, dists=dists, show_progress=show_progress,
                        probs=setting.probs)
        mr = method_run(rr, setting, criteria)
        # tracking: the method's own estimate at every step after its localisation step
        after = (np.arange(routes.width)[None, :] >= rr.first[:, None]) & (rr.first[:, None] > 0)
        after &= np.arange(routes.width)[None, :] < routes.length[:, None]
        mr.track_node = np.where(after, rr.node, -1).astype(np.int32)
        mr.track_loc = np.where(after, rr.location, -1).astype(np.int32)
        return mr

    def describe(self) -> dict[str, Any]:
        from dataclasses import asdict

        from .extended_methods import EXTENDED_METHODS

        return {"methods": EXTENDED_METHODS, "config": _jsonable(asdict(self.cfg)),
                "observation_model": "symmetric(q_junction, q_gap) of each setting",
                "seed": self.seed}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def evaluate_routes(index: GraphIndex, search: SearchFn, routes: TestRoutes,
                    settings: Sequence[Setting], methods: Sequence[str],
                    criteria: Sequence[Criterion], k: int = 10, tracking: bool = True,
                    show_progress: bool = True, extended: ExtendedRunner | None = None
                    ) -> EvalResult:
    """Run every (setting, method) over all routes; criteria[0] drives tracking.

    Methods are the paper's (``LOCALISE_METHODS``, through ``search``) and the extended
    ones (``EXTENDED_METHODS``, through ``extended``, an :class:`ExtendedRunner` over the
    same warehouse version; required when one is named). Extended runs have no separate
    tracking search: their tracking numbers are their own estimates at the steps after
    localisation."""
    methods = check_methods(methods)
    ext = [m for m in methods if is_extended(m)]
    if ext and extended is None:
        raise ConfigError(f"methods {ext} are extended methods: they need the warehouse "
                          "version (pass extended=ExtendedRunner(version, seed), or use "
                          "bsdpipe.evaluate.run_inputs / evaluate_city).")
    if ext:
        for s in settings:  # every setting's observation model, before any work (clear error)
            extended.context(s)
    t0 = time.perf_counter()
    turns = route_turns(index, routes)
    # "turns" ignores the descriptors: one run serves every setting
    paper = [m for m in methods if not is_extended(m)]
    n_jobs = sum(1 for m in paper if m != "turns") * len(settings) + ("turns" in paper)
    prog = (Progress(n_jobs * routes.width, "evaluate (steps)") if show_progress and n_jobs
            else None)
    runs: list[MethodRun] = []
    turns_run: MethodRun | None = None
    for s in settings:
        for m in methods:
            if is_extended(m):
                runs.append(extended.run(m, routes, s, criteria, show_progress=show_progress))
                log.debug("%s %s: %.2fs", s.label, m, runs[-1].seconds)
                continue
            if m == "turns" and turns_run is not None:
                runs.append(MethodRun(s, m, turns_run.steps, turns_run.first, turns_run.correct,
                                      turns_run.track_node, turns_run.track_loc, 0.0, 0))
                continue
            run = _run_method(index, search, routes, turns, s, m, list(criteria), k, tracking,
                              prog)
            if m == "turns":
                turns_run = run
            runs.append(run)
            log.debug("%s %s: %.2fs, %d queries", s.label, m, run.seconds, run.queries)
    if prog is not None:
        prog.close()
    return EvalResult(routes, list(criteria), runs, time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------
# metrics, tables
# --------------------------------------------------------------------------------------------
def _pct(x: np.ndarray) -> float:
    return round(100.0 * float(np.mean(x)), 2) if x.size else float("nan")


def run_metrics(run: MethodRun, routes: TestRoutes, criteria: Sequence[Criterion]
                ) -> dict[str, Any]:
    """Metrics of one (setting, method): per criterion within/false, per length top-1."""
    n_r = routes.n
    out: dict[str, Any] = {"setting": run.setting.label, "q": run.setting.q,
                           "q_junction": run.setting.q_junction, "q_gap": run.setting.q_gap,
                           "method": run.method, "routes": n_r, "criteria": {}}
    rows = np.arange(n_r)
    for crit in criteria:
        f, ok = run.first[crit.name], run.correct[crit.name]
        loc = f > 0
        at = np.clip(f - 1, 0, None)
        tied = run.steps["tied_elsewhere"][rows, at] & loc
        m = {
            "within": {str(L): _pct(loc & (f <= L) & ok) for L in BOUNDS},
            "false": _pct(loc & ~ok),
            "never": _pct(~loc),
            "median_steps_correct": float(np.median(f[ok])) if ok.any() else None,
            "false_with_tied_best": _pct(loc & ~ok & tied),
        }
        out["criteria"][crit.name] = m
    # ceilings: the best route is right at some step n <= L (any criterion that fires only
    # on right answers is bounded by this), and right at steps+1 successive steps ending by L
    # (the same for a criterion that needs the right route to persist, as the paper's does)
    cor = run.steps["correct_loc"]
    steps = criteria[0].steps
    run_ok = np.zeros_like(cor)
    streak = np.zeros(n_r, np.int32)
    for j in range(cor.shape[1]):
        streak = np.where(cor[:, j], streak + 1, 0)
        run_ok[:, j] = streak >= steps + 1
    out["ceiling_any"] = {str(L): _pct(cor[:, :L].any(1)) for L in BOUNDS}
    out["ceiling_persist"] = {str(L): _pct(run_ok[:, :L].any(1)) for L in BOUNDS}
    width = routes.width
    top5, top_end = {}, {}
    for n in range(1, width + 1):
        act = routes.length >= n
        top5[str(n)] = _pct(run.steps["top1_last5"][act, n - 1])
        top_end[str(n)] = _pct(run.steps["top1_end"][act, n - 1])
    out["top1_last5"] = top5
    out["top1_end"] = top_end
    out["tied_best"] = {str(n): _pct(run.steps["tied_elsewhere"][routes.length >= n, n - 1])
                        for n in range(1, width + 1)}
    return out


def summarise_result(res: EvalResult, index: GraphIndex) -> dict[str, Any]:
    """JSON-able summary: per setting and method, the metrics of every criterion."""
    true_loc = np.where(res.routes.nodes >= 0,
                        index.node_location[np.clip(res.routes.nodes, 0, None)], -1)
    items = []
    for run in res.runs:
        m = run_metrics(run, res.routes, res.criteria)
        tracked = run.track_loc >= 0
        m["tracking_correct"] = (_pct((run.track_loc == true_loc)[tracked]) if tracked.any()
                                 else None)
        m["seconds"] = round(run.seconds, 3)
        m["queries"] = run.queries
        m["kind"] = "extended" if is_extended(run.method) else "paper"
        if is_extended(run.method):
            m["rule"] = extended_rule(run.method, res.info.get("extended"))
        items.append(m)
    out = {"criterion": res.primary.name, "criteria": [c.name for c in res.criteria],
           "routes": res.routes.n, "route_len": res.routes.width,
           "seconds": round(res.seconds, 2), "results": items}
    if "extended" in res.info:
        out["extended"] = res.info["extended"]
    return out


def extended_rule(method: str, info: dict[str, Any] | None = None) -> str:
    """One line: the localisation rule an extended method uses in place of the criteria."""
    from .extended_methods import EXTENDED_METHODS, ExtendedConfig

    c = (info or {}).get("config") or asdict_cfg(ExtendedConfig())
    spec = EXTENDED_METHODS[method]
    if spec["kind"] == "db":
        return (f"route-database posterior of the best end {c['db_posterior_by']} >= "
                f"{c['db_threshold']} and no route at the lowest cost ending elsewhere")
    if spec.get("rule") == "consistency":
        return (f"paper's consistency rule on the Viterbi paths, a step counting only when the "
                f"best path beats every path ending elsewhere by {c['viterbi_margin']:.3g} nats")
    return (f"forward-filter posterior mass within {c['localise_radius_m']:g} m of the best "
            f"location >= {c['hmm_threshold']}")


def asdict_cfg(cfg: Any) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)


def _masked(values: np.ndarray, valid: np.ndarray) -> pl.Series:
    """A polars Series with nulls where ``valid`` is False."""
    import pyarrow as pa

    return pl.from_arrow(pa.array(values, mask=~np.asarray(valid, bool)))


def results_frame(res: EvalResult, index: GraphIndex) -> pl.DataFrame:
    """One row per route x method x setting x step (see docs; written as results.parquet)."""
    routes = res.routes
    r_idx, s_idx = np.nonzero(routes.nodes >= 0)
    true = routes.nodes[r_idx, s_idx]
    true_loc = index.node_location[true]
    frames = []
    crit = res.primary.name
    for run in res.runs:
        st = run.steps
        f = run.first[crit][r_idx]
        step = s_idx + 1
        localised = (f > 0) & (step >= f)
        tnode = run.track_node[r_idx, s_idx]
        tloc = run.track_loc[r_idx, s_idx]
        frames.append(pl.DataFrame({
            "route_id": pl.Series(routes.route_id[r_idx], dtype=pl.Int64),
            "method": pl.Series([run.method] * r_idx.size, dtype=pl.Utf8),
            "setting": pl.Series([run.setting.label] * r_idx.size, dtype=pl.Utf8),
            "q": pl.Series([run.setting.q] * r_idx.size, dtype=pl.Float64),
            "q_junction": pl.Series(np.full(r_idx.size, run.setting.q_junction)),
            "q_gap": pl.Series(np.full(r_idx.size, run.setting.q_gap)),
            "step": pl.Series(step.astype(np.int16)),
            "true_node": pl.Series(true.astype(np.int32)),
            "true_location": pl.Series(true_loc.astype(np.int32)),
            "true_bsd": pl.Series(index.node_bsd[true].astype(np.uint8)),
            "est_bsd": pl.Series(run.setting.est[r_idx, s_idx].astype(np.uint8)),
            "found": pl.Series(st["found"][r_idx, s_idx]),
            "hamming": pl.Series(st["h1"][r_idx, s_idx].astype(np.int16)),
            "second_hamming": pl.Series(st["h2"][r_idx, s_idx].astype(np.int16)),
            "n_best": pl.Series(st["n_best"][r_idx, s_idx]),
            "tied": pl.Series(st["tied"][r_idx, s_idx]),
            "tied_elsewhere": pl.Series(st["tied_elsewhere"][r_idx, s_idx]),
            "margin": pl.Series(st["margin"][r_idx, s_idx]),
            "log10_confidence": pl.Series(st["log10_conf"][r_idx, s_idx]),
            "best_start": pl.Series(st["best_start"][r_idx, s_idx]),
            "best_path": pl.Series(st["best_path"][r_idx, s_idx]),
            "best_node": pl.Series(st["end_node"][r_idx, s_idx]),
            "best_location": pl.Series(st["end_loc"][r_idx, s_idx]),
            "correct_location": pl.Series(st["correct_loc"][r_idx, s_idx]),
            "top1_last5": pl.Series(st["top1_last5"][r_idx, s_idx]),
            "top1_end": pl.Series(st["top1_end"][r_idx, s_idx]),
            "share": pl.Series(st["share"][r_idx, s_idx]),
            "localised": pl.Series(localised),
            "phase": pl.Series(np.where(localised & (step > f), "tracking", "bootstrap")),
            "track_node": _masked(tnode.astype(np.int32), tnode >= 0),
            "track_location": _masked(tloc.astype(np.int32), tloc >= 0),
            "track_correct": _masked(tloc == true_loc, tloc >= 0),
        }))
    return pl.concat(frames)


def localisation_frame(res: EvalResult, index: GraphIndex) -> pl.DataFrame:
    """One row per route x method x setting x criterion: where the criterion first held."""
    routes = res.routes
    rows = np.arange(routes.n)
    frames = []
    for run in res.runs:
        for crit in res.criteria:
            f = run.first[crit.name]
            at = np.clip(f - 1, 0, None)
            loc = f > 0
            frames.append(pl.DataFrame({
                "route_id": pl.Series(routes.route_id, dtype=pl.Int64),
                "method": [run.method] * routes.n,
                "setting": [run.setting.label] * routes.n,
                "q": pl.Series([run.setting.q] * routes.n, dtype=pl.Float64),
                "criterion": [crit.name] * routes.n,
                "localised_at": _masked(f.astype(np.int16), loc),
                "correct": pl.Series(run.correct[crit.name]),
                "false": pl.Series(loc & ~run.correct[crit.name]),
                "tied_elsewhere_at": pl.Series(loc & run.steps["tied_elsewhere"][rows, at]),
                "margin_at": _masked(run.steps["margin"][rows, at].astype(np.int32), loc),
            }))
    return pl.concat(frames)


# --------------------------------------------------------------------------------------------
# a whole evaluation over a warehouse version
# --------------------------------------------------------------------------------------------
@dataclass
class EvalInputs:
    version: Version
    index: GraphIndex
    routes: TestRoutes
    settings: list[Setting]
    cfg: LocaliseConfig
    criteria: list[Criterion]
    max_len: int
    sweep: bool = False
    estimates: str | None = None

    @property
    def main_setting(self) -> Setting:
        """The setting the single-q tables and figures use (q = cfg.q when swept)."""
        for s in self.settings:
            if s.q is not None and abs(s.q - self.cfg.q) < 1e-9:
                return s
        return self.settings[0]


def prepare(version: Version, cfg: LocaliseConfig, test_routes: str | Path | pl.DataFrame | None
            = None, estimates: str | None = None, sweep: bool = False,
            criteria: Sequence[str] = COMPARE_CRITERIA) -> EvalInputs:
    """Load the graph, draw or validate the test routes, build the estimate settings."""
    from .search import routes_stage

    version.require("graph", "routes")
    max_len = routes_stage(version).max_len
    index = GraphIndex.from_version(version)
    if test_routes is None:
        if cfg.route_len > max_len:
            raise ConfigError(f"localise.route_len = {cfg.route_len} exceeds the warehouse's "
                              f"longest routes (M = {max_len}); rebuild with --max-len "
                              f"{cfg.route_len} or evaluate shorter routes.")
        routes = draw_test_routes(index, cfg.n_routes, cfg.route_len, cfg.seed)
    elif isinstance(test_routes, pl.DataFrame):
        routes = validate_test_routes(test_routes, index, max_len)
    else:
        routes = read_test_routes(test_routes, index, max_len)
    true = np.where(routes.nodes >= 0, index.node_bsd[np.clip(routes.nodes, 0, None)], 0)
    if estimates is not None:
        if sweep:
            raise ConfigError("--q-sweep simulates estimates; it cannot be combined with "
                              "--estimates (a table has one accuracy).")
        est = estimates_for_routes(load_estimates(version, estimates, index), routes,
                                   name=f"estimates {estimates!r}")
        qj = cfg.q if cfg.q_junction is None else cfg.q_junction
        qg = cfg.q if cfg.q_gap is None else cfg.q_gap
        probs = estimate_probs(version, estimates, index)
        if probs is not None:  # per route; 0.5 (no information) past a route's end
            probs = np.where((routes.nodes >= 0)[..., None],
                             probs[np.clip(routes.nodes, 0, None)], 0.5)
        settings = [Setting(f"estimates={estimates}", est, None, qj, qg, source="table",
                            probs=probs)]
    else:
        u = flip_uniforms(routes.nodes.shape, cfg.seed)
        settings = simulated_settings(true.astype(np.uint8), cfg, sweep, u)
    crits = [Criterion.parse(c, cfg.consistency_steps, cfg.consistency_share)
             for c in dict.fromkeys([cfg.criterion, *criteria])]
    return EvalInputs(version, index, routes, settings, cfg, crits, max_len, sweep, estimates)


def run_inputs(inputs: EvalInputs, search: SearchFn | None = None,
               show_progress: bool = True) -> EvalResult:
    """Search and score every (setting, method) of ``inputs``."""
    if search is None:
        search = version_search(inputs.version, inputs.index, inputs.cfg.engine)
    ext = None
    if any(is_extended(m) for m in inputs.cfg.methods):
        ext = ExtendedRunner(inputs.version, seed=inputs.cfg.seed)
    res = evaluate_routes(inputs.index, search, inputs.routes, inputs.settings,
                          inputs.cfg.methods, inputs.criteria, k=inputs.cfg.k,
                          tracking=inputs.cfg.tracking, show_progress=show_progress,
                          extended=ext)
    res.info.update(engine=inputs.cfg.engine)
    if ext is not None:
        res.info["extended"] = ext.describe()
        res.info["extended"]["soft_probabilities"] = any(s.probs is not None
                                                         for s in inputs.settings)
    return res


def default_run_name(inputs: EvalInputs) -> str:
    """Derived from everything that changes the result, so two settings never collide."""
    c = inputs.cfg
    blob = json.dumps({"cfg": {k: v for k, v in Config(localise=c).to_dict()["localise"].items()
                               if k != "engine"},
                       "routes": inputs.routes.digest(), "estimates": inputs.estimates,
                       "sweep": inputs.sweep}, sort_keys=True)
    digest = hashlib.sha256(blob.encode()).hexdigest()[:8]
    what = "sweep" if inputs.sweep else (f"est-{inputs.estimates}" if inputs.estimates
                                         else inputs.settings[0].label.replace("=", "")
                                         .replace(",", "-"))
    src = "user" if inputs.routes.source != f"drawn(seed={c.seed})" else f"n{inputs.routes.n}"
    return f"{what}-{src}-s{c.seed}-{digest}"


def write_run(inputs: EvalInputs, res: EvalResult, run: str | None = None,
              figures: bool = True) -> dict[str, Any]:
    """Write ``eval/<run>/`` atomically; returns the summary (with ``path``)."""
    from . import figures as figs

    run = run or default_run_name(inputs)
    summary = summarise_result(res, inputs.index)
    summary.update(run=run, city=inputs.version.path.parent.name, version=inputs.version.name,
                   engine=res.info.get("engine"), sweep=inputs.sweep,
                   estimates=inputs.estimates, seed=inputs.cfg.seed,
                   test_routes=inputs.routes.source, written=now_iso())
    info: dict[str, Any] = {"run": run, "routes": inputs.routes.n,
                            "methods": list(inputs.cfg.methods),
                            "settings": [s.label for s in inputs.settings],
                            "criterion": inputs.cfg.criterion, "seconds": summary["seconds"]}
    with inputs.version.write_stage(f"eval/{run}", info) as tmp:
        inputs.routes.table().write_parquet(tmp / "test_routes.parquet")
        results_frame(res, inputs.index).write_parquet(tmp / "results.parquet",
                                                       compression="zstd")
        localisation_frame(res, inputs.index).write_parquet(tmp / "localisation.parquet")
        pngs = figs.write_figures(inputs, res, summary, tmp) if figures else []
        summary["figures"] = [p.name for p in pngs]
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        (tmp / "report.md").write_text(report_markdown(inputs, summary))
    summary["path"] = str(inputs.version.stage_path(f"eval/{run}"))
    return summary


def evaluate_city(version: Version, cfg: LocaliseConfig, test_routes: Any = None,
                  estimates: str | None = None, sweep: bool = False, run: str | None = None,
                  figures: bool = True, show_progress: bool = True) -> dict[str, Any]:
    """prepare -> run_inputs -> write_run (what the CLI and the flow call)."""
    inputs = prepare(version, cfg, test_routes, estimates, sweep)
    res = run_inputs(inputs, show_progress=show_progress)
    return write_run(inputs, res, run, figures)


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _fmt(x: Any) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.1f}" if isinstance(x, float) else str(x)


def within_table(items: list[dict], criterion: str) -> str:
    head = ("| method | " + " | ".join(f"0-{L}" for L in BOUNDS)
            + " | false | never | tracking |")
    lines = [head, "|" + "---|" * (len(BOUNDS) + 4)]
    for m in items:
        c = m["criteria"][criterion]
        lines.append(f"| {m['method']} | " + " | ".join(_fmt(c["within"][str(L)]) for L in BOUNDS)
                     + f" | {_fmt(c['false'])} | {_fmt(c['never'])} | "
                       f"{_fmt(m.get('tracking_correct'))} |")
    return "\n".join(lines)


def criteria_table(items: list[dict], criteria: Sequence[str]) -> str:
    lines = ["| method | criterion | 0-10 | 0-20 | 0-30 | 0-40 | false | false, tied best | "
             "median n (correct) |", "|" + "---|" * 9]
    for m in items:
        # an extended method has one rule: every criterion name holds the same numbers
        for cname in (criteria[:1] if m.get("kind") == "extended" else criteria):
            c = m["criteria"][cname]
            label = "own rule" if m.get("kind") == "extended" else cname
            lines.append(f"| {m['method']} | {label} | " + " | ".join(
                _fmt(c["within"][str(L)]) for L in (10, 20, 30, 40))
                + f" | {_fmt(c['false'])} | {_fmt(c['false_with_tied_best'])} | "
                  f"{_fmt(c['median_steps_correct'])} |")
    return "\n".join(lines)


def ceiling_table(items: list[dict]) -> str:
    lines = ["| method | bound | " + " | ".join(f"0-{L}" for L in BOUNDS) + " |",
             "|" + "---|" * (len(BOUNDS) + 2)]
    for m in items:
        for key, label in (("ceiling_any", "best right at some n <= L"),
                           ("ceiling_persist", "best right for steps+1 successive n <= L")):
            lines.append(f"| {m['method']} | {label} | "
                         + " | ".join(_fmt(m[key][str(L)]) for L in BOUNDS) + " |")
    return "\n".join(lines)


def top1_table(items: list[dict], width: int) -> str:
    ns = [n for n in (1, 2, 5, 10, 15, 20, 25, 30, 35, 40) if n <= width]
    lines = ["| method | metric | " + " | ".join(f"n={n}" for n in ns) + " |",
             "|" + "---|" * (len(ns) + 2)]
    for m in items:
        for key, label in (("top1_last5", "last 5 nodes"), ("top1_end", "end node"),
                           ("tied_best", "best tied elsewhere")):
            lines.append(f"| {m['method']} | {label} | "
                         + " | ".join(_fmt(m[key][str(n)]) for n in ns) + " |")
    return "\n".join(lines)


def sweep_table(items: list[dict], method: str, criterion: str) -> str:
    rows = [m for m in items if m["method"] == method and m["q"] is not None]
    lines = ["| q | " + " | ".join(f"0-{L}" for L in BOUNDS) + " | false |",
             "|" + "---|" * (len(BOUNDS) + 2)]
    for m in sorted(rows, key=lambda m: m["q"]):
        c = m["criteria"][criterion]
        lines.append(f"| {m['q']:.2f} | " + " | ".join(_fmt(c["within"][str(L)]) for L in BOUNDS)
                     + f" | {_fmt(c['false'])} |")
    return "\n".join(lines)


def _extended_section(items: list[dict], summary: dict[str, Any]) -> list[str]:
    ext = [m for m in items if m.get("kind") == "extended"]
    if not ext:
        return []
    info = summary.get("extended") or {}
    c = info.get("config") or {}
    out = ["## Extended methods", "",
           ("Same test routes and estimates as the paper's methods. Each extended method has "
           "its own localisation rule, which stands in for every criterion name (the tables "
           "show it under the configured criterion); their tracking is their own estimate at the "
           "steps after localisation (no separate fixed-window search). Observation "
           "model: each setting's known q (symmetric per bit type); observed signed turns from "
           f"the graph, heading changes with {c.get('heading_noise_deg', '?')} deg noise, "
           f"odometry with {c.get('odometry_noise_m', '?')} m noise (seed "
           f"{info.get('seed', '?')}). Thresholds are ExtendedConfig's defaults, not tuned on "
           "these routes.")]
    if info.get("soft_probabilities"):
        out += ["", "The estimates table carries per-bit probabilities: the extended methods "
                "use them (soft likelihoods in the filter, confidence-level terms in the "
                "database score); the paper's methods use its hard bsd column."]
    out += [""]
    out += [f"- `{m['method']}`: {m.get('rule', '')}" for m in ext] + [""]
    return out


def report_markdown(inputs: EvalInputs, summary: dict[str, Any]) -> str:
    crit = summary["criterion"]
    main = inputs.main_setting.label
    items = [m for m in summary["results"] if m["setting"] == main]
    cdesc = {c.name: c.describe for c in inputs.criteria}
    out = [
        f"# Localisation evaluation `{summary['run']}`",
        "",
        f"- city `{summary['city']}` version `{summary['version']}` "
        f"({inputs.index.n_nodes} nodes), routes up to M = {inputs.max_len}",
        f"- test routes: {inputs.routes.n} x {inputs.routes.width} nodes, "
        f"{inputs.routes.source}; seed {inputs.cfg.seed}",
        f"- estimates: {'table ' + repr(inputs.estimates) if inputs.estimates else 'simulated'}; "
        f"settings: {', '.join(s.label for s in inputs.settings)}",
        f"- methods: {', '.join(inputs.cfg.methods)}; k = {inputs.cfg.k}; engine "
        f"{summary['engine']}; {summary['seconds']} s",
        f"- criterion (tables, tracking): {cdesc[crit]}",
        "",
        f"## % correctly localised within 0-L nodes ({main}, criterion `{crit}`)",
        "",
        "Correct: the criterion first holds at a step n <= L and the best route's current "
        "location is the true one. false: the criterion held on a wrong location. tracking: "
        "% of steps after localisation (fixed window) with the true current location.",
        "",
        within_table(items, crit),
        "",
        *_extended_section(items, summary),
        f"## Criteria side by side ({main})",
        "",
        "\n".join(f"- {cdesc[c]}" for c in summary["criteria"]),
        "",
        criteria_table(items, summary["criteria"]),
        "",
        f"## Per-length top-1 ({main}): % of routes whose best route of length n ends with "
        "the true last 5 nodes / on the true node",
        "",
        top1_table(items, inputs.routes.width),
        "",
        f"## Upper bounds ({main}): % of routes whose best route's current location is right "
        "at some step n <= L, and at steps+1 successive steps ending by L (what a consistency "
        "rule that fires only on right answers could reach)",
        "",
        ceiling_table(items),
        "",
    ]
    if inputs.sweep:
        for method in inputs.cfg.methods:
            if method == "turns":
                continue
            out += [f"## {method} against q (criterion `{crit}`)", "",
                    sweep_table(summary["results"], method, crit), ""]
    if summary.get("figures"):
        out += ["## Figures", ""] + [f"![{p}]({p})" for p in summary["figures"]] + [""]
    out += [f"_{OSM_CREDIT}._", ""]
    return "\n".join(out)
