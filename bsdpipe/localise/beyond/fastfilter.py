"""Fast forward filter: a sparse posterior over directed-node states, compiled with numba.

Model
-----
The states, moves and transition weights are exactly those of :class:`bsdpipe.localise.beyond.hmm.ForwardFilter`
(built by :func:`bsdpipe.localise.beyond.hmm.build_moves`): edge states ``u -> v`` (at ``v``, arrived from
``u``; no immediate reversal) and fresh states ``v`` (the first capture), each capture
advancing 0, 1 or 2 nodes with probabilities ``advance``, transitions ``uniform`` or
``paths``. Each capture is scored by independent observation models, each its own object:

- :class:`BsdEmission`: the descriptor. ``P(estimate | true code)`` per node from the
  :class:`~bsdpipe.localise.beyond.observation.ObservationModel` (hard estimate) or a 16-way soft likelihood;
  a node's *code* is its BSD (0..15) or, for a richer descriptor, any integer code with its
  own confusion table (:class:`CodeEmission`).
- :class:`TurnClassModel`: the signed turn class (left / straight / right) or the paper's
  binary turn flag, as a hard filter (a mismatching move gets weight ``floor``, 0 = removed).
- :class:`HeadingChangeModel`: the heading change between captures (compass or gyro), a
  wrapped Gaussian of ``sigma_deg`` around the move's heading change, plus ``floor``.
  ``from_compass(sigma)``: two absolute compass readings with noise ``sigma`` each give a
  change with noise ``sqrt(2) sigma``.
- :class:`OdometryModel`: the travelled distance (step counter x step length, or wheel
  odometry) against the move's length, Gaussian with ``sqrt(sigma_m^2 + (rel d)^2)``
  (absolute and step-length, i.e. proportional, noise), plus ``floor`` (a wider tail).
- An emission with a ``pair`` table (:class:`bsdpipe.localise.beyond.fastcalibrated.ErrorEmission`:
  the Markov chain of classifier errors) scores capture t by the codes of the move's two
  states, ``P(est_t | true_t, est_(t-1) XOR true_(t-1))``, in place of the per-node term;
  the first capture (and a restart) by the per-node term.

The posterior after a step is ``alpha'(t) = lik(obs | t) sum_s alpha(s) w(s -> t | obs)``,
normalised; ``log z`` (the normaliser) is returned as the dense filter does.

Sparse posterior and pruning
----------------------------
Only states with mass are stored (state ids + masses). A step loops, in a numba kernel, over
the stored states and their out-moves (CSR by source state), accumulating into the
destinations through a state -> slot map: its cost is linear in the moves out of the
surviving states, never in the whole graph (the first steps of a city are dense, later ones
touch a few thousand states).

Pruning rule (``prune_mass`` = eps, per step): states are put into log-mass bands one octave
wide, counted down from the heaviest state (band = binary exponent of max minus that of m); whole
bands are dropped from the lightest upwards while the mass they hold together stays
``<= eps`` of the step's total. At most ``eps`` of the mass is discarded per step (the
survivors are renormalised); ``eps = 0`` drops only states of exactly zero mass, which gives
the dense filter's posterior (up to the order of floating-point sums). Optional
``max_states``: keep at most that many of the heaviest states (0 = no cap).

Viterbi (max-product, for best paths and the paper's consistency rule): the same kernel with
max instead of sum; states more than ``viterbi_beam_nats`` below the best are dropped (a beam;
``inf`` = exact). Back pointers are kept per step so a best path costs O(steps).

Localisation rule: the posterior mass within ``localise_radius_m`` of the best location
``>= localise_threshold``, as :class:`bsdpipe.localise.beyond.hmm.ForwardFilter`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.emission import (  # noqa: F401 - re-exported
    BsdEmission,
    Capture,
    CodeEmission,
    FactorEmission,
)
from bsdpipe.localise.beyond.fastkernels import (
    argmax_kernel,
    backtrack_kernel,
    best_kernel,
    forward_kernel_for,
    margin_kernel,
    prune_kernel,
    viterbi_kernel_for,
)
from bsdpipe.localise.beyond.hmm import FilterConfig, Observation, Trace, build_moves
from bsdpipe.localise.beyond.observation import ObservationModel, turn_class
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)

# the kernels' placeholders when there is no pair emission: tables, shifts, masks
_NO_PAIR = (np.ones((1, 1, 1)), np.zeros(1, np.int64), np.zeros(1, np.int64))
_WHOLE_CODE = (np.zeros(1, np.int64), np.full(1, -1, np.int64))  # one table, every bit


# ---------------------------------------------------------------------------------------
# observation models
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TurnClassModel:
    """Hard filter on the observed turn class: ``kind`` "signed" (-1 left, 0 straight, +1
    right, the graph's tau) or "turn" (the paper's binary turn flag); a move of another class
    keeps weight ``floor`` (0: impossible)."""

    kind: str = "signed"
    floor: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("signed", "turn"):
            raise ConfigError(f"turn model: kind must be 'signed' or 'turn', got {self.kind!r}.")
        if not 0 <= self.floor < 1:
            raise ConfigError(f"turn model: floor must be in [0, 1), got {self.floor}.")


@dataclass(frozen=True)
class HeadingChangeModel:
    """Wrapped Gaussian likelihood of the observed heading change given the move's change."""

    sigma_deg: float = 10.0
    floor: float = 0.0

    def __post_init__(self) -> None:
        if not self.sigma_deg > 0:
            raise ConfigError(f"heading model: sigma_deg must be > 0, got {self.sigma_deg}.")
        if not 0 <= self.floor < 1:
            raise ConfigError(f"heading model: floor must be in [0, 1), got {self.floor}.")

    @classmethod
    def from_compass(cls, compass_sigma_deg: float, floor: float = 0.0) -> HeadingChangeModel:
        """Heading change from two absolute compass readings of noise ``compass_sigma_deg``."""
        return cls(math.sqrt(2.0) * float(compass_sigma_deg), floor)


