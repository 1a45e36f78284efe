"""Metrics of evaluation runs (DESIGN.md): % correctly localised within L nodes, % false, top-1
per route length, ceilings; the per-step results and per-criterion localisation tables."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core import defaults
from bsdpipe.core.methods import (
    is_extended,
)
from bsdpipe.evaluate.inputs import TestRoutes
from bsdpipe.evaluate.results import EvalResult, MethodRun
from bsdpipe.localise import Criterion
from bsdpipe.localise.beyond.runner import RoutesRun, method_rule
from bsdpipe.store.graph_io import GraphArrays

BOUNDS = defaults.BOUNDS


# --------------------------------------------------------------------------------------------
# metrics, tables
# --------------------------------------------------------------------------------------------
def pct(x: np.ndarray) -> float:
    return round(100.0 * float(np.mean(x)), 2) if x.size else float("nan")


def ci(x: np.ndarray) -> list[float | None]:
    """95 % Wilson interval of a per-route boolean, in percent."""
    from bsdpipe.core.stats import pct_ci

    c = pct_ci(x)
    return [c["lo"], c["hi"]]


def localisation_pcts(first: np.ndarray, correct: np.ndarray) -> dict[str, Any]:
    """% correctly localised within each L of BOUNDS, % false, % never localised, from the
    first localised step of each route (1-based, 0 = never) and whether it was correct."""
    loc = first > 0
    return {"within": {str(L): pct(loc & (first <= L) & correct) for L in BOUNDS},
            "false": pct(loc & ~correct), "never": pct(~loc)}


def run_metrics(run: MethodRun, routes: TestRoutes, criteria: Sequence[Criterion]
                ) -> dict[str, Any]:
    """Metrics of one (setting, method): per criterion within/false, per length top-1."""
    n_r = routes.n
    out: dict[str, Any] = {"setting": run.setting.label, "q": run.setting.q,
                           "q_junction": run.setting.q_junction, "q_gap": run.setting.q_gap,
                           "method": run.method, "routes": n_r, "criteria": {}}
    rows = np.arange(n_r)
    for crit in criteria:
        f, ok = run.first[crit.name], run.correct[crit.name]
        loc = f > 0
        at = np.clip(f - 1, 0, None)
        tied = run.steps["tied_elsewhere"][rows, at] & loc
        m = {
            **localisation_pcts(f, ok),
            "median_steps_correct": float(np.median(f[ok])) if ok.any() else None,
            "false_with_tied_best": pct(loc & ~ok & tied),
            # 95 % Wilson intervals over the routes, in percent: [lo, hi]
            "ci95": {**{f"within_{L}": ci(loc & (f <= L) & ok) for L in BOUNDS},
                     "false": ci(loc & ~ok), "never": ci(~loc)},
        }
        out["criteria"][crit.name] = m
    # ceilings: the best route is right at some step n <= L (any criterion that fires only
    # on right answers is bounded by this), and right at steps+1 successive steps ending by L
    # (the same for a criterion that needs the right route to persist, as the paper's does)
    cor = run.steps["correct_loc"]
    steps = criteria[0].steps
    run_ok = np.zeros_like(cor)
    streak = np.zeros(n_r, np.int32)
    for j in range(cor.shape[1]):
        streak = np.where(cor[:, j], streak + 1, 0)
        run_ok[:, j] = streak >= steps + 1
    out["ceiling_any"] = {str(L): pct(cor[:, :L].any(1)) for L in BOUNDS}
    out["ceiling_persist"] = {str(L): pct(run_ok[:, :L].any(1)) for L in BOUNDS}
    width = routes.width
    top5, top_end = {}, {}
    for n in range(1, width + 1):
        act = routes.length >= n
        top5[str(n)] = pct(run.steps["top1_last5"][act, n - 1])
        top_end[str(n)] = pct(run.steps["top1_end"][act, n - 1])
    out["top1_last5"] = top5
    out["top1_end"] = top_end
    out["tied_best"] = {str(n): pct(run.steps["tied_elsewhere"][routes.length >= n, n - 1])
                        for n in range(1, width + 1)}
    return out


def summarise_result(res: EvalResult, index: GraphArrays) -> dict[str, Any]:
    """JSON-able summary: per setting and method, the metrics of every criterion."""
    true_loc = np.where(res.routes.nodes >= 0,
                        index.node_location[np.clip(res.routes.nodes, 0, None)], -1)
    items = []
    for run in res.runs:
        m = run_metrics(run, res.routes, res.criteria)
        tracked = run.track_loc >= 0
        m["tracking_correct"] = (pct((run.track_loc == true_loc)[tracked]) if tracked.any()
                                 else None)
        m["seconds"] = round(run.seconds, 3)
        m["queries"] = run.queries
        m["kind"] = "extended" if is_extended(run.method) else "paper"
        if is_extended(run.method):
            m["rule"] = method_rule(run.method, res.info.get("extended"))
            tuned = ((res.info.get("extended") or {}).get("tuned_thresholds") or {}).get(
                f"{run.setting.label}/{run.method}")
            if tuned is not None:
                m["threshold"] = tuned
                how = (f"(chosen on {tuned['routes']} tuning routes, seed {tuned['seed']}: <= "
                       f"{tuned['max_false_pct']:g} % false, Wilson z = {tuned.get('z', 0):g})")
                if "margin" in tuned:
                    m["rule"] = (m["rule"].rsplit(" by ", 1)[0] + f" by {tuned['margin']:g} "
                                 f"nats {how}")
                else:
                    m["rule"] = (m["rule"].rsplit(">=", 1)[0] + f">= {tuned['threshold']:g} "
                                 f"{how}")
        items.append(m)
    out = {"criterion": res.primary.name, "criteria": [c.name for c in res.criteria],
           "routes": res.routes.n, "route_len": res.routes.width,
           "seconds": round(res.seconds, 2), "results": items}
    if "extended" in res.info:
        out["extended"] = res.info["extended"]
    return out


def asdict_cfg(cfg: Any) -> dict[str, Any]:
    from dataclasses import asdict

    return asdict(cfg)


def masked(values: np.ndarray, valid: np.ndarray) -> pl.Series:
    """A polars Series with nulls where ``valid`` is False."""
    import pyarrow as pa

    return pl.from_arrow(pa.array(values, mask=~np.asarray(valid, bool)))


def results_frame(res: EvalResult, index: GraphArrays) -> pl.DataFrame:
    """One row per route x method x setting x step (see docs; written as results.parquet)."""
    routes = res.routes
    r_idx, s_idx = np.nonzero(routes.nodes >= 0)
    true = routes.nodes[r_idx, s_idx]
    true_loc = index.node_location[true]
    frames = []
    crit = res.primary.name
    for run in res.runs:
        st = run.steps
        f = run.first[crit][r_idx]
        step = s_idx + 1
        localised = (f > 0) & (step >= f)
        tnode = run.track_node[r_idx, s_idx]
        tloc = run.track_loc[r_idx, s_idx]
        frames.append(pl.DataFrame({
            "route_id": pl.Series(routes.route_id[r_idx], dtype=pl.Int64),
            "method": pl.Series([run.method] * r_idx.size, dtype=pl.Utf8),
            "setting": pl.Series([run.setting.label] * r_idx.size, dtype=pl.Utf8),
            "q": pl.Series([run.setting.q] * r_idx.size, dtype=pl.Float64),
            "q_junction": pl.Series(np.full(r_idx.size, run.setting.q_junction)),
            "q_gap": pl.Series(np.full(r_idx.size, run.setting.q_gap)),
            "step": pl.Series(step.astype(np.int16)),
            "true_node": pl.Series(true.astype(np.int32)),
            "true_location": pl.Series(true_loc.astype(np.int32)),
            "true_bsd": pl.Series(index.bsd[true].astype(np.uint8)),
            "est_bsd": pl.Series(run.setting.est[r_idx, s_idx].astype(np.uint8)),
            "found": pl.Series(st["found"][r_idx, s_idx]),
            "hamming": pl.Series(st["h1"][r_idx, s_idx].astype(np.int16)),
            "second_hamming": pl.Series(st["h2"][r_idx, s_idx].astype(np.int16)),
            "n_best": pl.Series(st["n_best"][r_idx, s_idx]),
            "tied": pl.Series(st["tied"][r_idx, s_idx]),
            "tied_elsewhere": pl.Series(st["tied_elsewhere"][r_idx, s_idx]),
            "margin": pl.Series(st["margin"][r_idx, s_idx]),
            "log10_confidence": pl.Series(st["log10_conf"][r_idx, s_idx]),
            "best_start": pl.Series(st["best_start"][r_idx, s_idx]),
            "best_path": pl.Series(st["best_path"][r_idx, s_idx]),
            "best_node": pl.Series(st["end_node"][r_idx, s_idx]),
            "best_location": pl.Series(st["end_loc"][r_idx, s_idx]),
            "correct_location": pl.Series(st["correct_loc"][r_idx, s_idx]),
            "top1_last5": pl.Series(st["top1_last5"][r_idx, s_idx]),
            "top1_end": pl.Series(st["top1_end"][r_idx, s_idx]),
            "share": pl.Series(st["share"][r_idx, s_idx]),
            "localised": pl.Series(localised),
            "phase": pl.Series(np.where(localised & (step > f), "tracking", "bootstrap")),
            "track_node": masked(tnode.astype(np.int32), tnode >= 0),
            "track_location": masked(tloc.astype(np.int32), tloc >= 0),
            "track_correct": masked(tloc == true_loc, tloc >= 0),
        }))
    return pl.concat(frames)


def localisation_frame(res: EvalResult, index: GraphArrays) -> pl.DataFrame:
    """One row per route x method x setting x criterion: where the criterion first held."""
    routes = res.routes
    rows = np.arange(routes.n)
    frames = []
    for run in res.runs:
        for crit in res.criteria:
            f = run.first[crit.name]
            at = np.clip(f - 1, 0, None)
            loc = f > 0
            frames.append(pl.DataFrame({
                "route_id": pl.Series(routes.route_id, dtype=pl.Int64),
                "method": [run.method] * routes.n,
                "setting": [run.setting.label] * routes.n,
                "q": pl.Series([run.setting.q] * routes.n, dtype=pl.Float64),
                "criterion": [crit.name] * routes.n,
                "localised_at": masked(f.astype(np.int16), loc),
                "correct": pl.Series(run.correct[crit.name]),
                "false": pl.Series(loc & ~run.correct[crit.name]),
                "tied_elsewhere_at": pl.Series(loc & run.steps["tied_elsewhere"][rows, at]),
                "margin_at": masked(run.steps["margin"][rows, at].astype(np.int32), loc),
            }))
    return pl.concat(frames)


def first_and_correct(run: RoutesRun) -> tuple[np.ndarray, np.ndarray]:
    return run.first, run.correct


def routes_metrics(first: np.ndarray, correct: np.ndarray, top1_last5: np.ndarray,
            lengths: np.ndarray) -> dict[str, Any]:
    """The evaluation's numbers (DESIGN.md): % correctly localised within L, % false, %
    never, per-length top-1 (last 5 nodes)."""
    width = top1_last5.shape[1]
    return {
        **localisation_pcts(first, correct),
        "top1_last5": {str(n): pct(top1_last5[lengths >= n, n - 1]) for n in range(1, width + 1)},
    }
