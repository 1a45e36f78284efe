"""What the evaluation commands share: ``--preset`` / ``--experiment FILE`` / ``--set KEY=VALUE``,
each command's flags as overrides of one experiment key, and the library's key names in an
error turned back into the flag the user typed."""

from __future__ import annotations

import argparse
import contextlib
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

#: (flag, dest, experiment key, convert) of a command's flags
Flag = tuple[str, str, str, Callable[[Any], Any] | None]


def add_experiment_args(p: argparse.ArgumentParser, preset: str | None) -> None:
    from bsdpipe.evaluate.experiment import presets

    p.add_argument("--preset", default=preset,
                   help=f"experiment preset, one of {presets()} (bsdpipe/evaluate/presets/; "
                        f"default {preset})")
    p.add_argument("--experiment", type=Path, metavar="FILE",
                   help="TOML file with an [experiment] table over the preset")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="set_",
                   help="override one experiment key, e.g. --set routes.count=50 --set "
                        "world.q_junction=0.6 (repeatable; after the preset, the file and "
                        "the flags)")


def numbers(value: str | None, flag: str, what: str) -> list[float] | None:
    """A comma-separated option as floats (None when not given); one clear error otherwise."""
    from bsdpipe.core.errors import InputError

    if value is None:
        return None
    try:
        return [float(x) for x in value.split(",") if x.strip()]
    except ValueError:
        raise InputError(f"{flag} {value!r}: comma-separated {what}.") from None


def names(value: str | None) -> list[str] | None:
    return None if value is None else [x.strip() for x in value.split(",") if x.strip()]


def resolve(args: argparse.Namespace, flags: Sequence[Flag],
            extra: dict[str, Any] | None = None) -> Any:
    """The experiment of ``--preset``, ``--experiment``, the command's flags and ``--set``;
    a ConfigError names the flag where one sets the key."""
    from bsdpipe.core.errors import ConfigError
    from bsdpipe.evaluate import experiment as ex

    over: dict[str, Any] = dict(extra or {})
    for _flag, dest, key, conv in flags:
        v = getattr(args, dest, None)
        if v is not None:
            over[key] = conv(v) if conv else v
    for item in getattr(args, "set_", None) or []:
        k, v = ex.parse_override(item)
        over[k] = v
    try:
        return ex.resolve(args.preset, getattr(args, "experiment", None), over)
    except ConfigError as e:
        raise ConfigError(flag_names(str(e), flags)) from None


@contextlib.contextmanager
def flags_in_errors(flags: Sequence[Flag]) -> Iterator[None]:
    """Library errors raised inside name the flags (:func:`flag_names`)."""
    from bsdpipe.core.errors import BsdpipeError

    try:
        yield
    except BsdpipeError as e:
        raise type(e)(flag_names(str(e), flags)) from None


def flag_names(msg: str, flags: Sequence[Flag]) -> str:
    """``experiment.routes.tuning_count must be ...`` -> ``--tune-routes must be ...``."""
    import re

    for flag, _dest, key, _conv in sorted(flags, key=lambda f: -len(f[2])):
        msg = re.sub(rf"experiment\.{re.escape(key)}(?!\w|\.\w)", flag, msg)
    return msg
