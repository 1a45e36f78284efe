"""Experiments as configuration: one ``[experiment]`` table, presets shipped as TOML, one entry
point (:func:`run`) and one writer of results (:func:`write`).

An experiment names its ``driver`` (what is evaluated and how the answer is counted) and four
sections that every driver reads the same way:

- ``routes``: how many test routes (``count``), of how many captures (``length``), drawn with
  ``seed``; tuning routes (``tuning_count``, ``tuning_seed``, default seed + 1000) for the
  thresholds; ``published``, a table of test routes instead of drawn ones (``folds``, ``tune``);
- ``world``: what the traveller observes. ``observations`` is ``simulated`` (bits flipped at
  ``q``, or ``q_junction`` / ``q_gap`` per bit kind and ``q_layer`` / ``q_layers`` per map
  layer) or ``estimated`` (the estimates table(s) ``estimates``, a classifier's output on
  images); ``captures`` on or off the map's locations, the simulator's ``motion`` and sensor
  noises;
- ``assumptions``: what the filters assume (observation ``models``, ``temperatures``, motion
  sigmas, pruning);
- ``threshold``: the rule on the tuning routes (``bsdpipe.core.thresholds``: exact counts).

Drivers: ``paper`` (the paper's Hamming-distance methods and the methods beyond it on the
paper's 40-node routes, with the paper's consistency criterion; ``bsdpipe.evaluate.run``),
``extended`` (the paper's ``bsd+turns`` beside the extended methods, thresholds tuned;
``bsdpipe.evaluate.extended``), ``robust`` (calibrated filters under real classifier errors;
``bsdpipe.evaluate.robust``), ``cityscale`` (long routes on a whole city with the fast filter
and the map layers; ``bsdpipe.evaluate.cityscale``), ``inmap`` (the "not in this map" model:
sequences of this city, of ``world.other_cities`` located in this map, and with a jump at
``world.jump_at``; ``bsdpipe.evaluate.knowing``). Each reads only the keys it uses; setting
another is one error naming the key, so a setting is never silently ignored.

Presets (``bsdpipe/evaluate/presets/<name>.toml``): ``paper``, ``extended``, ``robust``,
``cityscale``: the settings of the published tables. A key's value comes from, in order: the
dataclass default below, the preset, an ``--experiment`` TOML file, ``--set key=value``
overrides (dotted keys, e.g. ``routes.count=50``).

Every run is written by :func:`write` into the city's ``artifacts/eval/<run>/``:
``experiment.toml`` (the resolved settings), ``summary.json``, ``results.parquet`` (one row per
reported percentage: method, setting, metric, pct, lo, hi, k, n), ``report.md`` and figures.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from bsdpipe.core import defaults
from bsdpipe.core.config import Config, dataclass_from_dict
from bsdpipe.core.credit import OSM_CREDIT
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.jsonio import to_jsonable
from bsdpipe.evaluate.estimated_routes import ERROR_MODELS

DRIVERS = ("paper", "extended", "robust", "cityscale", "inmap")


@dataclass(frozen=True)
class Routes:
    count: int = 150
    length: int = 40
    seed: int = 0
    tuning_count: int = 300
    tuning_seed: int | None = None  # None: seed + 1000
    published: str | None = None  # a table of test routes (route_id, step, node_id)
    folds: int = 2  # published routes: cross-fitting folds (robust)
    tune: str = "drawn"  # published routes: tune on "drawn" routes, the "folds", or "area"
    tune_city: str | None = None  # tune = "area": the other area's city (leave one area out)


@dataclass(frozen=True)
class World:
    observations: str = "simulated"  # simulated | estimated
    estimates: tuple[str, ...] = ()  # estimated: estimates table names (one run each)
    q: float = defaults.Q
    q_junction: float | None = None  # the F / B bits (None: q)
    q_gap: float | None = None  # the L / R bits (None: q)
    q_layer: float | None = None  # every map layer (None: q)
    q_layers: dict[str, float] = field(default_factory=dict)  # per layer
    sweep: bool = False  # paper: q over LocaliseConfig.q_sweep
    captures: str = "on"  # on | off the map's locations
    motion: str = "standard"  # robust: the simulator / filter motion preset pair
    spacing_m: tuple[float, ...] = (6.0, 14.0)  # off-location capture spacing range
    position_noise_m: float = 1.5  # off-location capture position noise
    heading_noise_deg: float = 5.0
    odometry_noise_m: float = 0.5
    compass_noise_deg: float = 15.0
    compass_bias_deg: float = 5.0
    other_cities: tuple[str, ...] = ()  # inmap: cities whose sequences are located here
    jump_at: int = 0  # inmap: captures from this index on come from another route (0: none)


@dataclass(frozen=True)
class Assumptions:
    models: tuple[str, ...] = ("assumed", "confusion", "markov")
    temperatures: tuple[float, ...] = (0.7, 1.0, 1.4, 2.0)
    n_temp: int = 300
    widen_temperatures: bool = False  # robust: widen the grid while its best is at an edge
    calibration: str = "tuning-routes"
    heading_sigma_deg: float = 10.0
    compass_sigma_deg: float = 20.0
    distance_sigma_m: float = 4.0
    prune_mass: float = 1e-6
    localise_radius_m: float | None = None  # None: the driver's (robust: 0 on, 15 off)
    odometry_sigmas: tuple[float, ...] = ()
    heading_sigmas: tuple[float, ...] = ()
    odometry_floors: tuple[float, ...] = ()
    advances: tuple[str, ...] = ()  # "P0/P1/P2" triples
    evidence_nats: float = 12.0  # inmap: the in-map model's lambda (localise.beyond.inmap)
    prior_nats: tuple[float, ...] = ()  # inmap: prior log-odds grid (-x) fitted on tuning
    mixture_classes: int = 3  # robust: classes of routes of the "mixture" error model
    # cityscale, estimated: confusion | chain-bsd | chain (along a route) | soft | soft-chain
    error_model: str = "confusion"
    # cityscale, estimated: each layer scored with its estimate's confidence bin (1: not)
    confidence_bins: int = 1
    # cityscale: candidate error models, each method's chosen on the tuning routes (): the one
    error_models: tuple[str, ...] = ()


@dataclass(frozen=True)
class Threshold:
    max_false_pct: float = 1.0
    bound: str = "point"  # point | wilson
    z: float = 1.0  # wilson: one-sided z of the upper bound
    at: int = 20  # most correct within this many captures
    hold: int = 1  # cityscale: captures at or above the threshold before localising


@dataclass(frozen=True)
class Experiment:
    driver: str = "paper"
    methods: tuple[str, ...] = ()  # () : the driver's default
    criterion: str = "paper"  # paper: the consistency criterion
    engine: str = "numpy"  # paper: the search engine
    paper_baseline: bool = True  # cityscale: the paper's bsd+turns on the same routes
    information: bool = True  # cityscale: information curves
    run: str | None = None  # run name (None: derived from the settings)
    routes: Routes = field(default_factory=Routes)
    world: World = field(default_factory=World)
    assumptions: Assumptions = field(default_factory=Assumptions)
    threshold: Threshold = field(default_factory=Threshold)

    def __post_init__(self) -> None:
        if self.driver not in DRIVERS:
            raise ConfigError(f"experiment.driver {self.driver!r} unknown; choose from "
                              f"{list(DRIVERS)}.")
        r, w, t = self.routes, self.world, self.threshold
        for what, v, lo in (("routes.count", r.count, 1), ("routes.length", r.length, 2),
                            ("routes.tuning_count", r.tuning_count, 1),
                            ("routes.folds", r.folds, 2), ("threshold.at", t.at, 1),
                            ("threshold.hold", t.hold, 1),
                            ("assumptions.n_temp", self.assumptions.n_temp, 1),
                            ("assumptions.confidence_bins", self.assumptions.confidence_bins, 1)):
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ConfigError(f"experiment.{what} must be an integer >= {lo}, got {v!r}.")
        for what, v in (("routes.seed", r.seed), ("routes.tuning_seed", r.tuning_seed)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 0):
                raise ConfigError(f"experiment.{what} must be an integer >= 0, got {v!r}.")
        defaults.check_accuracy(w.q, "experiment.world.q")
        for name in ("q_junction", "q_gap", "q_layer"):
            defaults.check_accuracy(getattr(w, name), f"experiment.world.{name}", optional=True)
        for name, v in w.q_layers.items():
            defaults.check_accuracy(v, f"experiment.world.q_layers.{name}")
        choices = {"world.observations": (w.observations, ("simulated", "estimated")),
                   "world.captures": (w.captures, ("on", "off")),
                   "routes.tune": (r.tune, ("drawn", "folds", "area")),
                   "threshold.bound": (t.bound, ("point", "wilson")),
                   "assumptions.error_model": (self.assumptions.error_model, ERROR_MODELS),
                   "engine": (self.engine, ("numpy", "duckdb"))}
        for what, (v, ok) in choices.items():
            if v not in ok:
                raise ConfigError(f"experiment.{what} {v!r} unknown; choose from {list(ok)}.")
        for v in self.assumptions.error_models:
            if v not in ERROR_MODELS:
                raise ConfigError(f"experiment.assumptions.error_models: {v!r} unknown; choose "
                                  f"from {list(ERROR_MODELS)}.")
        if self.assumptions.confidence_bins > 1 and w.observations != "estimated":
            raise ConfigError("experiment.assumptions.confidence_bins > 1 bins the images' "
                              "confidence: it needs world.observations = 'estimated'.")
        if w.observations == "estimated" and not w.estimates:
            raise ConfigError("experiment.world: observations = 'estimated' needs estimates = "
                              "[NAME, ...] (tables of the city's estimates artifacts).")
        if w.observations == "simulated" and w.estimates:
            raise ConfigError("experiment.world: estimates given with observations = "
                              "'simulated'; set observations = 'estimated'.")
        if not 0 <= t.max_false_pct <= 100:
            raise ConfigError(f"experiment.threshold.max_false_pct must be a percentage in "
                              f"[0, 100], got {t.max_false_pct!r}.")
        if len(w.spacing_m) != 2 or not 0 < w.spacing_m[0] <= w.spacing_m[1]:
            raise ConfigError(f"experiment.world.spacing_m must be [MIN, MAX] metres with "
                              f"0 < MIN <= MAX, got {list(w.spacing_m)}.")
        if not 0 <= self.assumptions.prune_mass < 1:
            raise ConfigError(f"experiment.assumptions.prune_mass must be in [0, 1), got "
                              f"{self.assumptions.prune_mass!r}.")

    @property
    def tuning_seed(self) -> int:
        r = self.routes
        return r.seed + 1000 if r.tuning_seed is None else r.tuning_seed

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(dataclasses.asdict(self))

    def digest(self) -> str:
        d = self.to_dict()
        d.pop("run", None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


# ---------------------------------------------------------------------------------------
# which keys each driver reads (a set key outside these is an error)
# ---------------------------------------------------------------------------------------
_COMMON = {"driver", "methods", "run", "routes.count", "routes.seed", "world.q",
           "world.observations"}
USED: dict[str, set[str]] = {
    "paper": _COMMON | {"criterion", "engine", "routes.length", "routes.published",
                        "world.q_junction", "world.q_gap", "world.sweep", "world.estimates",
                        "world.heading_noise_deg", "world.odometry_noise_m",
                        "assumptions.heading_sigma_deg", "assumptions.distance_sigma_m"},
    "extended": _COMMON | {"routes.tuning_count", "routes.tuning_seed", "world.captures",
                           "world.spacing_m", "world.position_noise_m",
                           "world.heading_noise_deg", "assumptions.heading_sigma_deg",
                           "threshold.max_false_pct"},
    "robust": _COMMON | {"routes.length", "routes.tuning_count", "routes.published",
                         "routes.folds", "routes.tune", "routes.tune_city",
                         "world.estimates", "world.captures", "assumptions.widen_temperatures",
                         "world.motion", "assumptions.models", "assumptions.temperatures",
                         "assumptions.n_temp", "assumptions.calibration",
                         "assumptions.localise_radius_m", "assumptions.odometry_sigmas",
                         "assumptions.heading_sigmas", "assumptions.odometry_floors",
                         "assumptions.advances", "assumptions.prune_mass",
                         "assumptions.mixture_classes",
                         "threshold.max_false_pct", "threshold.z", "threshold.at"},
    "cityscale": _COMMON | {"paper_baseline", "information", "routes.length",
                            "routes.tuning_count", "routes.tuning_seed", "world.estimates",
                            "world.q_junction",
                            "world.q_gap", "world.q_layer", "world.q_layers",
                            "world.heading_noise_deg", "world.odometry_noise_m",
                            "world.compass_noise_deg", "world.compass_bias_deg",
                            "assumptions.heading_sigma_deg", "assumptions.compass_sigma_deg",
                            "assumptions.distance_sigma_m", "assumptions.prune_mass",
                            "assumptions.localise_radius_m", "threshold.max_false_pct",
                            "threshold.bound", "threshold.hold", "assumptions.temperatures",
                            "assumptions.widen_temperatures", "assumptions.error_model",
                            "assumptions.confidence_bins", "assumptions.error_models"},
    "inmap": _COMMON | {"routes.length", "routes.tuning_count", "routes.tuning_seed",
                        "world.q_junction", "world.q_gap", "world.q_layer",
                        "world.heading_noise_deg", "world.odometry_noise_m",
                        "world.compass_noise_deg", "world.compass_bias_deg",
                        "world.other_cities", "world.jump_at",
                        "assumptions.heading_sigma_deg", "assumptions.compass_sigma_deg",
                        "assumptions.distance_sigma_m", "assumptions.prune_mass",
                        "assumptions.localise_radius_m", "assumptions.evidence_nats",
                        "assumptions.prior_nats",
                        "threshold.max_false_pct", "threshold.hold", "threshold.bound",
                        "threshold.z"},
}


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and k in ("routes", "world", "assumptions", "threshold"):
            out.update(_flat(v, f"{key}."))
        else:
            out[key] = v
    return out


def _nest(flat: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, v in flat.items():
        parts = key.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ConfigError(f"experiment: {key!r} sets a key inside a value.")
        d[parts[-1]] = v
    return out


# ---------------------------------------------------------------------------------------
# presets, files, overrides
# ---------------------------------------------------------------------------------------
def presets() -> list[str]:
    """The names of the presets shipped in the package."""
    root = resources.files("bsdpipe.evaluate") / "presets"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def preset_table(name: str) -> dict[str, Any]:
    """The ``[experiment]`` table of a shipped preset."""
    if name not in presets():
        raise ConfigError(f"experiment preset {name!r} unknown; choose from {presets()}.")
    text = (resources.files("bsdpipe.evaluate") / "presets" / f"{name}.toml").read_text()
    return tomllib.loads(text)["experiment"]


def file_table(path: str | Path) -> dict[str, Any]:
    """The ``[experiment]`` table of a TOML file (one clear error for a missing or bad one)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{p}: no such experiment file.") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise InputError(f"{p}: not a readable TOML file ({e}).") from None
    if "experiment" not in data or not isinstance(data["experiment"], dict):
        raise ConfigError(f"{p}: no [experiment] table (sections: {sorted(data)}).")
    return data["experiment"]


