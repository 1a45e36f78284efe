"""Localisation over long routes at city scale with the fast filter, the paper's method beside.

One run (:func:`evaluate_city`): ``n_routes`` test routes of ``length`` nodes
(:func:`bsdpipe.evaluate.longroutes.draw_long_routes`, seed ``seed``) and ``n_tune`` tuning
routes (seed ``tune_seed``); simulated captures on the routes' nodes; each *configuration*
(a descriptor, a set of motion models and optionally a coarse prior: a name of ``CONFIGS`` or
any ``bsd+token+...`` of layer, motion and prior tokens, :func:`config_spec`) runs the fast
filter over both sets. Each map layer's bits are flipped with probability 1 - q_layer (per
layer where ``Simulation.q_layers`` says so), each layer from its own random stream, the
sensors from another, so a route set's captures do not depend on the layers a run loads.

The world and the filter disagree on purpose (``Simulation`` vs ``Assumptions``): the
simulator flips each BSD / layer bit with probability 1 - q, adds Gaussian noise of
``heading_noise_deg`` to heading changes (gyro), ``compass_noise_deg`` per capture plus a
per-route bias of ``compass_bias_deg`` (a constant offset, which the filter does not model)
to absolute headings and ``odometry_noise_m`` to travelled distances; the filter assumes
other spreads
(``heading_sigma_deg`` 10 vs 5, ``compass_sigma_deg`` 20 vs 15, ``distance_sigma_m`` 4 vs 0.5)
and the observation model is calibrated from simulated estimates of nodes that are on no test
route (as ``bsdpipe.evaluate.extended.compare`` does).

Localisation rule: localised at the first step where the posterior mass within
``localise_radius_m`` of the best location reaches the threshold; correct when that location is
the true node's location. Threshold rule (fixed before any test route is run): on the tuning
routes, the lowest threshold of ``THRESHOLDS`` whose false-localisation rate is
<= ``max_false_tune_pct`` (0.5 %, half the 1 % target: margin for the sampling error of the
reported routes). Percentages carry Wilson 95 % intervals.

The paper's ``bsd+turns`` runs on the same routes and estimates (its query grows to the
warehouse's M and then slides at M, as the paper's tracking does; `paper` consistency rule).
"""

from __future__ import annotations

import logging
import math
import time
import zlib
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from bsdpipe.core import methods, stats, thresholds
from bsdpipe.core.credit import OSM_CREDIT
from bsdpipe.core.defaults import LONG_BOUNDS, Q
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.progress import Progress
from bsdpipe.evaluate.inputs import flip_uniforms, simulate_estimates
from bsdpipe.evaluate.longroutes import draw_long_routes
from bsdpipe.localise.beyond.fastfilter import (
    Capture,
    CompassModel,
    FactorEmission,
    FastFilter,
    FastFilterConfig,
    HeadingChangeModel,
    OdometryModel,
    TurnClassModel,
    disc_prior,
)
from bsdpipe.localise.beyond.observation import (
    ObservationModel,
    calibrate,
    route_heading_changes,
    route_signs,
)
from bsdpipe.stages.layers import bit_table, layer_codes, load_layers, simulate_layer
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays

log = logging.getLogger(__name__)

