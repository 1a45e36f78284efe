"""Localisation that holds up on real classifier errors: calibrated observation models,
motion assumptions apart from the simulator's, a threshold chosen on other routes, error bars.

One evaluation (``evaluate_area``) runs, on the same test captures:

- the paper's ``bsd+turns`` (its consistency criterion, observed turn flags);
- forward filters over directed nodes on the fast engine
  (``bsdpipe.localise.beyond.fastcalibrated``: ``fastfilter.FastFilter`` with the error
  model's emission, pruning ``RobustConfig.prune_mass`` per step; the dense
  ``bsdpipe.localise.beyond.calibrated`` filters are its test reference): ``hmm+heading``
  (heading-change likelihood) and, where the graph
  has positions, ``hmm+odometry`` (plus travelled distance) and ``hmm+odometry+compass``
  (plus a compass bearing per capture), each with three observation models:

  ``assumed``    every bit right with probability ``--q``, independent (no calibration);
  ``confusion``  per-bit-type confusion fitted on calibration data, tempered;
  ``markov``     the confusion plus a 2-state Markov chain of errors per bit type, tempered
                 (``bsdpipe.localise.beyond.calibration``);
  ``chain``      the confusion (first capture) plus a 2-state Markov chain of errors per bit
                 (F, B, L, R) given the true bit at this capture and the previous one and the
                 previous error (``calibration.BitChainErrors``: a hypothesis's previous
                 location gives its previous true bits, so its previous error is known), tempered.

Data use (nothing is fitted on the reported routes):

1. calibration data (``RobustConfig.calibration``): ``tuning-routes`` (default): the tuning
   routes' captures, (true, estimated) BSDs for the confusion and consecutive captures for the
   Markov chain: the same kind of locations the reported routes visit. ``off-routes``: the
   nodes NOT on the reported routes and the graph's edges between them (an estimates table:
   one estimate per node; with simulated estimates, their own independent flips);
2. tuning routes: other routes (drawn with another seed; for a published route set, drawn on
   the same graph, or the other folds). On them, in order: the temperature (grid
   ``RobustConfig.temperatures``, on the first ``n_temp`` tuning routes: the value whose
   confidence localises the most routes correctly within ``at`` under the threshold rule,
   ties by the binary log loss), the confidence recalibration (a logistic map of the posterior
   mass, fitted over every tuning step) and the localisation threshold
   (``bsdpipe.localise.beyond.confidence.choose_threshold``);
   With ``RobustConfig.odometry_sigmas`` the filter's odometry sigma is chosen first, on the
   same routes with the untempered model, by the temperature's rule
   (``bsdpipe.evaluate.robust_tuning.choose_sigma``), then, with ``heading_sigmas`` /
   ``advances``, the heading sigma and the advance probabilities the same way (``choose_motion``);
3. reported routes: everything is measured once, with 95 % Wilson intervals.

Estimates: simulated independent flips at ``q`` on drawn routes; a per-node table on a map's
graph (e.g. a classifier's estimates of rendered views of every node) on drawn routes, each
capture taking its node's estimate (the tuning routes share nodes, and so estimates, with the
reported ones; ``off-routes`` calibrates on the nodes no reported route passes); or a table on
a capture graph's published routes (below).

For a published route set (``test_routes``) the routes are split into ``folds`` by position
(route i in fold i mod folds); each fold is reported with everything fitted on the other
folds' routes (whose nodes may also lie on the reported fold's routes: the per-node
estimates of a table are shared; only a few rates, one temperature and one threshold are
fitted) and the folds' routes are pooled (every route reported exactly once). With ``tune = "area"`` (leave
one area out) the tuning routes are drawn on ANOTHER area's capture graph (``tune_city``) with
its estimates table of the same name, and everything above (calibration data, temperature,
recalibration, threshold) is fitted there (``robust_splits.area_split``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from bsdpipe.core.defaults import Q, check_accuracy
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.stats import pct_ci
from bsdpipe.evaluate.robust_methods import (  # noqa: F401
    DEFAULT_MODELS,
    FILTER_METHODS,
    MODELS,
    filter_spec,
)
from bsdpipe.evaluate.robust_splits import (  # noqa: F401
    Split,
    area_split,
    simulated_splits,
    subset,
    table_splits,
)
from bsdpipe.evaluate.robust_tuning import (
    choose_motion,
    choose_temperature,
    make_filter,
    motion_rule,
    tune_score,
)
from bsdpipe.evaluate.robust_tuning import run as run_tuned
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import confidence as conf_mod
from bsdpipe.localise.beyond import errormix
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.fastcalibrated import PRUNE_MASS, correct_locations
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays

log = logging.getLogger(__name__)

CALIBRATIONS = ("tuning-routes", "off-routes")
BOUNDS = conf_mod.BOUNDS
from bsdpipe.core.credit import OSM_CREDIT  # noqa: E402,F401

OFF_RADIUS_M = 15.0  # off-location: a capture's position along the road is uncertain by ~1 node


@dataclass(frozen=True)
class RobustConfig:
    motion: str = "standard"  # bsdpipe.motion preset pair
    q: float = Q  # simulated accuracy (no estimates table); the "assumed" model's q
    max_false_pct: float = 1.0  # threshold rule bound on the tuning routes
    false_z: float = 1.0  # ... met with one-sided confidence (Wilson upper bound at z)
    at: int = 20  # threshold rule: most correct within this many captures
    temperatures: tuple[float, ...] = (0.7, 1.0, 1.4, 2.0)
    calibration: str = "tuning-routes"  # or "off-routes" (see the module docstring)
    radius_m: float | None = None  # correctness = confidence radius (None: 0 on the map's
    # locations (the location itself), OFF_RADIUS_M for off-location captures)
    capture: str = "on"  # "on" the map's locations, or "off" them (bsdpipe.offmap)
    width: int = 40  # captures per route
    n_routes: int = 150
    n_tune: int = 300
    seed: int = 0
    folds: int = 2  # published route sets: cross-fitting folds
    methods: tuple[str, ...] = ("hmm+heading", "hmm+odometry")
    models: tuple[str, ...] = DEFAULT_MODELS
    smoothing: float = 1.0
    n_temp: int = 300  # tuning routes the temperature is fitted on (the first n)
    tune: str = "drawn"  # published route sets: "drawn" tuning routes, or "folds"
    # the odometry sigma the filter assumes (metres): () keeps the motion preset's; a grid is
    # chosen on the first n_temp tuning routes (robust_tuning.choose_sigma), before the temperature
    odometry_sigmas: tuple[float, ...] = ()
    # heading sigma (deg) / advance probabilities grids, chosen after it (choose_motion)
    heading_sigmas: tuple[float, ...] = ()
    advances: tuple[tuple[float, float, float], ...] = ()
    odometry_floors: tuple[float, ...] = ()  # odometry likelihood floor grid (choose_motion)
    prune_mass: float = PRUNE_MASS  # the fast engine: posterior mass pruning may drop per step
    # the temperature grid widened by factors of sqrt 2 while its best value lies at an edge
    widen_temperatures: bool = False
    tune_city: str | None = None  # tune = "area": the other area (a capture graph's city)
    mixture_classes: int = 3  # the "mixture" model: classes of routes (errormix.fit_mixture)

    def __post_init__(self) -> None:
        mot.preset_pair(self.motion)
        for m in self.methods:
            filter_spec(m)
        badm = [m for m in self.models if m not in MODELS]
        if badm:
            raise ConfigError(f"robust: unknown observation model(s) {badm}; choose from "
                              f"{list(MODELS)}.")
        check_accuracy(self.q, "robust: q")
        if not 0 <= self.max_false_pct <= 100:
            raise ConfigError(f"robust: max_false_pct is a percentage, got {self.max_false_pct}.")
        if self.n_routes < 1 or self.n_tune < 1 or self.width < 2 or self.folds < 2:
            raise ConfigError("robust: need n_routes >= 1, n_tune >= 1, width >= 2, folds >= 2.")
        if self.tune not in ("drawn", "folds", "area"):
            raise ConfigError(f"robust: tune {self.tune!r} unknown; choose 'drawn' (tuning "
                              "routes drawn on the graph), 'folds' (cross-fitting) or 'area' "
                              "(routes drawn on another area's graph).")
        if (self.tune == "area") != bool(self.tune_city):
            raise ConfigError("robust: tuning on another area needs both tune = 'area' and "
                              "tune_city (the area whose drawn routes everything is fitted "
                              "on).")
        if self.calibration not in CALIBRATIONS:
            raise ConfigError(f"robust: calibration {self.calibration!r} unknown; choose from "
                              f"{list(CALIBRATIONS)}.")
        if self.capture not in ("on", "off"):
            raise ConfigError(f"robust: capture {self.capture!r} unknown; choose 'on' (the "
                              "map's locations) or 'off' (between them).")
        if self.radius_m is not None and self.radius_m < 0:
            raise ConfigError(f"robust: radius_m must be >= 0, got {self.radius_m}.")
        if self.capture == "off" and any(filter_spec(m).get("compass") for m in self.methods):
            raise ConfigError("robust: off-location captures carry no compass readings; "
                              "drop the compass method or capture on them (experiment.world.captures: on).")
        if not self.temperatures or min(self.temperatures) <= 0:
            raise ConfigError(f"robust: temperatures must be > 0, got {self.temperatures}.")
        if self.odometry_sigmas and min(self.odometry_sigmas) <= 0:
            raise ConfigError(f"robust: odometry sigmas must be > 0 metres, got "
                              f"{self.odometry_sigmas}.")
        if self.heading_sigmas and min(self.heading_sigmas) <= 0:
            raise ConfigError(f"robust: heading sigmas must be > 0 deg, got {self.heading_sigmas}.")
        for a in self.advances:
            mot.FilterMotion(advance=a)
        if not 0 <= self.prune_mass < 1:
            raise ConfigError(f"robust: prune_mass must be in [0, 1), got {self.prune_mass}.")
        if not (isinstance(self.mixture_classes, int) and self.mixture_classes >= 1):
            raise ConfigError(f"robust: mixture_classes must be an integer >= 1, got "
                              f"{self.mixture_classes!r}.")
        if "mixture" in self.models and any(filter_spec(m)["state"] == "edge"
                                            for m in self.methods):
            raise ConfigError("robust: the mixture error model runs on the filters over "
                              "nodes; drop hmm+edge / hmm+field or the mixture model.")
        if self.odometry_floors and not all(0 <= f < 1 for f in self.odometry_floors):
            raise ConfigError(f"robust: odometry floors must be in [0, 1), got "
                              f"{self.odometry_floors}.")


def fit_models(split: Split, cfg: RobustConfig, q: float, truth: str = "node"
               ) -> dict[str, Any]:
    """The observation models ``cfg.models`` fitted on the split's calibration data (an
    ``ErrorModel`` each; the mixture an ``errormix.ErrorMixture``)."""
    out: dict[str, Any] = {}
    if "assumed" in cfg.models:
        out["assumed"] = cal.symmetric_model(q)
    if {"confusion", "markov", "chain"} & set(cfg.models):
        t, e, pairs, desc = split.calibration_data(cfg.calibration, truth)
        conf = cal.fit_confusion(t, e, cfg.smoothing, desc)
        if "confusion" in cfg.models:
            out["confusion"] = cal.ErrorModel(conf, source=desc)
        if "markov" in cfg.models:
            out["markov"] = cal.ErrorModel(conf, cal.fit_markov(pairs, cfg.smoothing),
                                           source=desc)
        if "chain" in cfg.models:
            out["chain"] = cal.ErrorModel(conf, cal.fit_bit_chain(pairs, cfg.smoothing),
                                          source=desc)
    if "mixture" in cfg.models:
        if cfg.calibration != "tuning-routes":
            raise ConfigError("robust: the mixture error model is fitted on whole tuning "
                              "routes; use assumptions.calibration = 'tuning-routes'.")
        true = split.tune_true
        if truth == "capture" and split.tune.true_bsd is not None:
            true = split.tune.true_bsd
        out["mixture"] = errormix.fit_mixture(true, split.tune_est, split.tune.length,
                                              cfg.mixture_classes, cfg.smoothing,
                                              "tuning routes")
    return out


def _run_split(ga: GraphArrays, split: Split, cfg: RobustConfig, fm: mot.FilterMotion,
               q: float, show_progress: bool, field_bsd: np.ndarray | None = None
               ) -> dict[str, Any]:
    """Every (method, model) on one split: temperature + threshold on tuning, then test."""
    out: dict[str, Any] = {"models": {}, "runs": {}}
    gt = split.tune_ga if split.tune_ga is not None else ga  # the tuning routes' graph
    sub = subset(split.tune, np.arange(min(cfg.n_temp, split.tune.nodes.shape[0])))
    sub_est = split.tune_est[:sub.nodes.shape[0]]
    for meth in cfg.methods:
        spec = filter_spec(meth)
        if spec["odometry"]:
            mot.check_odometry(ga, meth)
        models = fit_models(split, cfg, q, "capture" if spec.get("field") else "node")
        for mname, model in models.items():
            key = f"{meth}/{mname}"
            mc = choose_motion(gt, cfg, fm, spec, model, sub, sub_est, key, split.name,
                               show_progress, field_bsd)
            motion = (mc["odometry_sigma_m"], mc["heading_sigma_deg"], mc["advance"],
                      mc["odometry_floor"])
            ft = make_filter(gt, cfg, fm, spec, model, field_bsd, *motion)
            ff = ft if gt is ga else make_filter(ga, cfg, fm, spec, model, field_bsd, *motion)
            temps = (1.0,) if mname == "assumed" else cfg.temperatures

            def score(t, key=key, ft=ft, model=model, spec=spec):
                return tune_score(gt, cfg, ft, model.tempered(t), sub, sub_est,
                                  spec["odometry"], f"{key} T={t:g} tune ({split.name})",
                                  show_progress)

            best_t, tries = choose_temperature(score, temps, cfg.widen_temperatures)
            m = model.tempered(best_t)
            tr = run_tuned(ft, m, split.tune, split.tune_est, spec["odometry"],
                            f"{key} tune ({split.name})", show_progress)
            tok = correct_locations(gt, tr.location, split.tune, cfg.radius_m)
            ab = conf_mod.fit_recalibration(tr.conf, tok, split.tune.length)
            ch = conf_mod.choose_threshold(conf_mod.recalibrate(tr.conf, ab), tok,
                                           split.tune.length, cfg.max_false_pct, cfg.at,
                                           z=cfg.false_z)
            te = run_tuned(ff, m, split.test, split.test_est, spec["odometry"],
                            f"{key} test ({split.name})", show_progress)
            ok = correct_locations(ga, te.location, split.test, cfg.radius_m)
            out["models"][key] = m.to_dict()
            out["runs"][key] = {"method": meth, "model": mname, "temperature": best_t,
                                "temperature_fit": tries, **mc, "threshold": ch["threshold"],
                                "recalibration": [round(ab[0], 4), round(ab[1], 4)],
                                "threshold_met_on_tuning": ch["met"],
                                "tuning_at_threshold": next(r for r in ch["table"]
                                                            if r["threshold"] == ch["threshold"]),
                                "raw_conf": te.conf,
                                "conf": conf_mod.recalibrate(te.conf, ab),
                                "correct_loc": ok, "resets": te.resets,
                                "seconds": round(te.seconds, 2)}
    return out


def outcome(first: np.ndarray, correct: np.ndarray, bounds: Sequence[int] = BOUNDS
            ) -> dict[str, Any]:
    """% within L / false / never with 95 % Wilson intervals (per route)."""
    f = np.asarray(first)
    ok = np.asarray(correct, dtype=bool)
    loc = f > 0
    return {"within": {str(L): pct_ci(loc & (f <= L) & ok) for L in bounds},
            "false": pct_ci(loc & ~ok), "never": pct_ci(~loc), "routes": int(f.size)}


# ---------------------------------------------------------------------------------------
# the paper's method on the same captures
# ---------------------------------------------------------------------------------------
def paper_method(version: Any, caps: mot.Captures, est: np.ndarray, q: float,
                 criterion: str = "paper", radius_m: float = 0.0,
                 ga: GraphArrays | None = None) -> dict[str, np.ndarray]:
    """``bsd+turns`` (the paper's method, its criterion) on the captures: (R,) first and
    correct (its best route ends at the capture's location, or within ``radius_m`` of the
    capture)."""
    from bsdpipe.evaluate.inputs import Setting, TestRoutes
    from bsdpipe.evaluate.paper import run_method
    from bsdpipe.localise import Criterion, version_search

    index = load_graph_arrays(version)
    routes = TestRoutes(np.arange(caps.nodes.shape[0], dtype=np.int64),
                        caps.nodes.astype(np.int32), caps.length.astype(np.int32),
                        source="robust")
    setting = Setting(f"q={q:.2f}", est, q, q, q)
    crit = Criterion.parse(criterion)
    run = run_method(index, version_search(version, index), routes, caps.turns, setting,
                     "bsd+turns", [crit], 10, False, None)
    first, correct = run.first[crit.name], run.correct[crit.name]
    if radius_m > 0:
        ok = correct_locations(ga, run.steps["end_loc"], caps, radius_m)
        correct = (first > 0) & ok[np.arange(first.size), np.clip(first - 1, 0, None)]
    return {"first": first, "correct": correct, "seconds": run.seconds}


# ---------------------------------------------------------------------------------------
# areas: simulated estimates on drawn routes, or an estimates table on published routes
# ---------------------------------------------------------------------------------------
def _graph(version: Any) -> GraphArrays:
    return load_graph_arrays(version)


# ---------------------------------------------------------------------------------------
# the whole evaluation
# ---------------------------------------------------------------------------------------
def evaluate_area(version: Any, cfg: RobustConfig | None = None, estimates: str | None = None,
                  test_routes: Any = None, show_progress: bool = True,
                  tune_version: Any = None) -> dict[str, Any]:
    """See the module docstring. ``estimates``: a table name in the version's estimates/
    (then ``test_routes``, a route table or file, is required); otherwise estimates are
    simulated at ``cfg.q`` on drawn routes. ``tune_version`` (with ``cfg.tune = "area"``):
    another area's capture graph with an estimates table of the same name, on whose drawn
    routes everything is fitted (leave one area out)."""
    from bsdpipe.evaluate.inputs import load_estimates, read_test_routes, validate_test_routes

    cfg = cfg or RobustConfig()
    t0 = time.perf_counter()
    ga = _graph(version)
    sim, fm = mot.preset_pair(cfg.motion)
    names = [m for m in cfg.methods if not filter_spec(m)["odometry"]
               or (ga.loc_xy is not None and np.isfinite(ga.loc_xy).all())]
    if len(names) < len(cfg.methods):
        log.warning("graph has no location positions: odometry methods skipped")
    radius = cfg.radius_m if cfg.radius_m is not None else (
        OFF_RADIUS_M if cfg.capture == "off" else 0.0)
    cfg = _replace(cfg, methods=tuple(names), radius_m=float(radius))
    field_bsd = None
    if any(filter_spec(m).get("field") for m in cfg.methods):
        from bsdpipe.stages.bsdfield import load_field

        field_bsd = load_field(version, ga, fm.edge_config().bin_m)
    if estimates is not None and test_routes is None and not _capture_graph(version):
        # a map's graph with a per-node table (e.g. a classifier on rendered views of every
        # node): routes drawn and captured as in the simulated case, the table's estimates
        if cfg.capture == "off":
            raise InputError("experiment.world.captures: off simulates captures between the map's "
                             "locations; an estimates table holds one estimate per node.")
        est_by_node = load_estimates(version, estimates, ga).astype(np.int64)
        splits = simulated_splits(version, ga, cfg, est_by_node, estimates)
        q_assumed = cfg.q
    elif estimates is not None:
        if cfg.capture == "off":
            raise InputError("experiment.world.captures: off simulates captures between the map's "
                             "locations; an estimates table belongs to its published routes' "
                             "nodes.")
        # published routes of a capture graph: every capture IS a node and consecutive
        # captures are joined by an edge (that is what the edge table says), so the filter
        # advances exactly one node per capture; its noise assumptions stay its own
        fm = replace(fm, advance=(0.0, 1.0, 0.0), name=f"{fm.name}, one node per capture")
        sim = replace(sim, advance=(0.0, 1.0, 0.0), name=f"{sim.name}, the published routes")
        if test_routes is None:
            raise InputError("experiment.world.estimates: give the published test routes "
                             "(experiment.routes.published) the estimates are to be evaluated "
                             "on.")
        index = ga
        routes = (validate_test_routes(test_routes, index, cfg.width)
                  if hasattr(test_routes, "columns") else
                  read_test_routes(test_routes, index, cfg.width))
        est_by_node = load_estimates(version, estimates, index).astype(np.int64)
        if cfg.tune == "area":
            if tune_version is None or not _capture_graph(tune_version):
                raise InputError("tuning on another area: give that area's capture graph "
                                 "(routes.tune_city) with an estimates table of the same "
                                 "name.")
            tga = _graph(tune_version)
            splits = [area_split(ga, cfg, est_by_node, routes, estimates, tga,
                                 load_estimates(tune_version, estimates, tga).astype(np.int64),
                                 tune_version.path.parent.name)]
        else:
            splits = table_splits(version, ga, cfg, est_by_node, routes, estimates)
        q_assumed = cfg.q
    else:
        if test_routes is not None:
            raise InputError("experiment.routes.published needs experiment.world.estimates (a "
                             "table of real estimates); without one, routes are drawn and "
                             "estimates simulated at experiment.world.q.")
        splits = simulated_splits(version, ga, cfg)
        q_assumed = cfg.q
    results = [_run_split(ga, s, cfg, fm, q_assumed, show_progress, field_bsd)
               for s in splits]
    # pool the reported routes of every split
    n_total = sum(s.test.nodes.shape[0] for s in splits)
    width = splits[0].test.nodes.shape[1]
    order = (np.concatenate([s.info["route_index"] for s in splits]) if "route_index" in
             splits[0].info else np.arange(n_total))
    caps = _pool([s.test for s in splits], order)
    est = np.zeros((n_total, width), np.uint8)
    est[order] = np.concatenate([s.test_est for s in splits])
    methods_out = []
    curves: dict[str, Any] = {}
    per_route: dict[str, Any] = {}
    for key in results[0]["runs"]:
        conf = np.zeros((n_total, width))
        ok = np.zeros((n_total, width), bool)
        first = np.zeros(n_total, np.int32)
        corr = np.zeros(n_total, bool)
        fold_info = []
        start = 0
        for s, res in zip(splits, results):
            rr = res["runs"][key]
            rows = order[start:start + s.test.nodes.shape[0]]
            start += rows.size
            conf[rows], ok[rows] = rr["conf"], rr["correct_loc"]
            f, c = conf_mod.first_localised(rr["conf"], rr["correct_loc"], s.test.length,
                                            rr["threshold"])
            first[rows], corr[rows] = f, c
            fold_info.append({k: rr[k] for k in ("temperature", "odometry_sigma_m",
                                                 "odometry_sigma_fit", "heading_sigma_deg",
                                                 "heading_sigma_fit", "advance", "advance_fit",
                                                 "odometry_floor", "odometry_floor_fit",
                                                 "threshold", "recalibration",
                                                 "threshold_met_on_tuning",
                                                 "tuning_at_threshold", "temperature_fit",
                                                 "resets", "seconds")})
        raw = np.zeros((n_total, width))
        start = 0
        for s, res in zip(splits, results):
            rows = order[start:start + s.test.nodes.shape[0]]
            start += rows.size
            raw[rows] = res["runs"][key]["raw_conf"]
        rel = conf_mod.reliability(conf, ok, caps.length)
        rel_raw = conf_mod.reliability(raw, ok, caps.length)
        oc = outcome(first, corr)
        rr0 = results[0]["runs"][key]
        methods_out.append({"method": rr0["method"], "model": rr0["model"], "label": key,
                            **oc, "ece": rel["ece"], "log_loss": rel["log_loss"],
                            "ece_raw": rel_raw["ece"], "reliability": rel,
                            "reliability_raw": rel_raw, "folds": fold_info})
        curves[key] = rel
        curves[key + " (raw)"] = rel_raw
        per_route[key] = {"first": first, "correct": corr}
    pm = paper_method(version, caps, est, q_assumed, radius_m=cfg.radius_m, ga=ga)
    paper = {"method": "bsd+turns", "model": "paper criterion", "label": "bsd+turns (paper)",
             **outcome(pm["first"], pm["correct"]), "seconds": round(pm["seconds"], 2)}
    per_route["bsd+turns (paper)"] = {"first": pm["first"], "correct": pm["correct"]}
    man = version.manifest()
    summary = {
        "city": man.get("city") or version.path.parent.name, "version": version.name,
        "estimates": estimates, "routes": int(n_total), "captures_per_route": int(width),
        "config": jsonable(asdict(cfg)),
        "motion": {"simulator": sim.to_dict(), "filter": fm.to_dict()},
        "graph": {"nodes": ga.n_nodes, "edges": ga.n_edges,
                  "turn_threshold_deg": ga.turn_threshold_deg,
                  "turn_rule": (man.get("stages", {}).get("graph") or {}).get("turn_rule")},
        "splits": [s.info | {"route_index": None} for s in splits],
        "models": {s.name: r["models"] for s, r in zip(splits, results)},
        "threshold_rule": (f"on the tuning routes: the threshold on a grid (0.5 .. 0.9999) "
                           f"with the most routes correctly localised within {cfg.at} among "
                           f"those whose false rate is <= {cfg.max_false_pct:g} % with one-sided"
                           f" confidence (Wilson upper bound, z = {cfg.false_z:g}; ties: the "
                           "higher)"),
        "temperature_rule": ("on the first "
                             f"{cfg.n_temp} tuning routes: the temperature in "
                             f"{list(cfg.temperatures)} whose (recalibrated) confidence, under "
                             "the threshold rule, localises the most routes correctly within "
                             f"{cfg.at} (ties: the lower binary log loss of the confidence)"),
        "odometry_sigma_rule": (None if not cfg.odometry_sigmas else
                                f"before the temperature, on the same first {cfg.n_temp} tuning "
                                f"routes with the untempered model: the filter's odometry "
                                f"sigma in {sorted(cfg.odometry_sigmas)} m by the temperature's "
                                "rule (ties: the lower log loss, then the larger sigma); "
                                "methods with odometry only"),
        "motion_rule": motion_rule(cfg),
        "correct": ("the best location is the capture's location" if cfg.radius_m <= 0 else
                    f"the best location lies within {cfg.radius_m:g} m of the capture"),
        "confidence": (f"posterior mass within {cfg.radius_m:g} m of the best location"
                       + (" (the best location itself)" if cfg.radius_m <= 0 else "")
                       + ", recalibrated on the tuning routes: P(correct) = sigmoid(a logit(mass)"
                         " + b), (a, b) by maximum likelihood over every tuning step (a "
                         "monotone map; raw-mass ECE reported beside)"),
        "results": [paper] + methods_out,
        "seconds": round(time.perf_counter() - t0, 1),
        "attribution": OSM_CREDIT if (man.get("kind") != "capture-graph") else None,
    }
    summary["_per_route"] = per_route
    summary["_curves"] = curves
    return summary


def _capture_graph(version: Any) -> bool:
    """Whether the version is an imported capture graph (its nodes are the captures)."""
    return version.manifest().get("kind") == "capture-graph"


def _pool(caps: list[mot.Captures], order: np.ndarray) -> mot.Captures:
    def cat(name):
        a = np.concatenate([getattr(c, name) for c in caps])
        out = np.empty_like(a)
        out[order] = a
        return out

    return mot.Captures(*(None if getattr(caps[0], n) is None else cat(n)
                          for n in mot.Captures.FIELDS))


def _replace(cfg: RobustConfig, **kw: Any) -> RobustConfig:
    from dataclasses import replace

    return replace(cfg, **kw)


def jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x
