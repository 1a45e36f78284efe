"""The BSD of a capture scored against the map's graded ground truth.

A classifier's errors are not spread evenly over the true 0s and 1s: a junction 35 m ahead
is called "junction" far more often than none at all, a gap of two open rays (too narrow for
the label) more often than a wall, and a gap only by a passage between two buildings is
missed more often than a wide opening. Neighbouring captures share those places, so such
errors come in runs along a route, and a model of the bits alone reads them as evidence
against the true location. The graded ground truth
(:func:`bsdpipe.stages.grades.grade_bsd`: 2 bits for each FBLR bit, 256 graded codes)
keeps those places apart, and :class:`GradedModel` gives each capture's likelihood over
them: per bit type (junction F / B pooled, gap L / R pooled), the distribution of the
classifier's logit for each of the 4 grades, as a histogram over ``bins`` equal-count bins
of the calibration captures' logits (additive smoothing). With 2 grades and 2 bins it is the
bits' confusion; a capture's likelihood is the product of its 4 bits' (errors independent
given the grades).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.stages.grades import GRADE_SHIFTS

#: the FBLR columns of each bit type
_TYPES = (("junction", (0, 1)), ("gap", (2, 3)))
_EPS = 1e-6


def _logit(p: np.ndarray) -> np.ndarray:
    q = np.clip(np.asarray(p, np.float64), _EPS, 1 - _EPS)
    return np.log(q / (1 - q))


@dataclass(frozen=True)
class GradedModel:
    """Per bit type: ``edges`` (the logit bin edges, ascending) and ``table`` (4 grades,
    bins) P(the logit's bin | grade)."""

    edges: tuple[np.ndarray, np.ndarray]
    table: tuple[np.ndarray, np.ndarray]
    counts: dict[str, Any]
    source: str = ""

    def grade_logliks(self, probs: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
        """(..., 4 bits FBLR, 4 grades) log P(the bit's logit | grade) of (..., 4) FBLR
        probabilities; a bit not ``seen`` (..., 4) scores 0 at every grade."""
        z = _logit(probs)
        out = np.empty((*z.shape, 4))
        for k, (_, cols) in enumerate(_TYPES):
            lt = np.log(self.table[k])  # (4, bins)
            for c in cols:
                b = np.searchsorted(self.edges[k], z[..., c], side="right")
                out[..., c, :] = np.moveaxis(lt[:, b], 0, -1)
        if seen is not None:
            out = np.where(np.asarray(seen, bool)[..., None], out, 0.0)
        return out

    def logliks(self, probs: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
        """(..., 256) log-likelihoods over graded codes (``GRADE_SHIFTS``: F high) of (..., 4)
        FBLR probabilities (bits not ``seen``: no evidence)."""
        g = self.grade_logliks(probs, seen)
        if GRADE_SHIFTS != (6, 4, 2, 0):
            raise InputError("graded model: the code layout changed; update logliks.")
        f, b, lft, r = (g[..., i, :] for i in range(4))
        out = (f[..., :, None, None, None] + b[..., None, :, None, None]
               + lft[..., None, None, :, None] + r[..., None, None, None, :])
        return out.reshape(*g.shape[:-2], 256)

    @classmethod
    def from_dict(cls, d: Any) -> GradedModel:
        """The model of :meth:`to_dict` (ValueError / KeyError / TypeError when malformed)."""
        edges, tables = [], []
        for name, _ in _TYPES:
            e = np.asarray(d["edges"][name], np.float64)
            t = np.asarray(d["p_bin_given_grade"][name], np.float64)
            if e.ndim != 1 or np.any(np.diff(e) <= 0) or t.shape != (4, e.size + 1) \
                    or not np.all(t > 0) or not np.allclose(t.sum(1), 1.0, atol=1e-3):
                raise ValueError(f"graded model: {name} needs ascending edges and a (4, "
                                 "edges + 1) table of positive rows summing to 1")
            edges.append(e)
            tables.append(t / t.sum(1, keepdims=True))
        return cls((edges[0], edges[1]), (tables[0], tables[1]), dict(d.get("counts") or {}),
                   str(d.get("source") or ""))

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "bins": int(self.table[0].shape[1]),
                "edges": {n: self.edges[k].tolist()
                          for k, (n, _) in enumerate(_TYPES)},
                "p_bin_given_grade": {n: np.round(self.table[k], 5).tolist()
                                      for k, (n, _) in enumerate(_TYPES)},
                "counts": self.counts}


def grades_of(graded: np.ndarray) -> np.ndarray:
    """(..., 4) FBLR grades 0..3 of graded codes."""
    g = np.asarray(graded).astype(np.int64)
    return np.stack([(g >> s) & 3 for s in GRADE_SHIFTS], axis=-1)


def fit_graded(probs: np.ndarray, graded: np.ndarray, bins: int = 16,
               smoothing: float = 1.0, source: str = "", seen: np.ndarray | None = None
               ) -> GradedModel:
    """Fit the model on calibration captures: ``probs`` (n, 4) FBLR probabilities, ``graded``
    (n,) their true graded codes (``seen`` (n, 4): the bits to count; default all). The bin
    edges are the logits' quantiles at k / ``bins`` (repeated edges merged); each grade's
    histogram is smoothed by ``smoothing`` per bin."""
    p = np.asarray(probs, np.float64)
    g = grades_of(graded)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] != g.shape[0] or p.shape[0] == 0:
        raise InputError(f"graded model: need (n, 4) probabilities and n graded codes, got "
                         f"{p.shape} and {np.shape(graded)}.")
    keep = np.ones(p.shape, bool) if seen is None else np.asarray(seen, bool)
    if keep.shape != p.shape or not keep[:, :2].any() or not keep[:, 2:].any():
        raise InputError(f"graded model: the seen mask must be (n, 4) with junction and gap "
                         f"bits seen, got {keep.shape}.")
    if bins < 2:
        raise InputError(f"graded model: bins must be >= 2, got {bins}.")
    z = _logit(p)
    edges, tables, counts = [], [], {"captures": int(p.shape[0])}
    for name, cols in _TYPES:
        zz = np.concatenate([z[keep[:, c], c] for c in cols])
        gg = np.concatenate([g[keep[:, c], c] for c in cols])
        e = np.unique(np.quantile(zz, np.arange(1, bins) / bins))
        b = np.searchsorted(e, zz, side="right")
        n = np.zeros((4, e.size + 1))
        np.add.at(n, (gg, b), 1.0)
        t = (n + smoothing) / (n.sum(1, keepdims=True) + smoothing * n.shape[1])
        edges.append(e)
        tables.append(t)
        counts[name] = {"per_grade": n.sum(1).astype(int).tolist(),
                        "p_est1_given_grade": [
                            round(float(np.mean(zz[gg == k] > 0)), 4) if np.any(gg == k)
                            else None for k in range(4)]}
    return GradedModel((edges[0], edges[1]), (tables[0], tables[1]), counts, source)