def parse_override(text: str) -> tuple[str, Any]:
    """``"routes.count=50"`` -> ("routes.count", 50): the value is read as a TOML value, or as
    a string when it is not one (``world.motion=exact``); comma-separated lists stay strings
    and are split by the key's type."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override {text!r}: use KEY=VALUE (e.g. routes.count=50).")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def resolve(preset: str | None = "paper", file: str | Path | None = None,
            overrides: dict[str, Any] | None = None) -> Experiment:
    """The experiment of a preset, then a file's table, then dotted-key overrides; every
    key checked against the fields and against what the driver reads."""
    table: dict[str, Any] = {}
    if preset:
        table.update(_flat(preset_table(preset)))
    if file:
        table.update(_flat(file_table(file)))
    user_keys = set()
    for k, v in (overrides or {}).items():
        if v is None:
            continue
        table[k] = v
        user_keys.add(k)
    for k in ("routes.tuning_seed", "routes.published", "routes.tune_city", "world.q_junction",
              "world.q_gap",
              "world.q_layer", "assumptions.localise_radius_m", "run"):
        if table.get(k) in ("", "none", "None"):
            table[k] = None
    if "world.estimates" in table and isinstance(table["world.estimates"], str):
        table["world.estimates"] = [x.strip() for x in table["world.estimates"].split(",")
                                    if x.strip()]
    for k in ("methods", "assumptions.models", "assumptions.advances", "world.other_cities"):
        if isinstance(table.get(k), str):
            table[k] = [x.strip() for x in table[k].split(",") if x.strip()]
    data = _nest({k: v for k, v in table.items() if v is not None})
    exp = dataclass_from_dict(Experiment, data, "experiment")
    unused = sorted(k for k in _flat(data) if k not in USED[exp.driver])
    if unused:
        raise ConfigError(f"experiment: {unused} have no effect with driver {exp.driver!r} "
                          f"(it reads {sorted(USED[exp.driver])}).")
    return exp


# ---------------------------------------------------------------------------------------
# the drivers
# ---------------------------------------------------------------------------------------
def _paper(version: Any, exp: Experiment, base: Config | None, show_progress: bool,
           figures: bool = True) -> dict[str, Any]:
    from bsdpipe.evaluate.run import evaluate_city

    base = base or Config()
    r, w = exp.routes, exp.world
    lc = {**base.to_dict()["localise"], "n_routes": r.count, "route_len": r.length,
          "seed": r.seed, "q": w.q, "q_junction": w.q_junction, "q_gap": w.q_gap,
          "criterion": exp.criterion, "engine": exp.engine}
    if exp.methods:
        lc["methods"] = list(exp.methods)
    ext = {**base.to_dict()["extended"], "heading_noise_deg": w.heading_noise_deg,
           "odometry_noise_m": w.odometry_noise_m,
           "heading_sigma_deg": exp.assumptions.heading_sigma_deg,
           "distance_sigma_m": exp.assumptions.distance_sigma_m}
    cfg = Config.from_dict({"localise": {k: v for k, v in lc.items() if v is not None},
                            "extended": ext})
    est = w.estimates[0] if w.estimates else None
    if len(w.estimates) > 1:
        raise ConfigError("experiment: driver 'paper' takes one estimates table.")
    return evaluate_city(version, cfg.localise, test_routes=r.published, estimates=est,
                         sweep=w.sweep, run=exp.run, figures=figures,
                         show_progress=show_progress, extended=cfg.extended,
                         files={"experiment.toml": to_toml(exp)})


def extended_args(exp: Experiment, base: Config | None = None) -> dict[str, Any]:
    """``bsdpipe.evaluate.extended.compare``'s arguments for an experiment."""
    from bsdpipe.core.methods import EXTENDED_METHODS

    base = base or Config()
    r, w = exp.routes, exp.world
    methods = list(exp.methods) or ["ll+signed", "hmm", "hmm+heading", "hmm+odometry",
                                    "hmm+viterbi"]
    bad = [m for m in methods if m not in EXTENDED_METHODS]
    if bad:
        raise ConfigError(f"experiment.methods: {bad} are not extended methods; driver "
                          f"'extended' runs {list(EXTENDED_METHODS)} beside bsd+turns.")
    cfg = dataclasses.replace(base.extended, heading_noise_deg=w.heading_noise_deg,
                              heading_sigma_deg=exp.assumptions.heading_sigma_deg)
    ocfg = None
    if w.captures == "off":
        o = base.offmap
        ocfg = dataclasses.replace(o, spacing_min_m=w.spacing_m[0], spacing_max_m=w.spacing_m[1],
                                   position_noise_m=w.position_noise_m,
                                   heading_noise_deg=cfg.heading_noise_deg)
    return dict(n_routes=r.count, q=w.q, seed=r.seed, tune_seed=exp.tuning_seed,
                n_tune=r.tuning_count, methods=methods, cfg=cfg,
                off_location=w.captures == "off", offmap_cfg=ocfg,
                max_false_pct=exp.threshold.max_false_pct)


