"""The fast engine (``fastfilter.FastFilter``, ``fastedge.FastEdgeFilter``) driven by a learned
error model (``bsdpipe.localise.beyond.calibration.ErrorModel``): the per-node
log-likelihood of each estimate, tempered, and, for the Markov chain of errors, the per-move
pair table over (BSD of the previous capture's state, BSD of this one's) for the observed
(previous estimate, estimate). ``run_filter`` runs one over many routes' captures.

The dense filters of ``bsdpipe.localise.beyond.calibrated`` compute the same model (their
heading and distance weights quantised to 1/8 deg and 1 mm) and are the test reference.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.errormix import ErrorMixture
from bsdpipe.localise.beyond.fastedge import FastEdgeFilter
from bsdpipe.localise.beyond.fastfilter import (
    Belief,
    Capture,
    CodeEmission,
    CompassModel,
    FastFilter,
    FastFilterConfig,
)
from bsdpipe.localise.beyond.hmm import FilterConfig, Trace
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
        if isinstance(model, ErrorMixture):
            raise InputError("an error mixture is scored by MixtureFilter (with_model), not "
                             "by one emission.")
        ll = np.stack([model.node_loglik(e) for e in range(16)])  # [est, true]
        #: log of the scale each table was divided by (the exact likelihood is table * e^scale)
        self.node_scale = ll.max(axis=1)  # [est]
        table = np.exp(ll - self.node_scale[:, None]).T  # [true, est]
        super().__init__(codes, table, name="BSD")
        self.model = model
        self._pairs = None
        self.pair_scale = None
        if model.markov is not None:
            p = cal.pair_table(model.markov) / model.temperature  # [ep, e, true_p, true]
            self.pair_scale = p.max(axis=(2, 3))  # [ep, e]
            self._pairs = np.exp(p - self.pair_scale[:, :, None, None])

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
    (each capture's bearing against its state's node heading, wrapped Gaussian, no floor).
    An :class:`~bsdpipe.localise.beyond.errormix.ErrorMixture` gives a :class:`MixtureFilter`."""
    cfg = FastFilterConfig.from_filter_config(fc, prune_mass)
    if compass_sigma_deg:
        ga.require("heading", what="a compass (bearing of each state)")
        cfg = replace(cfg, compass=CompassModel(float(compass_sigma_deg)))
    if isinstance(model, ErrorMixture):
        base = FastFilter(ga, None, cfg,
                          emission=ErrorEmission(ga.bsd.astype(np.int64), model.models[0]))
        return MixtureFilter(base, model)
    return FastFilter(ga, None, cfg, emission=ErrorEmission(ga.bsd.astype(np.int64), model))


def edge_likelihood_filter(ga: GraphArrays, model: cal.ErrorModel, ecfg: Any,
                           state_bsd: np.ndarray | None = None,
                           prune_mass: float = PRUNE_MASS) -> FastEdgeFilter:
    """The filter over positions along directed edges (``EdgeFilterConfig`` ``ecfg``) with the
    error model's emission; ``state_bsd`` (S,): the BSD each position is scored against
    (default: its nearest node's; the map's BSD field for ``hmm+field``)."""
    if isinstance(model, ErrorMixture):
        raise InputError("an error mixture runs on the filters over nodes (hmm+heading, "
                         "hmm+odometry, ...), not over positions along edges.")
    return FastEdgeFilter(ga, None, ecfg, prune_mass,
                          emission=ErrorEmission(ga.bsd.astype(np.int64), model),
                          state_codes=state_bsd)


def with_model(ff: Any, model: Any) -> Any:
    """``ff`` scoring with another error model (a temperature, say): the same states and
    moves, shared, a new emission; an ``ErrorMixture`` gives a :class:`MixtureFilter`."""
    if isinstance(ff, MixtureFilter):
        ff = ff.parts[0]
    if isinstance(model, ErrorMixture):
        return MixtureFilter(ff, model)
    twin = object.__new__(type(ff))
    twin.__dict__.update(ff.__dict__)
    twin.emission = ErrorEmission(ff.emission.codes, model)
    twin.model = None
    return twin


class MixtureFilter:
    """K filters over the same states and moves, one per class of an ``ErrorMixture``, run
    side by side; the location posterior is their posteriors weighted by each class's
    evidence ``log pi_c + sum_t log Z_c,t`` (exact likelihoods: each emission's scale added
    back), which sums the class out per hypothesis (``bsdpipe.localise.beyond.errormix``).
    A class every hypothesis of which is eliminated drops out; when all do, every class starts
    again from the capture. ``run`` gives the same ``Trace`` as ``FastFilter.run``."""

    def __init__(self, base: FastFilter, mixture: ErrorMixture):
        self.mixture = mixture
        self.parts = [with_model(base, m) for m in mixture.models]
        self.cfg = base.cfg
        self.log_prior = np.log(np.asarray(mixture.weights, dtype=np.float64))

    def _initial(self, part: FastFilter, obs: Capture) -> tuple[Belief, float]:
        em = part.emission
        a = em.lik(obs)[em.lik_index] / part.N
        cm, r = part.cfg.compass, getattr(obs, "compass_deg", None)
        if cm is not None and r is not None and np.isfinite(r):
            a = a * cm.lik(part.ga.heading[np.arange(part.N)], r)
        z = float(a.sum())
        lz = math.log(z) + float(em.node_scale[int(obs.bsd)]) if z > 0 else -math.inf
        return part.initial(obs), lz

    def _start(self, obs: Capture) -> tuple[list[Belief], np.ndarray]:
        got = [self._initial(p, obs) for p in self.parts]
        return [g[0] for g in got], self.log_prior + np.array([g[1] for g in got])

    def best(self, beliefs: list[Belief], log_ev: np.ndarray) -> tuple[int, int, float]:
        w = np.exp(log_ev - log_ev.max())
        w /= w.sum()
        keep = [k for k in range(len(beliefs)) if w[k] > 0 and beliefs[k].mass.size]
        idx = np.concatenate([beliefs[k].idx for k in keep])
        mass = np.concatenate([beliefs[k].mass * w[k] for k in keep])
        return self.parts[0].best(Belief(idx, mass))

    def run(self, observations: Any) -> Trace:
        n = len(observations)
        if n == 0:
            raise InputError("mixture filter: no observations.")
        nodes = np.zeros(n, np.int32)
        locs = np.zeros(n, np.int32)
        conf = np.zeros(n)
        resets = 0
        beliefs, log_ev = self._start(observations[0])
        for i in range(n):
            if i:
                prev, obs = observations[i - 1], observations[i]
                for k, p in enumerate(self.parts):
                    if not np.isfinite(log_ev[k]):
                        continue
                    b, lz = p.step(beliefs[k], obs, prev)
                    beliefs[k] = b
                    log_ev[k] += lz + float(p.emission.pair_scale[int(prev.bsd), int(obs.bsd)])
                if not np.isfinite(log_ev).any():
                    resets += 1
                    beliefs, log_ev = self._start(observations[i])
                log_ev = log_ev - log_ev.max()
            nodes[i], locs[i], conf[i] = self.best(beliefs, log_ev)
        return Trace("hmm", nodes, locs, conf, conf >= self.cfg.localise_threshold,
                     info={"resets": resets})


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
