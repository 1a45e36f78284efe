"""Exceptions raised by bsdpipe. Each message names the input, what was wrong and what to do."""

from __future__ import annotations


class BsdpipeError(ValueError):
    """Base class: every error bsdpipe raises on bad input or config."""


class InputError(BsdpipeError):
    """An input file, table or argument is missing, unreadable or inconsistent."""


class ConfigError(BsdpipeError):
    """A configuration value is out of range or inconsistent with another."""


class SchemaError(BsdpipeError):
    """A table does not have the columns, types or invariants the data contract requires."""


class WarehouseError(BsdpipeError):
    """A warehouse (or a stage inside it) is missing, half-written or from another schema."""


def raise_all(problems: list[str], exc: type[BsdpipeError] = InputError, prefix: str = "") -> None:
    """Raise one error listing every problem found (validators collect, then raise once)."""
    if problems:
        head = f"{prefix}: " if prefix else ""
        if len(problems) == 1:
            raise exc(head + problems[0])
        raise exc(head + f"{len(problems)} problems:\n  - " + "\n  - ".join(problems))