@dataclass(frozen=True)
class OdometryModel:
    """Gaussian likelihood of the travelled distance ``d`` given the move's length, standard
    deviation ``sqrt(sigma_m^2 + (rel d)^2)`` (absolute + step-length noise)."""

    sigma_m: float = 4.0
    rel: float = 0.0
    floor: float = 0.0  # added to the Gaussian (a wider tail)

    def __post_init__(self) -> None:
        if not self.sigma_m > 0 or self.rel < 0:
            raise ConfigError(f"odometry model: need sigma_m > 0 and rel >= 0, got "
                              f"{self.sigma_m}, {self.rel}.")
        if not 0 <= self.floor < 1:
            raise ConfigError(f"odometry model: floor must be in [0, 1), got {self.floor}.")

    def sigma(self, d: float) -> float:
        return math.sqrt(self.sigma_m ** 2 + (self.rel * d) ** 2)


@dataclass(frozen=True)
class CompassModel:
    """Wrapped Gaussian likelihood of an absolute heading reading (compass, degrees clockwise
    from true north) given the state's direction of travel (its node's heading), plus
    ``floor`` (a reading disturbed by a magnetic field)."""

    sigma_deg: float = 20.0
    floor: float = 0.0

    def __post_init__(self) -> None:
        if not self.sigma_deg > 0:
            raise ConfigError(f"compass model: sigma_deg must be > 0, got {self.sigma_deg}.")
        if not 0 <= self.floor < 1:
            raise ConfigError(f"compass model: floor must be in [0, 1), got {self.floor}.")

    def lik(self, heading_deg: np.ndarray, reading_deg: float) -> np.ndarray:
        z = (wrap_signed_deg(float(reading_deg) - heading_deg)) / self.sigma_deg
        return np.exp(-0.5 * z * z) + self.floor


