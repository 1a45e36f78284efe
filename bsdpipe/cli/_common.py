"""Argument helpers shared by CLI modules (config presets/files, bbox parsing)."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from bsdpipe.core.config import Config, preset
from bsdpipe.core.errors import ConfigError, InputError


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", help="config preset: paper | paper-service (default paper)")
    p.add_argument("--config", type=Path, help="TOML file of config sections overriding the preset")
    p.add_argument("--service", action="store_true", help="include highway=service roads")
    p.add_argument("--spacing", type=float, help="location spacing in metres (default 10)")
    p.add_argument("--turn-threshold", type=float, help="turn threshold tau in degrees (default 60)")
    p.add_argument("--turn-rule", choices=(">=", ">", "ge", "gt"),
                   help="a turn is a heading change >= tau (default, 'ge') or strictly > tau "
                        "('gt'; the StreetLearn authors' test); recorded in the graph manifest")
    p.add_argument("--max-len", type=int, help="longest route M (default 40)")
    p.add_argument("--respect-oneway", action="store_true", help="one-way roads get one node per location")
    p.add_argument("--allow-no-buildings", action="store_true",
                   help="accept an extract without buildings (every gap bit is then 0)")


def load_config(path: Path | None, base: Config | None = None) -> Config:
    """``base`` (the paper preset by default) with the sections of a TOML file merged in
    (sub-tables, e.g. ``[vision.render]``, merged key by key; unknown sections or keys are
    one ConfigError)."""
    cfg = base or preset("paper")
    if path is None:
        return cfg
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"config file {path}: no such file.") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {path}: not valid TOML ({e}).") from None
    merged = cfg.to_dict()
    data.pop("experiment", None)  # an evaluation's protocol (bsdpipe.evaluate.experiment)
    for k, v in data.items():
        if k not in merged or not isinstance(v, dict):
            raise ConfigError(f"config file {path}: unknown section [{k}]; "
                              f"known: {sorted(merged)}.")
    return Config.from_dict(_deep_merge(merged, data))


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) \
            else v
    return out


#: the config options of add_config_args with their "not given" values
_CONFIG_FLAGS = {"preset": None, "config": None, "service": False, "spacing": None,
                 "turn_threshold": None, "turn_rule": None, "max_len": None,
                 "respect_oneway": False,
                 "allow_no_buildings": False}


def config_given(args: argparse.Namespace) -> bool:
    """True if any config option (preset, file or flag) was given on the command line."""
    return any(getattr(args, k, v) != v for k, v in _CONFIG_FLAGS.items())


def config_from_args(args: argparse.Namespace) -> Config:
    cfg = load_config(getattr(args, "config", None), preset(args.preset or "paper"))
    over: dict[str, dict] = {}
    if getattr(args, "service", False) and "service" not in cfg.map.road_classes:
        over.setdefault("map", {})["road_classes"] = [*cfg.map.road_classes, "service"]
    if getattr(args, "allow_no_buildings", False):
        over.setdefault("map", {})["allow_no_buildings"] = True
    if getattr(args, "spacing", None) is not None:
        over.setdefault("graph", {})["spacing_m"] = args.spacing
    if getattr(args, "turn_threshold", None) is not None:
        over.setdefault("graph", {})["turn_threshold_deg"] = args.turn_threshold
    if getattr(args, "turn_rule", None) is not None:
        over.setdefault("graph", {})["turn_rule"] = {"ge": ">=", "gt": ">"}.get(args.turn_rule,
                                                                              args.turn_rule)
    if getattr(args, "respect_oneway", False):
        over.setdefault("graph", {})["respect_oneway"] = True
    if getattr(args, "max_len", None) is not None:
        over.setdefault("routes", {})["max_len"] = args.max_len
    return cfg.replace(**over) if over else cfg


def parse_bbox(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    try:
        w, s, e, n = (float(x) for x in text.split(","))
    except ValueError:
        raise InputError(f"--bbox {text!r}: expected four numbers W,S,E,N (lon/lat degrees).") from None
    problems = []
    if not (-180 <= w < e <= 180):
        problems.append("need -180 <= W < E <= 180")
    if not (-90 <= s < n <= 90):
        problems.append("need -90 <= S < N <= 90")
    if problems:
        raise InputError(f"--bbox {text!r}: " + "; ".join(problems) + ".")
    return (w, s, e, n)
