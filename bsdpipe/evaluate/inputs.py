"""Evaluation inputs: test routes (drawn or given), observed turns, estimated BSDs (simulated at a
classifier accuracy q, or an estimates table) as settings."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.defaults import check_accuracy
from bsdpipe.core.errors import ConfigError, InputError, SchemaError, raise_all
from bsdpipe.store import artifacts
from bsdpipe.store.graph_io import GraphArrays
from bsdpipe.store.warehouse import Version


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


def _neighbour_matrix(index: GraphArrays) -> np.ndarray:
    """(N, max out-degree) out-neighbours of each node, -1 padded."""
    deg = np.diff(index.indptr)
    width = int(deg.max()) if deg.size else 0
    nb = np.full((index.n_nodes, max(width, 1)), -1, np.int32)
    if index.dst.size:
        src = np.repeat(np.arange(index.n_nodes), deg)
        col = np.arange(index.dst.size) - index.indptr[src]
        nb[src, col] = index.dst
    return nb


def draw_test_routes(index: GraphArrays, n_routes: int, length: int, seed: int,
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
                         "too few long routes (use shorter routes, experiment.routes.length, or a "
                         "larger area).")
    return TestRoutes(np.arange(n_routes, dtype=np.int64), out,
                      np.full(n_routes, length, np.int32), source=f"drawn(seed={seed})")


def validate_test_routes(frame: pl.DataFrame, index: GraphArrays, max_len: int,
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


def read_test_routes(path: str | Path, index: GraphArrays, max_len: int) -> TestRoutes:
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


def route_turns(index: GraphArrays, routes: TestRoutes) -> np.ndarray:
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
    return check_accuracy(q, what)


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
    """The city's estimates table ``name`` (its artifact area first, then the version)."""
    p, _ = artifacts.resolve(version, "estimates", name)
    if p is None or not p.is_file():
        have = artifacts.available(version, "estimates")
        raise InputError(f"estimates {name!r}: no such table for city "
                         f"{artifacts.city_of(version).name!r}; available: {have or 'none'} "
                         "(`bsdpipe classify`, `bsdpipe estimates import`, or drop "
                         "experiment.world.estimates to simulate at experiment.world.q).")
    return p


def estimates_staleness(version: Version, name: str) -> dict | None:
    """A warning record when estimates ``name`` was made on another version than ``version``'s
    city's current one (logged), else None."""
    _, meta = artifacts.resolve(version, "estimates", name)
    return artifacts.warn_stale(version, "estimates", name, meta)


def load_estimates(version: Version, name: str, index: GraphArrays) -> np.ndarray:
    """Estimates table ``name`` -> (n_nodes,) int16 estimated BSD per node (-1: none)."""
    p = estimates_path(version, name)
    return estimates_from_frame(_read_estimates(p), index, name=str(p))


def _read_estimates(p: Path) -> pl.DataFrame:
    """An estimates Parquet file, or one clear error naming it."""
    try:
        return pl.read_parquet(p)
    except Exception as e:  # noqa: BLE001 - polars raises ComputeError, OSError, ...
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise InputError(f"estimates table {p}: not a readable Parquet file ({first[:160]}); "
                         "write it with `bsdpipe classify` or as Parquet (node_id, bsd).") from None


def estimates_from_frame(frame: pl.DataFrame, index: GraphArrays, name: str = "estimates"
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




def estimate_probs(version: Version, name: str, index: GraphArrays) -> np.ndarray | None:
    """``estimates/<name>.parquet``'s per-bit probabilities -> (n_nodes, 4) float64 FBLR
    (nan where a node has no estimate), or None when the table has no probability columns."""
    frame = _read_estimates(estimates_path(version, name))
    from bsdpipe.localise.beyond.observation import PROB_COLUMN_NAMES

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
    #: the observation model the extended methods use (an estimates table: calibrated on the
    #: nodes off the test routes); None: symmetric (q_junction, q_gap)
    model: Any = None


def simulated_settings(true_bsd: np.ndarray, cfg: LocaliseConfig, sweep: bool,
                       u: np.ndarray) -> list[Setting]:
    if sweep:
        pairs = [(q, q, q) for q in cfg.q_sweep]
        if cfg.q_junction is not None or cfg.q_gap is not None:
            raise ConfigError("a q sweep uses the same q for junction and gap bits; drop "
                              "experiment.world.q_junction / experiment.world.q_gap or the "
                              "sweep (experiment.world.sweep).")
    else:
        qj, qg = cfg.bit_accuracy()
        pairs = [(cfg.q, qj, qg)]
    out = []
    for q, qj, qg in pairs:
        label = f"q={q:.2f}" if qj == qg else f"qj={qj:.2f},qg={qg:.2f}"
        out.append(Setting(label, simulate_estimates(true_bsd, qj, qg, u), float(q) if qj == qg
                           else None, float(qj), float(qg)))
    return out
