"""Errors that follow a chain along a route, for every factor of a wide descriptor code.

A code of factors (low bits first: the BSD's 4 bits, then each map layer's bits, as
``bsdpipe.stages.layers.layer_codes`` builds it) is estimated capture by capture from
images. Neighbouring captures see the same street the same way, so an estimate's error
repeats while the scene stays, and lags where the scene changes. Per bit of a factor a
2-state chain of errors that also knows the true bit at the previous capture
(:class:`FactorChain`, the ``calibration.BitChainErrors`` of the BSD for any number of bits):
``P(e_t = 1 | true bit_t, true bit_(t-1), e_(t-1))``, counted over the consecutive captures of
tuning routes (:func:`fit_factor_chain`, additive smoothing).

With confidence bins (``bins`` > 1: each capture's estimate of the factor comes with the
bin of the classifier's confidence in it) the chain is counted per bin,
``P(e_t = 1 | bin_t, true bit_t, true bit_(t-1), e_(t-1))``: the bin sets how often the
estimate errs and is itself no evidence (the same scene gives the same confidence capture
after capture). One bin is the chain above.

Under it the likelihood of capture t depends on the hypothesis for capture t-1: per factor a
(2^b, 2^b) table over (true value at the previous state, true value at this state) for the
observed (previous estimate, estimate). :class:`ChainFactorEmission` gives the fast filter
(``fastfilter.FastFilter``) those tables for every chained factor, which its kernels multiply
per move (exact in the filter over directed nodes, for every advance); a factor without a
chain keeps its per-capture confusion. The first capture is scored by each factor's
confusion alone. Every factor is tempered: its log-likelihood divided by T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond.fastfilter import FactorEmission

_EPS = 1e-4


@dataclass(frozen=True)
class FactorChain:
    """``p[bit][true_t][true_(t-1)][e_(t-1)] = P(e_t = 1 | ...)`` for each of ``bits`` bits
    (bit 0 the lowest of the factor); with ``bins`` > 1, ``p[bin][bit][...]`` per
    confidence bin of the estimate at t."""

    bits: int
    p: tuple  # bits x (2 x 2 x 2) probabilities (bins x bits x ... with bins > 1)
    counts: dict[str, Any] = field(default_factory=dict, compare=False)
    bins: int = 1

    def __post_init__(self) -> None:
        a = np.asarray(self.p, dtype=float)
        shape = (self.bits, 2, 2, 2) if self.bins == 1 else (self.bins, self.bits, 2, 2, 2)
        if not (isinstance(self.bits, int) and 1 <= self.bits <= 8) or a.shape != shape \
                or not np.all((a > 0) & (a < 1)):
            raise ConfigError(f"factor error chain: need bits in 1..8 and a bits x 2 x 2 x 2 "
                              f"table of probabilities in (0, 1) (per bin with bins > 1), got "
                              f"bits {self.bits!r}, shape {a.shape}.")

    def log_pair_table(self, bin: int = 0) -> np.ndarray:
        """(K est_prev, K est, K true_prev, K true) log-likelihoods, K = 2^bits, of an
        estimate in confidence bin ``bin``."""
        v = np.arange(1 << self.bits)
        ep, es = v[:, None, None, None], v[None, :, None, None]
        tp, tt = v[None, None, :, None], v[None, None, None, :]
        out = np.zeros((v.size,) * 4)
        a = np.asarray(self.p, dtype=np.float64)
        a = a[bin] if self.bins > 1 else a
        for bit in range(self.bits):
            pe = a[bit][(tt >> bit) & 1, (tp >> bit) & 1, ((ep ^ tp) >> bit) & 1]
            out = out + np.log(np.where(((es ^ tt) >> bit) & 1, pe, 1 - pe))
        return out

    def persistence(self) -> list[float]:
        """Per bit, P(e_t | e_(t-1)) - P(e_t | no e_(t-1)), averaged over the true bits at t
        and t-1 (0: independent errors)."""
        a = np.asarray(self.p, dtype=np.float64)
        a = a if self.bins == 1 else a.mean(0)
        return [round(float(np.mean(a[b][..., 1] - a[b][..., 0])), 4) for b in range(self.bits)]

    def to_dict(self) -> dict[str, Any]:
        out = {"bits": self.bits, "p": np.round(np.asarray(self.p), 4).tolist(),
               "index": "[bit][true bit][previous true bit][previous error] -> P(error)",
               "persistence": self.persistence(), "counts": self.counts}
        if self.bins > 1:
            out.update(bins=self.bins, index="[bin][bit][true bit][previous true bit]"
                       "[previous error] -> P(error)")
        return out


def fit_factor_chain(true: np.ndarray, est: np.ndarray, bits: int, smoothing: float = 1.0,
                     source: str = "", conf_bin: np.ndarray | None = None, bins: int = 1
                     ) -> FactorChain:
    """Count ``e_t`` given (true bit at t, true bit at t-1, e_(t-1)) for each bit of a factor
    over the consecutive captures of routes: ``true``, ``est`` (R, W) integer values; with
    ``bins`` > 1 also given the confidence bin at t, ``conf_bin`` (R, W) in 0..bins-1."""
    t = np.asarray(true, dtype=np.int64)
    e = np.asarray(est, dtype=np.int64)
    if t.shape != e.shape or t.ndim != 2 or t.shape[1] < 2:
        raise InputError(f"factor error chain ({source}): true and estimated values must be "
                         f"(routes, steps >= 2) arrays of equal shape, got {t.shape} and "
                         f"{e.shape}.")
    c = np.zeros_like(t) if bins == 1 else np.asarray(conf_bin, dtype=np.int64)
    if c.shape != t.shape or c.min(initial=0) < 0 or c.max(initial=0) >= bins:
        raise InputError(f"factor error chain ({source}): confidence bins must be a "
                         f"{t.shape} array in 0..{bins - 1}.")
    s = float(smoothing)
    err = t ^ e
    # n[bin at t, bit, true_t, true_(t-1), e_(t-1), e_t]
    n = np.zeros((bins, bits, 2, 2, 2, 2))
    for b in range(bits):
        np.add.at(n[:, b], (c[:, 1:].ravel(), ((t[:, 1:] >> b) & 1).ravel(),
                            ((t[:, :-1] >> b) & 1).ravel(), ((err[:, :-1] >> b) & 1).ravel(),
                            ((err[:, 1:] >> b) & 1).ravel()), 1)
    p = np.clip((n[..., 1] + s) / (n.sum(-1) + 2 * s), _EPS, 1 - _EPS)
    counts = {"pairs": int(t.shape[0] * (t.shape[1] - 1)), "source": source}
    counts.update({str(b) if bins == 1 else f"{k}/{b}": n[k, b].astype(int).tolist()
                   for k in range(bins) for b in range(bits)})
    per_bin = [tuple(tuple(tuple(tuple(float(x) for x in r) for r in m) for m in p[k, b])
                     for b in range(bits)) for k in range(bins)]
    if bins == 1:
        return FactorChain(int(bits), per_bin[0], counts)
    return FactorChain(int(bits), tuple(per_bin), counts, bins=int(bins))


class ChainFactorEmission(FactorEmission):
    """A code of factors (``FactorEmission``: ``tables[i]`` the per-capture confusion
    ``P(estimate | true)`` of factor i, low bits first) whose factors with a chain
    (``chains[i]`` a :class:`FactorChain`; None: errors independent) are scored per move
    after the first capture. Every factor's log-likelihood is divided by ``temperature``; each
    pair table is scaled by its largest entry (the posterior is normalised per step)."""

    def __init__(self, codes: np.ndarray, tables: list[np.ndarray | None], chains: list,
                 temperature: float = 1.0, name: str = "code", soft_bits: int = 0,
                 compact: bool = False):
        t = float(temperature)
        if not (math.isfinite(t) and t > 0):
            raise InputError(f"{name} emission: temperature must be > 0, got {temperature}.")
        if len(chains) != len(tables):
            raise InputError(f"{name} emission: {len(chains)} chains for {len(tables)} "
                             "factors (None for a factor without one).")
        super().__init__(codes, [None if x is None else np.asarray(x, np.float64) ** (1.0 / t)
                                 for x in tables], name, soft_bits, compact)
        self.chains, self.temperature = list(chains), t
        self.soft_power = 1.0 / t
        self._pairs, use = [], []
        for f, ch in enumerate(self.chains):
            if ch is None:
                continue
            if ch.bits != self.bits[f]:
                raise InputError(f"{name} emission: factor {f} has {self.bits[f]} bits, its "
                                 f"chain {ch.bits}.")
            p = np.stack([ch.log_pair_table(b) for b in range(ch.bins)]) / t
            self._pairs.append(np.exp(p - p.max(axis=(3, 4), keepdims=True)))
            use.append(f)
        if not use:
            raise InputError(f"{name} emission: no factor has an error chain (use "
                             "FactorEmission).")
        self._use = use
        side = max(1 << self.bits[f] for f in use)
        self._buf = np.ones((len(use), side, side))
        self.pair_shifts = self._shifts[use]
        self.pair_masks = np.array([(1 << self.bits[f]) - 1 for f in use], np.int64)

    def _factor_values(self, code: int) -> list[int]:
        return [(code >> int(s)) & ((1 << nb) - 1) for s, nb in zip(self._shifts, self.bits,
                                                                    strict=True)]

    def pair(self, prev: Any, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if prev.bsd is None or obs.bsd is None:
            raise InputError(f"{self.name} emission with error chains: every capture needs "
                             "its estimated code.")
        vp, vo = self._factor_values(int(prev.bsd)), self._factor_values(int(obs.bsd))
        bins = getattr(obs, "factor_bins", None)
        buf = self._buf.copy()
        for j, f in enumerate(self._use):
            k = 1 << self.bits[f]
            b = int(bins[f]) if bins is not None and self._pairs[j].shape[0] > 1 else 0
            buf[j, :k, :k] = self._pairs[j][b, vp[f], vo[f]]
        return buf, self.pair_shifts, self.pair_masks

    def pair_rest(self, obs: Any) -> np.ndarray:
        if self.chains[0] is not None and getattr(obs, "bsd_lik", None) is not None:
            raise InputError(f"{self.name} emission: the BSD factor has an error chain over "
                             "estimated bits; a soft BSD likelihood takes an unchained one.")
        return self._product(int(obs.bsd), obs,
                             [f for f, ch in enumerate(self.chains) if ch is None])
