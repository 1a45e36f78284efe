"""City registry (``bsdpipe/ingest/cities.toml``): name, bbox, OSM source, config preset, schedule.

``load_registry()`` reads and validates the whole file once (every problem is collected and
reported in one :class:`~bsdpipe.core.errors.ConfigError`); ``Registry.get(name)`` returns a
:class:`CityEntry` or raises :class:`~bsdpipe.core.errors.InputError` for an unknown city. The
registry used is ``$BSDPIPE_CITIES`` if set, else the file shipped in the package.
"""

from __future__ import annotations

import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bsdpipe.core.config import PRESETS, Config, preset
from bsdpipe.core.errors import BsdpipeError, ConfigError, InputError, raise_all
from bsdpipe.store.warehouse import check_city

DEFAULT_REGISTRY = Path(__file__).with_name("cities.toml")
DEFAULT_OVERPASS = "https://overpass-api.de/api/interpreter"
DEFAULT_SCHEDULE = "0 3 * * 0"  # weekly, Sunday 03:00 UTC

_CITY_KEYS = {"title", "bbox", "preset", "config", "schedule", "keep", "source", "max_age"}
_SOURCE_KEYS = {"file", "url", "sha256", "overpass", "replication", "replication_sequence"}
_DEFAULT_KEYS = {"preset", "schedule", "keep", "overpass_url"}
_SHA = re.compile(r"^[0-9a-f]{64}$")
# minute, hour, day of month, month, day of week (0 or 7 = Sunday)
_CRON_RANGES = ((0, 59), (0, 23), (1, 31), (1, 12), (0, 7))
_CRON_NAMES = ("minute", "hour", "day-of-month", "month", "day-of-week")


@dataclass(frozen=True)
class Source:
    """Where a city's OSM extract comes from (see cities.toml for the meaning of each key)."""

    file: str | None = None
    url: str | None = None
    sha256: str | None = None
    overpass: str | None = None  # endpoint URL, resolved from `true` to the default endpoint
    # a replication server (its state.txt and change files): the scheduled job applies its
    # diffs to the published version instead of rebuilding from a new extract
    replication: str | None = None
    # the server's sequence the extract is at, when its header records none (first update)
    replication_sequence: int | None = None

    @property
    def downloadable(self) -> bool:
        return self.url is not None or self.overpass is not None

    def describe(self) -> str:
        parts = []
        if self.file:
            parts.append(f"file {self.file}")
        if self.url:
            parts.append(f"url {self.url}")
        if self.overpass:
            parts.append(f"overpass {self.overpass}")
        if self.replication:
            parts.append(f"replication {self.replication}")
        return ", ".join(parts)


@dataclass(frozen=True)
class CityEntry:
    name: str
    bbox: tuple[float, float, float, float]  # west, south, east, north
    source: Source
    preset: str = "paper"
    title: str = ""
    schedule: str = DEFAULT_SCHEDULE
    keep: int = 3
    overrides: dict[str, Any] = field(default_factory=dict)
    #: a downloaded extract older than this (seconds) is checked with the server again
    max_age_s: float | None = None

    def config(self) -> Config:
        """The build config: the preset with this city's overrides applied."""
        cfg = preset(self.preset)
        return cfg.replace(**self.overrides) if self.overrides else cfg

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "title": self.title, "bbox": list(self.bbox),
            "preset": self.preset, "config": self.overrides, "schedule": self.schedule,
            "keep": self.keep, "max_age_s": self.max_age_s,
            "source": {k: v for k, v in vars(self.source).items() if v is not None},
        }


