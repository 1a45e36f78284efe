"""Per-process breakdown of a route build's pass timeline (the routes manifest's
``pass_tasks``, or ``bench/pass_env.py``'s children): for each process that ran passes, its
passes, the wall time inside them, the idle gaps between them, the CPU (user, sys) and minor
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
                          round(t["usage_end"][1] - t["usage_start"][1], 2)] for t in ts]})
    span = t1 - t0
    cpu = sum(p["user_s"] + p["sys_s"] for p in procs)
    ends = sorted(p["last_end_s"] for p in procs)
    return {"span_s": round(span, 2), "cores_busy_in_passes": round(cpu / span, 2) if span else None,
            "user_s": round(sum(p["user_s"] for p in procs), 2),
            "sys_s": round(sum(p["sys_s"] for p in procs), 2),
            "minor_faults": sum(p["minor_faults"] for p in procs),
            "tail_alone_s": round(ends[-1] - ends[-2], 2) if len(ends) > 1 else 0.0,
            "processes": procs}


def main() -> None:
    man = json.loads((Path(sys.argv[1]) / "manifest.json").read_text())
    print(json.dumps(task_breakdown(man["stages"]["routes"].get("pass_tasks", [])), indent=1))


if __name__ == "__main__":
    main()
