"""The extended localisation methods as functions an evaluation loop can call.

Methods (``EXTENDED_METHODS``):

- ``ll+signed``: route-database search, routes scored by log-likelihood under the observation
  model (``bsdpipe.localise.beyond.likelihood``), exact signed-turn filter (left / straight / right).
  Posterior rule: every candidate route of the query's length weighted by exp(-cost) (= the
  paper's q^(4n-H) (1-q)^H for a symmetric q); localised when the posterior of the best end
  location >= ``db_threshold`` and no route at the lowest cost ends at another location.
- ``ll+turns``: the same with the paper's binary turn pattern (isolates the signed-turn gain).
- ``hmm``: forward filter over directed nodes (``bsdpipe.localise.beyond.hmm``), signed turns as a hard filter;
  localised when the posterior mass within ``localise_radius_m`` of the best location >=
  ``hmm_threshold``.
- ``hmm+heading``: the forward filter with the soft heading-change likelihood (observed heading
  change with noise ``heading_noise_deg``; model sigma ``heading_sigma_deg``).
- ``hmm+odometry``: ``hmm+heading`` plus the likelihood of the travelled distance since the
  previous capture (odometry, noise ``odometry_noise_m``) given the move's length (sigma
  ``distance_sigma_m``): it tells the filter how many nodes it passed.
- ``hmm+edge``: forward filter whose state is the position along a directed edge at
  sub-node resolution (``bsdpipe.localise.beyond.hmm.EdgeFilter``: bins of ``edge_bin_m``), moved by each
  capture's odometry distance (Gaussian, ``edge_sigma_m``), soft heading-change likelihood,
  descriptor scored against the node nearest to the sub-position; same posterior rule.
- ``hmm+field``: ``hmm+edge`` scoring each sub-position against the map's BSD computed at
  that position (``bsdpipe.stages.bsdfield``, stored once per version) instead of the nearest
  node's.
- ``hmm+viterbi``: the forward filter's Viterbi path with the paper's consistency criterion
  (5 successive best paths overlapping >= 80%), a step counting only when the best path beats
  every path ending at another location by ``viterbi_margin`` nats (a tied best never counts:
  with ties allowed the criterion fires on one of several tied paths, the evaluation's finding).

A method maps one observed sequence to a :class:`bsdpipe.localise.beyond.hmm.Trace` (per step: best node,
location, confidence, localised, best path). ``run_routes`` runs a method over a batch of
test routes and returns (N, W) arrays in the shape of ``bsdpipe.evaluate``'s per-step
arrays; ``metrics`` computes the evaluation's numbers (within L, false, top-1 per length)
with the same definitions (DESIGN.md).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bsdpipe.core.config import ExtendedConfig
from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.methods import EXTENDED_METHODS, method_spec
from bsdpipe.core.progress import Progress
from bsdpipe.localise.beyond.edge import EdgeFilterConfig
from bsdpipe.localise.beyond.fastedge import FastEdgeFilter
from bsdpipe.localise.beyond.fastfilter import FastFilter, fast_filter_for
from bsdpipe.localise.beyond.hmm import (
    FilterConfig,
    Observation,
    Trace,
)
from bsdpipe.localise.beyond.likelihood import RouteTable, posterior_step, warehouse_table
from bsdpipe.localise.beyond.observation import (
    ObservationModel,
    hard_decisions,
    route_heading_changes,
    route_signs,
    soft_likelihood,
    soft_terms,
    turn_class,
)
from bsdpipe.localise.criterion import NO_COMPETITOR, Criterion, path_shares
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays

log = logging.getLogger(__name__)

def check_method_inputs(name: str, ga: GraphArrays) -> None:
    """InputError when the graph cannot give what method ``name`` needs (odometry: location
    positions), instead of a run that localises nothing."""
    if method_spec(name).get("odometry") == "yes":
        from bsdpipe.localise.beyond.motion import check_odometry

        check_odometry(ga, name)


def filter_config(cfg: ExtendedConfig, motion: str, odometry: bool = False) -> FilterConfig:
    """The forward filter's settings for one motion model."""
    return FilterConfig(advance=tuple(cfg.advance), motion=motion,
                        distance_sigma_m=cfg.distance_sigma_m if odometry else 0.0,
                        heading_sigma_deg=cfg.heading_sigma_deg,
                        motion_floor=cfg.motion_floor,
                        transition=cfg.transition, localise_threshold=cfg.hmm_threshold,
                        localise_radius_m=cfg.localise_radius_m)


