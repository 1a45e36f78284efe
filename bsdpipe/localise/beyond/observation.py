"""Observation and motion models for the extended localisers.

Observation model
-----------------
A BSD has two bit types: junction bits (``F`` bit 3, ``B`` bit 2) and gap bits (``L`` bit 1,
``R`` bit 0). Each type has an asymmetric confusion ``P(estimated bit | true bit)``:
``p_fp = P(est 1 | true 0)`` and ``p_fn = P(est 0 | true 1)``. Against a fixed query ``q``
the negative log-likelihood of a true descriptor ``d`` is, up to a constant that depends on
``q`` only, a bit-count expression per type ``t``::

    cost(d) = sum_t  w_miss[t]  * bit_count(d & ~q & mask_t)      (true 1, estimated 0)
                   + w_false[t] * bit_count(~d & q & mask_t)      (true 0, estimated 1)
    w_miss  = log((1 - p_fp) / p_fn)      w_false = log((1 - p_fn) / p_fp)

With one symmetric rate ``1 - q`` both weights equal ``log(q / (1 - q))`` and the cost ranks
exactly as the Hamming distance (the paper's method). Weights are used in fixed point
(``WEIGHT_SCALE`` units per nat, int64) so that the numpy and SQL engines agree exactly.

Per-bit classifier probabilities ``P(bit = 1 | image)`` (an estimates table with columns
``p_f, p_b, p_l, p_r``) give per-bit weights ``|logit(p)|`` against the hard decision; for the
bit-count search they are quantised into a few levels, each level one (mask, weight) term.

Motion model
------------
Signed turns: the heading change of an edge ``u -> v`` is ``wrap(h_v - h_u)`` in (-180, 180],
positive clockwise (a right turn). An edge is a turn when the graph says so (``|change| >=
tau``); its sign is the sign of the change: ``-1`` left, ``0`` straight, ``+1`` right.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bsdpipe.core.defaults import check_accuracy
from bsdpipe.core.errors import ConfigError, InputError, SchemaError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)

BIT_TYPES = ("junction", "gap")
NIBBLE_MASK = {"junction": 0b1100, "gap": 0b0011}
WORD_MASK = {"junction": 0xCCCC_CCCC_CCCC_CCCC, "gap": 0x3333_3333_3333_3333}
WEIGHT_SCALE = 1000  # fixed-point units per nat (milli-nats)
N_TERMS = 4  # (mask, weight) terms the SQL query takes; unused terms have a zero mask
N_WORDS = 3  # 192-bit route descriptors: d0, d1, d2
_EPS = 1e-6  # smallest error rate used (q = 1 would give infinite weights)
# per-bit P(bit = 1) columns of an estimates table, FBLR order: the vision stage's names
# (bsdpipe.vision.classify) first, then the short form
PROB_COLUMN_NAMES = (("p_front", "p_back", "p_left", "p_right"), ("p_f", "p_b", "p_l", "p_r"))
_BIT_OF_COLUMN = (3, 2, 1, 0)
_U64 = np.uint64


# ---------------------------------------------------------------------------------------
# confusion per bit type
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BitConfusion:
    """``P(est 1 | true 0) = p_fp`` and ``P(est 0 | true 1) = p_fn`` of one bit type."""

    p_fp: float
    p_fn: float

    def __post_init__(self) -> None:
        for name in ("p_fp", "p_fn"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= float(v) <= 1.0):
                raise ConfigError(f"observation model: {name} must be a probability in [0, 1], "
                                  f"got {v!r}.")
        if self.p_fp + self.p_fn > 1.0 + 1e-12:
            raise ConfigError(
                f"observation model: p_fp + p_fn = {self.p_fp + self.p_fn:.3f} > 1 means the "
                "classifier is worse than chance for this bit type; recalibrate or flip it.")

    @property
    def rates(self) -> tuple[float, float]:
        """Error rates clipped away from 0 (a perfect classifier still gets finite weights)."""
        return max(self.p_fp, _EPS), max(self.p_fn, _EPS)

    def weights(self) -> tuple[float, float]:
        """(w_miss, w_false) in nats: extra cost of a true-1/est-0 and a true-0/est-1 bit."""
        fp, fn = self.rates
        return float(np.log((1 - fp) / fn)), float(np.log((1 - fn) / fp))


@dataclass(frozen=True)
class ObservationModel:
    """Asymmetric per-bit-type confusion of the BSD classifiers."""

    junction: BitConfusion
    gap: BitConfusion
    source: str = "config"
    counts: dict[str, Any] = field(default_factory=dict, compare=False)

    @classmethod
    def symmetric(cls, q: float, q_gap: float | None = None) -> ObservationModel:
        """Every bit correct with probability ``q`` (junction) / ``q_gap`` (gap; default q)."""
        qj = _check_q(q, "q")
        qg = qj if q_gap is None else _check_q(q_gap, "q_gap")
        return cls(BitConfusion(1 - qj, 1 - qj), BitConfusion(1 - qg, 1 - qg),
                   source=f"symmetric q={qj:g}" + ("" if q_gap is None else f", q_gap={qg:g}"))

    def accuracy(self, bit_type: str) -> float:
        """Mean per-bit accuracy of a bit type: 1 - (p_fp + p_fn) / 2."""
        c = self.confusion(bit_type)
        return 1.0 - (c.p_fp + c.p_fn) / 2

    def confusion(self, bit_type: str) -> BitConfusion:
        if bit_type not in BIT_TYPES:
            raise InputError(f"bit type {bit_type!r} unknown; use one of {BIT_TYPES}.")
        return getattr(self, bit_type)

    def bit_confusions(self) -> list[BitConfusion]:
        """Confusion of bits 0..3 (R, L, B, F)."""
        return [self.gap, self.gap, self.junction, self.junction]

    # -- likelihood tables -------------------------------------------------------------
    def likelihood_table(self) -> np.ndarray:
        """(16, 16) float64: ``P(est | true)`` indexed ``[true, est]`` (rows sum to 1)."""
        true = np.arange(16)[:, None]
        est = np.arange(16)[None, :]
        p = np.ones((16, 16))
        for bit, c in enumerate(self.bit_confusions()):
            fp, fn = c.p_fp, c.p_fn
            t = (true >> bit) & 1
            e = (est >> bit) & 1
            p = p * np.where(t == 1, np.where(e == 1, 1 - fn, fn), np.where(e == 1, fp, 1 - fp))
        return p

    def node_likelihood(self, node_bsd: np.ndarray, est: int) -> np.ndarray:
        """``P(est | node's true BSD)`` for every node (float64)."""
        return self.likelihood_table()[np.asarray(node_bsd, dtype=np.intp), int(est)]

    def fixed_weights(self) -> dict[str, tuple[int, int]]:
        """Per bit type (w_miss, w_false) in fixed point (int, ``WEIGHT_SCALE`` per nat)."""
        return {t: tuple(round(w * WEIGHT_SCALE) for w in self.confusion(t).weights())
                for t in BIT_TYPES}

    def terms(self) -> list[Term]:
        """Bit-count terms of the hard-decision weighted query (one per bit type)."""
        fw = self.fixed_weights()
        return [Term(t, WORD_MASK[t], fw[t][0], fw[t][1]) for t in BIT_TYPES]

    # -- simulation --------------------------------------------------------------------
    def sample(self, true_bsd: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Corrupt true BSDs (uint8 array) with this confusion, independently per bit."""
        t = np.asarray(true_bsd, dtype=np.uint8)
        out = np.zeros_like(t)
        for bit, c in enumerate(self.bit_confusions()):
            tb = (t >> bit) & 1
            u = rng.random(t.shape)
            eb = np.where(tb == 1, u >= c.p_fn, u < c.p_fp)
            out |= (eb.astype(np.uint8) << bit)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"junction": {"p_fp": self.junction.p_fp, "p_fn": self.junction.p_fn},
                "gap": {"p_fp": self.gap.p_fp, "p_fn": self.gap.p_fn},
                "source": self.source, "counts": self.counts}


def _check_q(q: float, name: str) -> float:
    return check_accuracy(q, f"observation model: {name}")


@dataclass(frozen=True)
class Term:
    """One bit-count term: ``w_miss * bc(d & ~q & mask) + w_false * bc(~d & q & mask)``.

    ``mask`` is either a 64-bit word pattern applied to every word (bit types) or a tuple of
    ``N_WORDS`` words (per-query masks, e.g. a confidence level of soft probabilities).
    """

    name: str
    mask: int | tuple[int, ...]
    w_miss: int
    w_false: int

    def mask_words(self, n: int) -> tuple[int, int, int]:
        """The mask restricted to the first ``4 n`` bits, as three Python ints."""
        full = (1 << (4 * n)) - 1
        if isinstance(self.mask, tuple):
            m = sum(int(w) << (64 * i) for i, w in enumerate(self.mask))
        else:
            m = sum(int(self.mask) << (64 * i) for i in range(N_WORDS))
        m &= full
        return tuple((m >> (64 * i)) & 0xFFFF_FFFF_FFFF_FFFF for i in range(N_WORDS))


# ---------------------------------------------------------------------------------------
# calibration
# ---------------------------------------------------------------------------------------
def calibrate(true_bsd: np.ndarray, est_bsd: np.ndarray, smoothing: float = 1.0,
              source: str = "calibrated") -> ObservationModel:
    """Confusion per bit type from (true, estimated) BSD pairs, with additive smoothing.

    The pairs must come from cities or routes that are NOT used for testing.
    """
    t = np.asarray(true_bsd)
    e = np.asarray(est_bsd)
    if t.shape != e.shape or t.ndim != 1:
        raise InputError(f"calibrate: true and estimated BSDs must be 1-D arrays of equal length, "
                         f"got shapes {t.shape} and {e.shape}.")
    if t.size == 0:
        raise InputError("calibrate: no (true, estimated) pairs; pass the nodes of a calibration "
                         "city or of training routes.")
    for name, a in (("true", t), ("estimated", e)):
        if a.min() < 0 or a.max() > 15:
            raise InputError(f"calibrate: {name} BSDs must be 0..15, got range "
                             f"{a.min()}..{a.max()}.")
    t = t.astype(np.uint8)
    e = e.astype(np.uint8)
    confs = {}
    counts: dict[str, Any] = {"pairs": int(t.size)}
    for bt, bits in (("junction", (3, 2)), ("gap", (1, 0))):
        tb = np.concatenate([(t >> b) & 1 for b in bits])
        eb = np.concatenate([(e >> b) & 1 for b in bits])
        n0 = int(np.sum(tb == 0))
        n1 = int(np.sum(tb == 1))
        fp = int(np.sum((tb == 0) & (eb == 1)))
        fn = int(np.sum((tb == 1) & (eb == 0)))
        s = float(smoothing)
        confs[bt] = BitConfusion((fp + s) / (n0 + 2 * s) if n0 + s > 0 else 0.5,
                                 (fn + s) / (n1 + 2 * s) if n1 + s > 0 else 0.5)
        counts[bt] = {"true0": n0, "true1": n1, "fp": fp, "fn": fn}
    return ObservationModel(confs["junction"], confs["gap"], source=source, counts=counts)


def calibrate_from_tables(nodes: Any, estimates: Any, exclude_nodes: Sequence[int] = (),
                          smoothing: float = 1.0, source: str = "estimates") -> ObservationModel:
    """Calibrate from a graph's node table (node_id, bsd) and an estimates table (node_id, bsd).

    ``exclude_nodes``: nodes of the test routes (never calibrate on what you report).
    """
    import polars as pl

    for name, df in (("nodes", nodes), ("estimates", estimates)):
        missing = [c for c in ("node_id", "bsd") if c not in df.columns]
        if missing:
            raise SchemaError(f"calibrate: {name} table lacks column(s) {missing}; it needs "
                              "node_id and bsd.")
    j = (pl.DataFrame(estimates).select("node_id", pl.col("bsd").alias("est"))
         .join(pl.DataFrame(nodes).select("node_id", "bsd"), on="node_id", how="left"))
    unknown = j.filter(pl.col("bsd").is_null()).height
    if unknown:
        raise InputError(f"calibrate: {unknown} estimate(s) name node ids that are not in the graph; "
                         "the estimates table belongs to another graph version.")
    if len(exclude_nodes):
        j = j.filter(~pl.col("node_id").is_in(list(map(int, exclude_nodes))))
    return calibrate(j["bsd"].to_numpy(), j["est"].to_numpy(), smoothing, source)


# ---------------------------------------------------------------------------------------
# soft (per-bit) probabilities
# ---------------------------------------------------------------------------------------
def check_probs(probs: np.ndarray, what: str = "per-bit probabilities") -> np.ndarray:
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 4:
        raise InputError(f"{what}: expected shape (n, 4) in FBLR order, got {p.shape}.")
    if not np.all(np.isfinite(p)) or p.min() < 0 or p.max() > 1:
        raise InputError(f"{what}: values must be probabilities in [0, 1].")
    return p


def probs_from_table(df: Any) -> np.ndarray | None:
    """(n, 4) FBLR probabilities from an estimates table (``PROB_COLUMN_NAMES``), or None."""
    cols = next((c for c in PROB_COLUMN_NAMES if all(x in df.columns for x in c)), None)
    if cols is None:
        return None
    return check_probs(np.column_stack([df[c].to_numpy() for c in cols]),
                       f"estimates table {'/'.join(cols)}")


def hard_decisions(probs: np.ndarray) -> np.ndarray:
    """BSDs (uint8) of the per-bit decisions ``p >= 0.5``."""
    p = check_probs(probs)
    out = np.zeros(p.shape[0], dtype=np.uint8)
    for col, bit in enumerate(_BIT_OF_COLUMN):
        out |= ((p[:, col] >= 0.5).astype(np.uint8) << bit)
    return out


def soft_likelihood(probs: np.ndarray, floor: float = 1e-3) -> np.ndarray:
    """(n, 16): likelihood of each true BSD given per-bit probabilities (FBLR columns).

    A calibrated classifier output ``p = P(bit=1 | image)`` under a uniform prior is
    proportional to the likelihood ``P(image | bit=1)``; probabilities are clipped to
    [floor, 1 - floor].
    """
    p = np.clip(check_probs(probs), floor, 1 - floor)
    true = np.arange(16)
    lik = np.ones((p.shape[0], 16))
    for col, bit in enumerate(_BIT_OF_COLUMN):
        tb = ((true >> bit) & 1)[None, :]
        lik *= np.where(tb == 1, p[:, col:col + 1], 1 - p[:, col:col + 1])
    return lik


def soft_terms(probs: np.ndarray, levels: int = N_TERMS, floor: float = 1e-3
               ) -> tuple[np.ndarray, list[Term]]:
    """Hard query + (mask, weight) terms that approximate per-bit weights ``|logit(p)|``.

    Bits are put into ``levels`` equal-width levels of ``|logit p|`` (0..max); each level is
    one term with its mean weight (equal for misses and false alarms: cost is paid whenever
    the route's bit differs from the hard decision). Returns (hard BSDs, terms).
    """
    if not 1 <= levels <= N_TERMS:
        raise ConfigError(f"soft_terms: levels must be in 1..{N_TERMS}, got {levels}.")
    p = np.clip(check_probs(probs), floor, 1 - floor)
    n = p.shape[0]
    if n > 16 * N_WORDS:
        raise InputError(f"soft_terms: at most {16 * N_WORDS} steps, got {n}.")
    w = np.abs(np.log(p / (1 - p)))  # (n, 4) in FBLR order
    top = float(w.max()) if w.size else 1.0
    edges = np.linspace(0, top, levels + 1)
    lvl = np.clip(np.searchsorted(edges, w, side="right") - 1, 0, levels - 1)
    terms = []
    for k in range(levels):
        sel = lvl == k
        if not sel.any():
            continue
        mask = 0
        for col, bit in enumerate(_BIT_OF_COLUMN):
            steps = np.nonzero(sel[:, col])[0]
            for i in steps:
                mask |= 1 << (4 * int(i) + bit)
        wk = round(float(w[sel].mean()) * WEIGHT_SCALE)
        words = tuple((mask >> (64 * i)) & 0xFFFF_FFFF_FFFF_FFFF for i in range(N_WORDS))
        terms.append(Term(f"level{k}", words, wk, wk))
    return hard_decisions(probs), terms


# ---------------------------------------------------------------------------------------
# graph arrays + motion model
# ---------------------------------------------------------------------------------------
def turn_class(change_deg: np.ndarray, tau: float, strict: bool = False) -> np.ndarray:
    """Signed turn class of heading changes: -1 left, 0 straight, +1 right (int8); a turn
    is ``|change| >= tau`` (``strict``: ``> tau``, the graph's ``turn_strict``)."""
    c = wrap_signed_deg(change_deg)
    big = np.abs(c) > tau if strict else np.abs(c) >= tau
    return np.where(big, np.sign(c), 0).astype(np.int8)


def route_heading_changes(ga: GraphArrays, node_ids: np.ndarray) -> np.ndarray:
    """Signed heading changes between consecutive nodes of a route (n - 1 values)."""
    v = np.asarray(node_ids, dtype=np.int64)
    return wrap_signed_deg(ga.heading[v[1:]] - ga.heading[v[:-1]])


def route_signs(ga: GraphArrays, node_ids: np.ndarray) -> np.ndarray:
    """Signed turns of a route's edges as the graph defines them (uses the edges' turn flag)."""
    v = np.asarray(node_ids, dtype=np.int64)
    ch = route_heading_changes(ga, v)
    e = ga.edge_index(v[:-1], v[1:])
    return np.where(ga.turn[e], np.where(ch > 0, 1, -1), 0).astype(np.int8)


