"""The states of a located capture and its uncertainty radius (``bsdpipe.vision.locate``):
the filter's posterior radius, its split-conformal calibration on tuning sequences, and the
coverage of the calibrated radius."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError

#: per-step states: searching (never localised yet), localised, re-localising (was
#: localised, the evidence no longer singles out one place: a jump, a wrong fix dropped),
#: not in this map (the filter ruled out every place of the map twice within RESET_WINDOW
#: steps, or, with a calibration, the recent log evidence is below what the tuning
#: sequences ever showed: the captures do not fit this city's graph)
STATES = ("searching", "localised", "re-localising", "not in this map")
RESET_WINDOW = 10
RADIUS_LEVEL = 0.95
RADIUS_FLOOR_M = 5.0
EVIDENCE_WINDOW = 10
EVIDENCE_QUANTILE = 0.01
#: the in-map model's challenger (``bsdpipe.localise.beyond.inmap``) starts when the in-map
#: evidence of the last CHALLENGE_WINDOW captures sums below the CHALLENGE_QUANTILE quantile
#: of those sums on the tuning sequences while their estimate was right (a right track is
#: challenged at about that rate per capture, whatever the correlation of the image errors)
CHALLENGE_WINDOW = 5
CHALLENGE_QUANTILE = 0.01
#: candidate locations kept per step (location id, posterior relative to the best), for the
#: viewer
MAX_CANDIDATES_KEPT = 50


def mass_radius(ga: Any, lp: np.ndarray, loc: int, level: float = RADIUS_LEVEL) -> float:
    """Smallest radius (m) around location ``loc`` that holds ``level`` of the location
    posterior ``lp`` (the filter's own spread, before calibration)."""
    nz = np.flatnonzero(lp > 0)
    if nz.size == 0:
        return 0.0
    d = np.hypot(*(ga.loc_xy[nz] - ga.loc_xy[loc]).T)
    o = np.argsort(d, kind="stable")
    cum = np.cumsum(lp[nz][o]) / lp[nz].sum()
    k = int(np.searchsorted(cum, level - 1e-12))
    return float(d[o][min(k, o.size - 1)])


@dataclass(frozen=True)
class RadiusCalibration:
    """radius = max(floor_m, scale[state] * max(mass radius, floor_m)): the scales make the
    radius hold the truth ``level`` of the time on tuning sequences (a split-conformal
    quantile of error / max(mass radius, floor_m) per state; states with fewer than
    ``min_samples`` tuning steps use the pooled scale). ``floor_m`` is the least radius
    reported (the filter's localisation radius: closer than that is the same place).

    ``evidence_threshold``: the state is "not in this map" while the mean log evidence of
    the last ``EVIDENCE_WINDOW`` steps (log of the filter's normaliser: how well the
    captures fit any path of the map) is below it; fitted as the ``EVIDENCE_QUANTILE``
    quantile of those means on the tuning sequences (in the map).

    ``challenge_below``: the in-map model's challenger threshold (nats; None: the model's
    default, 0), fitted by :func:`challenge_threshold`.

    ``tracker`` (None: unchanged): in-map settings and the declaration rule fitted on tuning
    sequences of this map and of another by ``locate_rule.fit``: ``prior_nats``,
    ``challenge_below`` (over the one above), ``challenger_min``, and ``mass_min`` with
    ``p_in_min`` (a fix when the mass near the best location and P(in this map) reach them,
    instead of their product reaching the filter's threshold).

    ``graded`` (None: each capture scored by its probabilities over the 16 BSDs): the
    classifier's logit per grade of the graded BSD (``graded.GradedModel.to_dict``), fitted
    on the same tuning sequences; the filter then scores every node by its graded BSD."""

    level: float = RADIUS_LEVEL
    floor_m: float = RADIUS_FLOOR_M
    scale: dict[str, float] | None = None
    pooled: float = 1.0
    samples: dict[str, int] | None = None
    source: str | None = None
    evidence_threshold: float | None = None
    challenge_below: float | None = None
    tracker: dict[str, float] | None = None
    graded: dict[str, Any] | None = None

    def radius(self, state: str, mass_r: float) -> float:
        k = (self.scale or {}).get(state, self.pooled)
        return float(max(self.floor_m, k * max(mass_r, self.floor_m)))

    def to_dict(self) -> dict[str, Any]:
        return {"level": self.level, "floor_m": self.floor_m, "scale": self.scale,
                "pooled": self.pooled, "samples": self.samples, "source": self.source,
                "evidence_window": EVIDENCE_WINDOW,
                "evidence_threshold": self.evidence_threshold,
                "challenge_window": CHALLENGE_WINDOW, "challenge_below": self.challenge_below,
                "tracker": self.tracker, "graded": self.graded}

    @classmethod
    def load(cls, path: str | Path) -> RadiusCalibration:
        p = Path(path)
        try:
            d = json.loads(p.read_text())
            cal = cls(float(d["level"]), float(d["floor_m"]),
                      {str(k): float(v) for k, v in (d.get("scale") or {}).items()},
                      float(d["pooled"]), d.get("samples"), d.get("source"),
                      None if d.get("evidence_threshold") is None
                      else float(d["evidence_threshold"]),
                      None if d.get("challenge_below") is None
                      else float(d["challenge_below"]),
                      _tracker(d.get("tracker")), _graded(d.get("graded")))
        except FileNotFoundError:
            raise InputError(f"`radius_calibration` {p}: file not found (write one with "
                             "`bsdpipe locate ... --truth ... --calibrate-radius FILE`).") from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"`radius_calibration` {p}: not a radius calibration "
                             f"({type(e).__name__}: {e}); write one with `bsdpipe locate "
                             "--calibrate-radius`.") from None
        if not (0 < cal.level < 1 and cal.floor_m >= 0 and cal.pooled > 0
                and (cal.challenge_below is None or math.isfinite(cal.challenge_below))):
            raise InputError(f"`radius_calibration` {p}: level / floor_m / pooled out of range.")
        return cal


