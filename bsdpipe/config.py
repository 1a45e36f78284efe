"""Strict, frozen configuration with named presets.

Every stage reads only its own section. Unknown keys are rejected (``Config.from_dict``),
cross-field checks live in ``__post_init__`` and say in one sentence what is wrong.
``Config.digest()`` names outputs so two settings never overwrite each other.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from .errors import ConfigError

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
    exclude_tunnels: bool = True  # tunnel=* other than "no", covered=yes: no street-level view
    building_roof: bool = False  # building=roof (canopies) counts as a building
    building_parts: bool = False  # building:part ways count as buildings
    allow_no_buildings: bool = False  # an extract with no buildings is an error unless True

    def __post_init__(self) -> None:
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

    def __post_init__(self) -> None:
        _check(self.spacing_m > 0, f"graph.spacing_m must be > 0, got {self.spacing_m}.")
        _check(0 < self.turn_threshold_deg <= 180,
               f"graph.turn_threshold_deg must be in (0, 180], got {self.turn_threshold_deg}.")


@dataclass(frozen=True)
class DescriptorConfig:
    radius_m: float = 30.0
    min_junction_m: float = 1.0
    junction_sector_deg: float = 90.0
    gap_sector_deg: float = 90.0
    gap_ray_step_deg: float = 5.0
    gap_min_open_rays: int = 3

    def __post_init__(self) -> None:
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
    shard_start_nodes: int = 2000  # start nodes per enumeration shard (bounds memory)
    zstd_level: int = 9

    def __post_init__(self) -> None:
        _check(1 <= self.max_len <= 48,
               f"routes.max_len (M) must be in 1..48 (192-bit descriptor, 64-bit turn pattern), "
               f"got {self.max_len}.")
        _check(self.shard_start_nodes >= 1,
               f"routes.shard_start_nodes must be >= 1, got {self.shard_start_nodes}.")


@dataclass(frozen=True)
class Config:
    map: MapConfig = field(default_factory=MapConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    descriptors: DescriptorConfig = field(default_factory=DescriptorConfig)
    routes: RouteConfig = field(default_factory=RouteConfig)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> "Config":
        """Build a config from nested dicts; unknown sections or keys are an error."""
        return _from_dict(cls, data or {}, "config")

    def to_dict(self) -> dict[str, Any]:
        return _to_jsonable(dataclasses.asdict(self))

    def replace(self, **sections: Any) -> "Config":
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


def _to_jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v) for v in x]
    return x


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
