"""Reports of ``bsdpipe.evaluate.robust``: the summary without its per-route arrays (``--json``),
text and markdown tables with 95 % intervals, ``eval/<run>/`` (summary.json, report.md,
reliability.png, per_route.parquet)."""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import Any

import numpy as np

from bsdpipe.core.stats import fmt_ci
from bsdpipe.evaluate.robust import RobustConfig, jsonable
from bsdpipe.localise.beyond import confidence as conf_mod


def public_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary without its per-route arrays (what --json prints)."""
    return jsonable({k: v for k, v in summary.items() if not k.startswith("_")})


def write_files(summary: dict[str, Any], version: Any) -> Any:
    """The run's own files beside the experiment writer's (``bsdpipe.evaluate.experiment.write``):
    reliability.png and per_route.parquet; returns ``extra(tmp) -> figure names``."""
    def extra(tmp: Any) -> list[str]:
        import polars as pl

        from bsdpipe.store import parquet_meta

        title = (f"{summary['city']} {summary.get('estimates') or 'simulated'}: confidence "
                 f"calibration on reported routes")
        conf_mod.plot_reliability(summary["_curves"], tmp / "reliability.png", title)
        rows = []
        for label, d in summary["_per_route"].items():
            rows.append(pl.DataFrame({"route": np.arange(d["first"].size, dtype=np.int32),
                                      "method": [label] * d["first"].size,
                                      "localised_at": d["first"].astype(np.int32),
                                      "correct": d["correct"].astype(bool)}))
        parquet_meta.write_polars(pl.concat(rows), tmp / "per_route.parquet", "eval/per_route",
                                  manifest=version.manifest())
        return ["reliability.png"]

    return extra


def _joined(r: dict[str, Any], key: str, fmt: str) -> str:
    return "/".join("-" if f.get(key) is None else format(f[key], fmt)
                    for f in r.get("folds") or []) or "-"


def _motion(r: dict[str, Any]) -> str:
    adv = "/".join("-" if f.get("advance") is None else
                   "(" + ", ".join(f"{p:g}" for p in f["advance"]) + ")"
                   for f in r.get("folds") or []) or "-"
    return f"{_joined(r, 'heading_sigma_deg', 'g')} / {adv} (odometry floor " \
           f"{_joined(r, 'odometry_floor', 'g')})"


def _ece(r: dict[str, Any], key: str) -> str:
    return "-" if r.get(key) is None else f"{r[key]:.3f}"


def render_text(s: dict[str, Any]) -> str:
    est = s.get("estimates") or f"simulated q={s['config']['q']}"
    lines = [f"{s['city']} {s['version']}  estimates={est}  routes={s['routes']} x "
             f"{s['captures_per_route']} captures  motion={s['config']['motion']}",
             f"  threshold rule: {s['threshold_rule']}",
             f"{'method':<24} {'within 20 [95% CI]':>19} {'within 40 [95% CI]':>20} "
             f"{'false [95% CI]':>17} {'T':>4} {'thr':>7} {'ECE':>6} {'raw':>6}"]
    for r in s["results"]:
        lines.append(f"{r['label']:<24} {fmt_ci(r['within']['20']):>19} "
                     f"{fmt_ci(r['within']['40']):>20} {fmt_ci(r['false']):>17} "
                     f"{_joined(r, 'temperature', 'g'):>4} {_joined(r, 'threshold', '.4g'):>7} "
                     f"{_ece(r, 'ece'):>6} {_ece(r, 'ece_raw'):>6}")
    if s.get("odometry_sigma_rule"):
        lines.append("odometry sigma (m, chosen on tuning routes): "
                     + ", ".join(f"{r['label']} {_joined(r, 'odometry_sigma_m', 'g')}"
                                 for r in s["results"] if r.get("folds")))
    if s.get("motion_rule"):
        lines.append("heading sigma (deg) / advance (odometry floor), chosen on tuning routes: "
                     + ", ".join(f"{r['label']} {_motion(r)}" for r in s["results"]
                                 if r.get("folds")))
    lines.append("ECE: of the recalibrated confidence (raw: of the posterior mass itself), every "
                 "step of the reported routes")
    if s.get("attribution"):
        lines.append(s["attribution"])
    if s.get("path"):
        lines.append(f"report: {s['path']}/report.md")
    return "\n".join(lines)


def render_markdown(s: dict[str, Any]) -> str:
    out = [f"# Robust localisation: {s['city']} {s['version']}", "",
           f"- estimates: {s.get('estimates') or 'simulated, q = ' + str(s['config']['q'])}; "
           f"{s['routes']} reported routes x {s['captures_per_route']} captures",
           f"- motion: simulator `{json.dumps(s['motion']['simulator'])}`; filter assumes "
           f"`{json.dumps(s['motion']['filter'])}`",
           f"- confidence: {s['confidence']}",
           f"- temperature rule: {s['temperature_rule']}",
           f"- threshold rule: {s['threshold_rule']}", ""]
    if s.get("odometry_sigma_rule"):
        out.insert(-1, f"- odometry sigma rule: {s['odometry_sigma_rule']}; chosen: "
                       + ", ".join(f"{r['label']} {_joined(r, 'odometry_sigma_m', 'g')} m"
                                   for r in s["results"] if r.get("folds")))
    if s.get("motion_rule"):
        out.insert(-1, f"- motion rule: {s['motion_rule']}; chosen heading sigma (deg) / "
                       "advance: " + ", ".join(f"{r['label']} {_motion(r)}"
                                              for r in s["results"] if r.get("folds")))
    for sp in s["splits"]:
        out.append(f"- split: reported {sp['test_routes']}; tuning {sp['tune_routes']}; "
                   f"calibration: {sp['calibration']}; estimates {sp['estimates']}")
    out += ["", "## % of reported routes (95 % Wilson intervals)", "",
            "| method | within 10 | within 20 | within 30 | within 40 | false | never | T | "
            "threshold | ECE | ECE raw |", "|" + "---|" * 11]
    for r in s["results"]:
        out.append(f"| {r['label']} | " + " | ".join(fmt_ci(r["within"][str(L)])
                                                    for L in (10, 20, 30, 40))
                   + f" | {fmt_ci(r['false'])} | {fmt_ci(r['never'])} | "
                   + f"{_joined(r, 'temperature', 'g')} | {_joined(r, 'threshold', '.4g')} | "
                   + f"{_ece(r, 'ece')} | {_ece(r, 'ece_raw')} |")
    out += ["", "![reliability](reliability.png)", "",
            "ECE: expected calibration error over every step of the reported routes (10 equal "
            "bins), of the recalibrated confidence and of the raw posterior mass.", ""]
    if s.get("attribution"):
        out += [f"_{s['attribution']}._", ""]
    return "\n".join(out)


def default_run(cfg: RobustConfig, estimates: str | None) -> str:
    import hashlib

    blob = json.dumps(jsonable(asdict(cfg)), sort_keys=True) + str(estimates)
    what = f"est-{estimates}" if estimates else f"q{cfg.q:g}"
    return f"robust-{what}-{cfg.motion}-s{cfg.seed}-{hashlib.sha256(blob.encode()).hexdigest()[:8]}"