TRACKER_KEYS = {"prior_nats": float, "challenge_below": float, "challenger_min": int,
                "mass_min": float, "p_in_min": float}


def _graded(d: Any) -> dict[str, Any] | None:
    """A calibration file's ``graded`` model, checked (ValueError / KeyError when malformed)."""
    if d is None:
        return None
    from bsdpipe.localise.beyond.graded import GradedModel

    GradedModel.from_dict(d)
    return d


def _tracker(d: Any) -> dict[str, float] | None:
    """A calibration file's ``tracker`` (ValueError / TypeError when malformed)."""
    if d is None:
        return None
    if not isinstance(d, dict) or set(d) - set(TRACKER_KEYS):
        raise ValueError(f"tracker: a table of {sorted(TRACKER_KEYS)}, got {d!r}")
    out = {k: TRACKER_KEYS[k](v) for k, v in d.items()}
    if ("mass_min" in out) != ("p_in_min" in out) or not all(
            0 < out.get(k, 0.5) <= 1 for k in ("mass_min", "p_in_min")):
        raise ValueError(f"tracker: mass_min and p_in_min together, each in (0, 1], got {d!r}")
    if not all(math.isfinite(v) for v in out.values()):
        raise ValueError(f"tracker: finite numbers, got {d!r}")
    return out


def _conformal_scale(scores: np.ndarray, level: float) -> float:
    n = scores.size
    k = min(n, int(math.ceil((n + 1) * level)))
    return float(np.sort(scores)[k - 1])


