"""Tables and figures of city-scale runs (:func:`bsdpipe.evaluate.cityscale.evaluate_city`).

- :func:`markdown`: per city, % localised within 10 .. 200 captures and % false with Wilson
  95 % intervals, the chosen threshold, the per-step filter cost; the paper's method beside;
  the information table (bits gained about the location per configuration and step).
- :func:`plot_localised`: ``localised_vs_length.png``, one panel per city, % correctly
  localised (solid) and % false (dotted) against the number of captures, every configuration
  and the paper's method.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.credit import OSM_CREDIT  # noqa: E402,F401

COLOURS = ["#1f5fbf", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf",
           "#bcbd22"]


def _cell(x: dict[str, Any]) -> str:
    lo, hi = x["ci95"]
    return f"{x['pct']:.1f} [{lo:.0f}-{hi:.0f}]"


def city_table(res: dict[str, Any]) -> list[str]:
    bounds = [b for b in ("10", "20", "40", "60", "100", "150", "200")
              if b in next(iter(res["configs"].values()))["within"]]
    head = ("| method | thr | " + " | ".join(f"<= {b}" for b in bounds)
            + " | false | ms/step (mean) |")
    lines = [head, "|" + "---|" * (len(bounds) + 4)]
    for name, r in res["configs"].items():
        lines.append(f"| {name} | {r['threshold']} | "
                     + " | ".join(_cell(r["within"][b]) for b in bounds)
                     + f" | {_cell(r['false'])} | {r['cost']['mean_ms_per_step']:.2f} |")
    if "paper" in res:
        p = res["paper"]
        lines.append(f"| bsd+turns (paper, M={p['M']} then sliding) | - | "
                     + " | ".join(_cell(p["within"][b]) for b in bounds)
                     + f" | {_cell(p['false'])} | - |")
    return lines


def rules_table(res: dict[str, Any]) -> list[str]:
    """Every threshold-rule variant on the same runs (threshold chosen on the tuning routes
    by each rule)."""
    if not any("rules" in r for r in res["configs"].values()):
        return []
    lines = ["| method | rule | thr | <= 40 | <= 100 | false |", "|---|---|---|---|---|---|"]
    for name, r in res["configs"].items():
        for rn, x in (r.get("rules") or {}).items():
            w = x["within"]
            lines.append(f"| {name} | {rn}{'' if x['qualified'] else ' (none qualified)'} | "
                         f"{x['threshold']} | {_cell(w['40']) if '40' in w else '-'} | "
                         f"{_cell(w['100']) if '100' in w else '-'} | {_cell(x['false'])} |")
    return lines


def info_table(results: dict[str, dict[str, Any]], steps=(10, 20, 40, 100)) -> list[str]:
    """Bits gained about the location (log2 L - posterior entropy) per city, configuration
    and number of captures; bits per step until half of log2 L is gained (the rate before
    the posterior saturates); median captures until the location posterior's entropy is
    below 1 bit."""
    lines = ["| city | log2 L | configuration | "
             + " | ".join(f"bits @{s}" for s in steps)
             + " | bits/step (to half of log2 L) | captures to < 1 bit (median) | "
             "share < 1 bit |",
             "|" + "---|" * (len(steps) + 6)]
    for city, res in results.items():
        for name, r in res["configs"].items():
            inf = r.get("information")
            if not inf:
                continue
            g = inf["gained_bits"]
            cells = [f"{g[s - 1]:.1f}" if s <= len(g) else "-" for s in steps]
            rate = half_rate(g, inf["prior_bits"])
            lines.append(f"| {city} | {inf['prior_bits']:.1f} | {name} | " + " | ".join(cells)
                         + f" | {rate:.2f} | {inf['median_steps_entropy_below_1bit']} | "
                         + f"{100 * inf['share_entropy_below_1bit']:.0f} % |")
    return lines


def half_rate(gained: list[float], prior_bits: float) -> float:
    """Bits per capture up to the first capture at which half of ``prior_bits`` is gained."""
    g = np.asarray(gained, dtype=float)
    hit = np.flatnonzero(g >= prior_bits / 2)
    if hit.size == 0:
        return float(g[-1] / g.size) if g.size else float("nan")
    n = int(hit[0]) + 1
    return float(g[n - 1] / n)


def feature_table(rows_by_city: dict[str, list[dict[str, Any]]]) -> list[str]:
    lines = ["| city | feature | values | share of nodes != 0 | entropy H (bits) | most common "
             "share | I(est; true) per capture at q (bits) | h_k along routes, k=1..4 (bits) | "
             "new bits per noisy step (rough: I x h_4 / H) |",
             "|---|---|---|---|---|---|---|---|---|"]

    def num(x: Any, fmt: str) -> str:
        return "-" if x is None or x != x else format(x, fmt)

    def pct(x: Any) -> str:
        return "-" if x is None or x != x else f"{100 * x:.1f} %"

    for city, rows in rows_by_city.items():
        for r in rows:
            lines.append(f"| {city} | {r['feature']} | {r['values']} | "
                         f"{pct(r.get('nonzero_share'))} | {r['entropy_bits']:.2f} | "
                         f"{pct(r['top_share'])} | {num(r['channel_bits_per_capture'], '.3f')} | "
                         + ", ".join(f"{x:.2f}" for x in r["h_k_bits"])
                         + f" | {num(r['new_bits_per_step_est'], '.3f')} |")
    return lines


def q_sweep_table(rows_by_city: dict[str, list[dict[str, Any]]]) -> list[str]:
    """Channel information per capture of each layer at every swept accuracy."""
    qs: list[str] = []
    for rows in rows_by_city.values():
        for r in rows:
            for q in r.get("channel_bits_by_q") or {}:
                if q not in qs:
                    qs.append(q)
    if not qs:
        return []
    lines = ["| city | feature | " + " | ".join(f"I at q = {q}" for q in qs) + " |",
             "|" + "---|" * (len(qs) + 2)]
    for city, rows in rows_by_city.items():
        for r in rows:
            sw = r.get("channel_bits_by_q")
            if sw:
                lines.append(f"| {city} | {r['feature']} | "
                             + " | ".join(f"{sw[q]:.3f}" if q in sw else "-" for q in qs) + " |")
    return lines


def markdown(results: dict[str, dict[str, Any]],
             features: dict[str, list[dict[str, Any]]] | None = None) -> str:
    out = ["# Localisation at city scale (fast forward filter, long routes)", ""]
    for city, res in results.items():
        out += [f"## {city} ({res['version']}: {res['locations']} locations, {res['nodes']} "
                f"nodes); {res['routes']} routes x {res['length']} captures, seed "
                f"{res['seed']}, q = {res['simulation']['q']}", "",
                f"Threshold rule: {res['threshold_rule']}. Routes: {res['route_rule']}.", ""]
        out += city_table(res)
        out.append("")
        rt = rules_table(res)
        if rt:
            out += ["Threshold-rule variants on the same runs (hold1: localised at the first "
                    "capture at or above the threshold, hold2: at the second of two consecutive "
                    "ones; point: <= the stated % false on the tuning routes; wilson95: the 95 % "
                    "Wilson upper bound of the tuning routes' false rate <= 1 %):", ""]
            out += rt + [""]
    out += ["## Information", "", "Bits gained about the location after n captures "
            "(log2 L minus the mean entropy of the filter's location posterior):", ""]
    out += info_table(results)
    if features:
        out += ["", "Per feature (noise-free map statistics and the noisy channel):", ""]
        out += feature_table(features)
        sweep = q_sweep_table(features)
        if sweep:
            out += ["", "Channel information per capture (bits) of each map layer at the layer "
                    "accuracy q (the BSD at the run's q throughout; combined codes with the BSD):",
                    ""]
            out += sweep
    out += ["", OSM_CREDIT, ""]
    return "\n".join(out)


ALL_LAYERS_TEXT = "road+oneway+lanes+signals+crossing+tree+shop+height"


def short_name(name: str) -> str:
    """A configuration's label in figures (every map layer: ``all layers``)."""
    return name.replace(ALL_LAYERS_TEXT, "all layers")