#: name -> (descriptor layers beside the BSD, motion models)
CONFIGS: dict[str, dict[str, Any]] = {
    "bsd": {"layers": [], "motion": []},
    "bsd+signed": {"layers": [], "motion": ["signed"]},  # = method hmm
    "bsd+heading": {"layers": [], "motion": ["heading"]},  # = method hmm+heading
    "bsd+heading+odometry": {"layers": [], "motion": ["heading", "odometry"]},  # hmm+odometry
    "bsd+heading+compass": {"layers": [], "motion": ["heading", "compass"]},
    "bsd+road+heading": {"layers": ["road"], "motion": ["heading"]},
    "bsd+road+heading+compass": {"layers": ["road"], "motion": ["heading", "compass"]},
    "bsd+road+oneway+heading+compass": {"layers": ["road", "oneway"],
                                        "motion": ["heading", "compass"]},
    # with a coarse prior: the user knows the district (DISTRICT_RULE)
    "bsd+road+oneway+heading+compass+district": {"layers": ["road", "oneway"],
                                                 "motion": ["heading", "compass"],
                                                 "prior": "district"},
    # every map layer (stages/layers.py, stages/maplayers.py)
    "bsd+road+oneway+lanes+signals+crossing+tree+shop+height+heading+compass": {
        "layers": ["road", "oneway", "lanes", "signals", "crossing", "tree", "shop", "height"],
        "motion": ["heading", "compass"]},
    "bsd+road+oneway+lanes+signals+crossing+tree+shop+height+heading+compass+lastfix": {
        "layers": ["road", "oneway", "lanes", "signals", "crossing", "tree", "shop", "height"],
        "motion": ["heading", "compass"], "prior": "lastfix"},
    # and open ground left / right of travel
    "bsd+road+oneway+lanes+signals+crossing+tree+shop+height+open+heading+compass": {
        "layers": ["road", "oneway", "lanes", "signals", "crossing", "tree", "shop", "height",
                   "open"],
        "motion": ["heading", "compass"]},
    "bsd+road+oneway+lanes+signals+crossing+tree+shop+height+open+heading+compass+lastfix": {
        "layers": ["road", "oneway", "lanes", "signals", "crossing", "tree", "shop", "height",
                   "open"],
        "motion": ["heading", "compass"], "prior": "lastfix"},
}
MOTIONS = ("signed", "heading", "odometry", "compass")
PRIORS = ("district", "lastfix")
#: the district prior: uniform over the nodes within DISTRICT_RADIUS_M of a centre drawn
#: uniformly within DISTRICT_OFFSET_M of the route's true start (so the start is inside)
DISTRICT_RADIUS_M = 2000.0
DISTRICT_OFFSET_M = 1000.0
#: the last-known-position prior: the user's last fix was LASTFIX_ELAPSED_S before the first
#: capture and they move at most LASTFIX_SPEED_MPS (walking), so the start lies within
#: R = speed x elapsed (840 m) of the fix; the fix is simulated uniformly within R of the
#: true start and the prior is uniform over the nodes within R of the fix
LASTFIX_ELAPSED_S = 600.0
LASTFIX_SPEED_MPS = 1.4


def config_spec(name: str) -> dict[str, Any]:
    """Layers, motion models and prior of a configuration: a name of ``CONFIGS`` or any
    forward filter of the method grammar (``bsdpipe.core.methods.parse``: ``bsd+road+heading``
    or ``hmm+heading``, one method) on node states with the posterior rule."""
    if name in CONFIGS:
        return CONFIGS[name]
    try:
        p = methods.parse(name)
    except ConfigError as e:
        raise ConfigError(f"configuration {name!r} unknown: name one of {list(CONFIGS)} or a "
                          f"filter of the method grammar ({e})") from None
    if p["state"] != "node" or p["rule"] != "posterior":
        raise ConfigError(f"configuration {name!r}: the city-scale filter runs on node states "
                          "with the posterior rule (no edge, field or viterbi).")
    spec: dict[str, Any] = {"layers": p["layers"], "motion": p["motion"]}
    if p["prior"]:
        spec["prior"] = p["prior"]
    return spec


THRESHOLDS = (0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999, 0.9999, 0.99999)
BOUNDS = LONG_BOUNDS


@dataclass(frozen=True)
class Simulation:
    """The simulated world (captures and sensors)."""

    q: float = Q
    q_layer: float = Q
    q_layers: dict[str, float] = field(default_factory=dict)  # per-layer accuracy overrides
    # the BSD's junction (F, B) and gap (L, R) bits apart (None: q), e.g. a classifier's
    q_junction: float | None = None
    q_gap: float | None = None

    heading_noise_deg: float = 5.0
    compass_noise_deg: float = 15.0  # per capture
    compass_bias_deg: float = 5.0  # per route (a constant offset drawn once per route)
    odometry_noise_m: float = 0.5

    def layer_q(self, name: str) -> float:
        return float(self.q_layers.get(name, self.q_layer))

    @property
    def bsd_q(self) -> tuple[float, float]:
        """(junction, gap) accuracy of the simulated BSD bits."""
        return (float(self.q if self.q_junction is None else self.q_junction),
                float(self.q if self.q_gap is None else self.q_gap))


@dataclass(frozen=True)
class Assumptions:
    """What the filter assumes (deliberately not the simulator's values)."""

    heading_sigma_deg: float = 10.0
    compass_sigma_deg: float = 20.0
    distance_sigma_m: float = 4.0
    prune_mass: float = 1e-6
    localise_radius_m: float = 5.0


def pct_ci(mask: np.ndarray) -> dict[str, Any]:
    """The percentage true and its 95 % Wilson interval (``bsdpipe.core.stats.pct_ci``) in
    this report's shape: ``{"pct", "ci95": [lo, hi], "k", "n"}``."""
    c = stats.pct_ci(mask)
    return {"pct": float("nan") if c["pct"] is None else c["pct"],
            "ci95": [float("nan") if c["lo"] is None else c["lo"],
                     float("nan") if c["hi"] is None else c["hi"]], "k": c["k"], "n": c["n"]}