def robust_config(exp: Experiment) -> Any:
    """The :class:`bsdpipe.evaluate.robust.RobustConfig` of an experiment."""
    from bsdpipe.evaluate.robust import RobustConfig

    r, w, a, t = exp.routes, exp.world, exp.assumptions, exp.threshold
    try:
        advances = tuple(tuple(float(p) for p in x.split("/")) for x in a.advances)
    except ValueError:
        advances = ((),)
    if any(len(x) != 3 for x in advances):
        raise ConfigError(f"experiment.assumptions.advances {list(a.advances)}: P0/P1/P2 "
                          "triples (e.g. [\"0.05/0.90/0.05\"]).")
    kw: dict[str, Any] = dict(
        motion=w.motion, q=w.q, max_false_pct=t.max_false_pct, false_z=t.z, at=t.at,
        temperatures=tuple(a.temperatures), radius_m=a.localise_radius_m, width=r.length,
        n_routes=r.count, n_tune=r.tuning_count, seed=r.seed, folds=r.folds,
        models=tuple(a.models), calibration=a.calibration, capture=w.captures, tune=r.tune,
        n_temp=a.n_temp, odometry_sigmas=tuple(a.odometry_sigmas),
        heading_sigmas=tuple(a.heading_sigmas), advances=advances,
        odometry_floors=tuple(a.odometry_floors), prune_mass=a.prune_mass,
        widen_temperatures=a.widen_temperatures, tune_city=r.tune_city,
        mixture_classes=a.mixture_classes)
    if exp.methods:
        kw["methods"] = tuple(exp.methods)
    return RobustConfig(**kw)


