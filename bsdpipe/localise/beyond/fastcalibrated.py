"""The fast engine (``fastfilter.FastFilter``, ``fastedge.FastEdgeFilter``) driven by a learned
error model (``bsdpipe.localise.beyond.calibration.ErrorModel``): the per-node
log-likelihood of each estimate, tempered, and, for the Markov chain of errors, the per-move
pair table over (BSD of the previous capture's state, BSD of this one's) for the observed
(previous estimate, estimate). ``run_filter`` runs one over many routes' captures.

The dense filters of ``bsdpipe.localise.beyond.calibrated`` compute the same model (their
heading and distance weights quantised to 1/8 deg and 1 mm) and are the test reference.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.fastedge import FastEdgeFilter
from bsdpipe.localise.beyond.fastfilter import (
    Capture,
    CodeEmission,
    CompassModel,
    FastFilter,
    FastFilterConfig,
)
from bsdpipe.localise.beyond.hmm import FilterConfig
from bsdpipe.store.graph_io import GraphArrays

#: pruning of the calibrated filters: mass that may be dropped per step
PRUNE_MASS = 1e-9


class ErrorEmission(CodeEmission):
    """The BSD scored by an :class:`~bsdpipe.localise.beyond.calibration.ErrorModel`: per
    estimate ``exp(node_loglik)`` over true BSDs and, with a Markov chain, per pair of
    consecutive estimates the (16, 16) table ``exp(pair_loglik)`` over (true BSD of the
    previous state, true BSD of this state). Each table is scaled by its largest entry (the
    posterior is normalised per step)."""

    def __init__(self, codes: np.ndarray, model: cal.ErrorModel):
        ll = np.stack([model.node_loglik(e) for e in range(16)])  # [est, true]
        table = np.exp(ll - ll.max(axis=1, keepdims=True)).T  # [true, est]
        super().__init__(codes, table, name="BSD")
        self.model = model
        self._pairs = None
        if model.markov is not None:
            p = cal.pair_table(model.markov) / model.temperature  # [ep, e, true_p, true]
            self._pairs = np.exp(p - p.max(axis=(2, 3), keepdims=True))

    def pair(self, prev: Any, obs: Any) -> np.ndarray | None:
        if self._pairs is None:
            return None
        if prev.bsd is None or obs.bsd is None:
            raise InputError("Markov error model: every capture needs its estimated BSD.")
        return self._pairs[int(prev.bsd), int(obs.bsd)]


def likelihood_filter(ga: GraphArrays, model: cal.ErrorModel, fc: FilterConfig,
                      compass_sigma_deg: float = 0.0, prune_mass: float = PRUNE_MASS
                      ) -> FastFilter:
    """The filter over directed nodes with the settings of ``fc`` (motion, sigmas, floors,
    advance, radius) and the error model's emission; ``compass_sigma_deg`` > 0 adds a compass
    (each capture's bearing against its state's node heading, wrapped Gaussian, no floor)."""
    cfg = FastFilterConfig.from_filter_config(fc, prune_mass)
    if compass_sigma_deg:
        ga.require("heading", what="a compass (bearing of each state)")
        cfg = replace(cfg, compass=CompassModel(float(compass_sigma_deg)))
    return FastFilter(ga, None, cfg, emission=ErrorEmission(ga.bsd.astype(np.int64), model))


def edge_likelihood_filter(ga: GraphArrays, model: cal.ErrorModel, ecfg: Any,
                           state_bsd: np.ndarray | None = None,
                           prune_mass: float = PRUNE_MASS) -> FastEdgeFilter:
    """The filter over positions along directed edges (``EdgeFilterConfig`` ``ecfg``) with the
    error model's emission; ``state_bsd`` (S,): the BSD each position is scored against
    (default: its nearest node's; the map's BSD field for ``hmm+field``)."""
    return FastEdgeFilter(ga, None, ecfg, prune_mass,
                          emission=ErrorEmission(ga.bsd.astype(np.int64), model),
                          state_codes=state_bsd)


def with_model(ff: FastFilter, model: cal.ErrorModel) -> FastFilter:
    """``ff`` scoring with another error model (a temperature, say): the same states and
    moves, shared, a new emission."""
    twin = object.__new__(type(ff))
    twin.__dict__.update(ff.__dict__)
    twin.emission = ErrorEmission(ff.emission.codes, model)
    twin.model = None
    return twin


@dataclass
class FilterRun:
    conf: np.ndarray  # (R, W)
    location: np.ndarray
    node: np.ndarray
    resets: int
    seconds: float


def run_filter(ff: FastFilter, caps: mot.Captures, est: np.ndarray, odometry: bool,
               desc: str = "", show_progress: bool = False) -> FilterRun:
    """The filter over every route's captures (its emission: an :class:`ErrorEmission`); per
    step the best location, its node and the confidence (mass within the filter's radius of
    the best location)."""
    t0 = time.perf_counter()
    n_r, width = caps.nodes.shape
    conf = np.zeros((n_r, width))
    loc = np.full((n_r, width), -1, np.int32)
    node = np.full((n_r, width), -1, np.int32)
    use_c = ff.cfg.compass is not None
    if use_c and caps.compass is None:
        raise InputError("compass: these captures carry no compass readings (off-location "
                         "captures have none); choose a method without a compass.")
    resets = 0
    prog = Progress(n_r, desc or "filter (routes)") if show_progress else None
    for r in range(n_r):
        L = int(caps.length[r])
        e = est[r]
        obs = [Capture(bsd=int(e[0]),
                       compass_deg=float(caps.compass[r, 0]) if use_c else None)]
        for j in range(1, L):
            d = caps.distance[r, j - 1] if odometry else None
            obs.append(Capture(bsd=int(e[j]), sign=int(caps.signs[r, j - 1]),
                               heading_change=float(caps.heading_change[r, j - 1]),
                               distance_m=None if d is None else float(d),
                               compass_deg=float(caps.compass[r, j]) if use_c else None))
        tr = ff.run(obs)
        node[r, :L], loc[r, :L], conf[r, :L] = tr.node, tr.location, tr.confidence
        resets += int(tr.info.get("resets", 0))
        if prog is not None:
            prog.update()
    if prog is not None:
        prog.close()
    return FilterRun(conf, loc, node, resets, time.perf_counter() - t0)


def correct_locations(ga: GraphArrays, location: np.ndarray, caps: mot.Captures,
                      radius_m: float) -> np.ndarray:
    """(R, W) the best location is the capture's location (radius 0) or within radius_m of
    it (of the capture's own position, off-location): ``runner.correct_locations`` of the
    captures."""
    from bsdpipe.localise.beyond.runner import correct_locations as at_positions

    nodes = caps.nodes
    if radius_m <= 0:
        return at_positions(ga, location, nodes, None, 0.0)
    xy = caps.xy if caps.xy is not None else ga.loc_xy[ga.node_location[np.clip(nodes, 0, None)]]
    return at_positions(ga, location, nodes, xy, radius_m)