# ---------------------------------------------------------------------------------------
# simulated captures
# ---------------------------------------------------------------------------------------
@dataclass
class RouteSet:
    nodes: np.ndarray  # (R, W) int32
    est: np.ndarray  # (R, W) uint8 estimated BSD
    layer_est: dict[str, np.ndarray]  # name -> (R, W) estimated layer values
    signs: np.ndarray  # (R, W-1) int8
    heads: np.ndarray  # (R, W-1) observed heading changes
    compass: np.ndarray  # (R, W) observed absolute headings
    dists: np.ndarray  # (R, W-1) observed travelled distance
    seed: int
    info: dict[str, Any]
    # (R, W, 16) soft BSD likelihoods (error model soft*), or (R, W, 256) over graded BSDs
    # (graded*)
    bsd_lik: np.ndarray | None = None
    layer_bins: dict[str, np.ndarray] | None = None  # layer -> (R, W) confidence bins


def simulate(ga: GraphArrays, nodes: np.ndarray, sim: Simulation, seed: int,
             layers: list[tuple[str, np.ndarray, int]], info: dict[str, Any]) -> RouteSet:
    """Captures on the routes' nodes (every route is full length)."""
    R, W = nodes.shape
    est = simulate_estimates(ga.bsd[nodes], *sim.bsd_q, flip_uniforms(nodes.shape, seed))
    # one random stream per layer (keyed by its name) and one for the sensors, so a route
    # set's captures do not depend on which other layers a run loads
    layer_est = {name: simulate_layer(v[nodes], bits, sim.layer_q(name), np.random.default_rng(
        [int(seed), 0x1A7E, zlib.crc32(name.encode())])) for name, v, bits in layers}
    rng = np.random.default_rng([int(seed), 0x5E45])
    signs = np.zeros((R, W - 1), np.int8)
    heads = np.zeros((R, W - 1))
    for r in range(R):
        signs[r] = route_signs(ga, nodes[r])
        heads[r] = route_heading_changes(ga, nodes[r])
    heads = wrap_signed_deg(heads + rng.normal(0, sim.heading_noise_deg, heads.shape))
    bias = rng.normal(0, sim.compass_bias_deg, (R, 1))
    compass = wrap_signed_deg(ga.heading[nodes] + bias
                       + rng.normal(0, sim.compass_noise_deg, nodes.shape)) % 360
    xy = ga.loc_xy[ga.node_location[nodes]]
    dists = np.hypot(*(xy[:, 1:] - xy[:, :-1]).transpose(2, 0, 1))
    dists = dists + rng.normal(0, sim.odometry_noise_m, dists.shape)
    return RouteSet(nodes, est, layer_est, signs, heads, compass, dists, seed, info)


def observations(rs: RouteSet, r: int, layers: list[tuple[str, np.ndarray, int]],
                 motion: list[str]) -> list[Capture]:
    """Captures of route r for a configuration (only the sensors it uses)."""
    code = rs.est[r].astype(np.int64)
    # the layers sit above the BSD's field: 4 bits, or the 8 of a graded BSD
    shift = 4 if rs.bsd_lik is None else int(rs.bsd_lik.shape[-1]).bit_length() - 1
    for name, _, bits in layers:
        code = code | (rs.layer_est[name][r].astype(np.int64) << shift)
        shift += bits
    use_h, use_c, use_d = "heading" in motion, "compass" in motion, "odometry" in motion
    use_s = "signed" in motion
    lik = rs.bsd_lik[r] if rs.bsd_lik is not None else [None] * code.size
    fb, lb = [None] * code.size, rs.layer_bins  # per capture, each factor's confidence bin
    if lb is not None:
        fb = [tuple(map(int, b)) for b in np.stack([0 * code] + [
            lb[n][r] if n in lb else 0 * code for n, _, _ in layers], 1)]
    out = [Capture(bsd=int(code[0]), compass_deg=float(rs.compass[r, 0]) if use_c else None,
                   bsd_lik=lik[0], factor_bins=fb[0])]
    for i in range(1, code.size):
        s = int(rs.signs[r, i - 1])
        out.append(Capture(bsd=int(code[i]), bsd_lik=lik[i], factor_bins=fb[i],
                           sign=s if use_s else None,
                           turn=(s != 0) if use_s else None,
                           heading_change=float(rs.heads[r, i - 1]) if use_h else None,
                           distance_m=float(rs.dists[r, i - 1]) if use_d else None,
                           compass_deg=float(rs.compass[r, i]) if use_c else None))
    return out


