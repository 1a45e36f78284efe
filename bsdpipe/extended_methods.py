"""The extended localisation methods as functions an evaluation loop can call.

Methods (``EXTENDED_METHODS``):

- ``ll+signed``: route-database search, routes scored by log-likelihood under the observation
  model (``bsdpipe.likelihood_search``), exact signed-turn filter (left / straight / right).
  Posterior rule: every candidate route of the query's length weighted by exp(-cost) (= the
  paper's q^(4n-H) (1-q)^H for a symmetric q); localised when the posterior of the best end
  location >= ``db_threshold`` and no route at the lowest cost ends at another location.
- ``ll+turns``: the same with the paper's binary turn pattern (isolates the signed-turn gain).
- ``hmm``: forward filter over directed nodes (``bsdpipe.hmm``), signed turns as a hard filter;
  localised when the posterior mass within ``localise_radius_m`` of the best location >=
  ``hmm_threshold``.
- ``hmm+heading``: the forward filter with the soft heading-change likelihood (observed heading
  change with noise ``heading_noise_deg``; model sigma ``heading_sigma_deg``).
- ``hmm+odometry``: ``hmm+heading`` plus the likelihood of the travelled distance since the
  previous capture (odometry, noise ``odometry_noise_m``) given the move's length (sigma
  ``distance_sigma_m``): beyond the issue, it tells the filter how many nodes it passed.
- ``hmm+edge``: forward filter whose state is the position along a directed edge at
  sub-node resolution (``bsdpipe.hmm.EdgeFilter``: bins of ``edge_bin_m``), moved by each
  capture's odometry distance (Gaussian, ``edge_sigma_m``), soft heading-change likelihood,
  descriptor scored against the node nearest to the sub-position; same posterior rule.
- ``hmm+viterbi``: the forward filter's Viterbi path with the paper's consistency criterion
  (5 successive best paths overlapping >= 80%), a step counting only when the best path beats
  every path ending at another location by ``viterbi_margin`` nats (a tied best never counts:
  with ties allowed the criterion fires on one of several tied paths, the evaluation's finding).

A method maps one observed sequence to a :class:`bsdpipe.hmm.Trace` (per step: best node,
location, confidence, localised, best path). ``run_routes`` runs a method over a batch of
test routes and returns (N, W) arrays in the shape of ``bsdpipe.evaluate``'s per-step
arrays; ``metrics`` computes the evaluation's numbers (within L, false, top-1 per length)
with the same definitions (DESIGN.md).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .errors import ConfigError, InputError
from .hmm import (
    EdgeFilter,
    EdgeFilterConfig,
    FilterConfig,
    ForwardFilter,
    Observation,
    Trace,
    consistency,
)
from .likelihood_search import RouteTable, posterior_step, warehouse_table
from .observation import (
    GraphArrays,
    ObservationModel,
    hard_decisions,
    route_heading_changes,
    route_signs,
    soft_likelihood,
    soft_terms,
    turn_class,
    wrap_deg,
)
from .progress import Progress

log = logging.getLogger(__name__)

EXTENDED_METHODS: dict[str, dict[str, str]] = {
    "ll+signed": {"kind": "db", "motion": "signed"},
    "ll+turns": {"kind": "db", "motion": "turn"},
    "hmm": {"kind": "hmm", "motion": "signed", "rule": "posterior"},
    "hmm+heading": {"kind": "hmm", "motion": "heading", "rule": "posterior"},
    "hmm+viterbi": {"kind": "hmm", "motion": "signed", "rule": "consistency"},
    "hmm+odometry": {"kind": "hmm", "motion": "heading", "rule": "posterior", "odometry": "yes"},
    "hmm+edge": {"kind": "hmm", "motion": "heading", "rule": "posterior", "odometry": "yes",
                 "state": "edge"},
}
BOUNDS = (5, 10, 15, 20, 25, 30, 35, 40)


@dataclass(frozen=True)
class ExtendedConfig:
    db_threshold: float = 0.95  # posterior of the best end location (route database)
    hmm_threshold: float = 0.95  # posterior mass near the best location (forward filter)
    localise_radius_m: float = 5.0
    heading_sigma_deg: float = 10.0  # motion model's heading-change noise (2 x the simulated)
    heading_noise_deg: float = 5.0  # simulated noise of observed heading changes
    transition: str = "uniform"
    advance: tuple[float, float, float] = (0.0, 1.0, 0.0)
    max_len: int = 40  # longest route in the warehouse (query grows to M, then slides)
    viterbi_margin: float = 1.0986  # nats (log 3: one bit at q = 0.75) for hmm+viterbi
    db_posterior_by: str = "location"  # route-database posterior over end locations | nodes
    distance_sigma_m: float = 4.0  # hmm+odometry: travelled distance vs the move's length
    odometry_noise_m: float = 0.5  # simulated noise of the travelled distance
    motion_floor: float = 0.0  # forward filter: weight of a move the signed filter rejects
    off_motion_floor: float = 0.02  # the same for off-location captures (noisy turn classes)
    edge_bin_m: float = 2.5  # hmm+edge: sub-position spacing along an edge
    edge_sigma_m: float = 1.2  # hmm+edge: odometry vs move length (noise + bin quantisation)

    def __post_init__(self) -> None:
        for name in ("db_threshold", "hmm_threshold"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ConfigError(f"extended.{name} must be in (0, 1], got {v}.")
        if self.heading_noise_deg < 0:
            raise ConfigError(f"extended.heading_noise_deg must be >= 0, got "
                              f"{self.heading_noise_deg}.")
        if self.max_len < 1:
            raise ConfigError(f"extended.max_len must be >= 1, got {self.max_len}.")

    def filter_config(self, motion: str, odometry: bool = False) -> FilterConfig:
        return FilterConfig(advance=tuple(self.advance), motion=motion,
                            distance_sigma_m=self.distance_sigma_m if odometry else 0.0,
                            heading_sigma_deg=self.heading_sigma_deg,
                            motion_floor=self.motion_floor,
                            transition=self.transition, localise_threshold=self.hmm_threshold,
                            localise_radius_m=self.localise_radius_m)


def check_method(name: str) -> dict[str, str]:
    if name not in EXTENDED_METHODS:
        raise ConfigError(f"extended method {name!r} unknown; choose from "
                          f"{list(EXTENDED_METHODS)}.")
    return EXTENDED_METHODS[name]


class ExtendedContext:
    """Everything the extended methods need for one city: graph arrays, the observation
    model, route tables (from a warehouse version, or given), forward filters (cached)."""

    def __init__(self, ga: GraphArrays, model: ObservationModel, cfg: ExtendedConfig | None = None,
                 version: Any = None, tables: dict[int, RouteTable] | None = None):
        self.ga = ga
        self.model = model
        self.cfg = cfg or ExtendedConfig()
        self.version = version
        self._tables = dict(tables or {})
        self._filters: dict[str, ForwardFilter] = {}
        self.terms = model.terms()

    @classmethod
    def from_version(cls, version: Any, model: ObservationModel,
                     cfg: ExtendedConfig | None = None) -> ExtendedContext:
        from .graph import load_graph

        g = load_graph(version.stage_path("graph"))
        ga = GraphArrays.from_graph(g)
        m = int(((version.manifest().get("stages") or {}).get("routes") or {}).get("max_len", 40))
        cfg = replace(cfg or ExtendedConfig(), max_len=m)
        return cls(ga, model, cfg, version=version)

    def table(self, n: int) -> RouteTable:
        if n not in self._tables:
            if self.version is None:
                raise InputError(f"extended methods: no routes of length {n} (no warehouse "
                                 "version and no table given).")
            self._tables[n] = warehouse_table(self.version, n, self.ga)
        return self._tables[n]

    def edge_filter(self) -> EdgeFilter:
        """``hmm+edge``'s filter (cached): sub-node positions along directed edges."""
        if "edge" not in self._filters:
            c = self.cfg
            self._filters["edge"] = EdgeFilter(self.ga, self.model, EdgeFilterConfig(
                bin_m=c.edge_bin_m, distance_sigma_m=c.edge_sigma_m,
                heading_sigma_deg=c.heading_sigma_deg, motion_floor=c.motion_floor,
                localise_threshold=c.hmm_threshold, localise_radius_m=c.localise_radius_m))
        return self._filters["edge"]

    def forward_filter(self, motion: str, odometry: bool = False) -> ForwardFilter:
        key = f"{motion}+odometry" if odometry else motion
        if key not in self._filters:
            self._filters[key] = ForwardFilter(self.ga, self.model,
                                               self.cfg.filter_config(motion, odometry))
        return self._filters[key]


