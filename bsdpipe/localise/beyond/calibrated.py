"""Dense forward filters whose observation term comes from a learned error model
(``bsdpipe.localise.beyond.calibration``): per-node log-likelihoods, or the Markov error
chain's per-move pair table. They reuse the forward filter's states and moves
(``ForwardFilter``: directed nodes; ``EdgeFilter``: positions along the edges) and replace only
the per-step weighting; ``run_filter`` runs one over many routes' captures.

The test reference of the fast engine's calibrated filters
(``bsdpipe.localise.beyond.fastcalibrated``), which the drivers run: the tests compare the two.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.progress import Progress
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.edge import EdgeFilter
from bsdpipe.localise.beyond.fastcalibrated import FilterRun, correct_locations  # noqa: F401
from bsdpipe.localise.beyond.hmm import ForwardFilter, Observation
from bsdpipe.store.graph_io import GraphArrays


class LikelihoodFilter(ForwardFilter):
    """:class:`bsdpipe.hmm.ForwardFilter` whose observation term is given per capture as a
    per-node log-likelihood (16,) over true BSDs, or, for the Markov error chain, as a
    (16, 16) table over (BSD of the previous capture's node, BSD of this node) applied per
    move (a move knows both nodes, for every advance).

    The heading-change and odometry likelihoods are the forward filter's (wrapped Gaussian
    with the floor, Gaussian in metres), evaluated from tables over the difference between
    observed and move values quantised to 1/8 deg and 1 mm (far below the sigmas).

    ``compass_sigma_deg`` > 0 adds a compass: each capture's bearing reading scores every
    state by a wrapped Gaussian of the difference to its node's heading (independent per
    capture; 0 = no compass)."""

    _HQ = 8  # heading bins per degree
    _DQ = 1000  # distance bins per metre

    def __init__(self, ga: GraphArrays, cfg: Any, compass_sigma_deg: float = 0.0):
        super().__init__(ga, None, cfg)
        self.compass_sigma_deg = float(compass_sigma_deg)
        if self.compass_sigma_deg:
            ga.require("heading", what="a compass (bearing of each state)")
            self._state_heading = ga.heading[self.node_of_state]
        self._cache: dict[int, dict[str, np.ndarray]] = {}
        c = self.cfg
        d = (np.arange(360 * self._HQ) / self._HQ + 180.0) % 360.0 - 180.0
        self._hw = np.exp(-0.5 * (d / c.heading_sigma_deg) ** 2) + c.motion_floor
        self._dmax = int(np.ceil(6 * max(c.distance_sigma_m, 1e-9) * self._DQ))
        if c.distance_sigma_m > 0:
            x = np.arange(self._dmax + 1) / self._DQ
            self._dw = np.exp(-0.5 * (x / c.distance_sigma_m) ** 2) + c.distance_floor
            self._dw[-1] = c.distance_floor

    def _arrays(self, ms: Any) -> dict[str, np.ndarray]:
        key = id(ms)
        if key not in self._cache:
            b = self.bsd_of_state
            self._cache[key] = {
                "pair": (b[ms.frm] * 16 + b[ms.to]).astype(np.intp),
                "hq": np.rint(ms.change * self._HQ).astype(np.int64),
                "dq": np.rint(np.nan_to_num(ms.length) * self._DQ).astype(np.int64)}
        return self._cache[key]

    def _weights(self, obs: Observation) -> tuple[Any, np.ndarray, dict[str, np.ndarray]]:
        """Moves for this capture and their motion weights (transition x heading x odometry)."""
        c = self.cfg
        if c.motion == "heading":
            if obs.heading_change is None or not np.isfinite(obs.heading_change):
                raise InputError("motion 'heading' needs each capture's heading change.")
            ms = self._sets["all"]
            a = self._arrays(ms)
            k = (int(round(float(obs.heading_change) * self._HQ)) - a["hq"]) % (360 * self._HQ)
            w = ms.w * self._hw[k]
        else:
            ms, lw = self._motion_moveset(obs)
            a = self._arrays(ms)
            w = ms.w if lw is None else np.exp(lw)
        if c.distance_sigma_m > 0 and obs.distance_m is not None:
            if not np.isfinite(obs.distance_m):
                raise InputError("odometry: a capture's travelled distance is not a number; "
                                 "the graph's locations need positions (x_m / y_m).")
            k = np.abs(int(round(float(obs.distance_m) * self._DQ)) - a["dq"])
            w = w * self._dw[np.minimum(k, self._dmax)]
        return ms, w, a

    def compass_weight(self, reading_deg: float) -> np.ndarray:
        """(S,) compass likelihood of every state for one bearing reading."""
        d = wrap_signed_deg(self._state_heading - float(reading_deg))
        return np.exp(-0.5 * (d / self.compass_sigma_deg) ** 2)

    def first(self, ll16: np.ndarray, compass_deg: float | None = None) -> np.ndarray:
        alpha = np.zeros(self.S)
        ll = ll16[self.ga.bsd]
        alpha[self.E:] = np.exp(ll - ll.max())
        if compass_deg is not None:
            alpha *= self.compass_weight(compass_deg)
            if not alpha.sum() > 0:  # the reading fits no heading at all: BSD alone
                alpha[self.E:] = np.exp(ll - ll.max())
        return alpha / alpha.sum()

    def advance(self, alpha: np.ndarray, obs: Observation, ll16: np.ndarray,
                llpair: np.ndarray | None = None, compass_deg: float | None = None
                ) -> tuple[np.ndarray, bool]:
        """One capture; returns (posterior, reset). ``ll16`` restarts the filter when every
        hypothesis is eliminated."""
        ms, w, a = self._weights(obs)
        if llpair is not None:
            pw = np.exp(llpair.ravel() - llpair.max())
            new = np.bincount(ms.to, weights=alpha[ms.frm] * w * pw[a["pair"]],
                              minlength=self.S)
        else:
            new = np.bincount(ms.to, weights=alpha[ms.frm] * w, minlength=self.S)
            new *= np.exp(ll16 - ll16.max())[self.bsd_of_state]
        if compass_deg is not None:
            new *= self.compass_weight(compass_deg)
        z = new.sum()
        if not (np.isfinite(z) and z > 0):
            return self.first(ll16, compass_deg), True
        return new / z, False


class EdgeLikelihoodFilter(EdgeFilter):
    """:class:`bsdpipe.hmm.EdgeFilter` (positions along directed edges, moved by odometry)
    with the observation term of :class:`LikelihoodFilter` (per-position log-likelihood, or
    the Markov pair table per move) and the same quantised heading / distance tables.
    ``state_bsd``: the BSD each position is scored against (default: its nearest node's;
    the map's BSD field for ``hmm+field``)."""

    _HQ = LikelihoodFilter._HQ
    _DQ = LikelihoodFilter._DQ

    def __init__(self, ga: GraphArrays, cfg: Any, state_bsd: np.ndarray | None = None):
        super().__init__(ga, None, cfg)
        if state_bsd is not None:
            if state_bsd.shape != self.bsd_of_state.shape:
                raise InputError(f"edge filter: {state_bsd.shape[0]} position BSDs for "
                                 f"{self.bsd_of_state.shape[0]} positions (another bin size?).")
            self.bsd_of_state = np.asarray(state_bsd, dtype=np.intp)
        c = self.ecfg
        d = (np.arange(360 * self._HQ) / self._HQ + 180.0) % 360.0 - 180.0
        self._hw = np.exp(-0.5 * (d / c.heading_sigma_deg) ** 2) + c.motion_floor
        self._dmax = int(np.ceil(6 * c.distance_sigma_m * self._DQ))
        x = np.arange(self._dmax + 1) / self._DQ
        self._dw = np.exp(-0.5 * (x / c.distance_sigma_m) ** 2)
        self._dw[-1] = 0.0
        self._prepared = -1.0

    def _prep(self) -> None:
        self._w = np.exp(self.mv_logw)
        self._hq = np.rint(self.mv_change * self._HQ).astype(np.int64)
        self._dq = np.rint(self.mv_len * self._DQ).astype(np.int64)
        b = self.bsd_of_state
        self._pair = (b[self.mv_frm] * 16 + b[self.mv_to]).astype(np.intp)
        self._prepared = self._built_to

    def first(self, ll16: np.ndarray) -> np.ndarray:
        ll = ll16[self.bsd_of_state]
        alpha = np.exp(ll - ll.max())
        return alpha / alpha.sum()

    def advance(self, alpha: np.ndarray, obs: Observation, ll16: np.ndarray,
                llpair: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        d = self._check(obs)  # may extend the precomputed moves
        if self._prepared != self._built_to:
            self._prep()
        sd = self.ecfg.distance_sigma_m
        lo, hi = np.searchsorted(self.mv_len, [d - 5 * sd, d + 5 * sd])
        sl = slice(int(lo), int(hi))
        kh = (int(round(float(obs.heading_change) * self._HQ)) - self._hq[sl]) % (360 * self._HQ)
        kd = np.minimum(np.abs(int(round(d * self._DQ)) - self._dq[sl]), self._dmax)
        w = self._w[sl] * self._hw[kh] * self._dw[kd]
        if llpair is not None:
            w *= np.exp(llpair.ravel() - llpair.max())[self._pair[sl]]
            new = np.bincount(self.mv_to[sl], weights=alpha[self.mv_frm[sl]] * w,
                              minlength=self.S)
        else:
            new = np.bincount(self.mv_to[sl], weights=alpha[self.mv_frm[sl]] * w,
                              minlength=self.S)
            new *= np.exp(ll16 - ll16.max())[self.bsd_of_state]
        z = new.sum()
        if not (np.isfinite(z) and z > 0):
            return self.first(ll16), True
        return new / z, False


def run_filter(ff: LikelihoodFilter, model: cal.ErrorModel, caps: mot.Captures,
               est: np.ndarray, odometry: bool, desc: str = "",
               show_progress: bool = False) -> FilterRun:
    """The filter over every route's captures; per step the best location, its node and the
    confidence (mass within the filter's radius of the best location)."""
    t0 = time.perf_counter()
    n_r, width = caps.nodes.shape
    conf = np.zeros((n_r, width))
    loc = np.full((n_r, width), -1, np.int32)
    node = np.full((n_r, width), -1, np.int32)
    ll16 = np.stack([model.node_loglik(e) for e in range(16)])  # [est, true]
    pair = (cal.pair_table(model.markov) / model.temperature
            if model.markov is not None else None)
    use_c = getattr(ff, "compass_sigma_deg", 0.0) > 0
    if use_c and caps.compass is None:
        raise InputError("compass: these captures carry no compass readings (off-location "
                         "captures have none); choose a method without a compass.")
    resets = 0
    prog = Progress(n_r, desc or "filter (routes)") if show_progress else None
    for r in range(n_r):
        L = int(caps.length[r])
        e = est[r]
        cr = caps.compass[r] if use_c else None
        alpha = (ff.first(ll16[e[0]], cr[0]) if use_c else ff.first(ll16[e[0]]))
        node[r, 0], loc[r, 0], conf[r, 0] = ff.best(alpha)
        for j in range(1, L):
            d = caps.distance[r, j - 1] if odometry else None
            obs = Observation(sign=int(caps.signs[r, j - 1]),
                              heading_change=float(caps.heading_change[r, j - 1]),
                              distance_m=None if d is None else float(d))
            pt = None if pair is None else pair[e[j - 1], e[j]]
            alpha, reset = (ff.advance(alpha, obs, ll16[e[j]], pt, cr[j]) if use_c
                            else ff.advance(alpha, obs, ll16[e[j]], pt))
            resets += reset
            node[r, j], loc[r, j], conf[r, j] = ff.best(alpha)
        if prog is not None:
            prog.update()
    if prog is not None:
        prog.close()
    return FilterRun(conf, loc, node, resets, time.perf_counter() - t0)
