"""A localisation confidence that means what it says.

A filter's confidence at a step is the posterior mass within ``radius_m`` of its best
location, the radius being the one the evaluation counts a location as correct within (0 on
the map's locations: the best location itself). A route is localised at the first step whose
confidence reaches the threshold; the localisation is correct if the best location at that
step is.

Threshold rule (``choose_threshold``): on TUNING routes (other routes, or another seed; never
the reported ones) take the threshold on ``GRID`` with the most routes correctly localised
within ``at`` nodes among those whose false-localisation rate is at most ``max_false_pct`` %
with one-sided confidence (the Wilson upper bound at ``z``, default 1: 84 %; ``z = 0``: the
tuning rate itself); ties go to the higher threshold; if no grid value meets the bound, the
highest one.

Calibration (``reliability``): over every (route, step) the confidence is binned (10 equal
bins) and the fraction of steps whose best location is correct is compared with the mean
confidence of the bin; the expected calibration error (ECE) is the step-weighted mean absolute
gap.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from bsdpipe.core import thresholds
from bsdpipe.core.defaults import BOUNDS  # noqa: F401  (re-exported)
from bsdpipe.core.errors import InputError

#: 0.5 .. 0.9999: the steps near 1 matter (1 - 10^(-k/4))
GRID = tuple(sorted({0.5, 0.6, 0.7, 0.8, 0.9, 0.95} |
                    {round(1 - 10 ** (-k / 4), 6) for k in range(5, 17)}))


def first_localised(conf: np.ndarray, correct_loc: np.ndarray, lengths: np.ndarray,
                    threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """(R,) first step (1-based, 0 = never) whose confidence >= threshold, and whether the
    best location was correct there."""
    c = np.asarray(conf)
    valid = np.arange(c.shape[1])[None, :] < np.asarray(lengths)[:, None]
    hit = (c >= threshold) & valid
    first = np.where(hit.any(1), np.argmax(hit, axis=1) + 1, 0).astype(np.int32)
    rows = np.arange(c.shape[0])
    ok = (first > 0) & np.asarray(correct_loc)[rows, np.clip(first - 1, 0, None)]
    return first, ok


def choose_threshold(conf: np.ndarray, correct_loc: np.ndarray, lengths: np.ndarray,
                     max_false_pct: float = 1.0, at: int = 20,
                     grid: Sequence[float] = GRID, z: float = 1.0) -> dict[str, Any]:
    """The module docstring's rule, on tuning routes; returns the threshold and the table."""
    if not 0 <= max_false_pct <= 100:
        raise InputError(f"max false % must be in [0, 100], got {max_false_pct}.")
    table, ok = [], []
    n = int(np.asarray(conf).shape[0])
    bound = "wilson" if z > 0 else "point"
    for t in grid:
        f, good = first_localised(conf, correct_loc, lengths, t)
        loc = f > 0
        k = int(np.sum(loc & ~good))
        table.append({"threshold": float(t),
                      "within": round(100 * float(np.mean(loc & (f <= at) & good)), 2),
                      "within40": round(100 * float(np.mean(loc & good)), 2),
                      "false": round(100 * float(np.mean(loc & ~good)), 2),
                      "false_upper": round(thresholds.false_upper_pct(k, n, bound, z), 3),
                      "false_k": k, "n": n})
        ok.append(thresholds.qualifies(k, n, max_false_pct, bound, z))
    i, met = thresholds.pick(table, ok, "most_within")
    return {"threshold": table[i]["threshold"], "max_false_pct": max_false_pct, "at": at, "z": z,
            "met": met, "table": table}


