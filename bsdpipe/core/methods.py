"""The one registry of localisation method names (a leaf: it imports nothing of bsdpipe but
the errors).

The paper's methods search the route warehouse by Hamming distance (``turns``, ``bsd``,
``bsd+turns``); the methods beyond the paper score routes (``ll+*``, route database) or run a
forward filter over the graph (``hmm*``). Each extended method's spec says how it runs:
``kind`` (``db`` | ``hmm``), ``motion`` (what the motion model observes: ``signed`` turn
classes, ``turn`` flags, ``heading`` changes), ``rule`` (``posterior``: posterior mass near the
best location; ``consistency``: the paper's consistency criterion on the filter's best
paths), ``odometry`` (travelled distance observed), ``state`` (``edge``: positions along
edges rather than nodes) and ``field`` (positions scored against the map's BSD at the
position itself, ``bsdpipe.stages.bsdfield``, instead of the nearest node's).
"""

from __future__ import annotations

from collections.abc import Sequence

from bsdpipe.core.errors import ConfigError

#: the paper's methods (the evaluation's default)
PAPER_METHODS: tuple[str, ...] = ("turns", "bsd", "bsd+turns")

EXTENDED_METHODS: dict[str, dict[str, str]] = {
    "ll+signed": {"kind": "db", "motion": "signed"},
    "ll+turns": {"kind": "db", "motion": "turn"},
    "hmm": {"kind": "hmm", "motion": "signed", "rule": "posterior"},
    "hmm+heading": {"kind": "hmm", "motion": "heading", "rule": "posterior"},
    "hmm+viterbi": {"kind": "hmm", "motion": "signed", "rule": "consistency"},
    "hmm+odometry": {"kind": "hmm", "motion": "heading", "rule": "posterior", "odometry": "yes"},
    "hmm+edge": {"kind": "hmm", "motion": "heading", "rule": "posterior", "odometry": "yes",
                 "state": "edge"},
    "hmm+field": {"kind": "hmm", "motion": "heading", "rule": "posterior", "odometry": "yes",
                  "state": "edge", "field": "yes"},
}


def known_methods() -> tuple[str, ...]:
    """Every method the evaluation and the localiser accept."""
    return PAPER_METHODS + tuple(EXTENDED_METHODS)


def is_extended(method: str) -> bool:
    return method not in PAPER_METHODS


def check_methods(methods: Sequence[str], what: str = "methods") -> list[str]:
    """The method names, or one ConfigError naming the unknown ones and listing the known."""
    methods = list(methods)
    known = known_methods()
    bad = [m for m in methods if m not in known]
    if bad or not methods:
        raise ConfigError(f"{what}: unknown method(s) {bad or '(none given)'}; known methods: "
                          f"paper {list(PAPER_METHODS)}, extended {list(EXTENDED_METHODS)} "
                          "(e.g. --methods bsd+turns,ll+signed,hmm+heading).")
    return methods


def method_spec(name: str) -> dict[str, str]:
    """The spec of an extended method (ConfigError for any other name)."""
    if name not in EXTENDED_METHODS:
        raise ConfigError(f"extended method {name!r} unknown; choose from "
                          f"{list(EXTENDED_METHODS)}.")
    return EXTENDED_METHODS[name]
