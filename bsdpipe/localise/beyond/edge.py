"""The forward filter over positions along edges (``hmm+edge``): sub-node positions every
``bin_m`` metres along each directed edge, driven by odometry, so that a capture between two
nodes is placed where it is."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.hmm import (
    ForwardFilter,
    Observation,
    backtrack,
    normalised_first,
    propagate,
)
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.store.graph_io import GraphArrays


# ---------------------------------------------------------------------------------------
# position along the directed chain (sub-node resolution), for off-location captures
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EdgeFilterConfig:
    """:class:`EdgeFilter`: every edge ``u -> v`` is cut into ``m = max(1, round(len /
    bin_m))`` sub-positions ``k * len / m`` (k = 0..m-1) from ``u``; a capture moves along
    the chain by its odometry distance (Gaussian, ``distance_sigma_m``, which should cover the
    odometry noise and the bins' quantisation, about ``bin_m / sqrt(6)``)."""

    bin_m: float = 2.5
    distance_sigma_m: float = 1.2
    heading_sigma_deg: float = 10.0
    motion_floor: float = 0.0  # weight of a heading change the model finds impossible
    max_distance_m: float = 25.0  # moves precomputed up to this length (extended on demand)
    localise_threshold: float = 0.95
    localise_radius_m: float = 5.0

    def __post_init__(self) -> None:
        for name in ("bin_m", "distance_sigma_m", "heading_sigma_deg", "max_distance_m"):
            v = getattr(self, name)
            if not v > 0:
                raise ConfigError(f"edge filter: {name} must be > 0, got {v}.")
        if not 0 <= self.motion_floor < 1:
            raise ConfigError(f"edge filter: motion_floor must be in [0, 1), got "
                              f"{self.motion_floor}.")
        if not 0 < self.localise_threshold <= 1:
            raise ConfigError(f"edge filter: localise_threshold must be in (0, 1], got "
                              f"{self.localise_threshold}.")
        if not self.localise_radius_m >= 0:
            raise ConfigError(f"edge filter: localise_radius_m must be >= 0, got "
                              f"{self.localise_radius_m}.")


class EdgeFilter(ForwardFilter):
    """Forward filter whose state is a position along a directed edge at sub-node
    resolution (see :class:`EdgeFilterConfig`). A capture's BSD is scored against the BSD of
    the node nearest to the sub-position (``u`` in the edge's first half, ``v`` in the
    second), its heading change against the change between the nearest nodes of the two
    positions (wrapped Gaussian, as ``hmm+heading``), and its odometry distance against the
    length of the move (Gaussian in metres). At the end of an edge the traveller continues
    on every out-edge of ``v`` that does not go straight back (equal shares).

    All moves (start sub-position -> end sub-position, log weight, length, heading change)
    up to ``max_distance_m`` are precomputed once and sorted by length, so a step touches
    only the moves within 5 sigma of the observed distance: one gather, one multiply and one
    ``np.bincount`` over them, linear in the states. The first capture is uniform over all
    sub-positions. Needs each capture's travelled distance (odometry) and heading change.
    """

    def __init__(self, ga: GraphArrays, model: ObservationModel | None = None,
                 cfg: EdgeFilterConfig | None = None):
        self.ga = ga
        self.ecfg = cfg or EdgeFilterConfig()
        self.cfg = self.ecfg  # localise_threshold / localise_radius_m for best() and run()
        self.model = model
        self._lik_table = model.likelihood_table() if model is not None else None
        E, N = ga.n_edges, ga.n_nodes
        self.E, self.N = E, N
        src, dst, loc = ga.src.astype(np.int64), ga.dst.astype(np.int64), ga.node_location
        exy = ga.loc_xy[loc[dst]] - ga.loc_xy[loc[src]]
        elen = np.nan_to_num(np.hypot(exy[:, 0], exy[:, 1]))
        m = np.maximum(1, np.rint(elen / self.ecfg.bin_m)).astype(np.int64)
        self.edge_len, self.edge_bins = elen, m
        self.sptr = np.concatenate([[0], np.cumsum(m)])
        S = int(self.sptr[-1])
        self.S = S
        edge = np.repeat(np.arange(E, dtype=np.int64), m)
        k = np.arange(S, dtype=np.int64) - self.sptr[edge]
        self.edge_of_state = edge
        self.offset_of_state = k * (elen / m)[edge]
        self.node_of_state = np.where(2 * k < m[edge], src[edge], dst[edge])
        self.loc_of_state = ga.node_location[self.node_of_state].astype(np.int64)
        self.bsd_of_state = ga.bsd[self.node_of_state].astype(np.intp)
        self.n_locations = int(ga.loc_xy.shape[0])
        order = np.argsort(self.loc_of_state, kind="stable")
        self._loc_states = order
        self._loc_ptr = np.searchsorted(self.loc_of_state[order], np.arange(self.n_locations + 1))
        # one sub-step (CSR by state): inside an edge k -> k + 1; from the last sub-position to
        # the first of every successor edge (no immediate reversal), equal shares
        cnt = ga.outdeg[dst]
        f = np.repeat(np.arange(E, dtype=np.int64), cnt)
        off = np.arange(f.size, dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        t = np.repeat(ga.indptr[dst], cnt) + off
        keep = loc[dst[t]] != loc[src[f]]
        sf, st = f[keep], t[keep]
        nsucc = np.bincount(sf, minlength=E)
        last = self.sptr[1:] - 1
        inner = np.flatnonzero(k < m[edge] - 1)
        a_frm = np.concatenate([inner, last[sf]])
        a_to = np.concatenate([inner + 1, self.sptr[st]])
        a_lw = np.concatenate([np.zeros(inner.size), -np.log(nsucc[sf].astype(float))])
        order = np.argsort(a_frm, kind="stable")
        self._t1_frm, self._t1_to, self._t1_lw = a_frm[order], a_to[order], a_lw[order]
        self._t1_ptr = np.searchsorted(self._t1_frm, np.arange(S + 1))
        self._t1_len = (elen / m)[edge]  # length of the sub-step leaving each state
        self._built_to = 0.0
        self._build(self.ecfg.max_distance_m)

    def _build(self, max_len: float) -> None:
        """All moves of length <= max_len (+ 5 sigma), sorted by length."""
        limit = max_len + 5 * self.ecfg.distance_sigma_m
        S = self.S
        fr = np.arange(S, dtype=np.int64)
        cur, lw, ln = fr.copy(), np.zeros(S), np.zeros(S)
        parts = [(fr, cur, lw, ln)]
        deg = np.diff(self._t1_ptr)
        while fr.size:
            c = deg[cur]
            rep = np.repeat(np.arange(cur.size, dtype=np.int64), c)
            o = np.arange(rep.size, dtype=np.int64) - np.repeat(np.cumsum(c) - c, c)
            idx = self._t1_ptr[cur[rep]] + o
            nln = ln[rep] + self._t1_len[cur[rep]]
            ok = nln <= limit
            fr, cur = fr[rep][ok], self._t1_to[idx][ok]
            lw, ln = (lw[rep] + self._t1_lw[idx])[ok], nln[ok]
            if fr.size:
                parts.append((fr, cur, lw, ln))
            if len(parts) > 10_000:  # zero-length cycles cannot happen (no reversal) but guard
                raise InputError("edge filter: the move enumeration does not end (zero-length "
                                 "edge cycle in the graph?).")
        frm, to, logw, length = (np.concatenate(x) for x in zip(*parts))
        order = np.argsort(length, kind="stable")
        self.mv_frm = frm[order].astype(np.int32 if S < 2**31 else np.int64)
        self.mv_to = to[order]
        self.mv_logw = logw[order]
        self.mv_len = length[order]
        h = self.ga.heading[self.node_of_state]
        self.mv_change = wrap_signed_deg(h[self.mv_to] - h[self.mv_frm])
        self._built_to = max_len
        # Viterbi: the same moves in length buckets of 2 sigma, each grouped by destination
        bw = 2 * self.ecfg.distance_sigma_m
        bucket = np.floor(self.mv_len / bw).astype(np.int64)
        vo = np.lexsort((self.mv_to, bucket))
        bk, to_v = bucket[vo], self.mv_to[vo]
        self._v_bw = bw
        self._v_ptr = np.searchsorted(bk, np.arange(int(bk.max(initial=0)) + 2))
        self._v_seg = np.flatnonzero(np.r_[True, (to_v[1:] != to_v[:-1]) | (bk[1:] != bk[:-1])])
        self._v_to = to_v
        self._v_frm = self.mv_frm[vo]
        self._v_cols = (self.mv_len[vo], self.mv_logw[vo], self.mv_change[vo])

    def _window(self, obs: Observation) -> tuple[slice, np.ndarray]:
        """Moves within 5 sigma of the observed distance and their log weights."""
        d = self._check(obs)
        sd = self.ecfg.distance_sigma_m
        lo, hi = np.searchsorted(self.mv_len, [d - 5 * sd, d + 5 * sd])
        sl = slice(int(lo), int(hi))
        return sl, self._logw(obs, self.mv_len[sl], self.mv_logw[sl], self.mv_change[sl])

    def _logw(self, obs: Observation, length: np.ndarray, logw: np.ndarray,
              change: np.ndarray) -> np.ndarray:
        """Log weight (transition x odometry x heading change) of moves."""
        d = float(obs.distance_m)
        sd = self.ecfg.distance_sigma_m
        z = (length - d) * (1.0 / sd)
        np.square(z, out=z)
        z *= -0.5
        z += logw
        hc = np.subtract(float(obs.heading_change) + 180.0, change)
        np.remainder(hc, 360.0, out=hc)
        hc -= 180.0
        hc *= 1.0 / self.ecfg.heading_sigma_deg
        np.square(hc, out=hc)
        hc *= -0.5
        if self.ecfg.motion_floor > 0:
            hc = np.logaddexp(hc, np.log(self.ecfg.motion_floor))
        z += hc
        return z

    def _check(self, obs: Observation) -> float:
        if obs.distance_m is None or not np.isfinite(obs.distance_m):
            raise InputError("edge filter: every capture after the first needs its travelled "
                             "distance (odometry, metres).")
        if obs.heading_change is None or not np.isfinite(obs.heading_change):
            raise InputError("edge filter: every capture after the first needs its heading "
                             "change (degrees).")
        d = float(obs.distance_m)
        if d > self._built_to:
            self._build(max(d, 2 * self._built_to))
        return d

    def initial(self, obs: Observation, prior: np.ndarray | None = None) -> np.ndarray:
        alpha = (np.full(self.S, 1.0 / self.S) if prior is None
                 else np.asarray(prior, float)) * self._state_lik(obs)
        return normalised_first(alpha, "edge filter", "position")

    def step(self, alpha: np.ndarray, obs: Observation) -> tuple[np.ndarray, float]:
        sl, lw = self._window(obs)
        return propagate(alpha, self.mv_frm[sl], self.mv_to[sl], np.exp(lw),
                         self._state_lik(obs))

    def viterbi_paths(self, observations: Sequence[Observation], margins: list | None = None
                      ) -> list[np.ndarray]:
        """Max-product best path after each step, as the nearest node of every capture."""
        n = len(observations)
        with np.errstate(divide="ignore"):
            delta = np.log(self._state_lik(observations[0])) - np.log(self.S)
        back: list[np.ndarray] = []
        paths = [np.array([self.node_of_state[int(np.argmax(delta))]], dtype=np.int32)]
        if margins is not None:
            margins.append(self._margin(delta))
        for i in range(1, n):
            obs = observations[i]
            d = self._check(obs)
            sd = self.ecfg.distance_sigma_m
            nb = self._v_ptr.size - 1
            b_lo = int(np.clip(np.floor((d - 5 * sd) / self._v_bw), 0, nb))
            b_hi = int(np.clip(np.floor((d + 5 * sd) / self._v_bw) + 1, 0, nb))
            new = np.full(self.S, -np.inf)
            bp = np.full(self.S, -1, dtype=np.int64)
            for b in range(b_lo, b_hi):  # a few length buckets, each vectorised
                p0, p1 = int(self._v_ptr[b]), int(self._v_ptr[b + 1])
                if p1 == p0:
                    continue
                frm = self._v_frm[p0:p1]
                cand = self._logw(obs, *(c[p0:p1] for c in self._v_cols))
                cand += delta[frm]
                g0, g1 = np.searchsorted(self._v_seg, [p0, p1])
                starts = self._v_seg[g0:g1] - p0
                segmax = np.maximum.reduceat(cand, starts)
                is_max = cand == np.repeat(segmax, np.diff(np.r_[starts, cand.size]))
                first = np.minimum.reduceat(np.where(is_max, np.arange(cand.size), cand.size),
                                            starts)
                st = self._v_to[p0:p1][starts]
                better = segmax > new[st]
                new[st[better]] = segmax[better]
                bp[st[better]] = frm[first[better]]
            with np.errstate(divide="ignore"):
                new += np.log(self._state_lik(obs))
            if not np.isfinite(new).any():
                with np.errstate(divide="ignore"):
                    new = np.log(self._state_lik(obs)) - np.log(self.S)
                bp[:] = -1
            delta = new - new.max()
            back.append(bp)
            if margins is not None:
                margins.append(self._margin(delta))
            paths.append(backtrack(back, delta, self.node_of_state))
        return paths