# ---------------------------------------------------------------------------------------
# filters per configuration
# ---------------------------------------------------------------------------------------
def make_filter(ga: GraphArrays, model: ObservationModel, config: str, ass: Assumptions,
                layers: list[tuple[str, np.ndarray, int]], sim: Simulation | float,
                tables: dict[str, np.ndarray] | None = None,
                temperature: float = 1.0, chains: dict[str, Any] | None = None,
                graded: np.ndarray | None = None) -> FastFilter:
    """The fast filter of a configuration; each layer's bits are assumed right with the
    simulated probability of that layer (``sim.layer_q``; a number: every layer's), or the
    layer's (K, K) confusion in ``tables`` when given. ``temperature`` T tempers what the
    images give (the BSD and layer factors, not the motion sensors): each factor's
    likelihood to the power 1 / T, i.e. its log-likelihood divided by T. ``chains``: the
    errors' chains along a route of the BSD (key ``bsd``) and of layers (their names;
    ``factorchain.FactorChain``): those factors of every capture after the first are then
    scored per move (``factorchain.ChainFactorEmission``). ``graded`` (N,): every node's
    graded BSD (``grades.grade_bsd``); its 8 bits then take the BSD's place in the
    node codes, scored only by each capture's likelihood over them (``bsd_lik``), at the
    codes the nodes have (compact)."""
    if not isinstance(sim, Simulation):
        sim = Simulation(q_layer=float(sim))
    spec = config_spec(config)
    use = [x for x in layers if x[0] in spec["layers"]]
    if len(use) != len(spec["layers"]):
        raise ConfigError(f"configuration {config!r} needs layers {spec['layers']}.")
    motion = spec["motion"]
    cfg = FastFilterConfig(
        turn=TurnClassModel("signed") if "signed" in motion else None,
        heading=HeadingChangeModel(ass.heading_sigma_deg) if "heading" in motion else None,
        odometry=OdometryModel(ass.distance_sigma_m) if "odometry" in motion else None,
        compass=CompassModel(ass.compass_sigma_deg) if "compass" in motion else None,
        prune_mass=ass.prune_mass, localise_radius_m=ass.localise_radius_m)
    factors = [None if graded is not None else model.likelihood_table()] + [
        tables[n] if tables and n in tables else bit_table(bits, sim.layer_q(n))
        for n, _, bits in use]
    if graded is not None:
        codes = layer_codes(graded, use, base_bits=8)
        graded_kw = {"soft_bits": 8, "compact": True}
    else:
        codes, graded_kw = layer_codes(ga.bsd, use), {}
    if chains:
        from bsdpipe.localise.beyond.factorchain import ChainFactorEmission

        em = ChainFactorEmission(codes, factors, [
            chains.get(n) for n in ["bsd"] + [u[0] for u in use]], temperature, name=config,
            **graded_kw)
        return FastFilter(ga, model, cfg, emission=em)
    if temperature != 1.0:
        if not (math.isfinite(temperature) and temperature > 0):
            raise ConfigError(f"emission temperature must be > 0, got {temperature}.")
        factors = [None if f is None else np.asarray(f, np.float64) ** (1.0 / temperature)
                   for f in factors]
    em = FactorEmission(codes, factors, name=config, **graded_kw)
    em.soft_power = 1.0 / temperature
    return FastFilter(ga, model, cfg, emission=em)


