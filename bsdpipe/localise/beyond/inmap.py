"""Knowing when the traveller is not in this map: a background model, a per-capture probability
of being in the map, and a fresh track after the observations stop fitting (a jump).

A forward filter normalises over the map's states only, so a sequence from another city still
ends with its mass on one place. This module scores each capture twice:

- under the **map**: the filter's own predictive probability ``z_t = P(obs_t | obs_<t, map)``
  (the normaliser of its step, ``FastFilter.step``);
- under a **background** (:class:`Background`): a first-order Markov model of the captures
  from the city's own statistics: the filter's one-step predictive from the previous capture
  alone (started afresh on it, stepped once), so the background knows what any street of
  this city looks like from one capture to the next (consecutive descriptors are correlated)
  but not where it is. The same likelihoods score both, so constants cancel in the ratio.
  (``markov=False``: every capture independent: a node's code, a move and a heading drawn
  from the city's histograms. Measured on London sequences in Munich's map it lets foreign
  sequences gain too much evidence early, since any street explains correlated descriptors
  better than independent draws.)

``log BF_t = log z_t - log z_bg_t`` is the evidence of capture t for "on a track of this map"
against "anywhere, nothing consistent". The probability of being in the map follows a
two-state chain (:class:`InMapConfig`): in / not in, switching with ``hazard`` per capture
(leaving the map, or a jump: a ferry, a tunnel, a taxi, a kidnapped robot), so the evidence of
long-past captures is forgotten at that rate and the log-odds stay within about
``log(1 / hazard)``:

    P- = P (1 - h) + (1 - P) h,    P = P- z / (P- z + (1 - P-) z_bg),

starting from P = h (nothing known: the traveller must show the map holds them), or from a
prior of its own (``InMapConfig.prior_nats``).

The first capture carries no evidence (under a uniform prior its map likelihood is the
background's). When P falls below ``restart_below`` after holding above it for ``min_track``
captures, the observations have stopped fitting the track: the filter restarts from the prior at that capture (a fresh track; at most
once per ``min_track`` captures, so that a fresh track gets the time to localise), and P
climbs again as the fresh track localises (re-localisation), or stays low (not in this map).

A jump inside the map need not lower P: the track's neighbourhood explains new captures about
as well as the background does, and it would re-localise near its old place. So while P is
high and the last ``window`` captures' evidence sums below ``challenge_below`` (0 by default;
``bsdpipe locate`` fits it on tuning sequences as a low quantile of those sums while the track
was right, since correlated image errors make a right track's sums dip below 0 far more often
than independent errors do), and the track is established (P has held at or above
``restart_below`` for ``min_track`` captures, as for a downward crossing: a track that has just
begun to show the map holds the traveller dips as its evidence builds, and a challenger then
would only hold its first fix back for ``challenger_min`` captures), a **challenger** track starts
afresh and runs beside the track; when its evidence since it started beats the track's over
the same captures by ``switch_nats``, it replaces the track (a jump at the challenger's start);
when the track beats it by as much (once the challenger has run ``challenger_min`` captures:
a fresh track needs captures to localise, and until it has, a wrong track that happens to
explain the captures after a jump beats it), or after ``challenger_captures`` captures, it is
dropped.
While a challenger runs the track's fix is in doubt and not declared (confidence 0). A track
that beats a challenger stays in doubt for ``window`` more captures and then until the last
``window`` captures' evidence sums to at least ``confirm_nats`` (4 nats: the margin a challenger
must show, here against the background, which is what a fresh track predicts before it has
localised) with no suffix of them below 0 (``confirm_suffixes``: a jump in the window's last
captures is otherwise hidden by the strong evidence of the captures before it): beating a
fresh track shows little when the fresh track has not localised yet, and after a jump the old
track explains the new captures about as well as the background, so a fixed probation would
let it be declared again at its old, wrong place. For the same reason a track whose declared
fix was lost (its mass dipped below the threshold, or it was in doubt) is declared again only
where its recent captures fit that way (:func:`declared`, ``redeclare_on_evidence``); a
track's first fix needs no such test (P(in this map) is its evidence).

A localisation is declared on two numbers, each with its own threshold: the mass near the
best location (0 while the track is in doubt) and the probability that the map holds the
traveller at all (``InMapFilter.run(threshold=, p_in_min=)``; ``bsdpipe.evaluate.knowing``
fits both on tuning sequences), or on their product (``confidence``) with one threshold.

When a challenger replaces the track, the fresh track starts at the change point of the
evidence (``InMapTracker._from_change_point``), not where the challenger started: a challenger
that began before the jump would carry captures of the old place into its fix.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.fastfilter import FastFilter
from bsdpipe.localise.beyond.hmm import Observation

#: the states of a capture reported by :meth:`InMapFilter.run`
SEARCHING, LOCALISED, NOT_IN_MAP, RELOCALISING = 0, 1, 2, 3
#: the change point's likelihood interval (nats; chi-square(1) 95 % / 2): a fresh track after a
#: jump starts at its late end (InMapTracker._from_change_point)
CHANGE_POINT_NATS = 1.92
STATE_NAMES = ("searching", "localised", "not in this map", "re-localising")


@dataclass(frozen=True)
class InMapConfig:
    """``evidence_nats`` (lambda): the prior log-odds of being in the map and the hazard are
    both ``-lambda`` (prior_in = hazard = 1 / (1 + e^lambda)), so the log-odds stay within
    [-lambda, lambda] + one capture's evidence: a track must gather about lambda nats more
    than the background before P(in map) passes 0.5, and a lost track is dropped after about
    lambda nats against it. ``prior_nats`` (None: lambda) sets the prior log-odds apart
    (``-prior_nats``): a smaller one lets a sequence of the map show it sooner from a standing
    start, while the hazard still bounds how far a foreign sequence's log-odds sink (and so
    how much evidence it must gather to rise again)."""

    evidence_nats: float = 12.0
    prior_nats: float | None = None
    restart_below: float = 0.5  # a downward crossing of P restarts the track ...
    min_track: int = 20  # ... once the track has run this many captures
    lost_below: float = 0.01  # "not in this map" once P is below this (InMapTracker.lost)
    window: int = 5  # a challenger starts when the last captures' evidence is negative ...
    switch_nats: float = 4.0  # ... and replaces the track once it explains them this much better
    challenger_captures: int = 60  # ... or is dropped after this many captures
    challenger_min: int = 20  # the track beats a challenger only once it has run this many
    challenge_below: float = 0.0  # a challenger starts when the window's evidence is below this
    confirm_nats: float | None = 4.0  # a track that beat a challenger is declared again once
    #   its last window's evidence reaches this (None: after window captures, whatever it is)
    challenge_established: bool = True  # a challenger starts only against a track that has
    #   held P >= restart_below for min_track captures (as a downward crossing restarts one)
    confirm_suffixes: bool = True  # out of doubt (confirm_nats) also needs no suffix of the
    #   window below 0 (InMapTracker.recent_fits; False: the window's sum alone)
    redeclare_on_evidence: bool = True  # a track's fix, once declared and lost, is declared
    #   again only where its recent captures fit (InMapTracker.recent_fits; False: at once)
    handover_from_prior: bool = True  # a challenger that replaces the track restarts P(in
    #   map) too: the prior, then the fresh track's evidence since the change point (a jump
    #   within the map and leaving it look alike; False: P carries on from the old track)

    def __post_init__(self) -> None:
        if not (isinstance(self.evidence_nats, (int, float)) and 0 < self.evidence_nats < 700):
            raise ConfigError(f"in-map model: evidence_nats must be in (0, 700), got "
                              f"{self.evidence_nats!r}.")
        if self.prior_nats is not None and not (isinstance(self.prior_nats, (int, float))
                                                and -700 < self.prior_nats < 700):
            raise ConfigError(f"in-map model: prior_nats must be None or in (-700, 700), got "
                              f"{self.prior_nats!r}.")
        if not (isinstance(self.min_track, int) and self.min_track >= 1):
            raise ConfigError(f"in-map model: min_track must be an integer >= 1, got "
                              f"{self.min_track!r}.")
        if not (isinstance(self.challenger_min, int) and self.challenger_min >= 0):
            raise ConfigError(f"in-map model: challenger_min must be an integer >= 0, got "
                              f"{self.challenger_min!r}.")
        if not (isinstance(self.window, int) and self.window >= 1
                and isinstance(self.challenger_captures, int) and self.challenger_captures >= 1
                and self.switch_nats > 0 and isinstance(self.challenge_below, (int, float))
                and math.isfinite(self.challenge_below)):
            raise ConfigError("in-map model: window and challenger_captures must be integers "
                              ">= 1, switch_nats > 0 and challenge_below a finite number, got "
                              f"{self.window!r}, {self.challenger_captures!r}, "
                              f"{self.switch_nats!r}, {self.challenge_below!r}.")
        for name in ("challenge_established", "confirm_suffixes", "redeclare_on_evidence"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"in-map model: {name} must be true or false, got "
                                  f"{getattr(self, name)!r}.")
        if self.confirm_nats is not None and not (isinstance(self.confirm_nats, (int, float))
                                                  and math.isfinite(self.confirm_nats)):
            raise ConfigError(f"in-map model: confirm_nats must be None or a finite number, "
                              f"got {self.confirm_nats!r}.")
        for name in ("restart_below", "lost_below"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < 1):
                raise ConfigError(f"in-map model: {name} must be in (0, 1), got {v!r}.")

    @property
    def hazard(self) -> float:
        return 1.0 / (1.0 + math.exp(self.evidence_nats))

    @property
    def prior_in(self) -> float:
        lam = self.evidence_nats if self.prior_nats is None else self.prior_nats
        return 1.0 / (1.0 + math.exp(lam))


def _logsumexp(x: np.ndarray) -> float:
    if x.size == 0:
        return -math.inf
    m = float(np.max(x))
    if not math.isfinite(m):
        return m
    return m + math.log(float(np.sum(np.exp(x - m))))


class Background:
    """The background capture model of a city, from a :class:`FastFilter`'s own tables.

    Markov (default): ``P(capture_t | capture_t-1)`` with the node (and so its descriptor)
    unknown: the BSD of the move's source and destination nodes and the move's motion (turn
    class, heading change, length) histogrammed over every move out of the fresh states
    (weighted as the filter weights them; heading changes in ``change_step_deg`` bins,
    lengths in ``length_step_m`` bins), so a step costs one pass over the occupied bins, not
    over the graph. Map layers beyond the BSD and the compass enter as independent factors
    (their city-wide marginals). ``markov=False``: every capture independent."""

    def __init__(self, ff: FastFilter, change_step_deg: float = 2.0, length_step_m: float = 1.0,
                 markov: bool = True):
        self.ff = ff
        self.markov = markov
        em = ff.emission
        self.code_p = np.bincount(em.codes, minlength=em.n_codes).astype(np.float64)
        self.code_p /= self.code_p.sum()
        bsd = np.asarray(ff.ga.bsd, dtype=np.int64) & 15
        self.bsd_n = np.bincount(bsd, minlength=16).astype(np.float64)
        self.bsd_p = self.bsd_n / self.bsd_n.sum()
        # iid: moves out of the edge states (where the belief is after the first capture);
        # markov: moves out of the fresh states (a belief started afresh on the previous capture)
        lo, hi = (ff.E, ff.S) if markov else (0, ff.E)
        m0, m1 = int(ff.ptr[lo]), int(ff.ptr[hi])
        frm = np.repeat(np.arange(lo, hi), np.diff(ff.ptr[lo:hi + 1]))
        w = np.exp(ff.logw[m0:m1])
        if not markov:
            w = w / max(hi - lo, 1)
        ch = np.rint(wrap_signed_deg(ff.change[m0:m1]) / change_step_deg).astype(np.int64)
        ln = np.rint(np.nan_to_num(ff.length[m0:m1]) / length_step_m).astype(np.int64)
        sg = ff.sign[m0:m1].astype(np.int64) + 1
        mkey = (sg * 4096 + (ch + 2048)) * 65536 + ln
        umk, minv = np.unique(mkey, return_inverse=True)
        first = np.zeros(umk.size, np.int64)
        first[minv] = np.arange(minv.size)
        self.sign = ff.sign[m0:m1][first].astype(np.int64)
        self.change = ch[first] * change_step_deg
        self.length = ln[first] * length_step_m
        if markov:
            a = bsd[ff.node_of_state[frm]]
            c = bsd[ff.node_of_state[ff.to[m0:m1]]]
            key = (a * 16 + c) * umk.size + minv
            uk, inv = np.unique(key, return_inverse=True)
            self.h = np.bincount(inv, weights=w)
            self.h_pair = uk // umk.size
            self.h_motion = uk % umk.size
        else:
            self.log_weight = np.log(np.maximum(np.bincount(minv, weights=w), 1e-300))
        hd = np.rint(np.asarray(ff.ga.heading, dtype=np.float64) % 360).astype(np.int64) % 360
        self.heading_p = np.bincount(hd, minlength=360) / max(hd.size, 1)
        self.heading_deg = np.arange(360, dtype=np.float64)

    def _motion_logk(self, obs: Observation) -> np.ndarray:
        """log of the filter's motion kernel at every motion bin (transition weight apart)."""
        mp = self.ff._motion_params(obs)  # the filter's own parameters
        mode, osign, lfloor = int(mp[0]), int(mp[1]), mp[2]
        hon, oh, ish, fh = mp[3] != 0.0, mp[4], mp[5], mp[6]
        odo, od, isd, wz, fo = mp[7] != 0.0, mp[8], mp[9], mp[10], mp[11]
        lw = np.zeros(self.change.size)
        if odo:
            z = (self.length - od) * isd
            lw += np.log(np.exp(-0.5 * z * z) + fo) if fo > 0 else -0.5 * z * z
            if wz > 0:
                lw[(z < -wz) | (z >= wz)] = -np.inf
        if mode == 1:
            lw[self.sign != osign] += lfloor
        elif mode == 2:
            lw[(self.sign != 0) != (osign != 0)] += lfloor
        if hon:
            z = wrap_signed_deg(oh - self.change) * ish
            g = -0.5 * z * z
            lw += np.log(np.exp(g) + fh) if fh > 0 else g
        return lw

    def _bsd_lik(self, obs: Observation) -> np.ndarray | None:
        """(16,) likelihood of the observation's BSD part (None: not separable)."""
        em = self.ff.emission
        if obs.likelihood is None and obs.bsd is not None and hasattr(em, "tables"):
            return em.tables[0][:, int(obs.bsd) & 15]
        lik = np.asarray(em.lik(obs), dtype=np.float64)
        return lik if lik.size == 16 else None

    def log_code(self, obs: Observation) -> float:
        lik = np.asarray(self.ff.emission.lik(obs), dtype=np.float64)
        return math.log(max(float(np.dot(self.code_p, lik)), 1e-300))

    def log_compass(self, obs: Observation) -> float:
        cm = self.ff.cfg.compass
        r = getattr(obs, "compass_deg", None)
        if cm is None or r is None or not np.isfinite(r):
            return 0.0
        return math.log(max(float(np.dot(self.heading_p, cm.lik(self.heading_deg, r))),
                            1e-300))

    def log_z(self, obs: Observation, prev: Observation | None = None) -> float:
        """log P(capture | background) on the filter's scale (a capture after the first)."""
        if not self.markov or prev is None:
            return _logsumexp(self.log_weight + self._motion_logk(obs)) if not self.markov \
                else self.log_code(obs) + self.log_compass(obs)
        lp, lc = self._bsd_lik(prev), self._bsd_lik(obs)
        if lp is None or lc is None:  # a soft likelihood over a wide code: the exact step
            _, lz = self.ff.step(self.ff.initial(prev), obs)
            return lz
        k = np.exp(self._motion_logk(obs))
        pair = np.outer(lp, lc).ravel()
        z = float(np.dot(self.h, pair[self.h_pair] * k[self.h_motion]))
        z /= max(float(np.dot(self.bsd_n, lp)), 1e-300)
        # the layers' part of the code, independent (its city-wide marginal)
        rest = self.log_code(obs) - math.log(max(float(np.dot(self.bsd_p, lc)), 1e-300))
        return math.log(max(z, 1e-300)) + rest + self.log_compass(obs)


