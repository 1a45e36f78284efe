"""The fast (sparse, numba) engine over :class:`bsdpipe.localise.beyond.edge.EdgeFilter`'s
state space: positions along directed edges (method ``hmm+edge``)."""

from __future__ import annotations

import math
import time

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.localise.beyond.edge import EdgeFilter, EdgeFilterConfig
from bsdpipe.localise.beyond.fastfilter import (
    Belief,
    CodeEmission,
    FastFilter,
    FastFilterConfig,
    HeadingChangeModel,
    OdometryModel,
)
from bsdpipe.localise.beyond.hmm import Observation
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.store.graph_io import GraphArrays


class FastEdgeFilter(FastFilter):
    """The sparse engine over :class:`bsdpipe.localise.beyond.edge.EdgeFilter`'s state space (positions along
    directed edges in bins of ``bin_m``) and moves (every walk up to ``max_distance_m`` +
    5 sigma, with its log weight, length and heading change). A step touches only the moves
    of the stored states within 5 sigma of the observed distance (the dense filter's window);
    the first capture is uniform over all positions. Needs every capture's travelled distance
    and heading change, as the dense one does. ``state_codes`` (S,): the code each position is
    scored against (default: its nearest node's; the map's BSD field for ``hmm+field``)."""

    WINDOW_SIGMAS = 5.0

    def __init__(self, ga: GraphArrays, model: ObservationModel | None = None,
                 ecfg=None, prune_mass: float = 1e-6, viterbi_beam_nats: float = 30.0,
                 emission: CodeEmission | None = None, state_codes: np.ndarray | None = None):
        self.ecfg = ecfg or EdgeFilterConfig()
        self._state_codes = state_codes
        super().__init__(ga, model, FastFilterConfig(
            heading=HeadingChangeModel(self.ecfg.heading_sigma_deg, self.ecfg.motion_floor),
            odometry=OdometryModel(self.ecfg.distance_sigma_m), prune_mass=prune_mass,
            viterbi_beam_nats=viterbi_beam_nats,
            localise_threshold=self.ecfg.localise_threshold,
            localise_radius_m=self.ecfg.localise_radius_m), emission=emission)
        t0 = time.perf_counter()
        self._dense = EdgeFilter(ga, model, self.ecfg)
        self._csr_from_dense()
        self.build_seconds += time.perf_counter() - t0

    def _build_moves(self) -> None:  # the node-state moves are not needed here
        pass

    def _csr_from_dense(self) -> None:
        d = self._dense
        self.S = d.S
        # stable on moves sorted by length: within each source state, ascending length (the
        # kernels binary-search the odometry window)
        order = np.argsort(d.mv_frm, kind="stable")
        frm = d.mv_frm[order].astype(np.int64)
        self.ptr = np.searchsorted(frm, np.arange(self.S + 1)).astype(np.int64)
        self.to = np.ascontiguousarray(d.mv_to[order], dtype=np.int64)
        self.logw = np.ascontiguousarray(d.mv_logw[order])
        self.change = np.ascontiguousarray(d.mv_change[order])
        self.length = np.ascontiguousarray(d.mv_len[order])
        self.sign = np.zeros(self.to.size, np.int8)
        self.move_id = order.astype(np.int64)
        self.n_moves = int(self.to.size)
        self.node_of_state = d.node_of_state.astype(np.int64)
        self.loc_of_state = d.loc_of_state.astype(np.int64)
        self.code_of_state = self.emission.codes[self.node_of_state]
        self.lik_of_state = self.emission.lik_index[self.node_of_state]
        if self._state_codes is not None:
            sc = np.asarray(self._state_codes, dtype=np.int64)
            if sc.shape != (self.S,):
                raise InputError(f"edge filter: {sc.size} position codes for {self.S} "
                                 "positions (another bin size or graph?).")
            if self.emission.lik_index is not self.emission.codes:
                raise InputError("edge filter: position codes need an emission scored by "
                                 "code (not a compact one).")
            self.code_of_state = self.lik_of_state = sc
        self._built_to = d._built_to
        for name, fill, dt in (("_acc", 0.0, np.float64), ("_vacc", -np.inf, np.float64),
                               ("_vbp", 0, np.int64), ("_vmid", 1 << 62, np.int64),
                               ("_seen", False, np.bool_), ("_out_idx", 0, np.int64),
                               ("_out_val", 0.0, np.float64), ("_out_bp", 0, np.int64)):
            setattr(self, name, np.full(self.S, fill, dt))

    def _motion_params(self, obs: Observation) -> np.ndarray:
        if obs.distance_m is None or not np.isfinite(obs.distance_m):
            raise InputError("edge filter: every capture after the first needs its travelled "
                             "distance (odometry, metres).")
        if obs.heading_change is None or not np.isfinite(obs.heading_change):
            raise InputError("edge filter: every capture after the first needs its heading "
                             "change (degrees).")
        if float(obs.distance_m) > self._built_to:
            self._dense._build(max(float(obs.distance_m), 2 * self._built_to))
            self._csr_from_dense()
        mp = super()._motion_params(obs)
        mp[10] = self.WINDOW_SIGMAS
        return mp

    def initial(self, obs: Observation, prior: np.ndarray | None = None) -> Belief:
        lik = self.emission.lik(obs)[self.lik_of_state]
        p = np.full(self.S, 1.0 / self.S) if prior is None else np.asarray(prior, float)
        a = p * lik
        nz = np.flatnonzero(a > 0)
        z = float(a[nz].sum())
        if not z > 0:
            raise InputError("edge filter: the first observation has zero likelihood at every "
                             "position (q = 1 with a descriptor no node has?).")
        return self._prune(Belief(nz.astype(np.int64), a[nz] / z))

    def _viterbi_start(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore"):
            d = np.log(self.emission.lik(obs)[self.lik_of_state]) - math.log(self.S)
        keep = np.flatnonzero(np.isfinite(d))
        return keep.astype(np.int64), d[keep]