def fit_radius(results: list[dict[str, Any]], level: float = RADIUS_LEVEL,
               floor_m: float = RADIUS_FLOOR_M, min_samples: int = 30,
               source: str | None = None) -> RadiusCalibration:
    """Scales of :class:`RadiusCalibration` from located tuning sequences with truth."""
    by: dict[str, list[float]] = {}
    for r in results:
        for s in r["steps"]:
            if s.get("error_m") is None:
                continue
            by.setdefault(s["state"], []).append(s["error_m"] / max(s["mass_radius_m"], floor_m))
    allv = np.array([v for vs in by.values() for v in vs])
    if allv.size < min_samples:
        raise InputError(f"radius calibration: {allv.size} steps with truth; need at least "
                         f"{min_samples} (give `truth` for the tuning sequences).")
    pooled = max(_conformal_scale(allv, level), 1e-6)
    scale = {st: max(_conformal_scale(np.array(v), level), 1e-6) for st, v in by.items()
             if len(v) >= min_samples}
    ev = [m for r in results for m in evidence_means(r["steps"])]
    thr = float(np.quantile(ev, EVIDENCE_QUANTILE)) if len(ev) >= min_samples else None
    return RadiusCalibration(level, floor_m, scale, pooled,
                             {st: len(v) for st, v in by.items()}, source,
                             None if thr is None else round(thr, 4),
                             challenge_threshold(results, floor_m, min_samples))


def challenge_sums(steps: list[dict[str, Any]], floor_m: float = RADIUS_FLOOR_M) -> list[float]:
    """In-map evidence summed over every CHALLENGE_WINDOW consecutive steps whose estimate
    holds the truth within its mass radius (at least ``floor_m``) and whose P(in this map)
    is at least 0.5 (where the model would start a challenger)."""
    ok, ev = [], []
    for s in steps:
        e, p = s.get("in_map_evidence"), s.get("p_in_map")
        ok.append(e is not None and p is not None and p >= 0.5 and s.get("error_m") is not None
                  and s["error_m"] <= max(s.get("mass_radius_m") or 0.0, floor_m))
        ev.append(0.0 if e is None else float(e))
    w = CHALLENGE_WINDOW
    good = np.convolve(np.asarray(ok, float), np.ones(w), "valid") >= w - 0.5
    sums = np.convolve(np.asarray(ev), np.ones(w), "valid")
    return [float(x) for x in sums[good]] if len(steps) >= w else []


def challenge_threshold(results: list[dict[str, Any]], floor_m: float = RADIUS_FLOOR_M,
                        min_samples: int = 30) -> float | None:
    """The CHALLENGE_QUANTILE quantile of :func:`challenge_sums` over the tuning sequences
    (None: fewer than ``min_samples`` windows, or no in-map model), at most 0 (the model's
    default: a right track that explains its captures better than the background is never
    challenged)."""
    v = [x for r in results for x in challenge_sums(r["steps"], floor_m)]
    if len(v) < min_samples:
        return None
    return round(min(float(np.quantile(v, CHALLENGE_QUANTILE)), 0.0), 4)


def evidence_means(steps: list[dict[str, Any]]) -> list[float]:
    """Mean log evidence of every ``EVIDENCE_WINDOW`` consecutive filter steps."""
    lz = np.array([s["log_evidence"] for s in steps if s.get("log_evidence") is not None])
    if lz.size < EVIDENCE_WINDOW:
        return []
    c = np.r_[0.0, np.cumsum(lz)]
    return list((c[EVIDENCE_WINDOW:] - c[:-EVIDENCE_WINDOW]) / EVIDENCE_WINDOW)


def radius_coverage(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Share of steps (with truth) whose radius holds the truth, overall and per state."""
    by: dict[str, list[bool]] = {}
    for r in results:
        for s in r["steps"]:
            if s.get("error_m") is not None:
                by.setdefault(s["state"], []).append(s["error_m"] <= s["radius_m"])
    allv = [v for vs in by.values() for v in vs]
    return {"steps": len(allv), "coverage": round(float(np.mean(allv)), 4) if allv else None,
            "per_state": {st: {"steps": len(v), "coverage": round(float(np.mean(v)), 4)}
                          for st, v in sorted(by.items())}}
