"""Per-process breakdown of a route build's pass timeline (the routes manifest's
``pass_tasks``, or ``bench/pass_env.py``'s children): for each process that ran passes, its
passes (per pass: index, rows, wall, user, sys, and the search / sort-and-write wall where
recorded), the wall time inside them, the idle gaps between them, the CPU (user, sys) and minor
page faults inside them and before its first one (imports, cluster and task-runner start),
and when it finished; for the whole, the span from the first pass start to the last end, the
cores the passes kept busy on average and the tail (the last process working alone).

    python bench/pass_timeline.py VERSION_FOLDER    # a built version's manifest
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def task_breakdown(tasks: list[dict]) -> dict:
    if not tasks:
        return {}
    t0 = min(t["start"] for t in tasks)
    t1 = max(t["end"] for t in tasks)
    procs = []
    for pid in sorted({t["pid"] for t in tasks}):
        ts = sorted((t for t in tasks if t["pid"] == pid), key=lambda t: t["start"])
        du = [sum(t["usage_end"][k] - t["usage_start"][k] for t in ts) for k in range(3)]
        first = ts[0]
        procs.append({
            "pid": pid, "passes": [t["pass"] for t in ts],
            "in_passes_s": round(sum(t["end"] - t["start"] for t in ts), 2),
            "gaps_s": round(sum(b["start"] - a["end"] for a, b in zip(ts, ts[1:])), 2),
            "first_start_s": round(first["start"] - t0, 2),
            "last_end_s": round(ts[-1]["end"] - t0, 2),
            "user_s": round(du[0], 2), "sys_s": round(du[1], 2), "minor_faults": int(du[2]),
            "before_first": {
                "user_s": first["usage_start"][0], "sys_s": first["usage_start"][1],
                "minor_faults": first["usage_start"][2],
                "wall_s": (round(first["start"] - first["process_start"], 2)
                           if first.get("process_start") else None)},
            "graph_load_s": round(sum(t.get("graph_s", 0) for t in ts), 2),
            "per_pass": [[t["pass"], t["rows"], round(t["end"] - t["start"], 2),
                          round(t["usage_end"][0] - t["usage_start"][0], 2),
                          round(t["usage_end"][1] - t["usage_start"][1], 2),
                          *([t["split_wall"]["search"], t["split_wall"]["sort_write"]]
                            if "split_wall" in t else [])] for t in ts]})
    span = t1 - t0
    cpu = sum(p["user_s"] + p["sys_s"] for p in procs)
    ends = sorted(p["last_end_s"] for p in procs)
    return {"span_s": round(span, 2), "cores_busy_in_passes": round(cpu / span, 2) if span else None,
            "user_s": round(sum(p["user_s"] for p in procs), 2),
            "sys_s": round(sum(p["sys_s"] for p in procs), 2),
            "minor_faults": sum(p["minor_faults"] for p in procs),
            "tail_alone_s": round(ends[-1] - ends[-2], 2) if len(ends) > 1 else 0.0,
            "processes": procs}


def flow_marks(timings: dict, tasks: list[dict]) -> dict:
    """Where a flow run's time before the first pass went (``flows/stitch_city.py``'s
    timings: ``start_epoch``, ``graph``, ``routes_counted``, ``routes_submitted``, seconds
    from the flow's start): the graph, the count, submitting the pass tasks, and from the
    last submit to the first pass's start (the task runner's dispatch and the worker's task
    start). Empty without those timings."""
    if not tasks or "start_epoch" not in timings or "routes_counted" not in timings:
        return {}
    first = min(t["start"] for t in tasks) - timings["start_epoch"]
    return {"graph_s": timings["graph"],
            "count_s": round(timings["routes_counted"] - timings["graph"], 2),
            "submit_s": round(timings["routes_submitted"] - timings["routes_counted"], 2),
            "submitted_to_first_pass_s": round(first - timings["routes_submitted"], 2),
            "count_end_to_first_pass_s": round(first - timings["routes_counted"], 2),
            "first_pass_start_s": round(first, 2),
            "last_pass_end_s": round(max(t["end"] for t in tasks) - timings["start_epoch"], 2),
            "total_s": timings.get("total")}


def main() -> None:
    man = json.loads((Path(sys.argv[1]) / "manifest.json").read_text())
    tasks = man["stages"]["routes"].get("pass_tasks", [])
    out = task_breakdown(tasks)
    if out:
        out["flow"] = flow_marks(man.get("timings") or {}, tasks)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