def _robust(version: Any, exp: Experiment, show_progress: bool) -> dict[str, Any]:
    from bsdpipe.evaluate import robust_report as rr
    from bsdpipe.evaluate.robust import evaluate_area

    cfg = robust_config(exp)
    names = list(exp.world.estimates) or [None]
    tune_version = None
    if cfg.tune_city:
        from bsdpipe.store.artifacts import city_of
        from bsdpipe.store.warehouse import Warehouse

        tune_version = Warehouse(city_of(version).root).current(cfg.tune_city)
    out = []
    for name in names:
        s = evaluate_area(version, cfg, estimates=name, test_routes=exp.routes.published,
                          show_progress=show_progress, tune_version=tune_version)
        run = exp.run if exp.run and len(names) == 1 else rr.default_run(cfg, name)
        one = dataclasses.replace(exp, world=dataclasses.replace(
            exp.world, estimates=(name,) if name else ()))
        pub = rr.public_summary(s)
        pub["path"] = str(write(version, one, run, pub, rr.render_markdown(pub),
                                rr.write_files(s, version)))
        out.append(pub)
    return out[0] if len(out) == 1 else {"runs": out}


def cityscale_args(exp: Experiment) -> dict[str, Any]:
    """``bsdpipe.evaluate.cityscale.evaluate_city``'s arguments for an experiment."""
    from bsdpipe.evaluate import cityscale as cs

    r, w, a, t = exp.routes, exp.world, exp.assumptions, exp.threshold
    configs = list(exp.methods) or ["bsd+heading"]
    for c in configs:
        cs.config_spec(c)
    sim = cs.Simulation(q=w.q, q_layer=w.q if w.q_layer is None else w.q_layer,
                        q_layers=dict(w.q_layers), q_junction=w.q_junction, q_gap=w.q_gap,
                        heading_noise_deg=w.heading_noise_deg,
                        compass_noise_deg=w.compass_noise_deg,
                        compass_bias_deg=w.compass_bias_deg, odometry_noise_m=w.odometry_noise_m)
    ass = cs.Assumptions(heading_sigma_deg=a.heading_sigma_deg,
                         compass_sigma_deg=a.compass_sigma_deg,
                         distance_sigma_m=a.distance_sigma_m, prune_mass=a.prune_mass,
                         localise_radius_m=(cs.Assumptions.localise_radius_m
                                            if a.localise_radius_m is None
                                            else a.localise_radius_m))
    if t.hold not in (1, 2):
        raise ConfigError(f"experiment.threshold.hold must be 1 or 2 for driver 'cityscale', "
                          f"got {t.hold}.")
    rule = f"hold{t.hold}" + ("-wilson95" if t.bound == "wilson" else "")
    est = None
    if w.observations == "estimated":
        if len(w.estimates) != 1:
            raise ConfigError("experiment.world.estimates: the cityscale driver reads one "
                              f"route-estimates artifact, got {list(w.estimates)}.")
        est = w.estimates[0]
    return dict(configs=configs, n_routes=r.count, length=r.length, seed=r.seed, estimates=est,
                tune_seed=exp.tuning_seed, n_tune=r.tuning_count, sim=sim, ass=ass,
                max_false_tune_pct=t.max_false_pct, paper=exp.paper_baseline,
                information=exp.information, rule=rule,
                temperatures=tuple(a.temperatures) if est is not None else (1.0,),
                widen_temperatures=a.widen_temperatures, error_model=a.error_model,
                confidence_bins=a.confidence_bins, error_models=tuple(a.error_models))


