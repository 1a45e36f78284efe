"""Project the scratch-free route build (``bsdpipe.stages.passes``) of a larger city from a
measured one: per-route CPU costs of the measured build's manifest entry (count, pass
searches, sort, write), the measured routes per length scaled by ``--scale``, and the pass
plan that ``plan_passes`` makes for them.

    python bench/project_passes.py VERSION_DIR --scale 5 [--memory-mb 4096] [--json]

Model (CPU seconds): count = c N; passes = c sum_p R(<= depth_p) + e N (c: count CPU per
route; e: the rest of the pass searches per route: the writes into the buffer); sort +
write = w N. Wall on two free cores >= CPU / 2; the measured build's wall / (CPU / 2) gives
the slowdown of the load it ran under.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def _cum_depth(passes, rows_per_len: np.ndarray) -> int:
    cum = np.cumsum(rows_per_len)
    return int(sum(cum[max(u[0] for u in units) - 1] for units in passes))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("version", type=Path)
    ap.add_argument("--scale", type=float, required=True)
    ap.add_argument("--memory-mb", type=int, default=None)
    ap.add_argument("--wall-s", type=float, default=None, help="measured routes wall (s)")
    a = ap.parse_args()
    from bsdpipe.core.config import Config
    from bsdpipe.stages import passes as P
    from bsdpipe.stages.routedfs import FINE
    from bsdpipe.stages.routes import n_buckets_for

    man = json.loads((a.version / "manifest.json").read_text())
    info = man["stages"]["routes"]
    cfg = Config.from_dict(man.get("config"))
    m = int(info["max_len"])
    rows = np.array([info["lengths"].get(str(j), {}).get("rows", 0) for j in range(1, m + 1)],
                    np.int64)
    n = int(rows.sum())
    sp = info["split_cpu_seconds"]
    limit = int(info["pass_rows_limit"])

    def plan_for(r: np.ndarray, lim: int):
        nbs = {j + 1: n_buckets_for(j + 1, int(r[j]), cfg.routes) for j in range(m) if r[j]}
        totals = np.zeros((m, FINE), np.int64)
        for j in range(m):
            if r[j]:
                totals[j] = r[j] // FINE
                totals[j, : r[j] % FINE] += 1
        return P.plan_passes(totals, nbs, lim)

    p0 = plan_for(rows, limit)
    c = info["count_cpu_seconds"] / n
    e = max(0.0, (sp["search"] - c * _cum_depth(p0, rows)) / n)
    w = (sp["sort"] + sp["write"]) / n
    r1 = np.round(rows * a.scale).astype(np.int64)
    n1 = int(r1.sum())
    lim1 = (P.pass_rows_limit(cfg.replace(routes={"memory_mb": a.memory_mb}))
            if a.memory_mb else limit)
    p1 = plan_for(r1, lim1)
    cpu = {"count": c * n1, "passes": c * _cum_depth(p1, r1) + e * n1, "sort_write": w * n1}
    out = {"measured": {"routes": n, "passes": len(p0), "cpu_s_per_route": {
               "count": c, "pass_extra": e, "sort_write": w},
               "routes_cpu_s": round(info["count_cpu_seconds"] + sum(sp.values()), 1)},
           "projected": {"routes": n1, "passes": len(p1), "pass_rows_limit": lim1,
                         "cpu_s": {k: round(v, 1) for k, v in cpu.items()},
                         "cpu_total_s": round(sum(cpu.values()), 1),
                         "wall_two_free_cores_s": round(sum(cpu.values()) / 2, 1)}}
    if a.wall_s:
        meas_cpu = info["count_cpu_seconds"] + sum(sp.values())
        slow = a.wall_s / (meas_cpu / 2)
        out["measured"]["load_slowdown"] = round(slow, 2)
        out["projected"]["wall_at_measured_load_s"] = round(sum(cpu.values()) / 2 * slow, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