# ---------------------------------------------------------------------------------------
# one observed sequence -> Trace
# ---------------------------------------------------------------------------------------
def make_observations(est: np.ndarray, signs: np.ndarray | None,
                      heading_changes: np.ndarray | None,
                      probs: np.ndarray | None = None,
                      distances: np.ndarray | None = None) -> list[Observation]:
    """Observations of one sequence; with ``probs`` (n, 4) per-bit classifier probabilities
    (FBLR) each carries the 16-way soft likelihood instead of relying on the hard BSD."""
    est = np.asarray(est)
    lik = None if probs is None else soft_likelihood(probs)
    if lik is not None and lik.shape[0] != est.size:
        raise InputError(f"observations: {est.size} BSDs but {lik.shape[0]} probability rows.")
    n = est.size
    for name, a in (("signs", signs), ("heading_changes", heading_changes)):
        if a is not None and np.asarray(a).size != n - 1:
            raise InputError(f"observations: {n} BSDs need {n - 1} {name}, got "
                             f"{np.asarray(a).size}.")
    obs = [Observation(bsd=int(est[0]), likelihood=None if lik is None else lik[0])]
    for i in range(1, n):
        s = None if signs is None else int(signs[i - 1])
        h = None if heading_changes is None else float(heading_changes[i - 1])
        d = None if distances is None else float(distances[i - 1])
        obs.append(Observation(bsd=int(est[i]), sign=s, turn=None if s is None else s != 0,
                               heading_change=h, likelihood=None if lik is None else lik[i],
                               distance_m=d))
    return obs