@dataclass(frozen=True)
class Registry:
    path: Path
    cities: dict[str, CityEntry]

    def names(self) -> list[str]:
        return sorted(self.cities)

    def get(self, name: str) -> CityEntry:
        if name not in self.cities:
            hint = f"known cities: {', '.join(self.names())}" if self.cities else "it is empty"
            raise InputError(
                f"city {name!r} is not in the registry {self.path} ({hint}); add a "
                f"[cities.{name}] table with bbox and source, or pass `osm` FILE."
            )
        return self.cities[name]

    def __contains__(self, name: object) -> bool:
        return name in self.cities

    def __iter__(self):
        return iter(self.cities[n] for n in self.names())


def registry_path(path: str | Path | None = None) -> Path:
    if path is not None:
        return Path(path)
    env = os.environ.get("BSDPIPE_CITIES")
    return Path(env) if env else DEFAULT_REGISTRY


def load_registry(path: str | Path | None = None) -> Registry:
    """Read and validate a registry file; all problems are reported in one ConfigError."""
    p = registry_path(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"city registry {p}: no such file; set $BSDPIPE_CITIES or pass an "
                         "existing cities.toml.") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"city registry {p}: not valid TOML ({e}); fix the file.") from None
    return parse_registry(data, p)


def parse_registry(data: dict[str, Any], path: str | Path = "<registry>") -> Registry:
    p = Path(path)
    problems: list[str] = []
    unknown = sorted(set(data) - {"defaults", "cities"})
    if unknown:
        problems.append(f"unknown top-level table(s) {unknown}; expected [defaults] and [cities.<name>]")
    defaults = data.get("defaults", {})
    if not isinstance(defaults, dict):
        problems.append("[defaults] must be a table")
        defaults = {}
    bad = sorted(set(defaults) - _DEFAULT_KEYS)
    if bad:
        problems.append(f"[defaults]: unknown key(s) {bad}; known: {sorted(_DEFAULT_KEYS)}")
    cities_raw = data.get("cities", {})
    if not isinstance(cities_raw, dict):
        problems.append("[cities] must be a table of [cities.<name>] tables")
        cities_raw = {}
    cities: dict[str, CityEntry] = {}
    for name, raw in cities_raw.items():
        entry = _parse_city(name, raw, defaults, problems)
        if entry is not None:
            cities[name] = entry
    raise_all(problems, ConfigError, prefix=f"city registry {p}")
    return Registry(p, cities)


def _parse_city(name: str, raw: Any, defaults: dict[str, Any], problems: list[str]) -> CityEntry | None:
    where = f"[cities.{name}]"
    n0 = len(problems)
    try:
        check_city(name)
    except InputError as e:
        problems.append(f"{where}: {e}")
    if not isinstance(raw, dict):
        problems.append(f"{where} must be a table")
        return None
    bad = sorted(set(raw) - _CITY_KEYS)
    if bad:
        problems.append(f"{where}: unknown key(s) {bad}; known: {sorted(_CITY_KEYS)}")

    bbox = _parse_bbox(raw.get("bbox"), where, problems)
    source = _parse_source(raw.get("source"), where, defaults, problems)

    preset_name = raw.get("preset", defaults.get("preset", "paper"))
    if preset_name not in PRESETS:
        problems.append(f"{where}: unknown preset {preset_name!r}; choose from {sorted(PRESETS)}")
    overrides = raw.get("config", {})
    if not isinstance(overrides, dict) or not all(isinstance(v, dict) for v in overrides.values()):
        problems.append(f"{where}: config must be a table of sections, e.g. "
                        "config.graph = { spacing_m = 5.0 }")
        overrides = {}
    schedule = raw.get("schedule", defaults.get("schedule", DEFAULT_SCHEDULE))
    cron_problem = check_cron(schedule)
    if cron_problem:
        problems.append(f"{where}: schedule {schedule!r}: {cron_problem}")
    keep = raw.get("keep", defaults.get("keep", 3))
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        problems.append(f"{where}: keep must be an integer >= 1, got {keep!r}")
    title = raw.get("title", "")
    max_age = None
    if "max_age" in raw or "max_age" in defaults:
        try:
            max_age = parse_max_age(raw.get("max_age", defaults.get("max_age")))
        except ValueError as e:
            problems.append(f"{where}: {e}")
    if len(problems) > n0:
        return None
    entry = CityEntry(name=name, bbox=bbox, source=source, preset=preset_name, title=str(title),
                      schedule=schedule, keep=keep, overrides=overrides, max_age_s=max_age)
    try:
        entry.config()
    except BsdpipeError as e:
        problems.append(f"{where}: config: {e}")
        return None
    return entry


