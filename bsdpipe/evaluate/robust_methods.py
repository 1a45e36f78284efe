"""The forward filters and observation models the calibrated evaluation
(``bsdpipe.evaluate.robust``) runs, by name in either spelling of the method grammar."""

from __future__ import annotations

from typing import Any

from bsdpipe.core import methods
from bsdpipe.core.errors import ConfigError

FILTER_METHODS = {
    "hmm+heading": {"motion": "heading", "odometry": False, "state": "node"},
    "hmm+odometry": {"motion": "heading", "odometry": True, "state": "node"},
    # plus a phone's compass (bearing per capture; simulated with a per-route bias)
    "hmm+odometry+compass": {"motion": "heading", "odometry": True, "state": "node",
                             "compass": True},
    # sub-node positions along the edges (bsdpipe.hmm.EdgeFilter), scored against the
    # nearest node's BSD, or against the map's BSD field at the position (bsdpipe.bsdfield)
    "hmm+edge": {"motion": "heading", "odometry": True, "state": "edge", "field": False},
    "hmm+field": {"motion": "heading", "odometry": True, "state": "edge", "field": True},
}
MODELS = ("assumed", "confusion", "markov", "chain", "mixture")
DEFAULT_MODELS = ("assumed", "confusion", "markov")  # a RobustConfig's unless told


def filter_spec(name: str) -> dict[str, Any]:
    """The spec of a filter this evaluation runs, by name in either spelling of the method
    grammar (``bsd+heading+odometry`` is ``hmm+odometry``); one ConfigError otherwise."""
    if name in FILTER_METHODS:
        return FILTER_METHODS[name]
    try:
        c = methods.canonical(name)
    except ConfigError:
        c = None
    for known, spec in FILTER_METHODS.items():
        if methods.canonical(known) == c:
            return spec
    raise ConfigError(f"robust: unknown filter method {name!r}; choose from "
                      f"{list(FILTER_METHODS)} (or the same filters as bsd+heading, "
                      "bsd+heading+odometry, ...).")