def run_method(name: str, ctx: ExtendedContext, est: np.ndarray, signs: np.ndarray | None,
               heading_changes: np.ndarray | None = None,
               probs: np.ndarray | None = None, distances: np.ndarray | None = None) -> Trace:
    """Run method ``name`` over one observed sequence (estimated BSDs, observed signed turns
    between consecutive captures, observed heading changes, optional per-bit probabilities
    (n, 4) FBLR from an estimates table: soft likelihoods in the filter, confidence-level
    terms in the database score)."""
    spec = check_method(name)
    est = np.asarray(est, dtype=np.uint8)
    if probs is not None:
        est = hard_decisions(probs)
    if signs is None and heading_changes is not None:
        signs = turn_class(heading_changes, ctx.ga.turn_threshold_deg)
    if spec["kind"] == "db":
        return _run_db(name, ctx, est, None if signs is None else np.asarray(signs),
                       spec["motion"], probs)
    if spec.get("state") == "edge":
        ff = ctx.edge_filter()
    else:
        ff = ctx.forward_filter(spec["motion"], odometry=spec.get("odometry") == "yes")
    obs = make_observations(est, signs, heading_changes, probs, distances)
    tr = ff.run(obs, viterbi=False, method=name)
    margins: list[float] = []
    tr.paths = ff.viterbi_paths(obs, margins)
    if spec.get("rule") == "consistency":
        # paper's rule on the Viterbi paths; a step counts only when the best path beats every
        # path ending at another location by viterbi_margin nats (no tied best)
        tr.localised = consistency(tr.paths, ctx.ga.node_loc,
                                   good=np.array(margins) >= ctx.cfg.viterbi_margin)
        # the Viterbi path's end is the estimate the criterion speaks for
        ends = np.array([p[-1] for p in tr.paths], dtype=np.int32)
        tr.node = ends
        tr.location = ctx.ga.node_loc[ends].astype(np.int32)
    return tr


def _run_db(name: str, ctx: ExtendedContext, est: np.ndarray, signs: np.ndarray | None,
            motion: str, probs: np.ndarray | None = None) -> Trace:
    from .routes import decode

    if signs is None:
        raise InputError(f"method {name}: needs the observed turns (signs) between captures.")
    n_obs = est.size
    nodes = np.full(n_obs, -1, np.int32)
    locs = np.full(n_obs, -1, np.int32)
    conf = np.zeros(n_obs)
    loc_ok = np.zeros(n_obs, dtype=bool)
    blocked = np.zeros(n_obs, dtype=bool)
    paths: list[np.ndarray] = []
    csr = (ctx.ga.indptr, ctx.ga.dst, ctx.ga.turn)
    for t in range(1, n_obs + 1):
        w = min(t, ctx.cfg.max_len)
        q = est[t - w:t]
        s = signs[t - w:t - 1]
        terms = ctx.terms
        if probs is not None:  # per-query masks: confidence levels of the window's bits
            q, terms = soft_terms(probs[t - w:t])
        if motion == "turn":
            s = np.abs(s)  # binary turn pattern: every turn counts as "right" -> rt = tp
            res = _posterior_binary(ctx.table(w), q, ctx, s, terms)
        else:
            res = posterior_step(ctx.table(w), q, terms, s, ctx.ga.node_loc,
                                 by=ctx.cfg.db_posterior_by)
        if not res["found"]:
            paths.append(np.zeros(0, np.int32))
            continue
        tab = ctx.table(w)
        top = res["top_row"]
        paths.append(decode(int(tab.start[top]), int(tab.path[top]), w, csr).astype(np.int32))
        nodes[t - 1], locs[t - 1] = res["best_node"], res["best_loc"]
        conf[t - 1] = res["confidence"]
        blocked[t - 1] = res["tie_elsewhere"]
        loc_ok[t - 1] = (res["confidence"] >= ctx.cfg.db_threshold) and not res["tie_elsewhere"]
    return Trace(name, nodes, locs, conf, loc_ok, paths=paths, info={"blocked": blocked})