@dataclass
class InMapRun:
    """Per capture of one sequence."""

    confidence: np.ndarray  # mass near the best location x P(in map)
    mass: np.ndarray  # mass near the best location (0 while the track is in doubt)
    location: np.ndarray  # best location (-1 when the track is empty)
    node: np.ndarray
    p_in: np.ndarray  # P(in this map)
    log_bf: np.ndarray  # evidence of the capture: map track against background
    state: np.ndarray  # SEARCHING, LOCALISED, NOT_IN_MAP, RELOCALISING (int8)
    restarts: np.ndarray  # captures at which the track restarted
    fits: np.ndarray | None = None  # the track's recent captures fit (InMapTracker.recent_fits)
    track: np.ndarray | None = None  # which track (restarts so far) holds the belief


def declared(raw: np.ndarray, fits: np.ndarray | None = None,
             track: np.ndarray | None = None) -> np.ndarray:
    """Where a fix is declared ((W,) or (R, W) bool), given where the thresholds are met
    (``raw``: the mass near the best location and P(in this map) reach theirs): a track's first
    fix at once, a fix that holds on from the capture before, and the fix of a track that was
    declared before and lost it (its mass or P dipped below a threshold, or it was in doubt)
    only where its recent captures fit (``fits``: :attr:`InMapTracker.recent_fits`; ``track``
    the track per capture, a restart starts a fresh one). P(in this map) still carries the
    evidence of the captures before a jump, so a track that dips and rises again just after
    one would otherwise be declared on that evidence at its old, now wrong, place. ``fits``
    None: ``raw``."""
    raw = np.asarray(raw, dtype=bool)
    if fits is None:
        return raw
    fits = np.asarray(fits, dtype=bool)
    track = np.zeros(raw.shape, np.int64) if track is None else np.asarray(track)
    out = np.zeros_like(raw)
    was = np.zeros(raw.shape[:-1], bool)  # this track has been declared
    prev = np.zeros(raw.shape[:-1], bool)
    for i in range(raw.shape[-1]):
        if i:
            was &= track[..., i] == track[..., i - 1]
        cur = raw[..., i] & (prev | ~was | fits[..., i])
        out[..., i] = cur
        was |= cur
        prev = cur
    return out


