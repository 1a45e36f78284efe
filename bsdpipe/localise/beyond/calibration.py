"""Observation models learned from (true, estimated) descriptor pairs, for classifier errors
that are correlated along a route.

Three layers, each fitted on data that is not reported on:

1. **Confusion per bit type** (``ObservationModel``, junction bits F/B and gap bits L/R):
   ``P(est bit | true bit)`` from (true, estimated) BSDs of calibration locations
   (``fit_confusion``). Where an estimates table has per-bit probabilities, a per-bit-type
   logistic recalibration of them (Platt scaling, ``fit_platt``) instead.
2. **Error correlation along a route**: a 2-state Markov chain per bit type on the error
   indicator ``e_t = est_t XOR true_t``: ``P(e_t = 1 | true_t, e_(t-1))`` (``MarkovErrors``,
   ``fit_markov``), fitted from consecutive (true, estimated) pairs: the graph's edges between
   calibration locations (an estimates table: one estimate per node) or consecutive captures
   of tuning routes. Under this model the likelihood of capture t depends on the hypothesis
   for capture t-1 too: ``P(est_t | true_t, est_(t-1) XOR true_(t-1))``, a (16 x 16) table over
   (previous node's BSD, this node's BSD) for the observed (est_(t-1), est_t)
   (``ErrorModel.pair_loglik``). A forward filter applies it per move (the move knows the node
   of the previous capture and of this one), exactly, for every advance. The finer chain
   ``BitChainErrors`` (``fit_bit_chain``) has one table per bit (F, B, L, R) and also
   conditions on the true bit at t-1: ``P(e_t = 1 | true_t, true_(t-1), e_(t-1))``, the same
   (16 x 16) pair table; it carries an estimate that lags a change of the true bit (the
   previous estimate repeated where the truth changed) as well as a repeated error where the
   truth stays, which the per-type chain averages together.
3. **Temperature** ``T >= 1``: every log-likelihood divided by T, for the correlation the
   first-order chain does not capture. ``T`` is fitted on held-out tuning routes by the binary
   log loss of the localisation confidence (see ``bsdpipe.evaluate.robust``).

What a filter consumes is a per-node log-likelihood (``ErrorModel.node_loglik``: the (16,)
vector over true BSDs, indexed by each node's BSD) and, for the Markov model, the per-pair
(16, 16) table; nothing here depends on how a filter stores its states.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel, calibrate

log = logging.getLogger(__name__)

#: bits of each type (bit 3 = F, 2 = B: junction; 1 = L, 0 = R: gap)
TYPE_BITS = {"junction": (3, 2), "gap": (1, 0)}
_TYPE_OF_BIT = ("gap", "gap", "junction", "junction")  # bit 0..3
_EPS = 1e-4


# ---------------------------------------------------------------------------------------
# pairs
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pairs:
    """Consecutive (true, estimated) BSD pairs: capture t-1 and capture t (uint8 arrays)."""

    true_prev: np.ndarray
    est_prev: np.ndarray
    true: np.ndarray
    est: np.ndarray
    source: str = ""

    @property
    def n(self) -> int:
        return int(self.true.size)


def pairs_from_edges(src: np.ndarray, dst: np.ndarray, true_bsd: np.ndarray,
                     est_bsd: np.ndarray, exclude_nodes: Sequence[int] = (),
                     source: str = "graph edges") -> Pairs:
    """Pairs along the graph's edges u -> v for a per-node estimates table (``est_bsd`` (N,),
    -1 where a node has no estimate); edges touching ``exclude_nodes`` (the reported routes'
    nodes) are left out."""
    s = np.asarray(src, dtype=np.int64)
    d = np.asarray(dst, dtype=np.int64)
    t = np.asarray(true_bsd)
    e = np.asarray(est_bsd).astype(np.int64)
    bad = np.zeros(t.size, bool)
    ex = np.asarray(list(exclude_nodes), dtype=np.int64)
    if ex.size:
        bad[ex] = True
    bad |= e < 0
    ok = ~bad[s] & ~bad[d]
    s, d = s[ok], d[ok]
    return Pairs(t[s].astype(np.uint8), e[s].astype(np.uint8), t[d].astype(np.uint8),
                 e[d].astype(np.uint8), f"{source}: {s.size} edges")


def pairs_from_routes(true_bsd: np.ndarray, est: np.ndarray, lengths: np.ndarray,
                      source: str = "routes") -> Pairs:
    """Pairs of consecutive captures of routes: ``true_bsd``, ``est`` (R, W) uint8, valid up
    to ``lengths`` (R,)."""
    t = np.asarray(true_bsd)
    e = np.asarray(est)
    if t.shape != e.shape or t.ndim != 2:
        raise InputError(f"pairs: true and estimated BSDs must be (routes, steps) arrays of "
                         f"equal shape, got {t.shape} and {e.shape}.")
    w = t.shape[1]
    valid = np.arange(1, w)[None, :] < np.asarray(lengths)[:, None]
    return Pairs(t[:, :-1][valid].astype(np.uint8), e[:, :-1][valid].astype(np.uint8),
                 t[:, 1:][valid].astype(np.uint8), e[:, 1:][valid].astype(np.uint8),
                 f"{source}: {int(valid.sum())} consecutive captures")


# ---------------------------------------------------------------------------------------
# confusion (marginal) and Markov errors
# ---------------------------------------------------------------------------------------
def fit_confusion(true_bsd: np.ndarray, est_bsd: np.ndarray, smoothing: float = 1.0,
                  source: str = "calibrated") -> ObservationModel:
    """Per-bit-type confusion from (true, estimated) BSDs (``bsdpipe.observation.calibrate``),
    refusing a bit type that is worse than chance with a clear message."""
    try:
        return calibrate(true_bsd, est_bsd, smoothing, source)
    except ConfigError as e:
        raise InputError(f"calibration ({source}): {e}") from None


@dataclass(frozen=True)
class MarkovErrors:
    """Per bit type, ``p[true_t, e_prev] = P(e_t = 1 | true bit at t, error at t-1)``."""

    junction: tuple[tuple[float, float], tuple[float, float]]
    gap: tuple[tuple[float, float], tuple[float, float]]
    counts: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for bt in TYPE_BITS:
            a = np.asarray(getattr(self, bt), dtype=float)
            if a.shape != (2, 2) or not np.all((a > 0) & (a < 1)):
                raise ConfigError(f"Markov errors ({bt}): need a 2 x 2 table of probabilities "
                                  f"in (0, 1), got {getattr(self, bt)!r}.")

    def table(self, bit_type: str) -> np.ndarray:
        return np.asarray(getattr(self, bit_type), dtype=np.float64)

    def bit_table(self, bit: int) -> np.ndarray:
        """(2, 2, 2) ``P(e_t = 1)`` of bit 0..3 indexed [true_t, true_(t-1), e_(t-1)] (this
        chain does not depend on the previous true bit)."""
        p = self.table(_TYPE_OF_BIT[bit])
        return np.broadcast_to(p[:, None, :], (2, 2, 2))

    def key(self) -> tuple:
        return ("type", self.junction, self.gap)

    def persistence(self) -> dict[str, float]:
        """Per bit type, P(e_t | e_(t-1)) - P(e_t | no e_(t-1)) averaged over the true bit
        (0: independent errors)."""
        return {bt: float(np.mean(self.table(bt)[:, 1] - self.table(bt)[:, 0]))
                for bt in TYPE_BITS}

    def to_dict(self) -> dict[str, Any]:
        return {"junction": [list(r) for r in self.junction], "gap": [list(r) for r in self.gap],
                "index": "[true bit][previous error] -> P(error)",
                "persistence": {k: round(v, 4) for k, v in self.persistence().items()},
                "counts": self.counts}


def fit_markov(pairs: Pairs, smoothing: float = 1.0) -> MarkovErrors:
    """Count ``e_t`` given (true bit at t, e_(t-1)) over both bits of each type."""
    if pairs.n == 0:
        raise InputError(f"Markov errors: no consecutive pairs ({pairs.source}); the "
                         "calibration data has no edges between estimated locations.")
    tabs: dict[str, Any] = {}
    counts: dict[str, Any] = {"pairs": pairs.n, "source": pairs.source}
    s = float(smoothing)
    for bt, bits in TYPE_BITS.items():
        n = np.zeros((2, 2, 2))
        for b in bits:
            ep = ((pairs.est_prev ^ pairs.true_prev) >> b) & 1
            tt = (pairs.true >> b) & 1
            et = ((pairs.est ^ pairs.true) >> b) & 1
            np.add.at(n, (tt, ep, et), 1)
        p = (n[..., 1] + s) / (n.sum(-1) + 2 * s)
        tabs[bt] = tuple(tuple(float(np.clip(x, _EPS, 1 - _EPS)) for x in row) for row in p)
        counts[bt] = n.astype(int).tolist()
    return MarkovErrors(tabs["junction"], tabs["gap"], counts)


BIT_NAMES = ("R", "L", "B", "F")  # bit 0..3


@dataclass(frozen=True)
class BitChainErrors:
    """A 2-state Markov chain of errors per bit (F, B, L, R apart) that also knows the true bit
    at the previous capture: ``p[bit][true_t][true_(t-1)][e_(t-1)] = P(e_t = 1 | ...)``, bits
    indexed 0..3 (R, L, B, F). Equivalently ``P(est bit_t | true bit_t, true bit_(t-1), est
    bit_(t-1))``: a classifier whose estimate lags a change of the true bit, or repeats its
    estimate while the scene stays the same, is carried by the table."""

    p: tuple  # 4 bits x (2 x 2 x 2) probabilities, nested tuples
    counts: dict[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        a = np.asarray(self.p, dtype=float)
        if a.shape != (4, 2, 2, 2) or not np.all((a > 0) & (a < 1)):
            raise ConfigError("bit-chain errors: need a 4 x 2 x 2 x 2 table of probabilities in "
                              f"(0, 1) indexed [bit][true][previous true][previous error], got "
                              f"shape {a.shape}.")

    def bit_table(self, bit: int) -> np.ndarray:
        return np.asarray(self.p[bit], dtype=np.float64)

    def key(self) -> tuple:
        return ("bit", self.p)

    def persistence(self) -> dict[str, float]:
        """Per bit, P(e_t | e_(t-1)) - P(e_t | no e_(t-1)) averaged over the true bits at t and
        t-1 (0: independent errors)."""
        return {BIT_NAMES[b]: float(np.mean(self.bit_table(b)[..., 1] - self.bit_table(b)[..., 0]))
                for b in range(4)}

    def to_dict(self) -> dict[str, Any]:
        return {"bits": {BIT_NAMES[b]: np.round(self.bit_table(b), 4).tolist() for b in range(4)},
                "index": "[bit name][true bit][previous true bit][previous error] -> P(error)",
                "persistence": {k: round(v, 4) for k, v in self.persistence().items()},
                "counts": self.counts}


def fit_bit_chain(pairs: Pairs, smoothing: float = 1.0) -> BitChainErrors:
    """Count ``e_t`` given (true bit at t, true bit at t-1, e_(t-1)) for each bit apart."""
    if pairs.n == 0:
        raise InputError(f"bit-chain errors: no consecutive pairs ({pairs.source}); the "
                         "calibration data has no edges between estimated locations.")
    s = float(smoothing)
    tabs = []
    counts: dict[str, Any] = {"pairs": pairs.n, "source": pairs.source}
    for b in range(4):
        n = np.zeros((2, 2, 2, 2))
        tt = (pairs.true >> b) & 1
        tp = (pairs.true_prev >> b) & 1
        ep = ((pairs.est_prev ^ pairs.true_prev) >> b) & 1
        et = ((pairs.est ^ pairs.true) >> b) & 1
        np.add.at(n, (tt, tp, ep, et), 1)
        p = np.clip((n[..., 1] + s) / (n.sum(-1) + 2 * s), _EPS, 1 - _EPS)
        tabs.append(tuple(tuple(tuple(float(x) for x in r) for r in m) for m in p))
        counts[BIT_NAMES[b]] = n.astype(int).tolist()
    return BitChainErrors(tuple(tabs), counts)


# ---------------------------------------------------------------------------------------
# soft probabilities: per-bit-type logistic recalibration
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Platt:
    """Per bit type ``P(bit = 1 | p) = sigmoid(a * logit(p) + b)`` and the base rate of 1s."""

    junction: tuple[float, float]
    gap: tuple[float, float]
    base_rate: tuple[float, float]  # (junction, gap): fraction of true 1s in the fit data

    def apply(self, probs: np.ndarray) -> np.ndarray:
        """Recalibrated (n, 4) FBLR probabilities."""
        p = np.clip(np.asarray(probs, dtype=np.float64), 1e-6, 1 - 1e-6)
        z = np.log(p / (1 - p))
        out = np.empty_like(p)
        for col, bt in enumerate(("junction", "junction", "gap", "gap")):  # F, B, L, R
            a, b = getattr(self, bt)
            out[..., col] = 1.0 / (1.0 + np.exp(-(a * z[..., col] + b)))
        return out


def logistic_fit(x: np.ndarray, y: np.ndarray, iters: int = 50) -> tuple[float, float]:
    """Maximum-likelihood (a, b) of y ~ sigmoid(a x + b) by Newton's method (tiny ridge),
    each step halved while it would raise the loss (a full Newton step from a = 1 diverges
    on inputs of large magnitude whose best slope is well below 1)."""
    X = np.column_stack([x, np.ones_like(x)])

    def loss(w: np.ndarray) -> float:
        u = np.clip(X @ w, -50, 50)
        return float(np.sum(np.logaddexp(0.0, u) - y * u) + 0.5e-6 * (w @ w))

    w = np.array([1.0, 0.0])
    f = loss(w)
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-np.clip(X @ w, -50, 50)))
        g = X.T @ (p - y) + 1e-6 * w
        h = (X * (p * (1 - p))[:, None]).T @ X + 1e-6 * np.eye(2)
        step = np.linalg.solve(h, g)
        t = 1.0
        while True:
            fn = loss(w - t * step)
            if fn <= f + 1e-12 * max(1.0, abs(f)) or t < 1e-8:
                break
            t *= 0.5
        w, f = w - t * step, fn
        if np.abs(t * step).max() < 1e-9:
            break
    return float(w[0]), float(w[1])


def fit_platt(probs: np.ndarray, true_bsd: np.ndarray) -> Platt:
    """Fit per-bit-type recalibration of per-bit probabilities (n, 4) FBLR against the true
    BSDs (n,) of calibration locations."""
    p = np.clip(np.asarray(probs, dtype=np.float64), 1e-6, 1 - 1e-6)
    t = np.asarray(true_bsd).astype(np.int64)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] != t.size or t.size == 0:
        raise InputError(f"Platt calibration: need (n, 4) probabilities and n true BSDs, got "
                         f"{p.shape} and {t.shape}.")
    out: dict[str, Any] = {}
    base = []
    for bt, cols, bits in (("junction", (0, 1), (3, 2)), ("gap", (2, 3), (1, 0))):
        x = np.concatenate([np.log(p[:, c] / (1 - p[:, c])) for c in cols])
        y = np.concatenate([((t >> b) & 1).astype(float) for b in bits])
        out[bt] = logistic_fit(x, y)
        base.append(float(np.clip(y.mean(), _EPS, 1 - _EPS)))
    return Platt(out["junction"], out["gap"], (base[0], base[1]))


# ---------------------------------------------------------------------------------------
# the model a filter consumes
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ErrorModel:
    """Per-capture log-likelihoods of estimated BSDs: marginal confusion, optional Markov
    error chain, temperature; or recalibrated per-bit probabilities (``platt``)."""

    confusion: ObservationModel
    markov: MarkovErrors | BitChainErrors | None = None
    temperature: float = 1.0
    platt: Platt | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if not (np.isfinite(self.temperature) and self.temperature > 0):
            raise ConfigError(f"error model: temperature must be > 0, got {self.temperature}.")

    @property
    def kind(self) -> str:
        base = "platt" if self.platt is not None else (
            "confusion" if self.markov is None else
            "chain" if isinstance(self.markov, BitChainErrors) else "markov")
        return base if self.temperature == 1.0 else f"{base}/T={self.temperature:g}"

    def tempered(self, temperature: float) -> ErrorModel:
        return replace(self, temperature=float(temperature))

    # -- tables --------------------------------------------------------------------------
    def node_loglik(self, est: int, probs: np.ndarray | None = None) -> np.ndarray:
        """(16,) log P(est | true BSD) / T over true BSDs 0..15 (marginal; first capture, or
        every capture without the Markov chain). With ``probs`` (4,) FBLR and a Platt fit:
        the recalibrated soft likelihood (prior divided out)."""
        if probs is not None and self.platt is not None:
            return _soft_loglik(self.platt, probs) / self.temperature
        e = int(est)
        if not 0 <= e <= 15:
            raise InputError(f"observed BSD {e} outside 0..15.")
        return np.log(self.confusion.likelihood_table()[:, e]) / self.temperature

    def pair_loglik(self, est_prev: int, est: int) -> np.ndarray:
        """(16, 16) log P(est | true, previous error) / T indexed [true_prev, true], the
        previous error being ``est_prev XOR true_prev`` per bit."""
        if self.markov is None:
            raise InputError("error model: no Markov error chain (fit one with fit_markov).")
        return pair_table(self.markov)[int(est_prev), int(est)] / self.temperature

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "source": self.source, "temperature": self.temperature,
                "confusion": self.confusion.to_dict(),
                "markov": None if self.markov is None else self.markov.to_dict(),
                "platt": None if self.platt is None else {
                    "junction": list(self.platt.junction), "gap": list(self.platt.gap),
                    "base_rate": list(self.platt.base_rate)}}


_PAIR_CACHE: dict[tuple, np.ndarray] = {}


def pair_table(mk: MarkovErrors | BitChainErrors) -> np.ndarray:
    """(16 est_prev, 16 est, 16 true_prev, 16 true) log-likelihoods of the error chain."""
    key = mk.key()
    if key not in _PAIR_CACHE:
        v = np.arange(16)
        ep = v[:, None, None, None]
        es = v[None, :, None, None]
        tp = v[None, None, :, None]
        tt = v[None, None, None, :]
        out = np.zeros((16, 16, 16, 16))
        for bit in range(4):
            p = mk.bit_table(bit)
            prev_err = ((ep ^ tp) >> bit) & 1
            tb = (tt >> bit) & 1
            tpb = (tp >> bit) & 1
            err = ((es ^ tt) >> bit) & 1
            pe = p[tb, tpb, prev_err]
            out = out + np.log(np.where(err == 1, pe, 1 - pe))
        _PAIR_CACHE[key] = out
    return _PAIR_CACHE[key]


def _soft_loglik(platt: Platt, probs: np.ndarray) -> np.ndarray:
    """(16,) log-likelihood over true BSDs of recalibrated per-bit probabilities (prior out)."""
    return soft_logliks(platt, np.asarray(probs, dtype=np.float64)[None, :])[0]


def soft_logliks(platt: Platt, probs: np.ndarray) -> np.ndarray:
    """(..., 16) log-likelihoods over true BSDs of (..., 4) FBLR per-bit probabilities:
    recalibrated by ``platt``, then each bit's base rate divided out, so ``log P(bit = 1 |
    image) / base rate`` scores true 1s and ``log P(bit = 0 | image) / (1 - base rate)``
    true 0s (the image's likelihood ratio, up to a constant)."""
    p = platt.apply(probs)
    tb = (np.arange(16)[:, None] >> np.array([3, 2, 1, 0])) & 1  # (16, 4) FBLR bits
    pi = np.array([platt.base_rate[0]] * 2 + [platt.base_rate[1]] * 2)
    one, zero = np.log(p / pi), np.log((1 - p) / (1 - pi))  # (..., 4)
    return np.where(tb == 1, one[..., None, :], zero[..., None, :]).sum(-1)


def symmetric_model(q: float, q_gap: float | None = None) -> ErrorModel:
    """The assumption the extended methods make without calibration: every bit right with
    probability q (independent errors)."""
    return ErrorModel(ObservationModel.symmetric(q, q_gap), source=f"assumed q={q:g}")


def fit_error_model(true_bsd: np.ndarray, est_bsd: np.ndarray, pairs: Pairs | None = None,
                    smoothing: float = 1.0, source: str = "") -> ErrorModel:
    """Confusion from (true, est) BSDs and, given consecutive ``pairs``, the Markov chain."""
    conf = fit_confusion(true_bsd, est_bsd, smoothing, source or "calibration locations")
    mk = fit_markov(pairs, smoothing) if pairs is not None else None
    return ErrorModel(conf, mk, 1.0, None, source)


def simulate_markov(true_bsd: np.ndarray, lengths: np.ndarray, conf: ObservationModel,
                    mk: MarkovErrors | BitChainErrors, seed: int) -> np.ndarray:
    """Estimates (R, W) uint8 for routes of true BSDs (R, W) with errors drawn from the Markov
    chain (first capture from the marginal confusion): correlated errors in simulation."""
    t = np.asarray(true_bsd).astype(np.uint8)
    rng = np.random.default_rng([int(seed), 0x3A4C])
    u = rng.random((*t.shape, 4))
    out = np.zeros_like(t)
    err_prev = np.zeros((t.shape[0], 4), dtype=np.uint8)
    confs: list[BitConfusion] = conf.bit_confusions()
    for j in range(t.shape[1]):
        e = np.zeros((t.shape[0], 4), dtype=np.uint8)
        for bit in range(4):
            tb = (t[:, j] >> bit) & 1
            if j == 0:
                p = np.where(tb == 1, confs[bit].p_fn, confs[bit].p_fp)
            else:
                tpb = (t[:, j - 1] >> bit) & 1
                p = mk.bit_table(bit)[tb, tpb, err_prev[:, bit]]
            e[:, bit] = u[:, j, bit] < p
        out[:, j] = t[:, j] ^ (e << np.arange(4, dtype=np.uint8)).sum(1).astype(np.uint8)
        err_prev = e
    valid = np.arange(t.shape[1])[None, :] < np.asarray(lengths)[:, None]
    return np.where(valid, out, 0).astype(np.uint8)


def calibrate_off_routes(true_bsd: np.ndarray, est_by_node: np.ndarray, route_nodes: np.ndarray,
                         name: str = "estimates", min_pairs: int = 100) -> ObservationModel:
    """Per-bit-type confusion of a per-node estimates table (``est_by_node`` (N,), -1: none)
    calibrated on the estimated nodes that are NOT on the test routes (``route_nodes``)."""
    e = np.asarray(est_by_node).astype(np.int64)
    keep = e >= 0
    rn = np.asarray(route_nodes)
    keep[rn[rn >= 0]] = False
    if int(keep.sum()) < min_pairs:
        raise InputError(f"estimates {name!r}: only {int(keep.sum())} estimated node(s) lie off "
                         f"the test routes; the observation model is calibrated on those and "
                         f"needs at least {min_pairs} (estimate more nodes, use fewer test "
                         "routes, or give experiment.world.q_junction and experiment.world.q_gap "
                         "to assume accuracies).")
    return fit_confusion(np.asarray(true_bsd)[keep], e[keep].astype(np.uint8), 1.0,
                         f"estimates {name!r} on {int(keep.sum())} nodes off the test routes")