def reliability(conf: np.ndarray, correct_loc: np.ndarray, lengths: np.ndarray,
                bins: int = 10) -> dict[str, Any]:
    """Reliability table and ECE over every valid (route, step)."""
    c = np.asarray(conf, dtype=np.float64)
    valid = np.arange(c.shape[1])[None, :] < np.asarray(lengths)[:, None]
    x = np.clip(c[valid], 0.0, 1.0)
    y = np.asarray(correct_loc, dtype=bool)[valid]
    if x.size == 0:
        raise InputError("reliability: no steps.")
    b = np.clip((x * bins).astype(np.int64), 0, bins - 1)
    rows = []
    ece = 0.0
    for k in range(bins):
        m = b == k
        if not m.any():
            rows.append({"bin": [k / bins, (k + 1) / bins], "n": 0, "confidence": None,
                         "accuracy": None})
            continue
        mc, acc = float(x[m].mean()), float(y[m].mean())
        ece += m.sum() / x.size * abs(mc - acc)
        rows.append({"bin": [k / bins, (k + 1) / bins], "n": int(m.sum()),
                     "confidence": round(mc, 4), "accuracy": round(acc, 4)})
    # log loss of the confidence as a probability of being right (lower is better)
    p = np.clip(x, 1e-6, 1 - 1e-6)
    ll = float(-np.mean(np.where(y, np.log(p), np.log(1 - p))))
    return {"ece": round(float(ece), 4), "log_loss": round(ll, 4), "steps": int(x.size),
            "bins": rows}


def log_loss(conf: np.ndarray, correct_loc: np.ndarray, lengths: np.ndarray) -> float:
    """Binary log loss of the confidence against correctness over every valid step."""
    c = np.asarray(conf, dtype=np.float64)
    valid = np.arange(c.shape[1])[None, :] < np.asarray(lengths)[:, None]
    p = np.clip(c[valid], 1e-6, 1 - 1e-6)
    y = np.asarray(correct_loc, dtype=bool)[valid]
    return float(-np.mean(np.where(y, np.log(p), np.log(1 - p))))


def plot_reliability(curves: dict[str, dict[str, Any]], path: Any, title: str) -> Any:
    """Reliability diagram PNG: one line per model (accuracy against mean confidence per bin),
    the diagonal, and the step counts per bin."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 4.4), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(121)
    ax2 = fig.add_subplot(122)
    ax.plot([0, 1], [0, 1], color="0.6", lw=1, ls="--", label="perfectly calibrated")
    for i, (name, rel) in enumerate(curves.items()):
        xs = [r["confidence"] for r in rel["bins"] if r["n"]]
        ys = [r["accuracy"] for r in rel["bins"] if r["n"]]
        ax.plot(xs, ys, marker="o", lw=1.5, label=f"{name} (ECE {rel['ece']:.3f})")
        ns = [r["n"] for r in rel["bins"]]
        centres = [(r["bin"][0] + r["bin"][1]) / 2 for r in rel["bins"]]
        w = 0.8 / max(len(curves), 1) / len(ns)
        ax2.bar(np.array(centres) + (i - (len(curves) - 1) / 2) * w, ns, w, label=name)
    ax.set_xlabel("confidence (raw: posterior mass at the best location)")
    ax.set_ylabel("fraction of steps with the best location correct")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title(title, fontsize=9)
    ax2.set_yscale("log")
    ax2.set_xlabel("confidence bin")
    ax2.set_ylabel("steps (log scale)")
    ax2.grid(axis="y", alpha=0.3)
    ax2.set_title("steps per bin", fontsize=9)
    fig.savefig(path)
    return path


def fit_recalibration(conf: np.ndarray, correct_loc: np.ndarray, lengths: np.ndarray
                      ) -> tuple[float, float]:
    """Logistic recalibration of a confidence on TUNING routes: ``(a, b)`` of
    ``P(correct) = sigmoid(a * logit(conf) + b)`` by maximum likelihood over every step
    (a monotone map: the same localisation decisions at the mapped threshold)."""
    from bsdpipe.localise.beyond.calibration import logistic_fit

    c = np.asarray(conf, dtype=np.float64)
    valid = np.arange(c.shape[1])[None, :] < np.asarray(lengths)[:, None]
    p = np.clip(c[valid], 1e-9, 1 - 1e-9)
    y = np.asarray(correct_loc, dtype=bool)[valid].astype(float)
    if y.size == 0 or y.min() == y.max():
        return 1.0, 0.0
    return logistic_fit(np.log(p / (1 - p)), y)


def recalibrate(conf: np.ndarray, ab: tuple[float, float]) -> np.ndarray:
    """Apply :func:`fit_recalibration`'s map."""
    a, b = ab
    p = np.clip(np.asarray(conf, dtype=np.float64), 1e-12, 1 - 1e-12)
    return 1.0 / (1.0 + np.exp(-np.clip(a * np.log(p / (1 - p)) + b, -60, 60)))