# ---------------------------------------------------------------------------------------
# config
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FastFilterConfig:
    advance: tuple[float, float, float] = (0.0, 1.0, 0.0)
    transition: str = "uniform"
    turn: TurnClassModel | None = None
    heading: HeadingChangeModel | None = None
    odometry: OdometryModel | None = None
    compass: CompassModel | None = None
    prune_mass: float = 1e-6  # eps: mass that pruning may discard per step (0: exact)
    max_states: int = 0  # keep at most this many states (0: no cap)
    viterbi_beam_nats: float = 30.0  # Viterbi: drop states this far below the best (inf: exact)
    localise_threshold: float = 0.95
    localise_radius_m: float = 5.0

    def __post_init__(self) -> None:
        FilterConfig(advance=self.advance, transition=self.transition)  # same checks
        object.__setattr__(self, "advance", tuple(float(x) for x in self.advance))
        if not 0 <= self.prune_mass < 1:
            raise ConfigError(f"fast filter: prune_mass must be in [0, 1), got {self.prune_mass}.")
        if self.max_states < 0:
            raise ConfigError(f"fast filter: max_states must be >= 0, got {self.max_states}.")
        if not self.viterbi_beam_nats > 0:
            raise ConfigError(f"fast filter: viterbi_beam_nats must be > 0, got "
                              f"{self.viterbi_beam_nats}.")
        if not 0 < self.localise_threshold <= 1:
            raise ConfigError(f"fast filter: localise_threshold must be in (0, 1], got "
                              f"{self.localise_threshold}.")
        if not self.localise_radius_m >= 0:
            raise ConfigError(f"fast filter: localise_radius_m must be >= 0, got "
                              f"{self.localise_radius_m}.")

    @classmethod
    def from_filter_config(cls, fc: FilterConfig, prune_mass: float = 1e-6,
                           viterbi_beam_nats: float = 30.0) -> FastFilterConfig:
        """The models of :class:`bsdpipe.localise.beyond.hmm.FilterConfig` (the dense filter's settings)."""
        turn = heading = odo = None
        if fc.motion in ("signed", "turn"):
            turn = TurnClassModel(fc.motion, fc.motion_floor)
        elif fc.motion == "heading":
            heading = HeadingChangeModel(fc.heading_sigma_deg, fc.motion_floor)
        if fc.distance_sigma_m > 0:
            odo = OdometryModel(fc.distance_sigma_m, floor=fc.distance_floor)
        return cls(advance=fc.advance, transition=fc.transition, turn=turn, heading=heading,
                   odometry=odo, prune_mass=prune_mass, viterbi_beam_nats=viterbi_beam_nats,
                   localise_threshold=fc.localise_threshold,
                   localise_radius_m=fc.localise_radius_m)


# ---------------------------------------------------------------------------------------
# the filter
# ---------------------------------------------------------------------------------------
@dataclass
class Belief:
    """Sparse posterior: state ids and their masses (summing to 1)."""

    idx: np.ndarray  # int64
    mass: np.ndarray  # float64
    pruned: float = 0.0  # mass discarded by pruning at this step

    @property
    def n_states(self) -> int:
        return int(self.idx.size)


@dataclass
class StepStats:
    states: list[int] = field(default_factory=list)
    seconds: list[float] = field(default_factory=list)
    pruned: list[float] = field(default_factory=list)


