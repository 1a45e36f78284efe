"""Forward filter (hidden Markov model over directed nodes) that needs no route database.

State space
-----------
A state is either an *edge state* ``e = (u -> v)`` (now at node ``v``, arrived from ``u``) or a
*fresh state* ``v`` (now at ``v``, no predecessor: the first capture). Remembering the
predecessor is what forbids immediate reversal exactly: a move ``(u -> v) -> (v -> w)`` is
allowed only when ``w`` is not at ``u``'s location. Each capture advances the traveller 0, 1
or 2 nodes (probabilities ``FilterConfig.advance``; on-location captures use (0, 1, 0)).

All transitions are precomputed once as a flat list of *moves* ``(from, to, weight, heading
change, signed turn)``; a filter step is then one gather, one multiply and one
``np.bincount`` over the moves, i.e. O(edges) (x the mean out-degree for 2-node advances),
vectorised, no Python loop over states.

Motion model (``FilterConfig.motion``)
--------------------------------------
- ``signed``: hard filter, the observed left / straight / right must equal the move's.
- ``turn``: hard filter on the paper's binary turn flag.
- ``heading``: soft likelihood of the observed heading change given the move's heading change,
  a wrapped Gaussian with ``heading_sigma_deg``.
- ``none``: descriptors only.

Transitions (``FilterConfig.transition``): ``uniform`` (a proper Markov chain: each advance
spread evenly over the moves it allows) or ``paths`` (every path weighs the same, which is
what a route database with routes weighted by their likelihood does).

Localised when the posterior mass within ``localise_radius_m`` of the best location reaches
``localise_threshold``. ``viterbi_paths`` gives the max-product best path after every step
for the paper's consistency criterion.

:class:`EdgeFilter` (method ``hmm+edge``) is the same filter with a finer state: the position
along a directed edge in sub-node bins, moved by each capture's odometry distance, for
captures that do not sit on the map's locations."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.observation import ObservationModel, turn_class
from bsdpipe.store.graph_io import GraphArrays

MOTIONS = ("signed", "turn", "heading", "none")
TRANSITIONS = ("uniform", "paths")


def backtrack(back: list[np.ndarray], delta: np.ndarray, node_of_state: np.ndarray) -> np.ndarray:
    """Viterbi path ending at the best state of ``delta``, followed through the back pointers
    (-1 = the path restarted there), as node ids."""
    s = int(np.argmax(delta))
    seq = [s]
    for k in range(len(back) - 1, -1, -1):
        s = int(back[k][s])
        if s < 0:
            break
        seq.append(s)
    return node_of_state[np.array(seq[::-1])].astype(np.int32)


def normalised_first(alpha: np.ndarray, what: str, unit: str) -> np.ndarray:
    """The first posterior ``alpha`` normalised; a clear error when it has no mass."""
    z = alpha.sum()
    if not z > 0:
        raise InputError(f"{what}: the first observation has zero likelihood at every {unit} "
                         "(q = 1 with a descriptor no node has?).")
    return alpha / z


def propagate(alpha: np.ndarray, frm: np.ndarray, to: np.ndarray, w: np.ndarray,
              lik: np.ndarray) -> tuple[np.ndarray, float]:
    """One forward step over a move list: mass moved along (frm -> to) with weights w, times
    the state likelihoods; returns (normalised posterior, log normaliser), -inf when all mass
    is lost."""
    new = np.bincount(to, weights=alpha[frm] * w, minlength=lik.size)
    new *= lik
    z = new.sum()
    if not z > 0:
        return new, -np.inf
    return new / z, float(np.log(z))


@dataclass(frozen=True)
class FilterConfig:
    advance: tuple[float, float, float] = (0.0, 1.0, 0.0)  # P(advance 0, 1, 2 nodes)
    motion: str = "signed"
    heading_sigma_deg: float = 15.0
    motion_floor: float = 0.0  # weight of a move the hard filter rejects (0: impossible)
    transition: str = "uniform"
    localise_threshold: float = 0.95
    localise_radius_m: float = 5.0
    distance_sigma_m: float = 0.0  # > 0: likelihood of an observed travelled distance (odometry)
    distance_floor: float = 0.0  # odometry likelihood: Gaussian + this floor (a wider tail)

    def __post_init__(self) -> None:
        a = tuple(float(x) for x in self.advance)
        if len(a) != 3 or min(a) < 0 or abs(sum(a) - 1) > 1e-9:
            raise ConfigError(f"filter.advance must be 3 probabilities (advance 0, 1, 2 nodes) "
                              f"summing to 1, got {self.advance!r}.")
        if a[1] == 0 and a[2] == 0:
            raise ConfigError("filter.advance: the traveller must be able to move (P(1)+P(2) > 0).")
        object.__setattr__(self, "advance", a)
        if self.motion not in MOTIONS:
            raise ConfigError(f"filter.motion {self.motion!r} unknown; choose from {MOTIONS}.")
        if self.transition not in TRANSITIONS:
            raise ConfigError(f"filter.transition {self.transition!r} unknown; choose from "
                              f"{TRANSITIONS}.")
        if not self.heading_sigma_deg > 0:
            raise ConfigError(f"filter.heading_sigma_deg must be > 0, got {self.heading_sigma_deg}.")
        if not 0 <= self.motion_floor < 1:
            raise ConfigError(f"filter.motion_floor must be in [0, 1), got {self.motion_floor}.")
        if not 0 < self.localise_threshold <= 1:
            raise ConfigError(f"filter.localise_threshold must be in (0, 1], got "
                              f"{self.localise_threshold}.")
        if not self.distance_sigma_m >= 0:
            raise ConfigError(f"filter.distance_sigma_m must be >= 0, got {self.distance_sigma_m}.")
        if not 0 <= self.distance_floor < 1:
            raise ConfigError(f"filter.distance_floor must be in [0, 1), got "
                              f"{self.distance_floor}.")
        if not self.localise_radius_m >= 0:
            raise ConfigError(f"filter.localise_radius_m must be >= 0, got "
                              f"{self.localise_radius_m}.")


@dataclass
class Observation:
    """What one capture gives: an estimated BSD (or its 16-way likelihood) and the motion
    since the previous capture (ignored for the first one)."""

    bsd: int | None = None
    likelihood: np.ndarray | None = None  # (16,) P(obs | true BSD), e.g. from soft probabilities
    sign: int | None = None  # -1 left, 0 straight, +1 right
    turn: bool | None = None
    heading_change: float | None = None  # degrees, positive clockwise
    distance_m: float | None = None  # travelled since the previous capture (odometry)


@dataclass
class Trace:
    """Per-step output of a method over one observed sequence (same shape for every method).

    ``node``/``location``: best estimate after each step; ``confidence``: the method's
    confidence (posterior mass near the best location); ``localised``: the method's
    localisation criterion holds at this step; ``paths``: best path (node ids) per step, if
    the method has one (Viterbi / best route).
    """

    method: str
    node: np.ndarray
    location: np.ndarray
    confidence: np.ndarray
    localised: np.ndarray
    paths: list[np.ndarray] | None = None
    info: dict = field(default_factory=dict)

    @property
    def first_localised(self) -> int | None:
        """0-based step at which the criterion first holds, or None."""
        idx = np.nonzero(self.localised)[0]
        return int(idx[0]) if idx.size else None


@dataclass(frozen=True)
class Moves:
    """Flat transition list. States 0..E-1 are edge states, E..E+N-1 fresh node states."""

    frm: np.ndarray  # int64
    to: np.ndarray  # int64 (always an edge state for advances 1/2)
    logw: np.ndarray  # log transition weight
    change: np.ndarray  # heading change over the move (deg)
    sign: np.ndarray  # int8 signed turn of the move
    adv: np.ndarray  # int8 nodes advanced
    length: np.ndarray  # metres between the locations the move starts and ends at


def build_moves(ga: GraphArrays, cfg: FilterConfig) -> tuple[Moves, np.ndarray]:
    """All moves of the model and ``node_of_state`` (S,)."""
    E, N = ga.n_edges, ga.n_nodes
    src, dst, loc = ga.src.astype(np.int64), ga.dst.astype(np.int64), ga.node_location
    echange = ga.edge_change()
    esign = ga.edge_sign()
    exy = ga.loc_xy[loc[dst]] - ga.loc_xy[loc[src]]
    elen = np.nan_to_num(np.hypot(exy[:, 0], exy[:, 1]))
    node_of_state = np.concatenate([dst, np.arange(N, dtype=np.int64)])
    # edge -> edge moves (no immediate reversal)
    cnt = ga.outdeg[dst]
    f = np.repeat(np.arange(E, dtype=np.int64), cnt)
    first = np.repeat(ga.indptr[dst], cnt)
    off = np.arange(f.size, dtype=np.int64) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    t = first + off
    keep = loc[dst[t]] != loc[src[f]]
    ee_f, ee_t = f[keep], t[keep]
    # fresh -> edge
    fe_f = E + src
    fe_t = np.arange(E, dtype=np.int64)
    one_f = np.concatenate([ee_f, fe_f])
    one_t = np.concatenate([ee_t, fe_t])
    parts = []
    p0, p1, p2 = cfg.advance
    if p0 > 0:
        s = np.arange(E + N, dtype=np.int64)
        parts.append((s, s, np.zeros(s.size), np.zeros(s.size, np.int8), 0, np.zeros(s.size)))
    if p1 > 0:
        parts.append((one_f, one_t, echange[one_t], esign[one_t], 1, elen[one_t]))
    if p2 > 0:
        # compose (s -> e1) with (e1 -> e2); ee moves are sorted by their from edge
        eptr = np.searchsorted(ee_f, np.arange(E + 1, dtype=np.int64))
        c2 = eptr[one_t + 1] - eptr[one_t]
        m1 = np.repeat(np.arange(one_f.size, dtype=np.int64), c2)
        off2 = np.arange(m1.size, dtype=np.int64) - np.repeat(np.cumsum(c2) - c2, c2)
        e2 = ee_t[eptr[one_t[m1]] + off2]
        ch2 = echange[one_t[m1]] + echange[e2]
        parts.append((one_f[m1], e2, ch2, turn_class(ch2, ga.turn_threshold_deg, ga.turn_strict), 2,
                      elen[one_t[m1]] + elen[e2]))
    frm, to, logw, change, sign, adv, length = [], [], [], [], [], [], []
    S = E + N
    for fa, ta, ch, sg, a, ln in parts:
        p = cfg.advance[a]
        if cfg.transition == "uniform":
            per_state = np.bincount(fa, minlength=S)
            lw = np.log(p) - np.log(per_state[fa])
        else:
            lw = np.full(fa.size, np.log(p))
        frm.append(fa)
        to.append(ta)
        logw.append(lw)
        change.append(np.asarray(ch, dtype=np.float64))
        sign.append(np.asarray(sg, dtype=np.int8))
        adv.append(np.full(fa.size, a, dtype=np.int8))
        length.append(np.asarray(ln, dtype=np.float64))
    mv = Moves(*(np.concatenate(x) for x in (frm, to, logw, change, sign, adv, length)))
    return mv, node_of_state


class MoveSet:
    """The moves of one motion class, sorted by destination state (for Viterbi reduceat)."""

    def __init__(self, frm, to, logw, change, S, length):
        order = np.argsort(to, kind="stable")
        self.length = length[order]
        self.frm = frm[order].astype(np.int32 if S < 2**31 else np.int64)
        self.to = to[order]
        self.logw = logw[order]
        self.w = np.exp(self.logw)
        self.change = change[order]
        starts = np.flatnonzero(np.r_[True, self.to[1:] != self.to[:-1]]) if self.to.size else \
            np.zeros(0, dtype=np.int64)
        self.seg_starts = starts
        self.seg_state = self.to[starts] if self.to.size else np.zeros(0, dtype=np.int64)
        self.S = S


class ForwardFilter:
    """Forward filter + Viterbi over one graph; reuse one instance for many sequences."""

    def __init__(self, ga: GraphArrays, model: ObservationModel | None = None,
                 cfg: FilterConfig | None = None):
        self.ga = ga
        self.cfg = cfg or FilterConfig()
        self.model = model
        self.E, self.N = ga.n_edges, ga.n_nodes
        self.S = self.E + self.N
        moves, self.node_of_state = build_moves(ga, self.cfg)
        self.moves = moves
        self.loc_of_state = ga.node_location[self.node_of_state].astype(np.int64)
        self.bsd_of_state = ga.bsd[self.node_of_state].astype(np.intp)
        self.n_locations = int(ga.loc_xy.shape[0])
        # states at each location (CSR), for the best node at the best location
        order = np.argsort(self.loc_of_state, kind="stable")
        self._loc_states = order
        self._loc_ptr = np.searchsorted(self.loc_of_state[order],
                                        np.arange(self.n_locations + 1))
        self._lik_table = model.likelihood_table() if model is not None else None
        self._sets: dict[object, MoveSet] = {}
        m = self.cfg.motion
        floor = self.cfg.motion_floor
        if m in ("signed", "turn"):
            cls = moves.sign if m == "signed" else np.abs(moves.sign)
            values = (-1, 0, 1) if m == "signed" else (0, 1)
            for c in values:
                sel = cls == c
                if floor > 0:
                    lw = moves.logw + np.where(sel, 0.0, np.log(floor))
                    self._sets[c] = MoveSet(moves.frm, moves.to, lw, moves.change, self.S,
                                             moves.length)
                else:
                    self._sets[c] = MoveSet(moves.frm[sel], moves.to[sel], moves.logw[sel],
                                             moves.change[sel], self.S, moves.length[sel])
        self._sets["all"] = MoveSet(moves.frm, moves.to, moves.logw, moves.change, self.S,
                                     moves.length)

    # -- observation / motion ----------------------------------------------------------
    def _state_lik(self, obs: Observation) -> np.ndarray:
        """Observation likelihood of every state (via its node's true BSD)."""
        return self._lik16(obs)[self.bsd_of_state]

    def _lik16(self, obs: Observation) -> np.ndarray:
        if obs.likelihood is not None:
            lik16 = np.asarray(obs.likelihood, dtype=np.float64)
            if lik16.shape != (16,):
                raise InputError(f"observation likelihood must have 16 entries, got {lik16.shape}.")
            return lik16
        if obs.bsd is None:
            raise InputError("observation has neither a BSD nor a likelihood vector.")
        if self._lik_table is None:
            raise InputError("forward filter: a hard BSD observation needs an ObservationModel.")
        b = int(obs.bsd)
        if not 0 <= b <= 15:
            raise InputError(f"observed BSD {b} outside 0..15.")
        return self._lik_table[:, b]

    def _node_lik(self, obs: Observation) -> np.ndarray:
        if obs.likelihood is not None:
            lik16 = np.asarray(obs.likelihood, dtype=np.float64)
            if lik16.shape != (16,):
                raise InputError(f"observation likelihood must have 16 entries, got {lik16.shape}.")
            return lik16[self.ga.bsd]
        if obs.bsd is None:
            raise InputError("observation has neither a BSD nor a likelihood vector.")
        if self._lik_table is None:
            raise InputError("forward filter: a hard BSD observation needs an ObservationModel.")
        b = int(obs.bsd)
        if not 0 <= b <= 15:
            raise InputError(f"observed BSD {b} outside 0..15.")
        return self._lik_table[self.ga.bsd, b]

    def _moveset(self, obs: Observation) -> tuple[MoveSet, np.ndarray | None]:
        """Moves for this capture and, for the soft models, per-move log weights."""
        ms, lw = self._motion_moveset(obs)
        sd = self.cfg.distance_sigma_m
        if sd > 0 and obs.distance_m is not None:
            d = (float(obs.distance_m) - ms.length) / sd
            ld = -0.5 * d * d
            if self.cfg.distance_floor > 0:
                ld = np.logaddexp(ld, np.log(self.cfg.distance_floor))
            lw = (ms.logw if lw is None else lw) + ld
        return ms, lw

    def _motion_moveset(self, obs: Observation) -> tuple[MoveSet, np.ndarray | None]:
        m = self.cfg.motion
        if m == "signed":
            s = obs.sign
            if s is None and obs.heading_change is not None:
                s = int(turn_class(obs.heading_change, self.ga.turn_threshold_deg,
                                     self.ga.turn_strict))
            if s is None:
                raise InputError("motion 'signed' needs each observation's sign (or heading change).")
            return self._sets[int(s)], None
        if m == "turn":
            t = obs.turn
            if t is None and obs.sign is not None:
                t = obs.sign != 0
            if t is None and obs.heading_change is not None:
                t = bool(turn_class(obs.heading_change, self.ga.turn_threshold_deg,
                                     self.ga.turn_strict) != 0)
            if t is None:
                raise InputError("motion 'turn' needs each observation's turn flag.")
            return self._sets[int(bool(t))], None
        ms = self._sets["all"]
        if m == "heading":
            if obs.heading_change is None:
                raise InputError("motion 'heading' needs each observation's heading change.")
            # in place, one buffer: lw = logw - 0.5 * (wrap(obs - change) / sigma)^2
            lw = np.subtract(float(obs.heading_change) + 180.0, ms.change)
            np.remainder(lw, 360.0, out=lw)
            lw -= 180.0  # [-180, 180): the square does not care about the end point
            lw *= 1.0 / self.cfg.heading_sigma_deg
            np.square(lw, out=lw)
            lw *= -0.5
            lw += ms.logw
            if self.cfg.motion_floor > 0:
                lw = np.logaddexp(lw, ms.logw + np.log(self.cfg.motion_floor))
            return ms, lw
        return ms, None

    # -- forward filter ----------------------------------------------------------------
    def initial(self, obs: Observation, prior: np.ndarray | None = None) -> np.ndarray:
        alpha = np.zeros(self.S)
        p = np.full(self.N, 1.0 / self.N) if prior is None else np.asarray(prior, float)
        alpha[self.E:] = p * self._node_lik(obs)
        return normalised_first(alpha, "forward filter", "node")

    def step(self, alpha: np.ndarray, obs: Observation) -> tuple[np.ndarray, float]:
        """One capture: returns (normalised posterior over states, log normaliser)."""
        ms, lw = self._moveset(obs)
        w = ms.w if lw is None else np.exp(lw)
        return propagate(alpha, ms.frm, ms.to, w, self._state_lik(obs))

    def node_posterior(self, alpha: np.ndarray) -> np.ndarray:
        return np.bincount(self.node_of_state, weights=alpha, minlength=self.N)

    def location_posterior(self, alpha: np.ndarray) -> np.ndarray:
        return np.bincount(self.loc_of_state, weights=alpha, minlength=self.n_locations)

    def best(self, alpha: np.ndarray) -> tuple[int, int, float]:
        """(best node, its location, posterior mass within the radius of that location)."""
        pl = self.location_posterior(alpha)
        best_loc = int(np.argmax(pl))
        st = self._loc_states[self._loc_ptr[best_loc]:self._loc_ptr[best_loc + 1]]
        nodes = self.node_of_state[st]
        un, inv = np.unique(nodes, return_inverse=True)
        best_node = int(un[np.argmax(np.bincount(inv, weights=alpha[st]))])
        xy = self.ga.loc_xy
        r = self.cfg.localise_radius_m
        if np.isfinite(xy[best_loc]).all() and r > 0:
            d2 = ((xy - xy[best_loc]) ** 2).sum(axis=1)
            near = float(pl[d2 <= r * r].sum())
        else:
            near = float(pl[best_loc])
        return best_node, best_loc, near

    def run(self, observations: Sequence[Observation], viterbi: bool = False,
            method: str = "hmm") -> Trace:
        """Filter a whole sequence; per-step best node, location, confidence, localised."""
        n = len(observations)
        if n == 0:
            raise InputError("forward filter: no observations.")
        nodes = np.zeros(n, np.int32)
        locs = np.zeros(n, np.int32)
        conf = np.zeros(n)
        resets = 0
        alpha = self.initial(observations[0])
        for i in range(n):
            if i:
                alpha_new, lz = self.step(alpha, observations[i])
                if not np.isfinite(lz):  # every hypothesis eliminated: start again
                    resets += 1
                    alpha_new = self.initial(observations[i])
                alpha = alpha_new
            nodes[i], locs[i], conf[i] = self.best(alpha)
        tr = Trace(method, nodes, locs, conf, conf >= self.cfg.localise_threshold,
                   info={"resets": resets})
        if viterbi:
            tr.paths = self.viterbi_paths(observations)
        return tr

    # -- Viterbi -----------------------------------------------------------------------
    def viterbi_paths(self, observations: Sequence[Observation], margins: list | None = None
                      ) -> list[np.ndarray]:
        """Max-product best path (node ids of every capture so far) after each step.

        ``margins`` (a list, filled in place): per step, the log-weight by which the best path
        beats the best path ending at another location (inf when there is none)."""
        n = len(observations)
        delta = np.full(self.S, -np.inf)
        with np.errstate(divide="ignore"):
            delta[self.E:] = np.log(self._node_lik(observations[0])) - np.log(self.N)
        back: list[np.ndarray] = []
        paths = [np.array([self.node_of_state[int(np.argmax(delta))]], dtype=np.int32)]
        if margins is not None:
            margins.append(self._margin(delta))
        for i in range(1, n):
            obs = observations[i]
            ms, lw = self._moveset(obs)
            lw = ms.logw if lw is None else lw
            cand = delta[ms.frm] + lw
            new = np.full(self.S, -np.inf)
            bp = np.full(self.S, -1, dtype=np.int64)
            if ms.to.size:
                segmax = np.maximum.reduceat(cand, ms.seg_starts)
                is_max = cand == np.repeat(segmax, np.diff(np.r_[ms.seg_starts, cand.size]))
                idx = np.where(is_max, np.arange(cand.size), cand.size)
                first = np.minimum.reduceat(idx, ms.seg_starts)
                ok = np.isfinite(segmax)
                new[ms.seg_state[ok]] = segmax[ok]
                bp[ms.seg_state[ok]] = ms.frm[first[ok]]
            with np.errstate(divide="ignore"):
                new += np.log(self._lik16(obs))[self.bsd_of_state]
            if not np.isfinite(new).any():
                with np.errstate(divide="ignore"):
                    new = np.full(self.S, -np.inf)
                    new[self.E:] = np.log(self._node_lik(obs)) - np.log(self.N)
                bp[:] = -1
            delta = new - new.max()
            back.append(bp)
            if margins is not None:
                margins.append(self._margin(delta))
            paths.append(backtrack(back, delta, self.node_of_state))
        return paths


    def _margin(self, delta: np.ndarray) -> float:
        s = int(np.argmax(delta))
        other = delta[self.loc_of_state != self.loc_of_state[s]]
        if other.size == 0 or not np.isfinite(other.max()):
            return float("inf")
        return float(delta[s] - other.max())


# ---------------------------------------------------------------------------------------
# consistency criterion (the paper's rule) on a sequence of best paths
# ---------------------------------------------------------------------------------------
def observations_from_route(ga: GraphArrays, node_ids: np.ndarray, est_bsd: np.ndarray,
                            heading_noise_deg: float = 0.0,
                            rng: np.random.Generator | None = None) -> list[Observation]:
    """Observations of an on-location route: estimated BSDs + signed turns / heading changes
    of the true route (heading changes with optional Gaussian noise)."""
    from bsdpipe.localise.beyond.observation import route_heading_changes, route_signs

    v = np.asarray(node_ids, dtype=np.int64)
    est = np.asarray(est_bsd)
    if est.shape != v.shape:
        raise InputError(f"observations: {v.size} nodes but {est.size} estimated BSDs.")
    signs = route_signs(ga, v)
    ch = route_heading_changes(ga, v)
    if heading_noise_deg > 0:
        rng = rng or np.random.default_rng(0)
        ch = wrap_signed_deg(ch + rng.normal(0, heading_noise_deg, ch.size))
    obs = [Observation(bsd=int(est[0]))]
    for i in range(1, v.size):
        obs.append(Observation(bsd=int(est[i]), sign=int(signs[i - 1]), turn=bool(signs[i - 1]),
                               heading_change=float(ch[i - 1])))
    return obs