def _cityscale(version: Any, exp: Experiment, show_progress: bool) -> dict[str, Any]:
    from bsdpipe.evaluate import cityscale_report as report
    from bsdpipe.evaluate.cityscale import evaluate_city

    res = evaluate_city(version, show_progress=show_progress, **cityscale_args(exp))
    city = version.manifest().get("city") or version.path.parent.name
    run = exp.run or (f"cityscale-s{exp.routes.seed}-n{exp.routes.count}-"
                      f"L{exp.routes.length}-q{exp.world.q:g}")

    def extra(tmp: Path) -> list[str]:
        (tmp / "results.json").write_text(json.dumps(res, indent=1, default=str))
        report.plot_localised({city: res}, tmp / "localised_vs_length.png")
        return ["localised_vs_length.png"]

    path = write(version, exp, run, res, report.markdown({city: res}), extra)
    res["path"] = str(path)
    return res


def _extended(version: Any, exp: Experiment, base: Config | None, show_progress: bool
              ) -> dict[str, Any]:
    from bsdpipe.evaluate.extended import compare, render_compare

    res = compare(version, show_progress=show_progress, **extended_args(exp, base))
    run = exp.run or f"extended-s{exp.routes.seed}-n{exp.routes.count}-q{exp.world.q:g}-" \
                     f"{exp.digest()}"
    md = "# Extended methods beside the paper's\n\n```\n" + render_compare(res) + "\n```\n"
    res["path"] = str(write(version, exp, run, res, md))
    return res