@dataclass
class RunArrays:
    """(R, W) per-step outputs of one configuration over one route set."""

    config: str
    confidence: np.ndarray
    location: np.ndarray
    correct: np.ndarray  # best location == true location
    states: np.ndarray
    seconds: np.ndarray  # filter time per step (step + best)
    entropy_bits: np.ndarray | None  # location-posterior entropy (nan when not recorded)
    truth_bits: np.ndarray | None  # -log2 posterior mass of the true location
    resets: int

    def first(self, threshold: float, hold: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(R,) first localised step (1-based, 0 = never) and whether it was correct: the
        first capture whose confidence, and that of the ``hold - 1`` captures before it,
        reach the threshold (the location reported is that capture's best)."""
        loc = self.confidence >= threshold
        held = loc.copy()
        for h in range(1, max(1, int(hold))):
            held[:, h:] &= loc[:, :-h]
            held[:, :h] = False
        loc = held
        first = np.where(loc.any(1), loc.argmax(1) + 1, 0)
        rows = np.arange(first.size)
        ok = (first > 0) & self.correct[rows, np.clip(first - 1, 0, None)]
        return first, ok


def run_config(ff: FastFilter, rs: RouteSet, config: str,
               layers: list[tuple[str, np.ndarray, int]], information: bool = False,
               show_progress: bool = False) -> RunArrays:
    spec = config_spec(config)
    R, W = rs.nodes.shape
    conf = np.zeros((R, W))
    loc = np.full((R, W), -1, np.int64)
    states = np.zeros((R, W), np.int64)
    secs = np.zeros((R, W))
    ent = np.full((R, W), np.nan) if information else None
    tb = np.full((R, W), np.nan) if information else None
    true_loc = ga_loc = ff.ga.node_location[rs.nodes]
    resets = 0
    prog = Progress(R, f"{config} ({R} routes x {W})") if show_progress else None
    use = [x for x in layers if x[0] in spec["layers"]]
    centres, radius = prior_centres(ff.ga, rs, spec.get("prior"))
    for r in range(R):
        obs = observations(rs, r, use, spec["motion"])
        prior = None
        if centres is not None:
            prior = disc_prior(ff.ga, centres[r], radius)
        t0 = time.perf_counter()
        b = ff.initial(obs[0], prior)
        for i in range(W):
            if i:
                t0 = time.perf_counter()
                nb_, lz = ff.step(b, obs[i], obs[i - 1])
                if not np.isfinite(lz):
                    resets += 1
                    nb_ = ff.initial(obs[i])
                b = nb_
            _, loc[r, i], conf[r, i] = ff.best(b)
            secs[r, i] = time.perf_counter() - t0
            states[r, i] = b.n_states
            if information:
                pl = np.bincount(ff.loc_of_state[b.idx], weights=b.mass)
                p = pl[pl > 0]
                ent[r, i] = float(-(p * np.log2(p)).sum())
                m = pl[true_loc[r, i]] if true_loc[r, i] < pl.size else 0.0
                tb[r, i] = -math.log2(m) if m > 0 else np.inf
        if prog is not None:
            prog.update()
    if prog is not None:
        prog.close()
    correct = loc == ga_loc
    return RunArrays(config, conf, loc, correct, states, secs, ent, tb, resets)


def prior_centres(ga: GraphArrays, rs: RouteSet, prior: str | None
                  ) -> tuple[np.ndarray | None, float]:
    """(R, 2) centres and the radius of a coarse prior's discs (None: no prior)."""
    if prior is None:
        return None, 0.0
    if prior == "district":
        return district_centres(ga, rs), DISTRICT_RADIUS_M
    if prior == "lastfix":
        r = LASTFIX_SPEED_MPS * LASTFIX_ELAPSED_S
        return district_centres(ga, rs, offset_m=r, salt=0x1A57), r
    raise ConfigError(f"prior {prior!r} unknown; choose from {list(PRIORS)}.")


def district_centres(ga: GraphArrays, rs: RouteSet, offset_m: float = DISTRICT_OFFSET_M,
                     salt: int = 0xD157) -> np.ndarray:
    """(R, 2) centres of the district priors (seeded by the route set's seed): uniform
    within ``offset_m`` of each route's true start."""
    rng = np.random.default_rng([int(rs.seed), salt])
    start = ga.loc_xy[ga.node_location[rs.nodes[:, 0]]]
    r = offset_m * np.sqrt(rng.random(start.shape[0]))
    a = rng.random(start.shape[0]) * 2 * np.pi
    return start + np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


#: threshold-rule variants every run reports beside its own: name -> (hold, bound); bound
#: "point": the tuning routes' false rate <= max_false_pct; "wilson95": its 95 % Wilson upper
#: bound <= WILSON_TARGET_PCT (the 1 % target)
RULES = {"hold1": (1, "point"), "hold2": (2, "point"), "hold1-wilson95": (1, "wilson95"),
         "hold2-wilson95": (2, "wilson95")}
WILSON_TARGET_PCT = 1.0


def choose_threshold(run: RunArrays, max_false_pct: float, hold: int = 1,
                     bound: str = "point") -> dict[str, Any]:
    """The lowest threshold of THRESHOLDS whose false count on these (tuning) routes meets
    ``max_false_pct`` (``bound="point"``) or whose 95 % Wilson upper bound is <=
    WILSON_TARGET_PCT (``"wilson95"``), on exact counts (``bsdpipe.core.thresholds``),
    localising after ``hold`` captures at or above it; the highest when none qualifies."""
    if bound not in ("point", "wilson95"):
        raise ConfigError(f"threshold bound {bound!r} unknown; choose point or wilson95.")
    table, ok = [], []
    for t in THRESHOLDS:
        f, good = run.first(t, hold)
        bad = (f > 0) & ~good
        k, n = int(bad.sum()), int(bad.size)
        table.append({"threshold": t, "false_pct": round(100 * float(np.mean(bad)), 2),
                      "false_upper95_pct": round(thresholds.false_upper_pct(
                          k, n, "wilson", stats.Z95), 1),
                      "false_k": k, "n": n,
                      "within100_pct": round(100 * float(np.mean(good & (f <= 100))), 2)})
        ok.append(thresholds.qualifies(k, n, max_false_pct) if bound == "point" else
                  thresholds.qualifies(k, n, WILSON_TARGET_PCT, "wilson", stats.Z95))
    i, met = thresholds.pick(table, ok, "lowest")
    return {"threshold": table[i]["threshold"], "qualified": met, "table": table,
            "hold": hold, "bound": bound}


def summarise(run: RunArrays, threshold: float, bounds=BOUNDS, hold: int = 1) -> dict[str, Any]:
    f, ok = run.first(threshold, hold)
    W = run.confidence.shape[1]
    out: dict[str, Any] = {"threshold": threshold,
                           "within": {str(L): pct_ci(ok & (f <= L)) for L in bounds if L <= W},
                           "false": pct_ci((f > 0) & ~ok), "never": pct_ci(f == 0),
                           "resets": run.resets}
    n = np.arange(1, W + 1)
    out["curve_localised_pct"] = [round(100 * float(np.mean(ok & (f <= k))), 2) for k in n]
    out["curve_false_pct"] = [round(100 * float(np.mean((f > 0) & ~ok & (f <= k))), 2)
                              for k in n]
    out["top1_pct"] = {str(L): round(100 * float(np.mean(run.correct[:, L - 1])), 1)
                       for L in bounds if L <= W}
    s = run.seconds
    out["cost"] = {"mean_ms_per_step": round(1e3 * float(s.mean()), 3),
                   "median_ms_per_step": round(1e3 * float(np.median(s)), 3),
                   "ms_per_route": round(1e3 * float(s.sum(1).mean()), 1),
                   "median_states": {str(L): int(np.median(run.states[:, L - 1]))
                                     for L in (1, 10, 20, 40, 100, 200) if L <= W}}
    return out


# ---------------------------------------------------------------------------------------
# the paper's method on the same routes (query grows to M, then slides)
# ---------------------------------------------------------------------------------------
def paper_run(version: Any, nodes: np.ndarray, est: np.ndarray, signs: np.ndarray,
              q: float | tuple[float, float], criterion: str = "paper", k: int = 10,
              show_progress: bool = False) -> dict[str, Any]:
    """``bsd+turns`` with the paper's consistency rule over routes longer than M: at step t
    the query is the last min(t, M) estimates and turns. Per-length arrays are loaded one
    length at a time (the city's whole route set need not fit in memory). ``q``: the bits'
    accuracy, or (junction, gap)."""
    from bsdpipe.localise.candidates import summarise as summarise_step
    from bsdpipe.localise.criterion import Criterion, location_share
    from bsdpipe.localise.localiser import version_search
    from bsdpipe.search.api import clear_cache

    index = load_graph_arrays(version)
    m = int(((version.manifest().get("stages") or {}).get("routes") or {}).get("max_len", 40))
    fn = version_search(version, index)
    qj, qg = (float(q), float(q)) if np.isscalar(q) else (float(q[0]), float(q[1]))
    crit = Criterion.parse(criterion)
    R, W = nodes.shape
    turns = signs != 0
    true_loc = index.node_location[nodes]
    found = np.zeros((R, W), bool)
    share = np.full((R, W), np.nan)
    margin = np.zeros((R, W), np.int32)
    correct = np.zeros((R, W), bool)
    prev = np.full((R, 0), -1, np.int32)
    t0 = time.perf_counter()
    loaded = None
    prog = Progress(W, f"bsd+turns ({R} routes x {W})") if show_progress else None
    for t in range(1, W + 1):
        w = min(t, m)
        if loaded is not None and loaded != w:
            clear_cache()  # one length's arrays in memory at a time
        loaded = w
        c = fn(est[:, t - w:t], turns[:, t - w:t - 1], w, k)
        s = summarise_step(c, index, est[:, t - w:t], qj, qg)
        share[:, t - 1] = location_share(prev, s.best_nodes, index.node_location)
        prev = np.where(s.found[:, None], s.best_nodes, -1)
        found[:, t - 1] = s.found
        margin[:, t - 1] = s.margin
        correct[:, t - 1] = s.found & (s.end_loc == true_loc[:, t - 1])
        if prog is not None:
            prog.update()
    if prog is not None:
        prog.close()
    clear_cache()
    good = crit.good(share, found, margin)
    first = crit.first_localised(good, margin)
    rows = np.arange(R)
    ok = (first > 0) & correct[rows, np.clip(first - 1, 0, None)]
    return {"first": first, "ok": ok, "correct": correct, "M": m,
            "seconds": time.perf_counter() - t0, "criterion": crit.describe}


def summarise_paper(p: dict[str, Any], bounds=BOUNDS) -> dict[str, Any]:
    f, ok = p["first"], p["ok"]
    W = p["correct"].shape[1]
    n = np.arange(1, W + 1)
    return {"within": {str(L): pct_ci(ok & (f <= L)) for L in bounds if L <= W},
            "false": pct_ci((f > 0) & ~ok), "never": pct_ci(f == 0),
            "false_within_M": pct_ci((f > 0) & ~ok & (f <= p["M"])),
            "curve_localised_pct": [round(100 * float(np.mean(ok & (f <= k))), 2) for k in n],
            "curve_false_pct": [round(100 * float(np.mean((f > 0) & ~ok & (f <= k))), 2)
                                for k in n],
            "seconds": round(p["seconds"], 1), "M": p["M"], "rule": p["criterion"]}


# ---------------------------------------------------------------------------------------
# the whole evaluation
# ---------------------------------------------------------------------------------------
def evaluate_city(version: Any, configs: list[str], n_routes: int = 150, length: int = 200,
                  seed: int = 1, tune_seed: int | None = None, n_tune: int = 300,
                  sim: Simulation | None = None, ass: Assumptions | None = None,
                  max_false_tune_pct: float = 0.5, paper: bool = True,
                  information: bool = True, show_progress: bool = True,
                  rule: str = "hold1", estimates: str | None = None,
                  temperatures: tuple[float, ...] = (1.0,),
                  widen_temperatures: bool = False, error_model: str = "confusion",
                  confidence_bins: int = 1, error_models: tuple[str, ...] = ()
                  ) -> dict[str, Any]:
    """Every configuration (and the paper's method) on the same test routes; thresholds on
    the tuning routes by ``rule`` (a name of RULES; the other variants are reported beside,
    under ``rules``). ``estimates``: the route-estimates artifact whose BSD and layer bits
    replace the simulated ones (``bsdpipe.evaluate.estimated_routes``), and the emission
    temperature of each configuration is then chosen on the tuning routes from
    ``temperatures`` (``estimated_routes.fit_temperature``; one value: that one).
    ``error_model``: ``confusion`` (each capture's errors independent), ``chain-bsd`` (the BSD's
    errors a chain along the route) or ``chain`` (the BSD's and every layer's), the chains
    fitted on the tuning routes' estimates alone (``estimated_routes.fit_route_chains``);
    ``soft`` / ``soft-chain``: the BSD scored by the images' probabilities recalibrated on the
    tuning routes (``estimated_routes.soft_world``), the layers as ``confusion`` / ``chain``;
    ``graded`` / ``graded-chain``: the same probabilities scored against the map's graded
    BSDs (``estimated_routes.graded_world``). ``confidence_bins`` > 1: each layer scored with
    its estimate's confidence bin (``estimated_routes.confidence_bins``). ``error_models``:
    candidates, each method's chosen on the tuning routes (``choose_error_model``; result key
    ``error_model`` per method). Returns a JSON dict."""
    if rule not in RULES:
        raise ConfigError(f"threshold rule {rule!r} unknown; choose from {list(RULES)}.")
    sim = sim or Simulation()
    ass = ass or Assumptions()
    for c in configs:
        config_spec(c)
    from bsdpipe.evaluate import estimated_routes as er

    tune_seed = seed + 1000 if tune_seed is None else tune_seed
    t_all = time.perf_counter()
    ga = load_graph_arrays(version)
    names = sorted({x for c in configs for x in config_spec(c)["layers"]})
    layers = load_layers(version, ga, names)
    test, tinfo = draw_long_routes(ga, n_routes, length, seed)
    tune, uinfo = draw_long_routes(ga, n_tune, length, tune_seed)
    # observation model: calibrated on simulated estimates of nodes on no test route
    on_test = np.zeros(ga.n_nodes, bool)
    on_test[test.nodes] = True
    cal = np.flatnonzero(~on_test)
    u = np.random.default_rng([tune_seed, 0xCA1]).random((cal.size, 1, 4))
    cal_est = simulate_estimates(ga.bsd[cal][:, None], *sim.bsd_q, u)[:, 0]
    model = calibrate(ga.bsd[cal], cal_est, source=f"simulated q={sim.bsd_q} on {cal.size} "
                      "non-test nodes")
    rs_test = simulate(ga, test.nodes, sim, seed, layers, tinfo)
    rs_tune = simulate(ga, tune.nodes, sim, tune_seed, layers, uinfo)
    setups = er.world_setups(version, estimates, ga, rs_test, rs_tune, layers,
                             list(error_models or (error_model,)), confidence_bins, model,
                             sim.bsd_q)
    results: dict[str, Any] = {}
    for c in configs:
        hold, bound = RULES[rule]
        tried = {}
        for su in setups:
            def run_at(t: float, c: str = c, hold: int = hold, bound: str = bound,
                       su: dict = su) -> tuple[RunArrays, dict[str, Any]]:
                tr = run_config(make_filter(ga, su["model"], c, ass, layers, sim, su["tables"],
                                            t, su["chain"], su["graded"]), su["tune"], c, layers)
                return tr, choose_threshold(tr, max_false_tune_pct, hold, bound)

            fit, temp = None, 1.0
            if su["world"] is not None and len(temperatures) > 1:
                fit = er.fit_temperature(run_at, length, hold, temperatures, widen_temperatures)
                temp = fit["temperature"]
            elif su["world"] is not None:
                temp = float(temperatures[0])
            tried[su["kind"]] = (su, fit, temp, run_at)
        pick, choice = er.choose_error_model(tried, length, hold)
        su, fit, temp, _ = tried[pick]
        ff = make_filter(ga, su["model"], c, ass, layers, sim, su["tables"], temp, su["chain"],
                         su["graded"])
        rs_test, rs_tune = su["test"], su["tune"]
        tr = run_config(ff, rs_tune, c, layers, show_progress=show_progress)
        ch = choose_threshold(tr, max_false_tune_pct, hold, bound)
        t0 = time.perf_counter()
        run = run_config(ff, rs_test, c, layers, information=information,
                         show_progress=show_progress)
        wall = time.perf_counter() - t0
        res = summarise(run, ch["threshold"], hold=hold)
        res["tuning"] = ch
        res["emission_temperature"] = temp
        if fit is not None:
            res["temperature"] = fit
        if choice is not None:
            res["error_model"] = choice
        res["rules"] = {}
        for rn, (h, bd) in RULES.items():
            cr = choose_threshold(tr, max_false_tune_pct, h, bd)
            sr = summarise(run, cr["threshold"], hold=h)
            res["rules"][rn] = {"threshold": cr["threshold"], "qualified": cr["qualified"],
                                "within": sr["within"], "false": sr["false"]}
        res["test_wall_s"] = round(wall, 1)
        if information:
            res["information"] = information_curve(run, ga)
        results[c] = res
    out: dict[str, Any] = {
        "city": version.manifest().get("city"), "version": version.name,
        "nodes": ga.n_nodes, "locations": int(ga.loc_xy.shape[0]), "edges": ga.n_edges,
        "routes": n_routes, "length": length, "seed": seed, "tune_seed": tune_seed,
        "tune_routes": n_tune, "simulation": asdict(sim), "assumptions": asdict(ass),
        "threshold_rule": (f"lowest of {list(THRESHOLDS)} with "
                           + (f"<= {max_false_tune_pct} % false" if RULES[rule][1] == "point"
                              else f"a 95 % Wilson upper bound of false <= {WILSON_TARGET_PCT} %")
                           + f" on the {n_tune} tuning routes (seed {tune_seed})"
                           + (f", localised after {RULES[rule][0]} consecutive captures at or "
                              "above it" if RULES[rule][0] > 1 else "")),
        "rule": rule,
        "route_rule": tinfo["rule"], "route_info": {"test": tinfo, "tune": uinfo},
        "model": setups[0]["model"].to_dict(), "configs": results,
        "error_model": er.error_model_report(setups),
        "observations": ("simulated" if (world := setups[0]["world"]) is None else
                         f"estimated from rendered images (route estimates {estimates!r})"),
        **({} if world is None else {"estimates": world["artifact"], "confidence_bins":
                                     world["bin_edges"], "measured_accuracy": world["measured"]}),
        "attribution": OSM_CREDIT}
    if paper:
        p = paper_run(version, test.nodes, setups[0]["test"].est, setups[0]["test"].signs,
                      setups[0]["bsd_q"], show_progress=show_progress)
        out["paper"] = summarise_paper(p)
    out["seconds"] = round(time.perf_counter() - t_all, 1)
    return out


def information_curve(run: RunArrays, ga: GraphArrays) -> dict[str, Any]:
    """Information about the location gained after n captures (bits): log2(L) minus the
    mean location-posterior entropy, and the mean surprisal of the true location."""
    L = int(ga.loc_xy.shape[0])
    h0 = math.log2(L)
    ent = run.entropy_bits
    tb = np.where(np.isfinite(run.truth_bits), run.truth_bits, np.nan)
    gained = h0 - ent.mean(0)
    below1 = ent < 1.0
    first = np.where(below1.any(1), below1.argmax(1) + 1, 0)
    return {"prior_bits": round(h0, 3),
            "gained_bits": [round(float(x), 3) for x in gained],
            "truth_surprisal_bits": [round(float(x), 3) for x in np.nanmean(tb, 0)],
            "median_steps_entropy_below_1bit": (int(np.median(first[first > 0]))
                                                if (first > 0).any() else None),
            "share_entropy_below_1bit": round(float(np.mean(first > 0)), 3)}
