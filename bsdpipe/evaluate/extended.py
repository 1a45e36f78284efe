"""The methods beyond the paper in the evaluation: run on the same test routes and settings as
the paper's (:class:`ExtendedRunner`), and a side-by-side comparison with thresholds tuned on
other routes (:func:`compare`)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from bsdpipe.core import thresholds
from bsdpipe.core.config import ExtendedConfig
from bsdpipe.core.credit import OSM_CREDIT
from bsdpipe.core.defaults import Q
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.jsonio import to_jsonable
from bsdpipe.core.methods import (
    EXTENDED_METHODS,
    method_spec,
)
from bsdpipe.evaluate.inputs import (
    Setting,
    TestRoutes,
    draw_test_routes,
    flip_uniforms,
    simulate_estimates,
)
from bsdpipe.evaluate.metrics import (
    BOUNDS,
    first_and_correct,
    routes_metrics,
    run_metrics,
)
from bsdpipe.evaluate.paper import run_method
from bsdpipe.evaluate.results import MethodRun
from bsdpipe.localise import Criterion, version_search
from bsdpipe.localise.beyond import offmap
from bsdpipe.localise.beyond.observation import ObservationModel, calibrate
from bsdpipe.localise.beyond.runner import (
    ExtendedContext,
    RoutesRun,
    correct_locations,
    first_correct,
    route_distances,
    route_motion,
    run_routes,
)
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays


class ExtendedRunner:
    """Runs the extended methods (``bsdpipe.localise.beyond.runner``) over the evaluation's test
    routes, with the same estimates as the paper's methods: per setting an observation model
    ``ObservationModel.symmetric(q_junction, q_gap)`` (the known simulated accuracy, as the
    paper's confidence uses), observed signed turns from the graph, heading changes with
    ``heading_noise_deg`` noise and odometry with ``odometry_noise_m`` noise drawn from
    ``seed`` (shared by every setting and method: common random numbers). Each method's own
    localisation rule (thresholds in ``ExtendedConfig``) stands in for every criterion."""

    def __init__(self, version: Any, seed: int = 0, cfg: Any = None):

        self.seed = int(seed)
        self.base = ExtendedContext.from_version(version, ObservationModel.symmetric(1.0), cfg)
        self._ctx: dict[tuple[float, float], Any] = {}
        self._motion: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._tune_inputs: dict[tuple, tuple] = {}  # tuning routes + their observations
        #: "setting/method" -> the threshold chosen on tuning routes (tuned_threshold)
        self.tuned: dict[str, dict[str, Any]] = {}

    @property
    def cfg(self) -> Any:
        return self.base.cfg

    def context(self, setting: Setting) -> Any:

        key = (float(setting.q_junction), float(setting.q_gap), id(setting.model))
        if key not in self._ctx:
            model = setting.model or ObservationModel.symmetric(key[0], key[1])
            self._ctx[key] = self.base.with_model(model)
        return self._ctx[key]

    def check_inputs(self, methods: Sequence[str]) -> None:
        """A method whose inputs the graph cannot give (odometry without positions) is one
        clear InputError, before any work."""
        from bsdpipe.localise.beyond.runner import check_method_inputs

        for m in methods:
            check_method_inputs(m, self.base.ga)

    def motion(self, routes: TestRoutes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signs, heading changes, distances) of the routes' moves, cached per routes."""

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

        signs, heads, dists = self.motion(routes)
        rr = run_routes(method, self.context(setting), routes.nodes, routes.length,
                        setting.est, signs, heads, dists=dists, show_progress=show_progress,
                        probs=setting.probs)
        tuned = self.tuned_threshold(method, routes, setting)
        if tuned is not None:
            rr = (with_margin(rr, tuned["margin"]) if "margin" in tuned
                  else with_threshold(rr, tuned["threshold"]))
            self.tuned[f"{setting.label}/{method}"] = tuned
        mr = method_run(rr, setting, criteria)
        # tracking: the method's own estimate at every step after its localisation step
        after = (np.arange(routes.width)[None, :] >= rr.first[:, None]) & (rr.first[:, None] > 0)
        after &= np.arange(routes.width)[None, :] < routes.length[:, None]
        mr.track_node = np.where(after, rr.node, -1).astype(np.int32)
        mr.track_loc = np.where(after, rr.location, -1).astype(np.int32)
        return mr

    def tuned_threshold(self, method: str, routes: TestRoutes, setting: Setting
                        ) -> dict[str, Any] | None:
        """The threshold of ``method``'s posterior rule on tuning routes (``ExtendedConfig
        .tune_thresholds``): as many routes as the test routes (at least ``tune_routes``), of
        their width, drawn with seed + 1000, the setting's accuracy simulated on them with their own flips and motion
        noise. The consistency rule on Viterbi paths (``hmm+viterbi``) gets its margin (nats
        the best path must beat every path ending elsewhere by, on each of the streak's steps)
        chosen the same way on ``MARGINS`` (``{"margin": ...}``). None: fixed thresholds, a
        rule with neither, or an estimates table (its estimates exist only at its nodes; its
        threshold stays the configured one)."""
        if not self.cfg.tune_thresholds or setting.source != "simulated":
            return None
        consistency = method_spec(method).get("rule") == "consistency"
        if consistency and method_spec(method).get("kind") != "hmm":
            return None
        seed = self.seed + 1000
        n = max(routes.n, self.cfg.tune_routes)
        key = (n, routes.width, seed, float(setting.q_junction), float(setting.q_gap))
        if key not in self._tune_inputs:  # one draw and simulation serves every method
            ga = self.base.ga
            tune = draw_test_routes(ga, n, routes.width, seed)
            true = ga.bsd[np.clip(tune.nodes, 0, None)]
            est = simulate_estimates(true, setting.q_junction, setting.q_gap,
                                     flip_uniforms(tune.nodes.shape, seed))
            signs, heads = route_motion(ga, tune.nodes, tune.length,
                                        self.cfg.heading_noise_deg, seed)
            dists = route_distances(ga, tune.nodes, tune.length, self.cfg.odometry_noise_m, seed)
            self._tune_inputs[key] = (tune, est, signs, heads, dists)
        tune, est, signs, heads, dists = self._tune_inputs[key]
        tr = run_routes(method, self.context(setting), tune.nodes, tune.length, est, signs,
                        heads, dists=dists)
        rule = dict(max_false_pct=self.cfg.tune_max_false_pct,
                    bound="wilson" if self.cfg.tune_z > 0 else "point", z=self.cfg.tune_z)
        if consistency:
            if "rule_score" not in tr.info:
                return None
            ch = choose_threshold(tr, tune.length, grid=MARGINS, apply=with_margin, **rule)
            key = "margin"
        else:
            ch = choose_threshold(tr, tune.length, **rule)
            key = "threshold"
        return {key: ch["threshold"], "met": ch["met"], "routes": tune.n,
                "seed": seed, "max_false_pct": self.cfg.tune_max_false_pct,
                "z": self.cfg.tune_z}

    def describe(self) -> dict[str, Any]:
        from dataclasses import asdict


        return {"methods": EXTENDED_METHODS, "config": to_jsonable(asdict(self.cfg)),
                "observation_model": ("symmetric(q_junction, q_gap) of each setting; an "
                                      "estimates table without explicit --q-junction/--q-gap: "
                                      "confusion calibrated on the nodes off the test routes"),
                "models": {f"qj={k[0]:.4g},qg={k[1]:.4g}": c.model.to_dict()
                           for k, c in self._ctx.items()},
                "tuned_thresholds": dict(self.tuned),
                "seed": self.seed}


def with_threshold(run: RoutesRun, threshold: float) -> RoutesRun:
    """The same run under another confidence threshold (posterior rules only)."""
    spec = method_spec(run.method)
    if spec.get("rule") == "consistency":
        raise ConfigError(f"method {run.method}: the consistency criterion has no threshold.")
    loc_ok = (run.confidence >= threshold) & ~run.blocked & (run.node >= 0)
    first, correct = first_correct(loc_ok, run.correct_loc)
    return replace(run, localised=loc_ok, first=first, correct=correct,
                   info={**run.info, "threshold": threshold})


def with_margin(run: RoutesRun, margin: float) -> RoutesRun:
    """The same consistency-rule run (``hmm+viterbi``) under another Viterbi margin (nats):
    localised where every step of the streak ending there beats each path ending elsewhere
    by ``margin`` (``runner.streak_margin``, kept in ``run.info["rule_score"]``)."""
    if "rule_score" not in run.info:
        raise ConfigError(f"method {run.method}: its run has no Viterbi margins to threshold.")
    loc_ok = (run.info["rule_score"] >= margin) & ~run.blocked & (run.node >= 0)
    first, correct = first_correct(loc_ok, run.correct_loc)
    return replace(run, localised=loc_ok, first=first, correct=correct,
                   info={**run.info, "viterbi_margin": margin})


THRESHOLDS = (0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.93, 0.95, 0.97, 0.98, 0.99, 0.995, 0.999)
#: the Viterbi margins (nats) tried for the consistency rule (log 3, the fixed default, among
#: them); 0: the consistency of the paths alone
MARGINS = (0.0, 0.5, 1.0986, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0)


def choose_threshold(run: RoutesRun, lengths: np.ndarray, max_false_pct: float = 1.0,
                     at: int = 20, grid: Sequence[float] = THRESHOLDS, bound: str = "point",
                     z: float = 0.0, apply: Any = None) -> dict[str, Any]:
    """On a TUNING run (routes drawn with another seed): the threshold with the most routes
    correctly localised within ``at`` among those whose false count meets ``max_false_pct``
    exactly (``bsdpipe.core.thresholds``: the ``point`` rate, or its ``wilson`` upper bound at
    ``z``); ties go to the higher (safer) threshold; the highest when none qualifies.
    ``apply(run, t)``: the run at threshold t (default :func:`with_threshold`; the
    consistency rule's margins: :func:`with_margin`)."""
    apply = apply or with_threshold
    table, ok = [], []
    for t in grid:
        first, correct = first_and_correct(apply(run, t))
        m = routes_metrics(first, correct, run.top1_last5, lengths)
        k_false = int(np.sum((first > 0) & ~correct))
        table.append({"threshold": t, "within": m["within"][str(at)], "false": m["false"],
                      "within40": m["within"]["40"], "false_k": k_false,
                      "n": int(first.size)})
        ok.append(thresholds.qualifies(k_false, first.size, max_false_pct, bound, z))
    i, met = thresholds.pick(table, ok, "most_within")
    return {"threshold": table[i]["threshold"], "table": table, "max_false_pct": max_false_pct,
            "met": met}


def routes_run_metrics(run: RoutesRun, lengths: np.ndarray) -> dict[str, Any]:
    m = routes_metrics(run.first, run.correct, run.top1_last5, lengths)
    m.update(method=run.method, seconds=round(run.seconds, 2),
             **{k: v for k, v in run.info.items() if k != "rule_score"})
    return m


def method_run(run: RoutesRun, setting: Any, criteria: Sequence[Any]) -> Any:
    """Wrap a :class:`RoutesRun` as ``bsdpipe.evaluate.MethodRun`` so that evaluate's metrics
    and tables take it like the paper's methods: the method's own localisation rule stands in
    for every criterion name (an extended method has one rule)."""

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
# side-by-side comparison with the paper's method
# ---------------------------------------------------------------------------------------
def paper_run(version: Any, index: Any, nodes: np.ndarray, lengths: np.ndarray,
               est: np.ndarray, turns: np.ndarray, q: float, criterion: str = "paper",
               ga: GraphArrays | None = None, true_xy: np.ndarray | None = None,
               radius_m: float = 0.0) -> dict[str, Any]:
    """The paper's ``bsd+turns`` through the paper-method evaluation (same routes, same estimates,
    same observed turns). With ``true_xy`` (off-location) correctness is recomputed as
    "within ``radius_m`` of the capture", as for the extended methods."""

    routes = TestRoutes(np.arange(nodes.shape[0], dtype=np.int64), nodes.astype(np.int32),
                        lengths.astype(np.int32), source="extended")
    setting = Setting(f"q={q:.2f}", est, q, q, q)
    crit = [Criterion.parse(criterion)]
    search = version_search(version, index)
    run = run_method(index, search, routes, turns, setting, "bsd+turns", crit, 10, False, None)
    if true_xy is not None:
        ok = correct_locations(ga, run.steps["end_loc"], nodes, true_xy, radius_m)
        f = run.first[criterion]
        corr = (f > 0) & ok[np.arange(f.size), np.clip(f - 1, 0, None)]
        m = routes_metrics(f, corr, run.steps["top1_last5"], lengths)
        return {"method": f"bsd+turns ({criterion})", **m, "seconds": round(run.seconds, 2)}
    m = run_metrics(run, routes, crit)
    c = m["criteria"][criterion]
    return {"method": f"bsd+turns ({criterion})", "within": c["within"], "false": c["false"],
            "never": c["never"], "top1_last5": m["top1_last5"], "seconds": round(run.seconds, 2)}


def compare(version: Any, n_routes: int = 150, q: float = Q, seed: int = 0,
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
    test routes. With ``off_location`` captures come from :mod:`bsdpipe.localise.beyond.offmap` and the
    forward filter advances 0/1/2 nodes with probabilities calibrated on the tuning captures;
    a capture's position along the road is then uncertain by about a node, so every method
    counts as correct an estimate within ``off_radius_m`` of the capture, and the filter's
    localisation radius is the same.
    """

    for m in methods:
        method_spec(m)
    tune_seed = seed + 1000 if tune_seed is None else tune_seed
    t0 = time.perf_counter()
    index = load_graph_arrays(version)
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
        jxy, bld, gh, dcfg = map_inputs(version)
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
    ctx_on = ctx.with_model(model, replace(ecfg, advance=(0.0, 1.0, 0.0)))
    ctx_field = ctx
    if off_location and any(method_spec(m).get("field") == "yes" for m in methods):
        # the field predicts the capture's own BSD: calibrate the classifier against that
        tc, te_ = tune_obs[5], tune_obs[2]
        okc = tc.nearest_node >= 0
        fmodel = calibrate(tc.true_bsd[okc], te_[okc], source="off-location tuning captures "
                           f"(estimate vs the capture's own map BSD, q={q})")
        info["field_model"] = fmodel.to_dict()
        ctx_field = ctx.with_model(fmodel)
    results = []
    nodes, lengths, est, signs, heads, caps, dists = test_obs
    turns = signs != 0

    def xy_of(c):
        return None if c is None else np.stack([c.x, c.y], axis=-1)

    rad = off_radius_m if off_location else 0.0
    for crit in ("paper", "untied"):
        results.append(paper_run(version, index, nodes, lengths, est, turns, q, crit, ga,
                                  xy_of(caps), rad))
    # a fixed rule without tuning: node posterior > 0.95, ll+signed
    proto = ctx.with_model(model, replace(ecfg, advance=(0.0, 1.0, 0.0),
                                          db_posterior_by="node", db_threshold=0.95))
    if "ll+signed" in methods:
        run = run_routes("ll+signed", proto, nodes, lengths, est, signs, heads, xy_of(caps), rad,
                         show_progress=show_progress, dists=dists)
        mm = routes_run_metrics(run, lengths)
        mm["method"] = "ll+signed (node>0.95)"
        mm["threshold"] = 0.95
        results.append(mm)
    thresholds = {}
    for m in methods:
        spec = method_spec(m)
        c = (ctx_field if spec.get("field") == "yes" else ctx) if spec["kind"] == "hmm" \
            else ctx_on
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
            mf = routes_metrics(fixed.first, fixed.correct, fixed.top1_last5, lengths)
            entry["at_0.95"] = {"within": mf["within"], "false": mf["false"]}
        mm = routes_run_metrics(run, lengths)
        mm.update(entry)
        results.append(mm)
    if off_location:
        # reference: the same test routes' first M nodes captured ON the locations, same
        # correctness radius, thresholds chosen the same way (on-location tuning routes)
        on_t, on_u = observe(test, seed, on=True), observe(tune, tune_seed, on=True)
        on_ctx = ctx.with_model(base_model, replace(base.cfg, localise_radius_m=off_radius_m))
        nodes, lengths, est, signs, heads, _, dists = on_t
        xy = ga.loc_xy[ga.node_location[np.clip(nodes, 0, None)]]
        txy = ga.loc_xy[ga.node_location[np.clip(on_u[0], 0, None)]]
        r = paper_run(version, index, nodes, lengths, est, signs != 0, q, "paper", ga, xy,
                       off_radius_m)
        r["method"] = "ON-LOC bsd+turns (paper)"
        results.append(r)
        for m in [x for x in methods if x in ("hmm", "hmm+heading", "hmm+odometry", "hmm+edge",
                                              "hmm+field")]:
            run = run_routes(m, on_ctx, nodes, lengths, est, signs, heads, xy, off_radius_m,
                             show_progress=show_progress, dists=dists)
            trun = run_routes(m, on_ctx, *on_u[:5], txy, off_radius_m,
                              show_progress=show_progress, dists=on_u[6])
            ch = choose_threshold(trun, on_u[1], max_false_pct=max_false_pct)
            run = with_threshold(run, ch["threshold"])
            mm = routes_run_metrics(run, lengths)
            mm.update(method=f"ON-LOC {m}", threshold=ch["threshold"])
            results.append(mm)
    info["thresholds"] = thresholds
    info["seconds"] = round(time.perf_counter() - t0, 1)
    for r in results:  # 95 % Wilson intervals over the test routes
        r["ci95"] = ci95(r, n_routes)
    return {"info": info, "results": results}


def ci95(r: dict[str, Any], n: int) -> dict[str, list[float]]:
    """95 % Wilson intervals (percent) of a result's within-L and false percentages."""
    from bsdpipe.core.stats import wilson

    def ci(pct: float) -> list[float]:
        lo, hi = wilson(int(round(pct * n / 100)), n)
        return [round(100 * lo, 1), round(100 * hi, 1)]

    return {**{f"within_{L}": ci(r["within"][str(L)]) for L in BOUNDS}, "false": ci(r["false"])}


MAP_CACHE: dict[str, Any] = {}


def map_inputs(version: Any) -> Any:

    key = str(version.path)
    if key not in MAP_CACHE:
        MAP_CACHE[key] = offmap.load_map_inputs(version)
    return MAP_CACHE[key]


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
    lines.append("95 % Wilson intervals: within 20 / within 40 / false")
    for r in res["results"]:
        c = r.get("ci95") or {}
        lines.append(f"{r['method']:<22} " + "  ".join(
            f"[{c[k][0]:.1f}, {c[k][1]:.1f}]" if k in c else "-"
            for k in ("within_20", "within_40", "false")))
    lines.append(OSM_CREDIT)
    return "\n".join(lines)
