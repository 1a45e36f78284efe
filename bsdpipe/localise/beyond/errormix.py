"""A mixture of error chains: classifier errors whose rate and persistence differ from route to
route (a street the classifier sees badly stays badly seen for the whole route).

Each route's captures are assumed to come from ONE of K classes, class ``c`` with prior weight
``pi_c`` and its own error model (a marginal confusion for the first capture and a per-bit
Markov chain of errors, ``calibration.BitChainErrors``, for every later one). The class is
not observed; per hypothesis it is summed out exactly: with ``alpha_c(x)`` the forward message
of the filter run under class c alone (``alpha_c(x) = P(captures, x | c)``), the posterior of
the location is ``P(x | captures) ~ sum_c pi_c alpha_c(x)``: K filters side by side, each
normalised per step, and the log evidence of each class, ``log pi_c + sum_t log Z_c,t``,
weighting their posteriors (``MixtureFilter``). A class whose errors fit the captures explains
them better and takes the weight, so evidence counts fully on a route the classifier sees
well and is discounted on one it sees badly, without a hand-set discount.

The classes are fitted by expectation maximisation over whole tuning routes (``fit_mixture``:
per route the counts of (true bit at t, true bit at t-1, error at t-1, error at t) per bit and
of (true bit, error) at the first capture; the E step weighs each route by its class
posterior, the M step refits every class from the weighted counts). Nothing here depends on
the reported routes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel

EM_ITERATIONS = 100
_EPS = 1e-4


@dataclass(frozen=True)
class ErrorMixture:
    """K error models (``calibration.ErrorModel``) and their prior weights; ``temperature``
    divides every log-likelihood (each class's and so its evidence)."""

    models: tuple[cal.ErrorModel, ...]
    weights: tuple[float, ...]
    temperature: float = 1.0
    source: str = ""

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float)
        if len(self.models) < 1 or w.shape != (len(self.models),) or not np.all(w > 0) \
                or abs(w.sum() - 1) > 1e-6:
            raise ConfigError(f"error mixture: need one positive weight per class summing to 1, "
                              f"got {self.weights!r} for {len(self.models)} classes.")
        if not (np.isfinite(self.temperature) and self.temperature > 0):
            raise ConfigError(f"error mixture: temperature must be > 0, got {self.temperature}.")

    @property
    def kind(self) -> str:
        base = f"mixture of {len(self.models)} chains"
        return base if self.temperature == 1.0 else f"{base}/T={self.temperature:g}"

    @property
    def markov(self) -> Any:
        """Every class has an error chain (the filters score moves by pairs)."""
        return self.models[0].markov

    def tempered(self, temperature: float) -> ErrorMixture:
        t = float(temperature)
        return replace(self, models=tuple(m.tempered(t) for m in self.models), temperature=t)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "source": self.source, "temperature": self.temperature,
                "weights": [round(float(w), 4) for w in self.weights],
                "classes": [m.to_dict() for m in self.models]}