class ExtendedContext:
    """Everything the extended methods need for one city: graph arrays, the observation
    model, route tables (from a warehouse version, or given), forward filters (cached)."""

    def __init__(self, ga: GraphArrays, model: ObservationModel, cfg: ExtendedConfig | None = None,
                 version: Any = None, tables: dict[int, RouteTable] | None = None,
                 edge_bsd: np.ndarray | None = None):
        self.ga = ga
        #: hmm+field's BSD per sub-position (default: the version's bsdpipe.stages.bsdfield)
        self.edge_bsd = edge_bsd
        self.model = model
        self.cfg = cfg or ExtendedConfig()
        self.version = version
        self._tables = dict(tables or {})
        self._filters: dict[str, Any] = {}
        self.terms = model.terms()

    def with_model(self, model: ObservationModel, cfg: ExtendedConfig | None = None
                   ) -> ExtendedContext:
        """A context for another observation model (and config) sharing this one's route
        tables (they do not depend on the model): loaded once, used by both."""
        ctx = ExtendedContext(self.ga, model, cfg or self.cfg, version=self.version)
        ctx._tables = self._tables
        return ctx

    @classmethod
    def from_version(cls, version: Any, model: ObservationModel,
                     cfg: ExtendedConfig | None = None) -> ExtendedContext:
        ga = load_graph_arrays(version)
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

    def edge_filter(self, field: bool = False) -> FastEdgeFilter:
        """``hmm+edge``'s filter (cached): sub-node positions along directed edges; with
        ``field`` (``hmm+field``) a capture is scored against the map's BSD at the
        sub-position itself (``bsdpipe.stages.bsdfield``) instead of the nearest node's."""
        key = "edge+field" if field else "edge"
        if key not in self._filters:
            c = self.cfg
            ecfg = EdgeFilterConfig(
                bin_m=c.edge_bin_m, distance_sigma_m=c.edge_sigma_m,
                heading_sigma_deg=c.heading_sigma_deg, motion_floor=c.motion_floor,
                localise_threshold=c.hmm_threshold, localise_radius_m=c.localise_radius_m)
            bsd = None
            if field:
                bsd = self.edge_bsd
                if bsd is None:
                    if self.version is None:
                        raise InputError("hmm+field needs the map's BSD field: a warehouse "
                                         "version with a map stage (an OSM build).")
                    from bsdpipe.stages.bsdfield import load_field

                    bsd = load_field(self.version, self.ga, c.edge_bin_m)
            ef = FastEdgeFilter(self.ga, self.model, ecfg, c.prune_mass, c.viterbi_beam_nats,
                                state_codes=bsd)
            self._filters[key] = ef
        return self._filters[key]

    def forward_filter(self, motion: str, odometry: bool = False) -> FastFilter:
        key = f"{motion}+odometry" if odometry else motion
        if key not in self._filters:
            fc = filter_config(self.cfg, motion, odometry)
            self._filters[key] = fast_filter_for(self.ga, self.model, fc, self.cfg.prune_mass,
                                                 self.cfg.viterbi_beam_nats)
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
    spec = method_spec(name)
    est = np.asarray(est, dtype=np.uint8)
    if probs is not None:
        est = hard_decisions(probs)
    if signs is None and heading_changes is not None:
        signs = turn_class(heading_changes, ctx.ga.turn_threshold_deg, ctx.ga.turn_strict)
    if spec["kind"] == "db":
        return _run_db(name, ctx, est, None if signs is None else np.asarray(signs),
                       spec["motion"], probs)
    if spec.get("state") == "edge":
        ff = ctx.edge_filter(field=spec.get("field") == "yes")
    else:
        ff = ctx.forward_filter(spec["motion"], odometry=spec.get("odometry") == "yes")
    obs = make_observations(est, signs, heading_changes, probs, distances)
    tr = ff.run(obs, viterbi=False, method=name)
    margins: list[float] = []
    tr.paths = ff.viterbi_paths(obs, margins)
    if spec.get("rule") == "consistency":
        # paper's rule on the Viterbi paths; a step counts only when the best path beats every
        # path ending at another location by viterbi_margin nats (no tied best)
        crit = Criterion()
        share = path_shares(tr.paths, ctx.ga.node_location)
        good = crit.good(share, np.ones(share.size, bool), np.full(share.size, NO_COMPETITOR))
        tr.localised = crit.holds(good & (np.array(margins) >= ctx.cfg.viterbi_margin))
        tr.info["rule_score"] = streak_margin(good, np.asarray(margins, float), crit.steps)
        # the Viterbi path's end is the estimate the criterion speaks for
        ends = np.array([p[-1] for p in tr.paths], dtype=np.int32)
        tr.node = ends
        tr.location = ctx.ga.node_location[ends].astype(np.int32)
    return tr