def plot_localised(results: dict[str, dict[str, Any]], path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = len(results)
    fig = Figure(figsize=(5.2 * n, 5.2), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, n, i + 1) for i in range(n)]
    for ax, (city, res) in zip(axes, results.items()):
        items = list(res["configs"].items())
        if "paper" in res:
            items.append(("bsd+turns (paper)", res["paper"]))
        for i, (name, r) in enumerate(items):
            col = "0.35" if name.startswith("bsd+turns") else COLOURS[i % len(COLOURS)]
            y = np.array(r["curve_localised_pct"])
            x = np.arange(1, y.size + 1)
            ax.plot(x, y, color=col, lw=1.8, label=short_name(name))
            ax.plot(x, r["curve_false_pct"], color=col, lw=1.0, ls=":")
        for L in (40, 100):
            ax.axvline(L, color="0.8", lw=0.8, zorder=0)
        ax.set_xlim(1, res["length"])
        ax.set_ylim(0, 100)
        ax.set_xlabel("captures (route length)")
        ax.set_ylabel("% of routes (solid: localised correctly, dotted: false)", fontsize=9)
        ax.set_title(f"{city}: {res['routes']} routes, q = {res['simulation']['q']}",
                     fontsize=10)
        ax.grid(alpha=0.3)
        if ax is axes[0]:
            handles, labels = ax.get_legend_handles_labels()
            fig.legend(handles, labels, loc="outside lower center", ncols=min(3, len(labels)),
                       fontsize=8)
    fig.suptitle(OSM_CREDIT, x=0.99, ha="right", fontsize=7, color="0.4")
    fig.savefig(path)
    return Path(path)