class InMapTracker:
    """The in-map model over one sequence, capture by capture (:meth:`push`): the track's
    belief, P(in this map), the capture's evidence, restarts and the challenger track of the
    module docstring. ``step(belief, obs) -> (belief, log z)`` is the filter's step (default
    ``ff.step``) and ``log_bg(obs, prev)`` the background's (default ``bg.log_z``): a caller
    may route captures without a heading change to filters without a heading model."""

    def __init__(self, ff: FastFilter, cfg: InMapConfig, bg: Background,
                 prior: np.ndarray | None = None, step: Any = None, log_bg: Any = None):
        self.ff, self.cfg, self.bg, self.prior = ff, cfg, bg, prior
        self.step_fn = step or ff.step
        self.log_bg = log_bg or bg.log_z
        self.P = cfg.prior_in
        self.belief: Any = None
        self.prev: Observation | None = None
        self.i = -1
        self.started = 0
        self.challenger: list | None = None  # [belief, started, its evidence, the track's,
        #   its captures, per-capture lead]
        self.recent: list[float] = []
        self.above = 0  # captures P has been at or above restart_below in a row
        self.probation = 0  # captures left in doubt after the track beat a challenger
        self.confirming = False  # ... and in doubt until its evidence reaches confirm_nats
        self.restarts: list[int] = []
        # the capture since which P has stayed below restart_below (None: it is not) and the
        # evidence summed since then, whatever restarts happened meanwhile
        self.low_since: int | None = 0 if self.P < cfg.restart_below else None
        self.low_evidence = 0.0
        self.log_z = None  # the last capture's log predictive under the track (None: first)

    @property
    def in_doubt(self) -> bool:
        """A challenger runs (the track's last captures fit worse than the background, and
        until the track beats the fresh one or the fresh one replaces it its fix is not
        declared), or the track has just beaten one and is on probation for ``window``
        captures (a challenger started before a jump is beaten by the old track; the captures
        after it must show the track still fits, else a fresh challenger starts), and then
        until its last ``window`` captures' evidence reaches ``confirm_nats``."""
        return self.challenger is not None or self.probation > 0 or self.confirming

    @property
    def recent_fits(self) -> bool:
        """The last ``window`` captures' evidence sums to at least ``confirm_nats`` (0 when
        None) and (``confirm_suffixes``) no suffix of them sums below 0: the track explains the
        recent captures clearly better than the background, and no run of its latest captures
        (which may follow a jump: a change point inside the window) is against it on balance.
        A window sum alone hides a jump in its last captures behind the strong evidence of the
        captures before it."""
        c = self.cfg
        if sum(self.recent) < (c.confirm_nats if c.confirm_nats is not None else 0.0):
            return False
        if c.confirm_suffixes:
            return bool(np.all(np.cumsum(self.recent[::-1]) >= 0.0))
        return True

    @property
    def lost(self) -> bool:
        """Not in this map: P is below ``lost_below``, has stayed below ``restart_below`` for
        ``min_track`` captures, and the evidence of those captures is below the
        background's (a sequence just begun is searching, not lost). Restarts meanwhile (a
        fresh track, every hypothesis eliminated) and P's flickers near the hazard's floor
        do not reset it: a sequence that has left the map is reported so even while fresh
        tracks keep starting."""
        c = self.cfg
        return (self.P < c.lost_below and self.low_since is not None
                and self.i - self.low_since >= c.min_track and self.low_evidence < 0)

    def _from_change_point(self, ch: list, clz: float) -> tuple[Any, float, int, float]:
        """(belief, log z of this capture, start, its evidence over the captures from the
        start to the one before this) of the track that replaces the current one.

        The challenger's lead over the track is the running sum of the per-capture
        differences of their log predictives since it started; the captures after that sum's
        minimum are the ones the track stopped explaining (a jump between them and the capture
        before: the change point's maximum likelihood). The fresh track is started after the
        latest capture whose lead is within ``CHANGE_POINT_NATS`` of that minimum (the late
        end of the change point's likelihood interval, so that with about 95 % confidence it
        holds no capture of the old place) and filtered up to this capture. A challenger
        started before the jump would otherwise carry the captures of the old place into its
        fix."""
        d = np.asarray(ch[5], dtype=np.float64)
        lead = np.concatenate([[0.0], np.cumsum(d)])
        # the latest change point within CHANGE_POINT_NATS of the most likely one
        k = int(np.flatnonzero(lead <= lead.min() + CHANGE_POINT_NATS)[-1]) + 1
        obs = ch[4][k:]  # (the last one is this capture; the lead there is above its minimum)
        b, lz = self.ff.initial(obs[0], self.prior), clz
        evidence = 0.0
        for j, o in enumerate(obs[1:]):
            nb, lz2 = self.step_fn(b, o)
            if j < len(obs) - 2 and np.isfinite(lz2):
                evidence += lz2 - self.log_bg(o, obs[j])
            b, lz = (nb, lz2) if np.isfinite(lz2) else (self.ff.initial(o, self.prior), clz)
        return b, lz, ch[1] + k, evidence

    def push(self, obs: Observation) -> tuple[float, bool]:
        """One capture: (its evidence log BF, whether the track restarted here)."""
        c, ff = self.cfg, self.ff
        self.i += 1
        i = self.i
        if self.belief is None:
            self.belief, self.prev = ff.initial(obs, self.prior), obs
            return 0.0, False
        nb_, lz = self.step_fn(self.belief, obs)
        lbg = self.log_bg(obs, self.prev)
        if not np.isfinite(lz):  # every hypothesis eliminated: the track ends
            lz = -math.inf
        restarted = False
        self.probation = max(self.probation - 1, 0)
        ch = self.challenger
        if ch is not None:
            cnb, clz = self.step_fn(ch[0], obs)
            if np.isfinite(clz):
                ch[4].append(obs)
                ch[5].append(clz - lz if np.isfinite(lz) else math.inf)
                ch = [cnb, ch[1], ch[2] + clz, ch[3] + lz, ch[4], ch[5]]
            else:
                ch = None
            if ch is not None and ch[2] - ch[3] > c.switch_nats:
                # the observations since the challenger started fit a fresh track better: the
                # fresh track starts where its lead began to grow (the change point)
                nb_, lz, self.started, fresh = self._from_change_point(ch, clz)
                self.restarts.append(self.started)
                restarted, ch = True, None
                if c.handover_from_prior:  # P from the prior and the fresh track's evidence
                    lo = -math.log((1 - c.prior_in) / c.prior_in) + fresh
                    self.P = 1.0 / (1.0 + math.exp(-max(min(lo, 700.0), -700.0)))
            elif ch is not None and (i - ch[1] >= c.challenger_captures
                                     or (ch[3] - ch[2] > c.switch_nats
                                         and i - ch[1] >= c.challenger_min)):
                ch = None  # the track holds: it explains the captures better ...
                self.probation = c.window  # ... but its next captures must show it still fits
                self.confirming = c.confirm_nats is not None
        bf = lz - lbg
        self.log_z = lz if np.isfinite(lz) else None
        h, before = c.hazard, self.P
        pm = before * (1 - h) + (1 - before) * h
        self.P = 1.0 / (1.0 + (1 - pm) / pm * math.exp(-max(min(bf, 700.0), -700.0)))
        # a downward crossing restarts a track that had held P above restart_below for
        # min_track captures (one that has just begun to show the map holds the traveller, and
        # dips, keeps its belief)
        crossed = (before >= c.restart_below > self.P and i - self.started >= c.min_track
                   and self.above >= c.min_track)
        self.above = self.above + 1 if self.P >= c.restart_below else 0
        if not np.isfinite(lz) or crossed:
            nb_ = ff.initial(obs, self.prior)
            self.restarts.append(i)
            self.started, ch, restarted = i, None, True
        if self.P < c.restart_below:
            if self.low_since is None:
                self.low_since, self.low_evidence = i, 0.0
            self.low_evidence += bf
        else:
            self.low_since = None
        self.belief = nb_
        self.recent = (self.recent + [bf])[-c.window:]
        if restarted or (self.confirming and self.probation == 0 and self.recent_fits):
            self.confirming = False  # a fresh track, or the held track has shown it fits
        if (ch is None and self.P >= c.restart_below and i - self.started >= c.min_track
                and (not c.challenge_established or self.above >= c.min_track)
                and sum(self.recent) < c.challenge_below):
            ch = [ff.initial(obs, self.prior), i, 0.0, 0.0, [obs], []]
        self.challenger = ch
        self.prev = obs
        return bf, restarted