def streak_margin(good: np.ndarray, margins: np.ndarray, steps: int) -> np.ndarray:
    """(T,) the margin a step's consistency rule can take: the smallest Viterbi margin over
    the ``steps`` steps ending there when all of them are good, -inf otherwise. The rule
    localises at a step with margin m exactly where this is >= m (``streak >= steps`` of good
    steps each beating every other ending by m nats), so one array serves every margin."""
    m = np.where(np.asarray(good, bool), np.asarray(margins, float), -np.inf)
    out = np.full(m.size, -np.inf)
    k = max(int(steps), 1)
    for j in range(k - 1, m.size):
        out[j] = m[j - k + 1:j + 1].min()
    return out


def _run_db(name: str, ctx: ExtendedContext, est: np.ndarray, signs: np.ndarray | None,
            motion: str, probs: np.ndarray | None = None) -> Trace:
    from bsdpipe.stages.routes import decode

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
            res = posterior_step(ctx.table(w), q, terms, s, ctx.ga.node_location,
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
    from bsdpipe.localise.beyond.likelihood import pack_bits, pack_query, weighted_cost
    from bsdpipe.localise.beyond.observation import WEIGHT_SCALE

    tp = pack_bits(turns != 0)
    rows = table.candidates(tp, None)
    if rows.size == 0:
        return {"found": False}
    cost = weighted_cost(tuple(wd[rows] for wd in table.words), pack_query(q),
                         ctx.terms if terms is None else terms, table.n)
    order = np.lexsort((table.path[rows], table.start[rows], cost))
    rows, cost = rows[order], cost[order]
    end = table.signed.end[rows]
    locs = ctx.ga.node_location[end]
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
    xy = ga.loc_xy[ga.node_location[np.clip(nodes, 0, None)]]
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
        heads[r, :v.size - 1] = wrap_signed_deg(route_heading_changes(ga, v) + noise[r, :v.size - 1])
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
    check_method_inputs(name, ctx.ga)
    t0 = time.perf_counter()
    n_r, width = nodes.shape
    out = {k: np.full((n_r, width), -1, np.int32) for k in ("node", "location")}
    conf = np.zeros((n_r, width))
    loc_ok = np.zeros((n_r, width), bool)
    blocked = np.zeros((n_r, width), bool)
    score = None  # the consistency rule's streak margin (streak_margin), when it has one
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
        if "rule_score" in tr.info:
            if score is None:
                score = np.full((n_r, width), -np.inf)
            score[r, :L] = tr.info["rule_score"]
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
    info: dict[str, Any] = {"resets": resets}
    if score is not None:
        info["rule_score"] = score
    return RoutesRun(name, out["node"], out["location"], conf, loc_ok, blocked, t5, tend,
                     correct_loc, first, correct, time.perf_counter() - t0, info)


def correct_locations(ga: GraphArrays, location: np.ndarray, nodes: np.ndarray,
                      true_xy: np.ndarray | None, radius_m: float) -> np.ndarray:
    """(N, W) bool: estimate == true node's location, or within radius_m of true_xy."""
    if true_xy is None:
        true_loc = np.where(nodes >= 0, ga.node_location[np.clip(nodes, 0, None)], -1)
        return (location == true_loc) & (location >= 0)
    est = ga.loc_xy[np.clip(location, 0, None)]
    with np.errstate(invalid="ignore"):
        d = np.hypot(est[..., 0] - true_xy[..., 0], est[..., 1] - true_xy[..., 1])
        return (location >= 0) & (nodes >= 0) & (d <= radius_m)


def first_correct(loc_ok: np.ndarray, correct_loc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) first localised step (1-based, 0 = never) and whether it was correct."""
    n_r = loc_ok.shape[0]
    first = np.zeros(n_r, np.int32)
    any_loc = loc_ok.any(1)
    first[any_loc] = np.argmax(loc_ok[any_loc], axis=1) + 1
    rows = np.arange(n_r)
    correct = (first > 0) & correct_loc[rows, np.clip(first - 1, 0, None)]
    return first, correct


def method_rule(method: str, info: dict[str, Any] | None = None) -> str:
    """One line: the localisation rule an extended method uses in place of the criteria."""

    c = (info or {}).get("config") or dataclasses.asdict(ExtendedConfig())
    spec = EXTENDED_METHODS[method]
    if spec["kind"] == "db":
        return (f"route-database posterior of the best end {c['db_posterior_by']} >= "
                f"{c['db_threshold']} and no route at the lowest cost ending elsewhere")
    if spec.get("rule") == "consistency":
        return (f"paper's consistency rule on the Viterbi paths, a step counting only when the "
                f"best path beats every path ending elsewhere by {c['viterbi_margin']:.3g} nats")
    return (f"forward-filter posterior mass within {c['localise_radius_m']:g} m of the best "
            f"location >= {c['hmm_threshold']}")