def _posterior_binary(table: RouteTable, q: np.ndarray, ctx: ExtendedContext,
                      turns: np.ndarray, terms: Sequence[Any] | None = None) -> dict[str, Any]:
    """Posterior step with the binary turn pattern only (no sign)."""
    from .likelihood_search import pack_bits, pack_query, weighted_cost
    from .observation import WEIGHT_SCALE

    tp = pack_bits(turns != 0)
    rows = table.candidates(tp, None)
    if rows.size == 0:
        return {"found": False}
    cost = weighted_cost(tuple(wd[rows] for wd in table.words), pack_query(q),
                         ctx.terms if terms is None else terms, table.n)
    order = np.lexsort((table.path[rows], table.start[rows], cost))
    rows, cost = rows[order], cost[order]
    end = table.signed.end[rows]
    locs = ctx.ga.node_loc[end]
    w = np.exp(-(cost - cost[0]) / WEIGHT_SCALE)
    uniq, inv = np.unique(locs, return_inverse=True)
    pl = np.bincount(inv, weights=w)
    pl /= pl.sum()
    b = int(np.argmax(pl))
    best_loc = int(uniq[b])
    tie = np.unique(locs[cost == cost[0]]).size > 1
    first_at = int(np.flatnonzero(locs == best_loc)[0])
    return {"found": True, "best_row": int(rows[first_at]), "best_loc": best_loc,
            "best_node": int(end[first_at]), "confidence": float(pl[b]),
            "tie_elsewhere": bool(tie), "top_row": int(rows[0]), "top_node": int(end[0]),
            "n_candidates": int(rows.size)}


# ---------------------------------------------------------------------------------------
# batches of test routes
# ---------------------------------------------------------------------------------------
def route_distances(ga: GraphArrays, nodes: np.ndarray, lengths: np.ndarray, noise_m: float,
                    seed: int) -> np.ndarray:
    """Observed travelled distances (odometry) between consecutive nodes of on-location
    routes: distance between their locations + Gaussian noise; (N, W-1), nan past the end."""
    width = nodes.shape[1]
    xy = ga.loc_xy[ga.node_loc[np.clip(nodes, 0, None)]]
    d = np.hypot(*(xy[:, 1:] - xy[:, :-1]).transpose(2, 0, 1))
    rng = np.random.default_rng([int(seed), 0x0D0])
    if noise_m > 0:
        d = d + rng.normal(0.0, noise_m, d.shape)
    valid = np.arange(width - 1)[None, :] < (np.asarray(lengths)[:, None] - 1)
    return np.where(valid, d, np.nan)


