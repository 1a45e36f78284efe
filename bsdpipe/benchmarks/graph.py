"""``bsdpipe bench graph``: wall time and peak RSS of ingest + graph + ground-truth BSDs.

Each repetition runs in a fresh Python process (``python -m bsdpipe.benchmarks.graph``) that
writes the ``map/`` and ``graph/`` stages of a throw-away warehouse version and reports its own
timings and ``ru_maxrss``; the parent also times the whole process (interpreter start and
imports included). Results are medians over the runs (peak RSS: the maximum).
Target: whole London extract with service roads in <= 20 s and <= 1.5 GB.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bsdpipe.cli import command

TARGET_S = 20.0
TARGET_RSS_MB = 1536.0


def _child(osm_path: str, service: bool, out_dir: str) -> dict[str, Any]:
    """One repetition (runs inside the fresh process)."""
    import resource

    t_imp = time.perf_counter()
    from bsdpipe.core.config import preset
    from bsdpipe.core.progress import set_enabled
    from bsdpipe.ingest.mapstream import ingest_stage
    from bsdpipe.stages.graph import graph_stage
    from bsdpipe.store.warehouse import Warehouse

    set_enabled(False)
    imports_s = time.perf_counter() - t_imp
    cfg = preset("paper-service" if service else "paper")
    v = Warehouse(out_dir).city("bench").build_dir("bench")
    t0 = time.perf_counter()
    ingest_stage(v, osm_path, cfg)
    t1 = time.perf_counter()
    graph_stage(v, cfg)
    t2 = time.perf_counter()
    st = v.manifest()["stages"]
    return {
        "imports_s": imports_s, "ingest_s": t1 - t0, "graph_bsd_s": t2 - t1, "stages_s": t2 - t0,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "road_km": st["map"]["road_km"], "junctions": st["map"]["junctions"],
        "buildings": st["map"]["buildings"], "locations": st["graph"]["locations"],
        "nodes": st["graph"]["nodes"], "edges": st["graph"]["edges"],
    }


def run_benchmark(osm_path: str | Path, service: bool = True, runs: int = 3) -> dict[str, Any]:
    if runs < 1:
        from bsdpipe.core.errors import InputError

        raise InputError(f"`runs` must be >= 1, got {runs}.")
    reps = []
    for i in range(runs):
        with tempfile.TemporaryDirectory(prefix="bsdpipe-bench-") as tmp:
            cmd = [sys.executable, "-m", "bsdpipe.benchmarks.graph", str(osm_path),
                   "1" if service else "0", tmp]
            t = time.perf_counter()
            proc = subprocess.run(cmd, check=False, capture_output=True, text=True)
            wall = time.perf_counter() - t
            if proc.returncode != 0:
                from bsdpipe.core.errors import InputError

                raise InputError(f"bench graph: run {i + 1} failed:\n{proc.stderr.strip()[-2000:]}")
            rep = json.loads(proc.stdout.strip().splitlines()[-1])
            rep["process_s"] = wall
            reps.append(rep)

    def med(k):
        return round(statistics.median(r[k] for r in reps), 3)

    res = {
        "osm": str(osm_path), "service": service, "runs": runs,
        "median_stages_s": med("stages_s"), "median_ingest_s": med("ingest_s"),
        "median_graph_bsd_s": med("graph_bsd_s"), "median_imports_s": med("imports_s"),
        "median_process_s": med("process_s"),
        "peak_rss_mb": round(max(r["peak_rss_mb"] for r in reps), 1),
        "all_process_s": [round(r["process_s"], 3) for r in reps],
        "counts": {k: reps[0][k] for k in ("road_km", "junctions", "buildings", "locations",
                                           "nodes", "edges")},
        "target_s": TARGET_S, "target_rss_mb": TARGET_RSS_MB,
    }
    res["meets_target"] = res["median_process_s"] <= TARGET_S and res["peak_rss_mb"] <= TARGET_RSS_MB
    return res


def _run(args) -> dict[str, Any]:
    from bsdpipe.ingest.data import locate_extract

    path = locate_extract(args.osm, download=False).path
    return run_benchmark(path, service=not args.car_only, runs=args.runs)


def render(r: dict[str, Any]) -> str:
    c = r["counts"]
    return "\n".join([
        (f"bench graph: {Path(r['osm']).name}, {'car + service' if r['service'] else 'car'} roads, "
        f"{r['runs']} run(s), each in a fresh process"),
        (f"  counts: {c['road_km']} km road, {c['junctions']} junctions, {c['buildings']} buildings, "
        f"{c['locations']} locations, {c['nodes']} nodes, {c['edges']} edges"),
        (f"  median wall, whole process:  {r['median_process_s']:7.2f} s  "
        f"(runs: {', '.join(f'{x:.2f}' for x in r['all_process_s'])})"),
        (f"    imports {r['median_imports_s']:.2f} s, ingest {r['median_ingest_s']:.2f} s, "
        f"graph + BSDs {r['median_graph_bsd_s']:.2f} s (stages {r['median_stages_s']:.2f} s)"),
        f"  peak RSS: {r['peak_rss_mb']:.0f} MB",
        (f"  target <= {r['target_s']:.0f} s and <= {r['target_rss_mb']:.0f} MB: "
        f"{'met' if r['meets_target'] else 'NOT met'}"),
        "  map data (c) OpenStreetMap contributors, ODbL 1.0",
    ])


def register(sub) -> None:
    p = command(sub, "graph", _run, "time ingest + graph + ground-truth BSDs (fresh process per run)",
                render)
    p.add_argument("--osm", default="london", help="registry city or extract path (default london)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--service", action="store_true", default=True,
                   help="car + service roads (the default)")
    g.add_argument("--car-only", action="store_true", help="car roads only")
    p.add_argument("--runs", type=int, default=3, help="repetitions (default 3)")


if __name__ == "__main__":  # the child process of one repetition
    print(json.dumps(_child(sys.argv[1], sys.argv[2] == "1", sys.argv[3])))
