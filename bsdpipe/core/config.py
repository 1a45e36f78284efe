"""Strict, frozen configuration with named presets.

Every stage reads only its own section. Unknown keys are rejected (``Config.from_dict``),
cross-field checks live in ``__post_init__`` and say in one sentence what is wrong.
``Config.digest()`` names outputs so two settings never overwrite each other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from bsdpipe.core.defaults import Q, check_accuracy
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.jsonio import to_jsonable
from bsdpipe.core.methods import PAPER_METHODS, known_methods
from bsdpipe.core.vision_config import VisionConfig

# Highway classes, as a readable table (OrienterNet style). "car" is the default set.
HIGHWAY_CLASSES: dict[str, tuple[str, ...]] = {
    "car": (
        "motorway", "motorway_link", "trunk", "trunk_link", "primary", "primary_link",
        "secondary", "secondary_link", "tertiary", "tertiary_link",
        "residential", "unclassified", "living_street",
    ),
    "service": ("service",),
    "pedestrian": ("pedestrian", "footway", "path", "steps", "cycleway", "track"),
}


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass(frozen=True)
class MapConfig:
    """OSM ingest: which ways are roads, which are buildings."""

    road_classes: tuple[str, ...] = ("car",)  # keys of HIGHWAY_CLASSES
    exclude_tunnels: bool = True  # tunnel=* other than "no", covered=* (below): no street-level view
    # covered=* other than "no" (arcade, colonnade, yes, ...) hides a way like a tunnel;
    # False: only covered=yes does (the earlier rule)
    covered_any: bool = True
    building_roof: bool = False  # building=roof (canopies) counts as a building
    building_parts: bool = False  # building:part ways count as buildings
    allow_no_buildings: bool = False  # an extract with no buildings is an error unless True
    # Buildings and junctions up to this far (m) outside the clip box are kept, so that the
    # descriptors of locations near the edge see them; must be >= descriptors.radius_m.
    context_m: float = 50.0
    level_height_m: float = 3.0  # height_m = building:levels x this when there is no height tag

    def __post_init__(self) -> None:
        _check(self.context_m >= 0, f"map.context_m must be >= 0, got {self.context_m}.")
        _check(self.level_height_m > 0,
               f"map.level_height_m must be > 0, got {self.level_height_m}.")
        unknown = [c for c in self.road_classes if c not in HIGHWAY_CLASSES]
        _check(not unknown, f"map.road_classes: unknown class(es) {unknown}; "
                            f"choose from {sorted(HIGHWAY_CLASSES)}.")
        _check(len(self.road_classes) > 0, "map.road_classes must name at least one class.")

    @property
    def highways(self) -> frozenset[str]:
        return frozenset(h for c in self.road_classes for h in HIGHWAY_CLASSES[c])


@dataclass(frozen=True)
class GraphConfig:
    spacing_m: float = 10.0
    respect_oneway: bool = False  # the paper's adjacency matrix A is symmetric
    turn_threshold_deg: float = 60.0  # tau
    turn_rule: str = ">="  # a turn: heading change >= tau (DESIGN.md) or > tau (strictly)

    def __post_init__(self) -> None:
        _check(self.spacing_m > 0, f"graph.spacing_m must be > 0, got {self.spacing_m}.")
        _check(0 < self.turn_threshold_deg <= 180,
               f"graph.turn_threshold_deg must be in (0, 180], got {self.turn_threshold_deg}.")
        _check(self.turn_rule in (">=", ">"),
               f"graph.turn_rule must be '>=' or '>' (strictly greater), got {self.turn_rule!r}.")


@dataclass(frozen=True)
class DescriptorConfig:
    radius_m: float = 30.0
    min_junction_m: float = 1.0
    junction_sector_deg: float = 90.0
    gap_sector_deg: float = 90.0
    gap_ray_step_deg: float = 5.0
    gap_min_open_rays: int = 3
    touch_tolerance_m: float = 0.05  # buildings this close count as touching (no gap between)
    # a junction sets the F/B bits only of roads on the layer of one of its ways (a viaduct
    # does not see the crossing below it, nor the street a junction on the viaduct);
    # False: every junction in range counts, whatever its layer (the earlier rule)
    same_layer_junctions: bool = True

    def __post_init__(self) -> None:
        _check(self.touch_tolerance_m >= 0,
               f"descriptors.touch_tolerance_m must be >= 0, got {self.touch_tolerance_m}.")
        _check(self.radius_m > 0, f"descriptors.radius_m must be > 0, got {self.radius_m}.")
        _check(0 <= self.min_junction_m < self.radius_m,
               f"descriptors.min_junction_m must be in [0, radius_m), got {self.min_junction_m}.")
        _check(0 < self.junction_sector_deg <= 180,
               f"descriptors.junction_sector_deg must be in (0, 180], got {self.junction_sector_deg}.")
        _check(0 < self.gap_sector_deg <= 180,
               f"descriptors.gap_sector_deg must be in (0, 180], got {self.gap_sector_deg}.")
        _check(self.gap_ray_step_deg > 0 and self.gap_sector_deg % self.gap_ray_step_deg == 0,
               "descriptors.gap_ray_step_deg must be > 0 and divide gap_sector_deg, "
               f"got {self.gap_ray_step_deg}.")
        _check(self.gap_min_open_rays >= 1,
               f"descriptors.gap_min_open_rays must be >= 1, got {self.gap_min_open_rays}.")


@dataclass(frozen=True)
class RouteConfig:
    max_len: int = 40  # M
    shard_start_nodes: int = 65536  # start nodes per shard of the frontier reference builder
    zstd_level: int = 6  # path, d0..d2. London+service: 8.6 B/route at 6; 9 saves ~3% for 2x the time
    # start and tp columns: level 2 is as small as 6 there (B/row at 2 vs 6, lengths 40 and
    # 25-30: start 1.28/1.29 Vancouver, 1.38/1.36 London, 1.59/1.62 stitched 10x; tp
    # 0.12/0.12, 0.42/0.42, 0.22/0.22) at under half the time
    zstd_key_level: int = 2
    # target rows per (length, bucket) file, which picks n_buckets per length: ~one row group
    # per bucket, so an exact-tp query reads one file of <= ~2 row groups. Fewer, bigger
    # buckets compress better (London+service n=40: 1 bucket 7.5 B/route, 8 buckets 10.0).
    bucket_rows: int = 131072
    max_buckets: int = 4096  # n_buckets is a power of two <= this (files ~bucket_rows at any size)
    row_group_rows: int = 131072  # Parquet row group size (tp statistics prune row groups)
    max_frontier: int = 262144  # partial routes expanded at once (bounds enumeration memory)
    # peak memory the route stage may use (MB): a pass holds half of it in 48-byte rows
    # (bsdpipe.stages.passes)
    memory_mb: int = 4096

    def __post_init__(self) -> None:
        _check(1 <= self.max_len <= 64,
               f"routes.max_len (M) must be in 1..48, got {self.max_len}: a route has at least "
               "one node and the turn pattern is one uint64 (64 edges).")
        _check(self.max_len <= 48,
               f"routes.max_len (M) = {self.max_len} exceeds 48: the packed descriptor d0..d2 "
               "holds 192 bits = 48 steps of 4 bits (a 4th word is not supported); use M <= 48.")
        _check(self.shard_start_nodes >= 1,
               f"routes.shard_start_nodes must be >= 1, got {self.shard_start_nodes}.")
        _check(1 <= self.zstd_level <= 22,
               f"routes.zstd_level must be in 1..22, got {self.zstd_level}.")
        _check(1 <= self.zstd_key_level <= 22,
               f"routes.zstd_key_level must be in 1..22, got {self.zstd_key_level}.")
        _check(self.bucket_rows >= 1, f"routes.bucket_rows must be >= 1, got {self.bucket_rows}.")
        _check(1 <= self.max_buckets <= 4096 and self.max_buckets & (self.max_buckets - 1) == 0,
               f"routes.max_buckets must be a power of two in 1..4096, got {self.max_buckets}.")
        _check(self.memory_mb >= 256, f"routes.memory_mb must be >= 256, got {self.memory_mb}.")
        _check(self.max_frontier >= 1,
               f"routes.max_frontier must be >= 1, got {self.max_frontier}.")
        _check(self.row_group_rows >= 1024,
               f"routes.row_group_rows must be >= 1024, got {self.row_group_rows}.")


LOCALISE_METHODS = PAPER_METHODS  # the paper's methods (the evaluation's default)


_CRITERION = re.compile(r"^(paper|untied|margin:[0-9]{1,3}|confident:[0-9]{1,3})$")


#: largest number of evaluation test routes accepted (150 is the paper's; 1e5 x 40 nodes = 16 MB)
MAX_TEST_ROUTES = 100_000


@dataclass(frozen=True)
class LocaliseConfig:
    """Localiser (paper: "Localisation and bootstrapping") and evaluation (bsdpipe.evaluate)."""

    method: str = "bsd+turns"  # one of known_methods(), for the single-sequence localiser
    criterion: str = "paper"  # paper | untied | margin:N | confident:N (localise.Criterion)
    consistency_steps: int = 5  # successive steps whose best route overlaps the previous one
    consistency_share: float = 0.8  # overlap, as a share of the previous best route's locations
    k: int = 10  # candidates per query (second best, ties, margin)
    q: float = Q  # per-bit classifier accuracy: simulated flips and the likelihood ratio
    q_junction: float | None = None  # overrides q for the F/B junction bits
    q_gap: float | None = None  # overrides q for the L/R gap bits
    q_sweep: tuple[float, ...] = (0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85, 0.9, 0.95, 1.0)
    n_routes: int = 150  # test routes drawn by the evaluation
    route_len: int = 40  # nodes per test route (M)
    seed: int = 0
    methods: tuple[str, ...] = LOCALISE_METHODS  # evaluated side by side (known_methods())
    engine: str = "numpy"  # search engine: numpy | duckdb
    tracking: bool = True  # after localisation, slide a fixed-length window (paper)

    def __post_init__(self) -> None:
        names = (self.method, *self.methods)
        known = LOCALISE_METHODS if all(m in LOCALISE_METHODS for m in names) else known_methods()
        bad = [m for m in names if m not in known]
        _check(not bad, f"localise: unknown method(s) {bad}; known methods: paper "
               f"{list(LOCALISE_METHODS)}, extended {list(known[len(LOCALISE_METHODS):])}.")
        dup = sorted({m for m in self.methods if self.methods.count(m) > 1})
        _check(not dup, f"localise.methods names {dup} more than once; name each method once.")
        _check(len(self.methods) > 0, "localise.methods must name at least one method.")
        _check(bool(_CRITERION.match(self.criterion)),
               f"localise.criterion {self.criterion!r} unknown; use paper, untied, margin:N or "
               "confident:N (N bits, e.g. margin:2, confident:3).")
        _check(isinstance(self.consistency_steps, int) and self.consistency_steps >= 1,
               f"localise.consistency_steps must be an integer >= 1, got {self.consistency_steps}.")
        _check(0 < self.consistency_share <= 1,
               f"localise.consistency_share must be in (0, 1], got {self.consistency_share}.")
        _check(self.k >= 2, f"localise.k must be >= 2 (best and second best), got {self.k}.")
        for name in ("q", "q_junction", "q_gap"):
            check_accuracy(getattr(self, name), f"localise.{name}", optional=name != "q")
        _check(len(self.q_sweep) > 0, "localise.q_sweep: no accuracies given.")
        for v in self.q_sweep:
            check_accuracy(v, f"localise.q_sweep ({list(self.q_sweep)})")
        _check(self.n_routes >= 1, f"localise.n_routes must be >= 1, got {self.n_routes}.")
        _check(self.n_routes <= MAX_TEST_ROUTES,
               f"localise.n_routes = {self.n_routes} (--routes) is more than {MAX_TEST_ROUTES} "
               "test routes (their node table alone would not fit in memory, and 150 routes "
               "take seconds); evaluate fewer, or several runs with different --seed.")
        _check(self.route_len >= 2, f"localise.route_len must be >= 2, got {self.route_len}.")
        _check(isinstance(self.seed, int) and not isinstance(self.seed, bool)
               and 0 <= self.seed < 2**63,
               f"localise.seed (--seed) must be an integer in 0..2^63-1, got {self.seed!r}.")
        _check(self.engine in ("numpy", "duckdb"),
               f"localise.engine must be numpy or duckdb, got {self.engine!r}.")

    def bit_accuracy(self) -> tuple[float, float]:
        """(q_junction, q_gap): the per-bit accuracies, each defaulting to ``q``."""
        return (self.q if self.q_junction is None else self.q_junction,
                self.q if self.q_gap is None else self.q_gap)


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
    # the engine of every forward filter (hmm, hmm+heading, hmm+odometry, hmm+viterbi,
    # hmm+edge, hmm+field, and the calibrated ones): "fast" (sparse posterior, numba:
    # localise/beyond/fastfilter), the one engine; the dense filters (localise/beyond/hmm,
    # edge, calibrated) are its test reference, run by no driver
    filter_engine: str = "fast"
    prune_mass: float = 1e-9  # fast engine: posterior mass pruning may drop per step
    viterbi_beam_nats: float = 30.0  # fast engine: Viterbi beam
    # evaluate: the posterior rules' thresholds chosen on tuning routes (drawn with seed + 1000,
    # as many as the test routes and at least tune_routes, simulated the same way; the most
    # correct within 20 among those whose false rate meets tune_max_false_pct with one-sided
    # confidence: Wilson upper bound at tune_z, 0 = the rate itself; exact counts); false:
    # the fixed thresholds above
    tune_thresholds: bool = True
    tune_max_false_pct: float = 1.0
    tune_z: float = 1.0
    tune_routes: int = 150

    def __post_init__(self) -> None:
        if self.tune_z < 0 or self.tune_routes < 1:
            raise ConfigError(f"extended.tune_z must be >= 0 and tune_routes >= 1, got "
                              f"{self.tune_z}, {self.tune_routes}.")
        if not 0 <= self.tune_max_false_pct <= 100:
            raise ConfigError(f"extended.tune_max_false_pct must be a percentage, got "
                              f"{self.tune_max_false_pct}.")
        for name in ("db_threshold", "hmm_threshold"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                raise ConfigError(f"extended.{name} must be in (0, 1], got {v}.")
        if self.heading_noise_deg < 0:
            raise ConfigError(f"extended.heading_noise_deg must be >= 0, got "
                              f"{self.heading_noise_deg}.")
        if self.max_len < 1:
            raise ConfigError(f"extended.max_len must be >= 1, got {self.max_len}.")
        if self.filter_engine == "dense":
            raise ConfigError("extended.filter_engine 'dense': the dense filters are the fast "
                              "engine's test reference (tests compare the two), not an engine "
                              "the drivers run; use 'fast' (or leave the key out).")
        if self.filter_engine != "fast":
            raise ConfigError(f"extended.filter_engine must be 'fast', got "
                              f"{self.filter_engine!r}.")
        if not 0 <= self.prune_mass < 1 or not self.viterbi_beam_nats > 0:
            raise ConfigError(f"extended.prune_mass must be in [0, 1) and viterbi_beam_nats "
                              f"> 0, got {self.prune_mass}, {self.viterbi_beam_nats}.")


@dataclass(frozen=True)
class OffMapConfig:
    spacing_min_m: float = 6.0
    spacing_max_m: float = 14.0
    position_noise_m: float = 1.5
    heading_noise_deg: float = 5.0
    odometry_noise_m: float = 0.5
    captures: int = 40

    def __post_init__(self) -> None:
        if not 0 < self.spacing_min_m <= self.spacing_max_m:
            raise ConfigError(f"offmap: need 0 < spacing_min_m <= spacing_max_m, got "
                              f"{self.spacing_min_m}, {self.spacing_max_m}.")
        if self.position_noise_m < 0 or self.heading_noise_deg < 0:
            raise ConfigError("offmap: position_noise_m and heading_noise_deg must be >= 0.")
        if self.captures < 1:
            raise ConfigError(f"offmap: captures must be >= 1, got {self.captures}.")


@dataclass(frozen=True)
class Config:
    map: MapConfig = field(default_factory=MapConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    routes: RouteConfig = field(default_factory=RouteConfig)
    localise: LocaliseConfig = field(default_factory=LocaliseConfig)
    extended: ExtendedConfig = field(default_factory=ExtendedConfig)
    offmap: OffMapConfig = field(default_factory=OffMapConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> Config:
        """Build a config from nested dicts; unknown sections or keys are an error."""
        return _from_dict(cls, data or {}, "config")

    def to_dict(self) -> dict[str, Any]:
        return to_jsonable(dataclasses.asdict(self))

    def replace(self, **sections: Any) -> Config:
        """``cfg.replace(graph={"spacing_m": 5})``: a new config with some keys changed."""
        merged = self.to_dict()
        for name, values in sections.items():
            if name not in merged:
                raise ConfigError(f"config: unknown section {name!r}; known: {sorted(merged)}.")
            merged[name] = {**merged[name], **values}
        return Config.from_dict(merged)

    def digest(self, *sections: str) -> str:
        """Short sha256 of the given sections (all if none): names outputs, detects changes."""
        d = self.to_dict()
        if sections:
            d = {s: d[s] for s in sections}
        blob = json.dumps(d, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table of keys, got {type(data).__name__}.")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(known)}.")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = known[name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if is_dataclass(default):
            kwargs[name] = _from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            if isinstance(value, str):
                value = [v for v in value.split(",") if v]
            kwargs[name] = tuple(value)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{where}.{name}: expected true/false, got {value!r}.")
            kwargs[name] = value
        elif isinstance(default, (int, float)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ConfigError(f"{where}.{name}: expected a number, got {value!r}.")
            if isinstance(default, int) and not isinstance(default, bool):
                if float(value) != int(value):
                    raise ConfigError(f"{where}.{name}: expected an integer, got {value!r}.")
                value = int(value)
            kwargs[name] = type(default)(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def dataclass_from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    """A frozen config dataclass from nested dicts, with the checks of :meth:`Config.from_dict`
    (unknown keys, types); ``where`` names the table in errors."""
    return _from_dict(cls, data, where)


PRESETS: dict[str, dict[str, Any]] = {
    # The paper's settings: 30 m radius, quadrant sectors, tau 60 deg, M 40, car roads.
    "paper": {},
    # The same with service roads (more locations; closer to GSV's coverage).
    "paper-service": {"map": {"road_classes": ["car", "service"]}},
}


def preset(name: str) -> Config:
    if name not in PRESETS:
        raise ConfigError(f"unknown config preset {name!r}; choose from {sorted(PRESETS)}.")
    return Config.from_dict(PRESETS[name])