def route_motion(ga: GraphArrays, nodes: np.ndarray, lengths: np.ndarray, noise_deg: float,
                 seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Observed signed turns (exact, from the graph) and noisy heading changes of on-location
    test routes: (N, W-1) int8 and float64 (0 / nan past a route's end)."""
    n_r, width = nodes.shape
    signs = np.zeros((n_r, max(width - 1, 0)), np.int8)
    heads = np.full((n_r, max(width - 1, 0)), np.nan)
    rng = np.random.default_rng([int(seed), 0x4EAD])
    noise = rng.normal(0.0, noise_deg, heads.shape) if noise_deg > 0 else np.zeros(heads.shape)
    for r in range(n_r):
        v = nodes[r, :lengths[r]]
        signs[r, :v.size - 1] = route_signs(ga, v)
        heads[r, :v.size - 1] = wrap_deg(route_heading_changes(ga, v) + noise[r, :v.size - 1])
    return signs, heads


@dataclass
class RoutesRun:
    """Per-step arrays (N, W) of one method over a batch of routes."""

    method: str
    node: np.ndarray
    location: np.ndarray
    confidence: np.ndarray
    localised: np.ndarray  # criterion holds at this step
    blocked: np.ndarray  # a tie between routes ending in different places (never localised)
    top1_last5: np.ndarray  # best path's last min(n, 5) nodes equal the true ones
    top1_end: np.ndarray
    correct_loc: np.ndarray  # best location is the true location
    first: np.ndarray  # (N,) first localised step, 1-based (0 = never)
    correct: np.ndarray  # (N,) localised and correct at that step
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)


def run_routes(name: str, ctx: ExtendedContext, nodes: np.ndarray, lengths: np.ndarray,
               est: np.ndarray, signs: np.ndarray, heads: np.ndarray | None,
               true_xy: np.ndarray | None = None, correct_radius_m: float = 0.0,
               show_progress: bool = True, dists: np.ndarray | None = None,
               probs: np.ndarray | None = None) -> RoutesRun:
    """Run ``name`` over N routes. Correct at a step: the estimated location is the true
    node's location (on-location), or, given ``true_xy`` (N, W, 2) capture positions, lies
    within ``correct_radius_m`` of the capture (off-location). ``probs`` (N, W, 4): per-bit
    classifier probabilities (FBLR) instead of the hard ``est`` (see ``run_method``)."""
    check_method(name)
    t0 = time.perf_counter()
    n_r, width = nodes.shape
    out = {k: np.full((n_r, width), -1, np.int32) for k in ("node", "location")}
    conf = np.zeros((n_r, width))
    loc_ok = np.zeros((n_r, width), bool)
    blocked = np.zeros((n_r, width), bool)
    t5 = np.zeros((n_r, width), bool)
    tend = np.zeros((n_r, width), bool)
    prog = Progress(n_r, f"{name} (routes)") if show_progress else None
    resets = 0
    for r in range(n_r):
        L = int(lengths[r])
        tr = run_method(name, ctx, est[r, :L], signs[r, :L - 1],
                        None if heads is None else heads[r, :L - 1],
                        distances=None if dists is None else dists[r, :L - 1],
                        probs=None if probs is None else probs[r, :L])
        out["node"][r, :L] = tr.node
        out["location"][r, :L] = tr.location
        conf[r, :L] = tr.confidence
        loc_ok[r, :L] = tr.localised
        if "blocked" in tr.info:
            blocked[r, :L] = tr.info["blocked"]
        resets += int(tr.info.get("resets", 0))
        for j, p in enumerate(tr.paths or []):
            if p.size == 0:
                continue
            k = min(j + 1, 5, p.size)
            t5[r, j] = np.array_equal(p[-k:], nodes[r, j + 1 - k:j + 1])
            tend[r, j] = p[-1] == nodes[r, j]
        if prog is not None:
            prog.update()
    if prog is not None:
        prog.close()
    correct_loc = correct_locations(ctx.ga, out["location"], nodes, true_xy, correct_radius_m)
    first, correct = first_correct(loc_ok, correct_loc)
    return RoutesRun(name, out["node"], out["location"], conf, loc_ok, blocked, t5, tend,
                     correct_loc, first, correct, time.perf_counter() - t0, {"resets": resets})


def correct_locations(ga: GraphArrays, location: np.ndarray, nodes: np.ndarray,
                      true_xy: np.ndarray | None, radius_m: float) -> np.ndarray:
    """(N, W) bool: estimate == true node's location, or within radius_m of true_xy."""
    if true_xy is None:
        true_loc = np.where(nodes >= 0, ga.node_loc[np.clip(nodes, 0, None)], -1)
        return (location == true_loc) & (location >= 0)
    est = ga.loc_xy[np.clip(location, 0, None)]
    with np.errstate(invalid="ignore"):
        d = np.hypot(est[..., 0] - true_xy[..., 0], est[..., 1] - true_xy[..., 1])
        return (location >= 0) & (d <= radius_m)


def first_correct(loc_ok: np.ndarray, correct_loc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) first localised step (1-based, 0 = never) and whether it was correct."""
    n_r = loc_ok.shape[0]
    first = np.zeros(n_r, np.int32)
    any_loc = loc_ok.any(1)
    first[any_loc] = np.argmax(loc_ok[any_loc], axis=1) + 1
    rows = np.arange(n_r)
    correct = (first > 0) & correct_loc[rows, np.clip(first - 1, 0, None)]
    return first, correct


def with_threshold(run: RoutesRun, threshold: float) -> RoutesRun:
    """The same run under another confidence threshold (posterior rules only)."""
    spec = check_method(run.method)
    if spec.get("rule") == "consistency":
        raise ConfigError(f"method {run.method}: the consistency criterion has no threshold.")
    loc_ok = (run.confidence >= threshold) & ~run.blocked & (run.node >= 0)
    first, correct = first_correct(loc_ok, run.correct_loc)
    return replace(run, localised=loc_ok, first=first, correct=correct,
                   info={**run.info, "threshold": threshold})


THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995, 0.999)


def choose_threshold(run: RoutesRun, lengths: np.ndarray, max_false_pct: float = 1.0,
                     at: int = 20, grid: Sequence[float] = THRESHOLDS) -> dict[str, Any]:
    """On a TUNING run (routes drawn with another seed): the threshold with the most routes
    correctly localised within ``at`` among those with <= ``max_false_pct`` false; ties go to
    the higher (safer) threshold."""
    table = []
    for t in grid:
        m = metrics(*_fc(with_threshold(run, t)), run.top1_last5, lengths)
        table.append({"threshold": t, "within": m["within"][str(at)], "false": m["false"],
                      "within40": m["within"]["40"]})
    ok = [r for r in table if r["false"] <= max_false_pct]
    best = max(ok, key=lambda r: (r["within"], r["threshold"])) if ok else max(
        table, key=lambda r: r["threshold"])
    return {"threshold": best["threshold"], "table": table, "max_false_pct": max_false_pct}


def _fc(run: RoutesRun) -> tuple[np.ndarray, np.ndarray]:
    return run.first, run.correct


def metrics(first: np.ndarray, correct: np.ndarray, top1_last5: np.ndarray,
            lengths: np.ndarray) -> dict[str, Any]:
    """The evaluation's numbers (DESIGN.md): % correctly localised within L, % false, %
    never, per-length top-1 (last 5 nodes)."""
    loc = first > 0

    def pct(x):
        return round(100.0 * float(np.mean(x)), 2) if np.size(x) else float("nan")

    width = top1_last5.shape[1]
    return {
        "within": {str(L): pct(loc & (first <= L) & correct) for L in BOUNDS},
        "false": pct(loc & ~correct),
        "never": pct(~loc),
        "top1_last5": {str(n): pct(top1_last5[lengths >= n, n - 1]) for n in range(1, width + 1)},
    }


def run_metrics(run: RoutesRun, lengths: np.ndarray) -> dict[str, Any]:
    m = metrics(run.first, run.correct, run.top1_last5, lengths)
    m.update(method=run.method, seconds=round(run.seconds, 2), **run.info)
    return m


def method_run(run: RoutesRun, setting: Any, criteria: Sequence[Any]) -> Any:
    """Wrap a :class:`RoutesRun` as ``bsdpipe.evaluate.MethodRun`` so that evaluate's metrics
    and tables take it like the paper's methods: the method's own localisation rule stands in
    for every criterion name (an extended method has one rule)."""
    from .evaluate import MethodRun

    n_r, width = run.node.shape
    shape = (n_r, width)
    with np.errstate(divide="ignore"):
        odds = np.log10(run.confidence) - np.log10(np.clip(1 - run.confidence, 0, None))
    steps = {
        # what an extended method has ...
        "found": run.node >= 0, "end_node": run.node, "end_loc": run.location,
        "correct_loc": run.correct_loc, "top1_last5": run.top1_last5, "top1_end": run.top1_end,
        "tied_elsewhere": run.blocked, "tied": run.blocked, "confidence": run.confidence,
        "log10_conf": np.where(run.node >= 0, odds, np.nan),  # posterior odds, log10
        # ... and neutral values for the Hamming-search fields it does not have
        "h1": np.full(shape, -1, np.int32), "h2": np.full(shape, -1, np.int32),
        "n_best": np.zeros(shape, np.int16), "margin": np.zeros(shape, np.int32),
        "best_start": np.full(shape, -1, np.int64), "best_path": np.zeros(shape, np.uint64),
        "share": np.full(shape, np.nan),
    }
    names = [c.name for c in criteria]
    return MethodRun(setting, run.method, steps, {n: run.first for n in names},
                     {n: run.correct for n in names}, np.full((n_r, width), -1, np.int32),
                     np.full((n_r, width), -1, np.int32), run.seconds, int(n_r * width))


# ---------------------------------------------------------------------------------------
# side-by-side comparison with the paper's method (the must-show)
# ---------------------------------------------------------------------------------------
def _paper_run(version: Any, index: Any, nodes: np.ndarray, lengths: np.ndarray,
               est: np.ndarray, turns: np.ndarray, q: float, criterion: str = "paper",
               ga: GraphArrays | None = None, true_xy: np.ndarray | None = None,
               radius_m: float = 0.0) -> dict[str, Any]:
    """The paper's ``bsd+turns`` through engineer E's evaluation (same routes, same estimates,
    same observed turns). With ``true_xy`` (off-location) correctness is recomputed as
    "within ``radius_m`` of the capture", as for the extended methods."""
    from .evaluate import Setting, TestRoutes, _run_method
    from .evaluate import run_metrics as e_metrics
    from .localise import Criterion, version_search

    routes = TestRoutes(np.arange(nodes.shape[0], dtype=np.int64), nodes.astype(np.int32),
                        lengths.astype(np.int32), source="extended")
    setting = Setting(f"q={q:.2f}", est, q, q, q)
    crit = [Criterion.parse(criterion)]
    search = version_search(version, index)
    run = _run_method(index, search, routes, turns, setting, "bsd+turns", crit, 10, False, None)
    if true_xy is not None:
        ok = correct_locations(ga, run.steps["end_loc"], nodes, true_xy, radius_m)
        f = run.first[criterion]
        corr = (f > 0) & ok[np.arange(f.size), np.clip(f - 1, 0, None)]
        m = metrics(f, corr, run.steps["top1_last5"], lengths)
        return {"method": f"bsd+turns ({criterion})", **m, "seconds": round(run.seconds, 2)}
    m = e_metrics(run, routes, crit)
    c = m["criteria"][criterion]
    return {"method": f"bsd+turns ({criterion})", "within": c["within"], "false": c["false"],
            "never": c["never"], "top1_last5": m["top1_last5"], "seconds": round(run.seconds, 2)}


def compare(version: Any, n_routes: int = 150, q: float = 0.75, seed: int = 0,
            tune_seed: int | None = None, n_tune: int = 300,
            methods: Sequence[str] = ("ll+signed", "hmm", "hmm+heading", "hmm+odometry",
                                      "hmm+viterbi"),
            cfg: ExtendedConfig | None = None, off_location: bool = False,
            offmap_cfg: Any = None, max_false_pct: float = 1.0,
            off_radius_m: float = 15.0, show_progress: bool = True) -> dict[str, Any]:
    """Paper's ``bsd+turns`` and the extended methods on the same N test routes at q.

    Thresholds of the posterior rules are chosen on ``n_tune`` routes drawn with
    ``tune_seed`` (default seed + 1000): most correct within 20 with <= ``max_false_pct``
    false. The observation model is calibrated on simulated estimates of nodes not on the
    test routes. With ``off_location`` captures come from :mod:`bsdpipe.offmap` and the
    forward filter advances 0/1/2 nodes with probabilities calibrated on the tuning captures;
    a capture's position along the road is then uncertain by about a node, so every method
    counts as correct an estimate within ``off_radius_m`` of the capture, and the filter's
    localisation radius is the same.
    """
    from . import offmap
    from .evaluate import draw_test_routes, flip_uniforms, simulate_estimates
    from .localise import GraphIndex
    from .observation import calibrate

    for m in methods:
        check_method(m)
    tune_seed = seed + 1000 if tune_seed is None else tune_seed
    t0 = time.perf_counter()
    index = GraphIndex.from_version(version)
    base = ExtendedContext.from_version(version, ObservationModel.symmetric(q), cfg)
    ga = base.ga
    width = base.cfg.max_len
    draw_len = width if not off_location else int(width * 1.6)
    test = draw_test_routes(index, n_routes, draw_len, seed)
    tune = draw_test_routes(index, n_tune, draw_len, tune_seed)
    # observation model: calibrated on nodes NOT on the test routes
    on_test = np.zeros(ga.n_nodes, bool)
    on_test[test.nodes[test.nodes >= 0]] = True
    cal_nodes = np.flatnonzero(~on_test)
    u = np.random.default_rng([tune_seed, 0xCA1]).random((cal_nodes.size, 1, 4))
    cal_est = simulate_estimates(ga.bsd[cal_nodes][:, None], q, q, u)[:, 0]
    model = calibrate(ga.bsd[cal_nodes], cal_est, source=f"simulated q={q} on "
                      f"{cal_nodes.size} non-test nodes")
    base_model = model
    info: dict[str, Any] = {"city": version.manifest().get("city"), "version": version.name,
                            "q": q, "routes": n_routes, "seed": seed, "tune_seed": tune_seed,
                            "tune_routes": n_tune, "off_location": off_location,
                            "model": model.to_dict()}

    def observe(routes, s, on=False):
        if on or not off_location:
            nodes = routes.nodes[:, :width]
            lengths = np.minimum(routes.length, width)
            u = flip_uniforms(nodes.shape, s)
            est = simulate_estimates(ga.bsd[np.clip(nodes, 0, None)], q, q, u)
            signs, heads = route_motion(ga, nodes, lengths, base.cfg.heading_noise_deg, s)
            dists = route_distances(ga, nodes, lengths, base.cfg.odometry_noise_m, s)
            return nodes, lengths, est, signs, heads, None, dists
        ocfg = offmap_cfg or offmap.OffMapConfig(captures=width,
                                                 heading_noise_deg=base.cfg.heading_noise_deg)
        jxy, bld, gh, dcfg = _map_inputs(version)
        caps = offmap.simulate_captures(ga, gh, routes.nodes, routes.length, ocfg, s, jxy, bld,
                                        dcfg)
        est = caps.estimates(ObservationModel.symmetric(q), s)
        return (caps.nearest_node, caps.length, est, caps.signs, caps.heading_change, caps,
                caps.distance)

    test_obs = observe(test, seed)
    tune_obs = observe(tune, tune_seed)
    ecfg = base.cfg
    if off_location:
        # calibrated on the TUNING captures: how often the traveller passes 0/1/2 nodes, and
        # the confusion between a capture's estimate and its nearest location's map BSD
        adv = offmap.advance_probabilities(tune_obs[5])
        ecfg = replace(ecfg, advance=adv, motion_floor=ecfg.off_motion_floor,
                       localise_radius_m=off_radius_m)
        info["correct_radius_m"] = off_radius_m
        info["advance"] = adv
        tn, tl, te = tune_obs[0], tune_obs[1], tune_obs[2]
        ok = tn >= 0
        model = calibrate(ga.bsd[tn[ok]], te[ok], source="off-location tuning captures "
                          f"(estimate vs nearest location's map BSD, q={q})")
        info["model"] = model.to_dict()
        info["capture_bsd_equals_nearest_node"] = round(float(np.mean(
            test_obs[5].true_bsd[test_obs[0] >= 0] == ga.bsd[test_obs[0][test_obs[0] >= 0]])), 4)
    ctx = ExtendedContext(ga, model, ecfg, version=version)
    ctx_on = ExtendedContext(ga, model, replace(ecfg, advance=(0.0, 1.0, 0.0)), version=version)
    ctx_on._tables = ctx._tables  # share the route tables
    results = []
    nodes, lengths, est, signs, heads, caps, dists = test_obs
    turns = signs != 0

    def xy_of(c):
        return None if c is None else np.stack([c.x, c.y], axis=-1)

    rad = off_radius_m if off_location else 0.0
    for crit in ("paper", "untied"):
        results.append(_paper_run(version, index, nodes, lengths, est, turns, q, crit, ga,
                                  xy_of(caps), rad))
    # the independent prototype's rule: node posterior > 0.95, ll+signed (no tuning)
    proto = ExtendedContext(ga, model, replace(ecfg, advance=(0.0, 1.0, 0.0),
                                               db_posterior_by="node", db_threshold=0.95),
                            version=version)
    proto._tables = ctx._tables
    if "ll+signed" in methods:
        run = run_routes("ll+signed", proto, nodes, lengths, est, signs, heads, xy_of(caps), rad,
                         show_progress=show_progress, dists=dists)
        mm = run_metrics(run, lengths)
        mm["method"] = "ll+signed (node>0.95)"
        mm["threshold"] = 0.95
        results.append(mm)
    thresholds = {}
    for m in methods:
        spec = check_method(m)
        c = ctx if spec["kind"] == "hmm" else ctx_on
        run = run_routes(m, c, nodes, lengths, est, signs, heads, xy_of(caps), rad,
                         show_progress=show_progress, dists=dists)
        entry: dict[str, Any] = {}
        if spec.get("rule") != "consistency":
            tn, tl, te, ts, th, tcaps, tdist = tune_obs
            trun = run_routes(m, c, tn, tl, te, ts, th, xy_of(tcaps), rad,
                              show_progress=show_progress, dists=tdist)
            ch = choose_threshold(trun, tl, max_false_pct=max_false_pct)
            thresholds[m] = ch
            run = with_threshold(run, ch["threshold"])
            entry["threshold"] = ch["threshold"]
            fixed = with_threshold(run, 0.95)
            mf = metrics(fixed.first, fixed.correct, fixed.top1_last5, lengths)
            entry["at_0.95"] = {"within": mf["within"], "false": mf["false"]}
        mm = run_metrics(run, lengths)
        mm.update(entry)
        results.append(mm)
    if off_location:
        # reference: the same test routes' first M nodes captured ON the locations, same
        # correctness radius, thresholds chosen the same way (on-location tuning routes)
        on_t, on_u = observe(test, seed, on=True), observe(tune, tune_seed, on=True)
        on_ctx = ExtendedContext(ga, base_model, replace(base.cfg, localise_radius_m=off_radius_m),
                                 version=version)
        on_ctx._tables = ctx._tables
        nodes, lengths, est, signs, heads, _, dists = on_t
        xy = ga.loc_xy[ga.node_loc[np.clip(nodes, 0, None)]]
        txy = ga.loc_xy[ga.node_loc[np.clip(on_u[0], 0, None)]]
        r = _paper_run(version, index, nodes, lengths, est, signs != 0, q, "paper", ga, xy,
                       off_radius_m)
        r["method"] = "ON-LOC bsd+turns (paper)"
        results.append(r)
        for m in [x for x in methods if x in ("hmm", "hmm+heading", "hmm+odometry", "hmm+edge")]:
            run = run_routes(m, on_ctx, nodes, lengths, est, signs, heads, xy, off_radius_m,
                             show_progress=show_progress, dists=dists)
            trun = run_routes(m, on_ctx, *on_u[:5], txy, off_radius_m,
                              show_progress=show_progress, dists=on_u[6])
            ch = choose_threshold(trun, on_u[1], max_false_pct=max_false_pct)
            run = with_threshold(run, ch["threshold"])
            mm = run_metrics(run, lengths)
            mm.update(method=f"ON-LOC {m}", threshold=ch["threshold"])
            results.append(mm)
    info["thresholds"] = thresholds
    info["seconds"] = round(time.perf_counter() - t0, 1)
    return {"info": info, "results": results}


_map_cache: dict[str, Any] = {}


def _map_inputs(version: Any) -> Any:
    from . import offmap

    key = str(version.path)
    if key not in _map_cache:
        _map_cache[key] = offmap.load_map_inputs(version)
    return _map_cache[key]


def render_compare(res: dict[str, Any]) -> str:
    """A readable side-by-side table of :func:`compare`'s result."""
    i = res["info"]
    lines = [(f"{i.get('city')} {i.get('version')}  q={i['q']}  routes={i['routes']} "
              f"(seed {i['seed']}; thresholds on {i['tune_routes']} routes, seed "
              f"{i['tune_seed']})  off_location={i['off_location']}"),
             "method                 " + " ".join(f"<={L:>2}" for L in BOUNDS)
             + "  false  never  top1@10 top1@20 top1@40  thr"]
    for r in res["results"]:
        w = r["within"]
        t = r.get("top1_last5", {})
        lines.append(f"{r['method']:<22} " + " ".join(f"{w[str(L)]:5.1f}" for L in BOUNDS)
                     + f"  {r['false']:5.1f}  {r['never']:5.1f}  "
                     + " ".join(f"{t.get(str(n), float('nan')):6.1f}" for n in (10, 20, 40))
                     + f"  {r.get('threshold', '')}")
    lines.append("Map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)
