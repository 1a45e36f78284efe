"""Markdown and table views of build and evaluation summaries (for reports and orchestrators).

``build_markdown(summary)`` / ``build_table(summary)`` take ``bsdpipe.build.summary(...)``;
``evaluation_markdown(summary)`` / ``evaluation_table(summary)`` take the summary that
``bsdpipe.evaluate.write_run`` returns (its ``path`` folder holds ``report.md``). Tables are
lists of flat dicts (one row each), markdown is a string; both carry the data's credit.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bsdpipe.core.credit import OSM_CREDIT  # noqa: E402,F401


def build_table(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per route length: length, routes."""
    per = summary.get("routes_per_length") or {}
    return [{"length": int(k), "routes": int(v)} for k, v in sorted(per.items(),
                                                                      key=lambda kv: int(kv[0]))]


def build_markdown(summary: dict[str, Any]) -> str:
    g, m = summary.get("graph") or {}, summary.get("map") or {}
    rows = build_table(summary)
    show = [r for r in rows if r["length"] in (1, 5, 10, 20, 30, 40)] or rows
    lines = [f"# {summary.get('city')} {summary.get('version')}"
             + (" (unchanged: build skipped)" if summary.get("skipped") else ""), "",
             "| map road km | junctions | buildings | locations | nodes | edges (turns) | routes |",
             "|---|---|---|---|---|---|---|",
             f"| {m.get('road_km', '-')} | {m.get('junctions', '-')} | {m.get('buildings', '-')} | "
             f"{g.get('locations', '-')} | {g.get('nodes', '-')} | {g.get('edges', '-')} "
             f"({g.get('turn_edges', '-')}) | {summary.get('routes_total', '-'):,} |", "",
             "| route length | " + " | ".join(str(r["length"]) for r in show) + " |",
             "|---|" + "---|" * len(show),
             "| routes | " + " | ".join(f"{r['routes']:,}" for r in show) + " |", ""]
    t = summary.get("timings_s") or {}
    if t:
        lines += ["Seconds: " + ", ".join(f"{k} {v}" for k, v in sorted(t.items())), ""]
    lines += [f"Warehouse: `{summary.get('path')}`", "", f"_{OSM_CREDIT}._"]
    return "\n".join(lines)


def evaluation_table(summary: dict[str, Any], criterion: str | None = None
                     ) -> list[dict[str, Any]]:
    """One row per (setting, method): % localised within each L and % false (criterion)."""
    crit = criterion or summary.get("criterion")
    out = []
    for r in summary.get("results") or []:
        c = (r.get("criteria") or {}).get(crit) or {}
        row: dict[str, Any] = {"setting": r.get("setting"), "method": r.get("method"),
                               "routes": r.get("routes"), "criterion": crit}
        for k, v in sorted((c.get("within") or {}).items(), key=lambda kv: int(kv[0])):
            row[f"within_{k}"] = v
        row["false"] = c.get("false")
        out.append(row)
    return out


def evaluation_markdown(summary: dict[str, Any]) -> str:
    """The run's ``report.md`` when present, else a table from the summary."""
    p = Path(summary.get("path") or "") / "report.md"
    if summary.get("path") and p.is_file():
        return p.read_text()
    rows = evaluation_table(summary)
    if not rows:
        return f"# evaluation {summary.get('run')}\n\n(no results)\n\n_{OSM_CREDIT}._"
    cols = list(rows[0])
    lines = [f"# evaluation {summary.get('run')} ({summary.get('city')} "
             f"{summary.get('version')})", "", "| " + " | ".join(cols) + " |",
             "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join("" if r[c] is None else str(r[c]) for c in cols) + " |"
              for r in rows]
    return "\n".join(lines + ["", f"_{OSM_CREDIT}._"])