def _parse_bbox(value: Any, where: str, problems: list[str]):
    if value is None:
        problems.append(f"{where}: no bbox; add bbox = [west, south, east, north] in WGS84 degrees "
                        "(see ../shared/data/osm/SOURCES.md for the shipped extracts)")
        return None
    if (not isinstance(value, list) or len(value) != 4
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        problems.append(f"{where}: bbox must be 4 numbers [west, south, east, north], got {value!r}")
        return None
    w, s, e, n = (float(v) for v in value)
    if not all(math.isfinite(v) for v in (w, s, e, n)):
        problems.append(f"{where}: bbox has a non-finite value: {value!r}")
        return None
    if not (-180 <= w < e <= 180):
        problems.append(f"{where}: bbox west {w} must be < east {e}, both in [-180, 180] "
                        "(order is [west, south, east, north])")
    if not (-90 <= s < n <= 90):
        problems.append(f"{where}: bbox south {s} must be < north {n}, both in [-90, 90] "
                        "(order is [west, south, east, north])")
    return (w, s, e, n)


def _parse_source(value: Any, where: str, defaults: dict[str, Any], problems: list[str]):
    if value is None:
        problems.append(f"{where}: no source; add source = {{ file = \"NAME.osm.pbf\" }} and/or "
                        "url = \"https://...osm.pbf\" or overpass = true")
        return None
    if isinstance(value, str):
        value = {"file": value}
    if not isinstance(value, dict):
        problems.append(f"{where}: source must be a table (file / url / sha256 / overpass), got {value!r}")
        return None
    bad = sorted(set(value) - _SOURCE_KEYS)
    if bad:
        problems.append(f"{where}: source: unknown key(s) {bad}; known: {sorted(_SOURCE_KEYS)}")
    file, url, sha, op = (value.get(k) for k in ("file", "url", "sha256", "overpass"))
    n0 = len(problems)
    for k, v in (("file", file), ("url", url)):
        if v is not None and (not isinstance(v, str) or not v):
            problems.append(f"{where}: source.{k} must be a non-empty string, got {v!r}")
    if url is not None and isinstance(url, str) and not re.match(r"^(https?|file)://", url):
        problems.append(f"{where}: source.url {url!r} must start with http://, https:// or file://")
    rep, rseq = value.get("replication"), value.get("replication_sequence")
    if rep is not None and (not isinstance(rep, str) or not re.match(r"^(https?|file)://", rep)):
        problems.append(f"{where}: source.replication must be a replication server URL starting "
                        f"with http://, https:// or file://, got {rep!r}")
    if rseq is not None and (isinstance(rseq, bool) or not isinstance(rseq, int) or rseq < 0):
        problems.append(f"{where}: source.replication_sequence must be an integer >= 0 (the "
                        f"server's sequence the extract is at), got {rseq!r}")
    elif rseq is not None and rep is None:
        problems.append(f"{where}: source.replication_sequence belongs to a replication server; "
                        "there is no source.replication")
    if sha is not None:
        if not isinstance(sha, str) or not _SHA.match(sha.lower()):
            problems.append(f"{where}: source.sha256 must be 64 hex digits, got {sha!r}")
        elif url is None:
            problems.append(f"{where}: source.sha256 checks the file downloaded from source.url; "
                            "there is no url")
    if op is True:
        op = defaults.get("overpass_url", DEFAULT_OVERPASS)
    elif op is False:
        op = None
    elif op is not None and (not isinstance(op, str) or not re.match(r"^https?://", op)):
        problems.append(f"{where}: source.overpass must be true/false or an http(s) endpoint URL, "
                        f"got {op!r}")
    if len(problems) > n0:
        return None
    if not (file or url or op):
        problems.append(f"{where}: source names no file, url or overpass endpoint; give at least one")
        return None
    return Source(file=file, url=url, sha256=sha.lower() if sha else None, overpass=op,
                  replication=rep, replication_sequence=rseq)


_AGE_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 604800}