def _inmap(version: Any, exp: Experiment, show_progress: bool) -> dict[str, Any]:
    from bsdpipe.evaluate import knowing
    from bsdpipe.localise.beyond.inmap import InMapConfig
    from bsdpipe.store.artifacts import city_of
    from bsdpipe.store.warehouse import Warehouse

    kw = cityscale_args(exp)  # the same simulation, assumptions and filter names
    configs = kw["configs"]
    if len(configs) != 1:
        raise ConfigError(f"experiment.methods: driver 'inmap' evaluates one filter, got "
                          f"{configs}.")
    wh = Warehouse(city_of(version).root)
    others = [wh.current(c) for c in exp.world.other_cities]
    res = knowing.evaluate(version, configs[0], others, n_routes=exp.routes.count,
                           length=exp.routes.length, seed=exp.routes.seed,
                           tune_seed=exp.tuning_seed, n_tune=exp.routes.tuning_count,
                           sim=kw["sim"], ass=kw["ass"],
                           inmap=InMapConfig(evidence_nats=exp.assumptions.evidence_nats),
                           prior_nats=tuple(exp.assumptions.prior_nats),
                           max_false_tune_pct=exp.threshold.max_false_pct,
                           hold=exp.threshold.hold, jump_at=exp.world.jump_at,
                           show_progress=show_progress, bound=exp.threshold.bound,
                           z=exp.threshold.z)
    run = exp.run or f"inmap-s{exp.routes.seed}-n{exp.routes.count}-{exp.digest()}"
    res["path"] = str(write(version, exp, run, res, knowing.markdown(res)))
    return res