class InMapFilter:
    """A :class:`FastFilter` with the in-map probability and restarts of the module docstring."""

    def __init__(self, ff: FastFilter, cfg: InMapConfig | None = None,
                 background: Background | None = None):
        self.ff = ff
        self.cfg = cfg or InMapConfig()
        self.bg = background or Background(ff)

    def run(self, observations: Sequence[Observation], prior: np.ndarray | None = None,
            threshold: float = 1.0, p_in_min: float | None = None) -> InMapRun:
        """Filter a sequence; ``threshold`` and ``p_in_min`` only label the per-capture
        states: localised where the mass reaches ``threshold`` and P(in map) reaches
        ``p_in_min`` (the two-threshold rule), or, with ``p_in_min`` None, where the
        confidence (their product) reaches ``threshold``; a fix lost and found again by the
        same track only where its recent captures fit (:func:`declared`,
        ``redeclare_on_evidence``)."""
        c, ff = self.cfg, self.ff
        W = len(observations)
        conf, mass, p_in, bf = np.zeros(W), np.zeros(W), np.zeros(W), np.zeros(W)
        loc = np.full(W, -1, np.int64)
        node = np.full(W, -1, np.int64)
        state = np.zeros(W, np.int8)
        fits, track = np.zeros(W, bool), np.zeros(W, np.int64)
        raw, lost = np.zeros(W, bool), np.zeros(W, bool)
        tr = InMapTracker(ff, c, self.bg, prior)
        for i in range(W):
            bf[i], _ = tr.push(observations[i])
            p_in[i] = tr.P
            node[i], loc[i], m = ff.best(tr.belief)
            mass[i] = 0.0 if tr.in_doubt else m
            conf[i] = mass[i] * tr.P
            fits[i], track[i], lost[i] = tr.recent_fits, len(tr.restarts), tr.lost
            raw[i] = (conf[i] >= threshold if p_in_min is None
                      else mass[i] >= threshold and tr.P >= p_in_min)
        fixed = declared(raw, fits if c.redeclare_on_evidence else None, track)
        ever = np.cumsum(fixed) > 0
        state[:] = np.where(fixed, LOCALISED, np.where(lost, NOT_IN_MAP,
                                                       np.where(ever, RELOCALISING, SEARCHING)))
        return InMapRun(conf, mass, loc, node, p_in, bf, state,
                        np.asarray(tr.restarts, np.int64), fits, track)