def parse_max_age(value: Any) -> float:
    """``max_age``: seconds (a number) or text like ``"12h"``, ``"7d"``, ``"2w"``."""
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value >= 0:
        return float(value)
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([smhdw])\s*", str(value)) if isinstance(value, str) \
        else None
    if m is None:
        raise ValueError(f"max_age {value!r}: give seconds or a number with a unit s/m/h/d/w "
                         "(e.g. \"7d\")")
    return float(m[1]) * _AGE_UNITS[m[2]]


_cron_parser = None
_CRON_ALIASES = {"@yearly": "0 0 1 1 *", "@annually": "0 0 1 1 *", "@monthly": "0 0 1 * *",
                 "@weekly": "0 0 * * 0", "@daily": "0 0 * * *", "@midnight": "0 0 * * *",
                 "@hourly": "0 * * * *"}
_CRON_WORDS = ({}, {}, {}, {m: str(i) for i, m in enumerate(
    ("jan", "feb", "mar", "apr", "may", "jun", "jul", "aug", "sep", "oct", "nov", "dec"), 1)},
    {d: str(i) for i, d in enumerate(("sun", "mon", "tue", "wed", "thu", "fri", "sat"))})


def set_cron_parser(parse) -> None:
    """Delegate schedule checks to ``parse(expr)`` (raises ValueError when invalid), e.g. the
    scheduler's own cron parser; None restores the built-in check."""
    global _cron_parser
    _cron_parser = parse


def check_cron(expr: Any) -> str | None:
    """None if ``expr`` is a valid cron expression, else what is wrong.

    With a parser installed by ``set_cron_parser`` that parser decides. The built-in check
    takes 5 fields (minute hour day month weekday) of '*', N, N-M, lists and /STEP, month and
    weekday names (JAN, SUN, ...) and the aliases @yearly @monthly @weekly @daily @hourly."""
    if not isinstance(expr, str):
        return "must be a string of 5 cron fields"
    if _cron_parser is not None:
        try:
            _cron_parser(expr)
        except ValueError as e:
            return str(e).splitlines()[0] if str(e) else "not a valid cron expression"
        return None
    expr = _CRON_ALIASES.get(expr.strip().lower(), expr)
    fields_ = expr.split()
    if len(fields_) != 5:
        return f"has {len(fields_)} fields; a cron expression has 5 (minute hour day month weekday)"
    for text, (lo, hi), what, words in zip(fields_, _CRON_RANGES, _CRON_NAMES, _CRON_WORDS):
        shown = text
        for w, num in words.items():
            text = re.sub(rf"(?i)\b{w}\b", num, text)
        for part in text.split(","):
            m = re.fullmatch(r"(\*|(\d+)(?:-(\d+))?)(?:/(\d+))?", part)
            if not m:
                return f"{what} field {shown!r} is not '*', N, N-M or a list of these (with /STEP)"
            nums = [int(g) for g in (m.group(2), m.group(3)) if g is not None]
            if any(not lo <= x <= hi for x in nums):
                return f"{what} field {shown!r} is outside {lo}-{hi}"
            if len(nums) == 2 and nums[0] > nums[1]:
                return f"{what} field {shown!r}: range start after end"
            if m.group(4) is not None and int(m.group(4)) == 0:
                return f"{what} field {shown!r}: step 0"
    return None