def run(version: Any, exp: Experiment, base: Config | None = None,
        show_progress: bool = True, figures: bool = True) -> dict[str, Any]:
    """Run an experiment on a published version and write it (:func:`write`); returns the
    driver's summary with ``path``. ``base``: the ``[localise]`` / ``[extended]`` /
    ``[offmap]`` settings the paper and extended drivers start from (a ``--config`` file)."""
    if exp.driver == "paper":
        return _paper(version, exp, base, show_progress, figures)
    if exp.driver == "extended":
        return _extended(version, exp, base, show_progress)
    if exp.driver == "robust":
        return _robust(version, exp, show_progress)
    if exp.driver == "inmap":
        return _inmap(version, exp, show_progress)
    return _cityscale(version, exp, show_progress)


# ---------------------------------------------------------------------------------------
# the one writer
# ---------------------------------------------------------------------------------------
def metric_rows(result: Any) -> list[dict[str, Any]]:
    """Every percentage with its interval in a driver's result, one row each: the dotted path
    of the metric, the method / configuration it belongs to, pct, lo, hi, k, n."""
    rows: list[dict[str, Any]] = []

    def method_of(d: dict[str, Any], cur: str | None) -> str | None:
        for k in ("method", "label", "config"):
            if isinstance(d.get(k), str):
                return d[k]
        return cur

    def walk(x: Any, path: list[str], method: str | None) -> None:
        if isinstance(x, dict):
            if "pct" in x and ("ci95" in x or "lo" in x):
                lo, hi = (x["ci95"] if "ci95" in x else (x.get("lo"), x.get("hi")))
                rows.append({"method": method, "metric": ".".join(path),
                             "pct": _num(x["pct"]), "lo": _num(lo), "hi": _num(hi),
                             "k": x.get("k"), "n": x.get("n")})
                return
            m = method_of(x, method)
            for k, v in x.items():
                if not str(k).startswith("_"):
                    walk(v, [*path, str(k)], m if k != "configs" else None)
        elif isinstance(x, list):
            for i, v in enumerate(x):
                walk(v, [*path, str(i)], method)

    walk(result, [], None)
    return rows


