"""Route stage cost by phase on a published version's graph (the pass builder): wall and
process CPU seconds (user + sys, all threads: what a loaded machine does not inflate), the
manifest's split of count / search / sort / write thread-CPU seconds and the published bytes
per route.

    python bench/routes_phases.py VERSION_DIR [--workers 2] [--out DIR] [--set KEY=VALUE ...]

The graph and map stages are copied into ``--out`` (default: a ``phases`` folder beside the
version's city folder); the routes stage is built there from scratch.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import time
from pathlib import Path


def _cpu() -> float:
    t = os.times()
    return t.user + t.system


def _du(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.exists() else 0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("version", type=Path)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--set", action="append", default=[], help="routes.KEY=VALUE")
    a = ap.parse_args()
    from bsdpipe.core.config import Config
    from bsdpipe.stages import passes as PS
    from bsdpipe.stages.routes import graph_for
    from bsdpipe.store.warehouse import Version

    src = a.version.resolve()
    out = (a.out or src.parent.parent / "phases" / src.name).resolve()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for stage in ("map", "graph"):  # stitched cities have no map stage
        if (src / stage).is_dir():
            shutil.copytree(src / stage, out / stage)
    man = json.loads((src / "manifest.json").read_text())
    man["stages"] = {k: v for k, v in man["stages"].items() if (out / k).is_dir()}
    (out / "manifest.json").write_text(json.dumps(man))
    v = Version(out)
    cfg = Config.from_dict(man.get("config"))
    over = {}
    for kv in a.set:
        k, val = kv.split("=", 1)
        over[k.removeprefix("routes.")] = type(getattr(cfg.routes, k.removeprefix("routes.")))(val)
    if over:
        cfg = cfg.replace(routes=over)
    ga = graph_for(v, None)
    res: dict = {"version": str(src), "workers": a.workers, "load_before": os.getloadavg()}
    w0, c0 = time.perf_counter(), _cpu()
    PS.build_routes(v, cfg, graph=ga, workers=a.workers)
    w3, c3 = time.perf_counter(), _cpu()
    info = v.stage_info("routes")
    res.update({
        "builder": "passes", "routes": info["total"], "passes": info["n_passes"],
        "max_pass_rows": info["max_pass_rows"], "files": info["files"],
        "bytes_per_route": info["bytes_per_route"], "scratch_bytes": 0,
        "wall_s": {"count": info["count_seconds"], "total": round(w3 - w0, 2)},
        "thread_cpu_s": info["split_cpu_seconds"], "cpu_s": {"total": round(c3 - c0, 2)}})
    res["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    res["load_after"] = os.getloadavg()
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