def route_counts(true: np.ndarray, est: np.ndarray, lengths: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Per route: (R, 4 bits, 2 true, 2 true_prev, 2 err_prev, 2 err) counts of consecutive
    captures and (R, 2 bit types, 2 true, 2 err) counts of the first capture."""
    t = np.asarray(true).astype(np.int64)
    e = np.asarray(est).astype(np.int64)
    lens = np.asarray(lengths).astype(np.int64)
    if t.shape != e.shape or t.ndim != 2 or lens.shape != (t.shape[0],):
        raise InputError(f"error mixture: need (routes, steps) true and estimated BSDs and one "
                         f"length per route, got {t.shape}, {e.shape}, {lens.shape}.")
    n_r, w = t.shape
    err = t ^ e
    valid = np.arange(1, w)[None, :] < lens[:, None]
    rows = np.broadcast_to(np.arange(n_r)[:, None], (n_r, w - 1))[valid]
    pair = np.zeros((n_r, 4, 2, 2, 2, 2))
    first = np.zeros((n_r, 2, 2, 2))
    for b in range(4):
        tb = (t >> b) & 1
        eb = (err >> b) & 1
        np.add.at(pair, (rows, b, tb[:, 1:][valid], tb[:, :-1][valid], eb[:, :-1][valid],
                         eb[:, 1:][valid]), 1)
        np.add.at(first, (np.arange(n_r), 1 - b // 2, tb[:, 0], eb[:, 0]), 1)
    has = lens > 0
    return pair[has], first[has]


def _fit_class(pair: np.ndarray, first: np.ndarray, w: np.ndarray, smoothing: float
               ) -> tuple[np.ndarray, np.ndarray]:
    c = np.tensordot(w, pair, axes=(0, 0))
    c0 = np.tensordot(w, first, axes=(0, 0))
    s = float(smoothing)
    p = np.clip((c[..., 1] + s) / (c.sum(-1) + 2 * s), _EPS, 1 - _EPS)
    p0 = np.clip((c0[..., 1] + s) / (c0.sum(-1) + 2 * s), _EPS, 1 - _EPS)
    return p, p0


def _route_loglik(pair: np.ndarray, first: np.ndarray, p: np.ndarray, p0: np.ndarray
                  ) -> np.ndarray:
    return ((pair[..., 1] * np.log(p) + pair[..., 0] * np.log(1 - p)).sum((1, 2, 3, 4))
            + (first[..., 1] * np.log(p0) + first[..., 0] * np.log(1 - p0)).sum((1, 2)))


def fit_mixture(true: np.ndarray, est: np.ndarray, lengths: np.ndarray, classes: int,
                smoothing: float = 1.0, source: str = "tuning routes") -> ErrorMixture:
    """EM over whole routes (see the module docstring); classes start from the routes sorted
    by error rate, cut into ``classes`` equal groups (deterministic)."""
    if not isinstance(classes, int) or classes < 1:
        raise ConfigError(f"error mixture: classes must be an integer >= 1, got {classes!r}.")
    pair, first = route_counts(true, est, lengths)
    n_r = pair.shape[0]
    if n_r < 2 * classes:
        raise InputError(f"error mixture ({source}): {n_r} route(s) with captures for "
                         f"{classes} classes; give at least {2 * classes} tuning routes.")
    rate = pair[..., 1].sum((1, 2, 3, 4)) / np.maximum(pair.sum((1, 2, 3, 4, 5)), 1)
    order = np.argsort(rate, kind="stable")
    resp = np.zeros((n_r, classes))
    for k in range(classes):
        resp[order[k * n_r // classes:(k + 1) * n_r // classes], k] = 1.0
    for _ in range(EM_ITERATIONS):
        fits = [_fit_class(pair, first, resp[:, k], smoothing) for k in range(classes)]
        pi = np.clip(resp.mean(0), 1e-6, None)
        pi /= pi.sum()
        ll = np.stack([_route_loglik(pair, first, *fits[k]) + np.log(pi[k])
                       for k in range(classes)], 1)
        new = np.exp(ll - ll.max(1, keepdims=True))
        new /= new.sum(1, keepdims=True)
        done = np.abs(new - resp).max() < 1e-8
        resp = new
        if done:
            break
    fits = [_fit_class(pair, first, resp[:, k], smoothing) for k in range(classes)]
    pi = np.clip(resp.mean(0), 1e-6, None)
    pi /= pi.sum()
    models = []
    for k, (p, p0) in enumerate(fits):
        conf = ObservationModel(BitConfusion(float(p0[0, 0]), float(p0[0, 1])),
                                BitConfusion(float(p0[1, 0]), float(p0[1, 1])),
                                source=f"{source}, class {k + 1} (first captures)")
        chain = cal.BitChainErrors(tuple(tuple(tuple(tuple(float(x) for x in r) for r in m)
                                               for m in p[b]) for b in range(4)),
                                   {"routes": round(float(resp[:, k].sum()), 1)})
        models.append(cal.ErrorModel(conf, chain, source=f"{source}, class {k + 1}"))
    return ErrorMixture(tuple(models), tuple(float(x) for x in pi),
                        source=f"{source}: {n_r} routes, EM over {classes} classes")
