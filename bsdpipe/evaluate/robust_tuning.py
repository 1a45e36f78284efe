"""Choices made on tuning routes for ``bsdpipe.evaluate.robust``: the filter of a method
under a filter motion (its odometry sigma possibly set), the score of one setting on tuning
captures (the threshold rule met, % correct within ``at``, log loss), and the choice of the
filter's motion assumptions (odometry sigma, heading sigma, advance distribution) from
grids, one after the other."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import confidence as conf_mod
from bsdpipe.localise.beyond import fastcalibrated as fc
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.localise.beyond.fastcalibrated import correct_locations
from bsdpipe.store.graph_io import GraphArrays


def make_filter(ga: GraphArrays, cfg: Any, fm: mot.FilterMotion, spec: dict[str, Any],
                 model: cal.ErrorModel, field_bsd: np.ndarray | None, sigma: float | None,
                 heading: float | None = None,
                 advance: tuple[float, float, float] | None = None,
                 floor: float | None = None) -> Any:
    """The method's filter (the fast engine, ``bsdpipe.localise.beyond.fastcalibrated``,
    pruning ``cfg.prune_mass`` per step) scoring with ``model`` under the filter motion
    ``fm``, its odometry sigma set to ``sigma``, its heading sigma to ``heading`` and
    (node-state filters) its advance probabilities to ``advance`` (None: the motion
    preset's). ``run`` scores with another model (a temperature) on the same moves."""
    if heading is not None:
        fm = replace(fm, heading_sigma_deg=heading)
    if advance is not None:
        fm = replace(fm, advance=advance)
    if floor is not None:
        fm = replace(fm, distance_floor=floor)
    if spec["state"] == "edge":
        ec = fm.edge_config(cfg.radius_m)
        if sigma is not None:
            ec = replace(ec, distance_sigma_m=sigma)
        return fc.edge_likelihood_filter(ga, model, ec, field_bsd if spec["field"] else None,
                                         cfg.prune_mass)
    if sigma is not None:
        fm = replace(fm, distance_sigma_m=sigma)
    return fc.likelihood_filter(
        ga, model, fm.filter_config(spec["motion"], spec["odometry"], cfg.radius_m),
        fm.compass_sigma_deg if spec.get("compass") else 0.0, cfg.prune_mass)


def run(ff: Any, model: cal.ErrorModel, caps: mot.Captures, est: np.ndarray, odometry: bool,
        label: str, show_progress: bool) -> fc.FilterRun:
    """``ff`` (from :func:`make_filter`) scoring with ``model`` over the captures."""
    return fc.run_filter(fc.with_model(ff, model), caps, est, odometry, label, show_progress)


def tune_score(ga: GraphArrays, cfg: Any, ff: Any, model: cal.ErrorModel,
                sub: mot.Captures, sub_est: np.ndarray, odometry: bool, label: str,
                show_progress: bool) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """Run ``ff`` on tuning captures: the rank (threshold rule met, % correct within ``at``
    at the chosen threshold, - log loss of the recalibrated confidence) and its row."""
    tr = run(ff, model, sub, sub_est, odometry, label, show_progress)
    ok = correct_locations(ga, tr.location, sub, cfg.radius_m)
    ab = conf_mod.fit_recalibration(tr.conf, ok, sub.length)
    rc = conf_mod.recalibrate(tr.conf, ab)
    ll = conf_mod.log_loss(rc, ok, sub.length)
    ch = conf_mod.choose_threshold(rc, ok, sub.length, cfg.max_false_pct, cfg.at, z=cfg.false_z)
    w = next(r["within"] for r in ch["table"] if r["threshold"] == ch["threshold"])
    return (ch["met"], w, -ll), {"within": w, "met": ch["met"], "log_loss": round(ll, 5)}


def choose_sigma(ga: GraphArrays, cfg: Any, fm: mot.FilterMotion, spec: dict[str, Any],
                  model: cal.ErrorModel, sub: mot.Captures, sub_est: np.ndarray, key: str,
                  split_name: str, show_progress: bool, field_bsd: np.ndarray | None
                  ) -> tuple[float | None, list[dict[str, Any]]]:
    """The filter's odometry sigma from ``cfg.odometry_sigmas``, chosen on the first
    ``n_temp`` tuning routes with the untempered model by the temperature's rule (most
    routes correct within ``at`` under the threshold rule; ties: the lower log loss, then
    the larger sigma). None (the preset's) without a grid or for a method without odometry."""
    if not cfg.odometry_sigmas or not spec["odometry"]:
        return None, []
    tries: list[dict[str, Any]] = []
    best, best_rank = None, None
    for sg in sorted(cfg.odometry_sigmas, reverse=True):
        ff = make_filter(ga, cfg, fm, spec, model, field_bsd, sg)
        rank, row = tune_score(ga, cfg, ff, model, sub, sub_est, spec["odometry"],
                                f"{key} sigma={sg:g} m tune ({split_name})", show_progress)
        tries.append({"odometry_sigma_m": sg, **row})
        if best_rank is None or rank > best_rank:
            best, best_rank = sg, rank
    return best, tries


def choose_motion(ga: GraphArrays, cfg: Any, fm: mot.FilterMotion, spec: dict[str, Any],
                  model: cal.ErrorModel, sub: mot.Captures, sub_est: np.ndarray, key: str,
                  split_name: str, show_progress: bool, field_bsd: np.ndarray | None
                  ) -> dict[str, Any]:
    """The filter's motion assumptions, chosen one after the other on the first ``n_temp``
    tuning routes with the untempered model, each by the temperature's rule (most routes
    correct within ``at`` under the threshold rule; ties: the lower log loss) given the
    earlier choices: the odometry sigma (``choose_sigma``), then the heading sigma from
    ``cfg.heading_sigmas`` (ties: the larger), then (filters over nodes with odometry) the
    odometry likelihood's floor from ``cfg.odometry_floors`` (ties: the first listed), then
    (filters over nodes) the advance
    probabilities from ``cfg.advances`` (ties: the first listed). An empty grid keeps the
    preset's value (None)."""
    sigma, sigma_tries = choose_sigma(ga, cfg, fm, spec, model, sub, sub_est, key,
                                      split_name, show_progress, field_bsd)
    out: dict[str, Any] = {"odometry_sigma_m": sigma, "odometry_sigma_fit": sigma_tries,
                           "heading_sigma_deg": None, "heading_sigma_fit": [],
                           "odometry_floor": None, "odometry_floor_fit": [],
                           "advance": None, "advance_fit": []}

    def pick(name: str, fit: str, grid: list[Any], build: Any) -> None:
        best, best_rank = None, None
        for v in grid:
            rank, row = tune_score(ga, cfg, build(v), model, sub, sub_est, spec["odometry"],
                                   f"{key} {name}={v} tune ({split_name})", show_progress)
            out[fit].append({name: v, **row})
            if best_rank is None or rank > best_rank:
                best, best_rank = v, rank
        out[name] = best

    hs = sorted(getattr(cfg, "heading_sigmas", ()), reverse=True)
    if hs:
        pick("heading_sigma_deg", "heading_sigma_fit", hs,
             lambda h: make_filter(ga, cfg, fm, spec, model, field_bsd, sigma, heading=h))
    fl = list(getattr(cfg, "odometry_floors", ()))
    if fl and spec["state"] == "node" and spec["odometry"]:
        pick("odometry_floor", "odometry_floor_fit", fl,
             lambda f: make_filter(ga, cfg, fm, spec, model, field_bsd, sigma,
                                   heading=out["heading_sigma_deg"], floor=f))
    adv = [tuple(a) for a in getattr(cfg, "advances", ())]
    if adv and spec["state"] == "node":
        pick("advance", "advance_fit", adv, lambda a: make_filter(
            ga, cfg, fm, spec, model, field_bsd, sigma, heading=out["heading_sigma_deg"], advance=a,
            floor=out["odometry_floor"]))
    return out


def motion_rule(cfg: Any) -> str | None:
    """The rule of ``choose_motion`` for the heading sigma and advance grids, in words."""
    parts = []
    if getattr(cfg, "heading_sigmas", ()):
        parts.append(f"the heading sigma in {sorted(cfg.heading_sigmas)} deg (ties: the larger)")
    if getattr(cfg, "odometry_floors", ()):
        parts.append(f"the odometry floor (added to the Gaussian) in "
                     f"{list(cfg.odometry_floors)} (ties: the first listed; filters over nodes "
                     "with odometry only)")
    if getattr(cfg, "advances", ()):
        parts.append(f"the advance probabilities (0 / 1 / 2 nodes) in "
                     f"{[list(a) for a in cfg.advances]} (ties: the first listed; filters "
                     "over nodes only)")
    if not parts:
        return None
    return (f"after the odometry sigma, before the temperature, one after the other on the "
            f"first {cfg.n_temp} tuning routes with the untempered model, each given the "
            "earlier choices, by the temperature's rule: " + "; then ".join(parts))


def choose_temperature(score: Any, temps: tuple[float, ...], widen: bool = False,
                       max_widen: int = 8, needs: Any = None
                       ) -> tuple[float, list[dict[str, Any]]]:
    """The temperature of best rank ``score(t) -> (rank, row)`` over the grid ``temps``
    (ties: the first listed), and every try. One temperature: it, untried. ``widen``: while
    the best lies at the grid's top (bottom) edge, the next value out (x sqrt 2, / sqrt 2) is
    tried too (the edge times sqrt 2 ** k, rounded to 4 digits), at most ``max_widen`` in all,
    so that the choice is never an edge the grid
    imposed (a best at the last widened value is reported as such: ``edge`` in its row).
    ``needs(rank) -> bool``: with ``widen``, while no try meets it, the grid widens upward
    (more tempering) wherever its best lies."""
    if len(temps) <= 1:
        return float(temps[0]), []
    tries: list[dict[str, Any]] = []
    best_t, best_rank = None, None
    tried: dict[float, Any] = {}

    def attempt(t: float) -> None:
        nonlocal best_t, best_rank
        rank, row = score(t)
        tried[t] = rank
        tries.append({"temperature": t, **row})
        if best_rank is None or rank > best_rank:
            best_t, best_rank = t, rank

    for t in temps:
        attempt(float(t))
    if widen:
        top, bottom = max(tried), min(tried)
        up = down = 0
        for _ in range(max_widen):
            lo, hi = min(tried), max(tried)
            unmet = needs is not None and not any(needs(r) for r in tried.values())
            if best_t == hi or unmet:
                up += 1
                attempt(round(top * 2 ** (up / 2), 4))
            elif best_t == lo:
                down += 1
                attempt(round(bottom / 2 ** (down / 2), 4))
            else:
                break
        lo, hi = min(tried), max(tried)
        if best_t in (lo, hi):
            for r in tries:
                if r["temperature"] == best_t:
                    r["edge"] = True
    return float(best_t), tries
