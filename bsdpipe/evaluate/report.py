"""The evaluation report (markdown tables)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from bsdpipe.core.credit import OSM_CREDIT
from bsdpipe.evaluate.metrics import BOUNDS
from bsdpipe.evaluate.results import EvalInputs


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------
def _fmt(x: Any) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.1f}" if isinstance(x, float) else str(x)


def within_table(items: list[dict], criterion: str) -> str:
    head = ("| method | " + " | ".join(f"0-{L}" for L in BOUNDS)
            + " | false | never | tracking |")
    lines = [head, "|" + "---|" * (len(BOUNDS) + 4)]
    for m in items:
        c = m["criteria"][criterion]
        lines.append(f"| {m['method']} | " + " | ".join(_fmt(c["within"][str(L)]) for L in BOUNDS)
                     + f" | {_fmt(c['false'])} | {_fmt(c['never'])} | "
                       f"{_fmt(m.get('tracking_correct'))} |")
    return "\n".join(lines)


def ci_table(items: list[dict], criterion: str) -> str:
    """% within 10 / 20 / 30 / 40 and false with their 95 % Wilson intervals."""
    def cell(c: dict, key: str, pct: Any) -> str:
        lo, hi = (c.get("ci95") or {}).get(key, (None, None))
        return "-" if lo is None else f"{_fmt(pct)} [{lo:.1f}, {hi:.1f}]"

    lines = ["| method | 0-10 | 0-20 | 0-30 | 0-40 | false |", "|" + "---|" * 6]
    for m in items:
        c = m["criteria"][criterion]
        lines.append(f"| {m['method']} | " + " | ".join(
            cell(c, f"within_{L}", c["within"][str(L)]) for L in (10, 20, 30, 40))
            + f" | {cell(c, 'false', c['false'])} |")
    return "\n".join(lines)


def criteria_table(items: list[dict], criteria: Sequence[str]) -> str:
    lines = ["| method | criterion | 0-10 | 0-20 | 0-30 | 0-40 | false | false, tied best | "
             "median n (correct) |", "|" + "---|" * 9]
    for m in items:
        # an extended method has one rule: every criterion name holds the same numbers
        for cname in (criteria[:1] if m.get("kind") == "extended" else criteria):
            c = m["criteria"][cname]
            label = "own rule" if m.get("kind") == "extended" else cname
            lines.append(f"| {m['method']} | {label} | " + " | ".join(
                _fmt(c["within"][str(L)]) for L in (10, 20, 30, 40))
                + f" | {_fmt(c['false'])} | {_fmt(c['false_with_tied_best'])} | "
                  f"{_fmt(c['median_steps_correct'])} |")
    return "\n".join(lines)


def ceiling_table(items: list[dict]) -> str:
    lines = ["| method | bound | " + " | ".join(f"0-{L}" for L in BOUNDS) + " |",
             "|" + "---|" * (len(BOUNDS) + 2)]
    for m in items:
        for key, label in (("ceiling_any", "best right at some n <= L"),
                           ("ceiling_persist", "best right for steps+1 successive n <= L")):
            lines.append(f"| {m['method']} | {label} | "
                         + " | ".join(_fmt(m[key][str(L)]) for L in BOUNDS) + " |")
    return "\n".join(lines)


def top1_table(items: list[dict], width: int) -> str:
    ns = [n for n in (1, 2, 5, 10, 15, 20, 25, 30, 35, 40) if n <= width]
    lines = ["| method | metric | " + " | ".join(f"n={n}" for n in ns) + " |",
             "|" + "---|" * (len(ns) + 2)]
    for m in items:
        for key, label in (("top1_last5", "last 5 nodes"), ("top1_end", "end node"),
                           ("tied_best", "best tied elsewhere")):
            lines.append(f"| {m['method']} | {label} | "
                         + " | ".join(_fmt(m[key][str(n)]) for n in ns) + " |")
    return "\n".join(lines)


def sweep_table(items: list[dict], method: str, criterion: str) -> str:
    rows = [m for m in items if m["method"] == method and m["q"] is not None]
    lines = ["| q | " + " | ".join(f"0-{L}" for L in BOUNDS) + " | false |",
             "|" + "---|" * (len(BOUNDS) + 2)]
    for m in sorted(rows, key=lambda m: m["q"]):
        c = m["criteria"][criterion]
        lines.append(f"| {m['q']:.2f} | " + " | ".join(_fmt(c["within"][str(L)]) for L in BOUNDS)
                     + f" | {_fmt(c['false'])} |")
    return "\n".join(lines)


def _extended_section(items: list[dict], summary: dict[str, Any]) -> list[str]:
    ext = [m for m in items if m.get("kind") == "extended"]
    if not ext:
        return []
    info = summary.get("extended") or {}
    c = info.get("config") or {}
    out = ["## Extended methods", "",
           ("Same test routes and estimates as the paper's methods. Each extended method has "
           "its own localisation rule, which stands in for every criterion name (the tables "
           "show it under the configured criterion); their tracking is their own estimate at the "
           "steps after localisation (no separate fixed-window search). Observation "
           "model: each setting's known q (symmetric per bit type); observed signed turns from "
           f"the graph, heading changes with {c.get('heading_noise_deg', '?')} deg noise, "
           f"odometry with {c.get('odometry_noise_m', '?')} m noise (seed "
           f"{info.get('seed', '?')}). Thresholds are ExtendedConfig's defaults, not tuned on "
           "these routes.")]
    if info.get("soft_probabilities"):
        out += ["", "The estimates table carries per-bit probabilities: the extended methods "
                "use them (soft likelihoods in the filter, confidence-level terms in the "
                "database score); the paper's methods use its hard bsd column."]
    out += [""]
    out += [f"- `{m['method']}`: {m.get('rule', '')}" for m in ext] + [""]
    return out


def report_markdown(inputs: EvalInputs, summary: dict[str, Any]) -> str:
    crit = summary["criterion"]
    main = inputs.main_setting.label
    items = [m for m in summary["results"] if m["setting"] == main]
    cdesc = {c.name: c.describe for c in inputs.criteria}
    out = [
        f"# Localisation evaluation `{summary['run']}`",
        "",
        f"- city `{summary['city']}` version `{summary['version']}` "
        f"({inputs.index.n_nodes} nodes), routes up to M = {inputs.max_len}",
        f"- test routes: {inputs.routes.n} x {inputs.routes.width} nodes, "
        f"{inputs.routes.source}; seed {inputs.cfg.seed}",
        f"- estimates: {'table ' + repr(inputs.estimates) if inputs.estimates else 'simulated'}; "
        f"settings: {', '.join(s.label for s in inputs.settings)}",
        f"- methods: {', '.join(inputs.cfg.methods)}; k = {inputs.cfg.k}; engine "
        f"{summary['engine']}; {summary['seconds']} s",
        f"- criterion (tables, tracking): {cdesc[crit]}",
        "",
        f"## % correctly localised within 0-L nodes ({main}, criterion `{crit}`)",
        "",
        "Correct: the criterion first holds at a step n <= L and the best route's current "
        "location is the true one. false: the criterion held on a wrong location. tracking: "
        "% of steps after localisation (fixed window) with the true current location.",
        "",
        within_table(items, crit),
        "",
        f"95 % Wilson intervals over the {inputs.routes.n} routes (criterion `{crit}`):",
        "",
        ci_table(items, crit),
        "",
        *_extended_section(items, summary),
        f"## Criteria side by side ({main})",
        "",
        "\n".join(f"- {cdesc[c]}" for c in summary["criteria"]),
        "",
        criteria_table(items, summary["criteria"]),
        "",
        f"## Per-length top-1 ({main}): % of routes whose best route of length n ends with "
        "the true last 5 nodes / on the true node",
        "",
        top1_table(items, inputs.routes.width),
        "",
        f"## Upper bounds ({main}): % of routes whose best route's current location is right "
        "at some step n <= L, and at steps+1 successive steps ending by L (what a consistency "
        "rule that fires only on right answers could reach)",
        "",
        ceiling_table(items),
        "",
    ]
    if inputs.sweep:
        for method in inputs.cfg.methods:
            if method == "turns":
                continue
            out += [f"## {method} against q (criterion `{crit}`)", "",
                    sweep_table(summary["results"], method, crit), ""]
    if summary.get("figures"):
        out += ["## Figures", ""] + [f"![{p}]({p})" for p in summary["figures"]] + [""]
    out += [f"_{OSM_CREDIT}._", ""]
    return "\n".join(out)