def _num(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return None if math.isnan(v) else v


def to_toml(exp: Experiment) -> str:
    """The resolved experiment as an ``[experiment]`` TOML table: every key its driver reads
    (None values left out), so that :func:`resolve` of it gives the same experiment."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{json.dumps(k)} = {val(x)}" for k, x in v.items()) + "}"
        return json.dumps(str(v))

    d, used = exp.to_dict(), USED[exp.driver]
    lines = ["[experiment]"]
    lines += [f"{k} = {val(v)}" for k, v in d.items()
              if k in used and not isinstance(v, dict) and v is not None]
    for sec in ("routes", "world", "assumptions", "threshold"):
        keys = [(k, v) for k, v in d[sec].items() if f"{sec}.{k}" in used and v is not None]
        if keys:
            lines += ["", f"[experiment.{sec}]", *[f"{k} = {val(v)}" for k, v in keys]]
    return "\n".join(lines) + "\n"


def write(version: Any, exp: Experiment, run_name: str, result: dict[str, Any], report_md: str,
          extra: Any = None) -> Path:
    """Write a run into the city's ``artifacts/eval/<run_name>/`` atomically: experiment.toml,
    summary.json, results.parquet, report.md (+ whatever ``extra(tmp)`` writes: figures)."""
    import polars as pl

    from bsdpipe.store import artifacts, parquet_meta

    area = artifacts.Artifacts.of(version)
    rows = metric_rows(result)
    info = {"run": run_name, "driver": exp.driver, "routes": exp.routes.count,
            "observations": exp.world.observations}
    with area.write("eval", run_name, version, inputs={"experiment": exp.to_dict()},
                    info=info) as tmp:
        (tmp / "experiment.toml").write_text(to_toml(exp))
        frame = pl.DataFrame(rows, schema={"method": pl.Utf8, "metric": pl.Utf8,
                                           "pct": pl.Float64, "lo": pl.Float64,
                                           "hi": pl.Float64, "k": pl.Int64, "n": pl.Int64})
        parquet_meta.write_polars(frame, tmp / "results.parquet", "eval/metrics",
                                  manifest=version.manifest())
        figures = extra(tmp) if extra is not None else []
        summary = {**to_jsonable(result), "experiment": exp.to_dict(), "figures": figures,
                   "observations": exp.world.observations}
        (tmp / "summary.json").write_text(json.dumps(summary, indent=1, default=str))
        label = ("observations: simulated" if exp.world.observations == "simulated" else
                 f"observations: estimated from images ({', '.join(exp.world.estimates)})")
        (tmp / "report.md").write_text(f"{report_md.rstrip()}\n\n{label}. {OSM_CREDIT}\n")
    return area.path("eval", run_name)
