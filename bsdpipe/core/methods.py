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

One grammar names every forward filter (:func:`parse`), whichever evaluation runs it:
``MATCHER+FACTOR+...`` with the matcher ``hmm`` (the extended methods' spelling) or ``bsd``
followed by at least one factor (the city-scale spelling), and factors from: map layers
(``LAYER_NAMES``), motion observations (``signed`` turn classes or ``heading`` changes;
``odometry``, ``compass``), the state (``edge``: positions along the edges; ``field``: scored
against the map's BSD field), the rule (``viterbi``: the consistency criterion on the best
paths) and at most one prior (``lastfix``, ``district``). ``hmm`` alone observes signed turns;
``hmm+odometry`` and the edge states observe heading changes too. Two names are one method when
their :func:`canonical` forms agree: ``hmm+heading`` = ``bsd+heading``, ``hmm`` =
``bsd+signed``, ``hmm+odometry+compass`` = ``bsd+heading+odometry+compass``. ``bsd`` alone
and ``bsd+turns`` stay the paper's search methods.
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
    """The registry names of ``methods`` (a filter may be named in either spelling of the
    grammar), or one ConfigError naming the unknown ones and listing the known."""
    methods = [extended_name(m) for m in methods]  # bsd+heading is hmm+heading
    known = known_methods()
    bad = [m for m in methods if m not in known]
    if bad or not methods:
        raise ConfigError(f"{what}: unknown method(s) {bad or '(none given)'}; known methods: "
                          f"paper {list(PAPER_METHODS)}, extended {list(EXTENDED_METHODS)} "
                          "(e.g. `methods` bsd+turns,ll+signed,hmm+heading).")
    return methods


def method_spec(name: str) -> dict[str, str]:
    """The spec of an extended method (ConfigError for any other name)."""
    if name not in EXTENDED_METHODS:
        raise ConfigError(f"extended method {name!r} unknown; choose from "
                          f"{list(EXTENDED_METHODS)}.")
    return EXTENDED_METHODS[name]


# ---------------------------------------------------------------------------------------
# the filter grammar
# ---------------------------------------------------------------------------------------
#: map layers a filter can read beside the BSD, in canonical order (``bsdpipe.stages.layers``)
LAYER_NAMES: tuple[str, ...] = ("road", "oneway", "lanes", "signals", "crossing", "tree", "shop",
                                "height", "open")
MOTION_TOKENS: tuple[str, ...] = ("signed", "heading", "odometry", "compass")
STATE_TOKENS: tuple[str, ...] = ("edge", "field", "viterbi")
PRIOR_TOKENS: tuple[str, ...] = ("district", "lastfix")


def parse(name: str) -> dict:
    """The spec of a forward filter named in the grammar above: ``layers``, ``motion`` (the
    motion observations), ``odometry``, ``compass``, ``state`` (``node`` | ``edge``), ``field``,
    ``rule`` (``posterior`` | ``consistency``), ``prior`` (or None) and its ``canonical`` name;
    one ConfigError for a name outside the grammar or a paper / route-database method."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"method {name!r}: a name such as hmm+heading or bsd+road+heading.")
    toks = name.split("+")
    head, rest = toks[0], toks[1:]
    known = LAYER_NAMES + MOTION_TOKENS + STATE_TOKENS + PRIOR_TOKENS
    if name in PAPER_METHODS or head == "ll" or head not in ("hmm", "bsd") or (
            head == "bsd" and not rest):
        raise ConfigError(f"method {name!r} is not a forward filter: name one as hmm[+factors] "
                          f"or bsd+factors, factors from {list(known)}.")
    bad = [t for t in rest if t not in known]
    priors = [t for t in rest if t in PRIOR_TOKENS]
    if bad or len(set(rest)) != len(rest) or len(priors) > 1 or (
            "signed" in rest and "heading" in rest):
        raise ConfigError(f"method {name!r}: unknown or repeated factor(s) {bad or rest}; "
                          f"factors are layers {list(LAYER_NAMES)}, motion "
                          f"{list(MOTION_TOKENS)} (signed or heading, not both), state "
                          f"{list(STATE_TOKENS)} and at most one prior {list(PRIOR_TOKENS)}, "
                          "each once.")
    edge = "edge" in rest or "field" in rest
    odometry = "odometry" in rest or edge
    if "signed" in rest:
        turn = "signed"
    elif "heading" in rest or odometry or head == "bsd":
        turn = "heading" if ("heading" in rest or odometry) else None
    else:
        turn = "signed"  # hmm alone, hmm+viterbi: signed turn classes
    motion = [m for m in (turn, "odometry" if odometry else None,
                          "compass" if "compass" in rest else None) if m]
    spec = {"layers": [x for x in LAYER_NAMES if x in rest], "motion": motion,
            "odometry": odometry, "compass": "compass" in rest,
            "state": "edge" if edge else "node", "field": "field" in rest,
            "rule": "consistency" if "viterbi" in rest else "posterior",
            "prior": priors[0] if priors else None}
    extra = [t for t in STATE_TOKENS if t in rest and not (t == "edge" and "field" in rest)]
    spec["canonical"] = "+".join(["bsd", *spec["layers"], *motion, *extra,
                                  *([spec["prior"]] if spec["prior"] else [])])
    return spec


def canonical(name: str) -> str:
    """The one name of a method: a filter's canonical spelling (:func:`parse`), any other
    method's own name."""
    if name in PAPER_METHODS or name.startswith("ll+"):
        return name
    return parse(name)["canonical"]


def same_method(a: str, b: str) -> bool:
    return canonical(a) == canonical(b)


def extended_name(name: str) -> str:
    """The extended methods' registry name of ``name`` (``bsd+heading`` -> ``hmm+heading``), or
    ``name`` itself when it is not one of them."""
    if name in EXTENDED_METHODS or name in PAPER_METHODS:
        return name
    try:
        c = canonical(name)
    except ConfigError:
        return name
    for known in EXTENDED_METHODS:
        if EXTENDED_METHODS[known]["kind"] == "hmm" and canonical(known) == c:
            return known
    return name