class FastFilter:
    """Sparse forward filter + beam Viterbi over one graph (reuse it for many sequences).

    The same interface as :class:`bsdpipe.localise.beyond.hmm.ForwardFilter` (``initial``, ``step``,
    ``best``, ``run``, ``viterbi_paths``, ``node_posterior``, ``location_posterior``), with a
    :class:`Belief` in place of the dense state vector.
    """

    def __init__(self, ga: GraphArrays, model: ObservationModel | None = None,
                 cfg: FastFilterConfig | None = None, emission: CodeEmission | None = None):
        self.ga = ga
        self.cfg = cfg or FastFilterConfig()
        if emission is None:
            if model is None:
                raise InputError("fast filter: give an ObservationModel or an emission model.")
            emission = BsdEmission(ga, model)
        if emission.codes.shape != (ga.n_nodes,):
            raise InputError(f"fast filter: the emission has {emission.codes.size} node codes, "
                             f"the graph {ga.n_nodes} nodes.")
        self.emission = emission
        self.model = model
        self.E, self.N = ga.n_edges, ga.n_nodes
        self.S = self.E + self.N
        t0 = time.perf_counter()
        self._build_moves()
        self.n_locations = int(ga.loc_xy.shape[0])
        self.loc_xy = np.ascontiguousarray(ga.loc_xy, dtype=np.float64)
        self._lslot = np.full(self.n_locations, -1, np.int64)
        self._lbuf = np.empty(self.n_locations, np.int64)
        self._lmass = np.empty(self.n_locations, np.float64)
        self.build_seconds = time.perf_counter() - t0

    def _build_moves(self) -> None:
        """Moves of the node-state model (CSR by source state) and the scratch arrays."""
        ga = self.ga
        mv, node_of_state = build_moves(ga, FilterConfig(advance=self.cfg.advance,
                                                         transition=self.cfg.transition))
        order = np.argsort(mv.frm, kind="stable")
        self.ptr = np.searchsorted(mv.frm[order], np.arange(self.S + 1)).astype(np.int64)
        self.to = np.ascontiguousarray(mv.to[order], dtype=np.int64)
        self.logw = np.ascontiguousarray(mv.logw[order])
        self.change = np.ascontiguousarray(mv.change[order])
        self.sign = np.ascontiguousarray(mv.sign[order])
        self.length = np.ascontiguousarray(mv.length[order])
        self.move_id = order.astype(np.int64)  # position in build_moves' order (Viterbi ties)
        self.n_moves = int(self.to.size)
        self.node_of_state = node_of_state.astype(np.int64)
        self.loc_of_state = ga.node_location[self.node_of_state].astype(np.int64)
        self.code_of_state = self.emission.codes[self.node_of_state]
        self.lik_of_state = self.emission.lik_index[self.node_of_state]
        # scratch (reused by every step; slots are reset by the kernels)
        self._acc = np.zeros(self.S)
        self._vacc = np.full(self.S, -np.inf)
        self._vbp = np.zeros(self.S, np.int64)
        self._vmid = np.full(self.S, 1 << 62, np.int64)
        self._seen = np.zeros(self.S, np.bool_)
        self._out_idx = np.empty(self.S, np.int64)
        self._out_val = np.empty(self.S, np.float64)
        self._out_bp = np.empty(self.S, np.int64)

    # -- observations ------------------------------------------------------------------
    @staticmethod
    def _flags(mp: np.ndarray) -> tuple[int, bool, bool]:
        return int(mp[0]), bool(mp[3] != 0.0), bool(mp[7] != 0.0)

    def _vit_kernel(self, mp: np.ndarray):
        return viterbi_kernel_for(self._flags(mp))

    def _motion_params(self, obs: Observation) -> np.ndarray:
        c = self.cfg
        mp = np.zeros(12)
        if c.turn is not None:
            log_floor = math.log(c.turn.floor) if c.turn.floor > 0 else -np.inf
            if c.turn.kind == "signed":
                s = obs.sign
                if s is None and obs.heading_change is not None:
                    s = int(turn_class(obs.heading_change, self.ga.turn_threshold_deg))
                if s is None:
                    raise InputError("turn model 'signed' needs each observation's sign (or "
                                     "heading change).")
                mp[:3] = (1.0, float(int(s)), log_floor)
            else:
                t = obs.turn
                if t is None and obs.sign is not None:
                    t = obs.sign != 0
                if t is None and obs.heading_change is not None:
                    t = bool(turn_class(obs.heading_change, self.ga.turn_threshold_deg) != 0)
                if t is None:
                    raise InputError("turn model 'turn' needs each observation's turn flag.")
                mp[:3] = (2.0, float(bool(t)), log_floor)
        if c.heading is not None:
            if obs.heading_change is None:
                raise InputError("heading model needs each observation's heading change.")
            mp[3:7] = (1.0, float(wrap_signed_deg(obs.heading_change)), 1.0 / c.heading.sigma_deg,
                       c.heading.floor)
        if c.odometry is not None and obs.distance_m is not None:
            d = float(obs.distance_m)
            if np.isfinite(d):
                mp[7:10] = (1.0, d, 1.0 / c.odometry.sigma(d))
                mp[11] = c.odometry.floor
        return mp

    # -- forward filter ----------------------------------------------------------------
    def initial(self, obs: Observation, prior: np.ndarray | None = None) -> Belief:
        """Fresh states at every node, weighted by ``prior`` (N,) (uniform if None) and the
        observation's likelihood. A prior with zeros (a district, a disc around the last
        known position) starts the filter on fewer states."""
        lik = self.emission.lik(obs)[self.emission.lik_index]
        p = np.full(self.N, 1.0 / self.N) if prior is None else np.asarray(prior, float)
        if p.shape != (self.N,):
            raise InputError(f"fast filter: the prior must have one weight per node ({self.N}), "
                             f"got {p.shape}.")
        a = p * lik
        c = self._compass(obs, np.arange(self.N))
        if c is not None:
            a = a * c
        nz = np.flatnonzero(a > 0)
        z = float(a[nz].sum())
        if not z > 0:
            raise InputError("forward filter: the first observation has zero likelihood at every "
                             "node (q = 1 with a descriptor no node has?).")
        b = Belief(nz.astype(np.int64) + self.E, a[nz] / z)
        return self._prune(b)

    def _compass(self, obs: Observation, nodes: np.ndarray) -> np.ndarray | None:
        """Compass likelihood of ``nodes`` (None without a compass model or reading)."""
        cm = self.cfg.compass
        r = getattr(obs, "compass_deg", None)
        if cm is None or r is None or not np.isfinite(r):
            return None
        return cm.lik(self.ga.heading[nodes], r)

    def _prune(self, b: Belief) -> Belief:
        c = self.cfg
        if c.prune_mass == 0 and c.max_states == 0 and b.mass.size and b.mass.min() > 0:
            return b
        idx, mass = b.idx.copy(), b.mass.copy()
        k, kept = prune_kernel(idx, mass, idx.size, c.prune_mass, c.max_states)
        total = float(b.mass.sum())
        if k == 0:
            return Belief(idx[:0], mass[:0], 1.0)
        return Belief(idx[:k], mass[:k] / kept, pruned=(total - kept) / total if total else 0.0)

    def step(self, b: Belief, obs: Observation, prev: Observation | None = None
             ) -> tuple[Belief, float]:
        """One capture: (normalised sparse posterior, log normaliser); -inf when every
        hypothesis is eliminated (the Belief is then empty). ``prev``: the previous capture's
        observation, which an emission with a pair table (the Markov error chain) needs."""
        mp = self._motion_params(obs)
        pair = None if prev is None else self.emission.pair(prev, obs)
        if pair is None:
            lik = np.ascontiguousarray(self.emission.lik(obs), dtype=np.float64)
            pt, ps, pm = _NO_PAIR
        else:
            lik = np.ascontiguousarray(self.emission.pair_rest(obs), dtype=np.float64)
            pt, ps, pm = pair if isinstance(pair, tuple) else (pair[None], *_WHOLE_CODE)
            pt = np.ascontiguousarray(pt, dtype=np.float64)
        n, z = forward_kernel_for(self._flags(mp), pair is not None)(
            b.idx, b.mass, self.ptr, self.to, self.logw, self.change, self.sign, self.length,
            self.code_of_state, self.lik_of_state, lik, mp, self._acc, self._seen, self._out_idx, self._out_val,
            pt, ps, pm)
        idx = self._out_idx[:n].copy()
        val = self._out_val[:n].copy()
        c = self._compass(obs, self.node_of_state[idx])
        if c is not None:
            val *= c
            z = float(val.sum())
        if not z > 0:
            return Belief(np.zeros(0, np.int64), np.zeros(0)), -np.inf
        val /= z
        return self._prune(Belief(idx, val)), float(math.log(z))

    def dense(self, b: Belief) -> np.ndarray:
        """The posterior as a dense (S,) vector in the dense filter's state order."""
        out = np.zeros(self.S)
        out[b.idx] = b.mass
        return out

    def node_posterior(self, b: Belief) -> np.ndarray:
        return np.bincount(self.node_of_state[b.idx], weights=b.mass, minlength=self.N)

    def location_posterior(self, b: Belief) -> np.ndarray:
        return np.bincount(self.loc_of_state[b.idx], weights=b.mass, minlength=self.n_locations)

    def best(self, b: Belief) -> tuple[int, int, float]:
        """(best node, its location, posterior mass within the radius of that location)."""
        r = self.cfg.localise_radius_m
        node, loc, near = best_kernel(b.idx, b.mass, self.loc_of_state, self.node_of_state,
                                       self.loc_xy, r * r, self._lslot, self._lbuf, self._lmass)
        return int(node), int(loc), float(near)

    def run(self, observations: Sequence[Observation], viterbi: bool = False,
            method: str = "hmm", stats: StepStats | None = None,
            prior: np.ndarray | None = None) -> Trace:
        """Filter a whole sequence; per-step best node, location, confidence, localised.
        ``stats`` (filled in place): stored states, seconds (step + best) and pruned mass."""
        n = len(observations)
        if n == 0:
            raise InputError("forward filter: no observations.")
        nodes = np.zeros(n, np.int32)
        locs = np.zeros(n, np.int32)
        conf = np.zeros(n)
        resets = 0
        t0 = time.perf_counter()
        b = self.initial(observations[0], prior)
        for i in range(n):
            if i:
                t0 = time.perf_counter()
                nb_, lz = self.step(b, observations[i], observations[i - 1])
                if not np.isfinite(lz):  # every hypothesis eliminated: start again
                    resets += 1
                    nb_ = self.initial(observations[i])
                b = nb_
            nodes[i], locs[i], conf[i] = self.best(b)
            if stats is not None:
                stats.states.append(b.n_states)
                stats.seconds.append(time.perf_counter() - t0)
                stats.pruned.append(b.pruned)
        tr = Trace(method, nodes, locs, conf, conf >= self.cfg.localise_threshold,
                   info={"resets": resets})
        if viterbi:
            tr.paths = self.viterbi_paths(observations)
        return tr

    # -- Viterbi -----------------------------------------------------------------------
    def _viterbi_start(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore"):
            d = np.log(self.emission.lik(obs)[self.emission.lik_index]) - math.log(self.N)
            c = self._compass(obs, np.arange(self.N))
            if c is not None:
                d = d + np.log(c)
        keep = np.flatnonzero(np.isfinite(d))
        return keep.astype(np.int64) + self.E, d[keep]

    def viterbi_paths(self, observations: Sequence[Observation], margins: list | None = None
                      ) -> list[np.ndarray]:
        """Max-product best path (node ids of every capture so far) after each step.

        ``margins`` (a list, filled in place): per step, the log-weight by which the best path
        beats the best path ending at another location (inf when there is none among the
        states in the beam)."""
        n = len(observations)
        if n == 0:
            return []
        if n > 1 and self.emission.pair(observations[0], observations[1]) is not None:
            raise InputError("Viterbi paths: the Markov error-pair emission scores moves, not "
                             "states; the max-product paths take a per-node emission.")
        beam = self.cfg.viterbi_beam_nats
        idx, delta = self._viterbi_start(observations[0])
        cap = max(4 * idx.size, 1024)
        flat_state = np.empty(cap, np.int64)
        flat_bp = np.empty(cap, np.int64)
        used = 0

        def push(idx, delta, bp_global):
            nonlocal flat_state, flat_bp, used
            need = used + idx.size
            if need > flat_state.size:
                size = max(need, 2 * flat_state.size)
                flat_state = np.resize(flat_state, size)
                flat_bp = np.resize(flat_bp, size)
            flat_state[used:need] = idx
            flat_bp[used:need] = bp_global
            base = used
            used = need
            return base

        def trim(idx, delta, bp, shift=True):
            # the best path is kept at 0 after every step, as the dense filter does (not at
            # the start: the same rounding keeps exactly tied paths tied the same way)
            mx = float(delta.max()) if delta.size else -np.inf
            keep = delta >= mx - beam if np.isfinite(beam) else np.isfinite(delta)
            keep &= np.isfinite(delta)
            return idx[keep], delta[keep] - (mx if shift else 0.0), bp[keep]

        idx, delta, _ = trim(idx, delta, np.zeros(idx.size, np.int64), shift=False)
        base = push(idx, delta, np.full(idx.size, -1, np.int64))
        paths = []

        def record(idx, delta, base):
            b = int(argmax_kernel(idx, delta))
            paths.append(backtrack_kernel(flat_state, flat_bp, base + b, self.node_of_state))
            if margins is not None:
                margins.append(float(margin_kernel(idx, delta, b, self.loc_of_state)))

        record(idx, delta, base)
        for i in range(1, n):
            obs = observations[i]
            mp = self._motion_params(obs)
            with np.errstate(divide="ignore"):
                ll = np.log(np.ascontiguousarray(self.emission.lik(obs), dtype=np.float64))
            m = self._vit_kernel(mp)(idx, delta, self.ptr, self.to, self.logw, self.change, self.sign,
                                self.length, self.move_id, self.code_of_state,
                                self.lik_of_state, ll, mp,
                                self._vacc, self._vbp, self._vmid, self._seen, self._out_idx,
                                self._out_val, self._out_bp)
            nidx, nd = self._out_idx[:m].copy(), self._out_val[:m].copy()
            nbp = self._out_bp[:m] + base
            c = self._compass(obs, self.node_of_state[nidx])
            if c is not None:
                with np.errstate(divide="ignore"):
                    nd += np.log(c)
            if m == 0 or not np.isfinite(nd).any():  # every path eliminated: restart
                nidx, nd = self._viterbi_start(obs)
                nbp = np.full(nidx.size, -1, np.int64)
            idx, delta, nbp = trim(nidx, nd, nbp)
            base = push(idx, delta, nbp)
            record(idx, delta, base)
        return paths


def fast_filter_for(ga: GraphArrays, model: ObservationModel, fc: FilterConfig,
                    prune_mass: float = 1e-6, viterbi_beam_nats: float = 30.0) -> FastFilter:
    """A :class:`FastFilter` with the models of a dense :class:`~bsdpipe.localise.beyond.hmm.FilterConfig`."""
    return FastFilter(ga, model, FastFilterConfig.from_filter_config(fc, prune_mass,
                                                                      viterbi_beam_nats))


def disc_prior(ga: GraphArrays, center_xy: tuple[float, float], radius_m: float,
               sigma_m: float | None = None) -> np.ndarray:
    """A coarse prior over nodes (for :meth:`FastFilter.initial`): uniform over the nodes
    within ``radius_m`` of ``center_xy`` (metric CRS of the graph), e.g. a district or the last
    known position plus the distance since then; with ``sigma_m`` a Gaussian of that spread
    instead, cut at the radius. Never required: without a prior the filter starts uniform."""
    if not radius_m > 0:
        raise InputError(f"disc prior: radius_m must be > 0, got {radius_m}.")
    xy = ga.loc_xy[ga.node_location]
    if not np.isfinite(xy).all():
        raise InputError("disc prior: the graph has no location positions (capture graph "
                         "without x/y); a prior needs them.")
    d2 = ((xy - np.asarray(center_xy, float)) ** 2).sum(1)
    p = (d2 <= radius_m * radius_m).astype(float)
    if sigma_m:
        p *= np.exp(-0.5 * d2 / (sigma_m * sigma_m))
    if not p.sum() > 0:
        raise InputError(f"disc prior: no node within {radius_m} m of {tuple(center_xy)}.")
    return p / p.sum()
