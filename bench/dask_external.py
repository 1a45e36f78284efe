"""Wall time of one city build four ways, side by side in one run, same content hash:

    python bench/dask_external.py --city london --repeats 2 --json out.json

- ``library``: ``bsdpipe.build.build_city(workers=1)`` in this process (what ``bsdpipe build``
  runs), no Prefect;
- ``flow threads``: the ``build_city`` Prefect flow with its default runner (a thread pool of 2
  in this process);
- ``flow local 2-worker``: the flow on ``DaskTaskRunner`` with a local cluster of 2 worker
  processes (``--dask local:2``); the cluster's start and stop are inside the flow's wall time;
- ``flow external``: the flow given only the address of an external cluster, a ``dask
  scheduler`` and 2 ``dask worker`` commands started once for the whole run
  (``flows.dask_cluster``; their start-up is reported apart).

Every build goes into a fresh warehouse folder (the workers write the passes there), in an
order rotated every repetition so that load drift hits all modes alike. One temporary Prefect
server serves every flow run and the external workers (``PREFECT_API_URL``). Reported: the
wall time of each build, medians per mode, the routes' content hash of each build (all must
be equal), route pass tasks, the 1-minute load average before each build. The builds use the
registry city's extract, bbox and config under the name ``CITY-bench``; ``--memory-mb``
(``routes.memory_mb``: a pass holds half of it) splits the route stage into more passes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "flows"))

import _prefect_env  # noqa: E402,I001  (Prefect settings first)

MODES = ("library", "flow threads", "flow local 2-worker", "flow external")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--city", default="london")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--memory-mb", type=int, default=0,
                    help="routes.memory_mb of the builds (0: the preset's; 256: London's 4.36 M "
                    "routes in 2 passes)")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--tmp", default=None, help="folder for the throw-away warehouses")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    modes = [m for m in a.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; choose from {list(MODES)}")

    from bsdpipe import build
    from bsdpipe.core.progress import set_enabled
    from bsdpipe.stages import routes
    from bsdpipe.store.warehouse import Warehouse
    from flows.build_city import build_city as flow_build
    from flows.build_city import runner_for
    from flows.dask_cluster import external_cluster

    set_enabled(False)
    tmp = Path(tempfile.mkdtemp(prefix="bench-dask-", dir=a.tmp))
    ident = build.resolve_identity(tmp / "probe", a.city, locate=False)
    cfg = ident.cfg
    if a.memory_mb:
        cfg = cfg.replace(routes={"memory_mb": a.memory_mb})
    osm = build.resolve_extract(a.city, ident.osm)
    name = f"{a.city}-bench"  # the registry city's extract, bbox and config, under a new name
    bbox = list(ident.bbox) if ident.bbox else None
    res: dict = {"city": a.city, "repeats": a.repeats, "osm": str(osm), "builds": [],
                 "memory_mb": a.memory_mb or None}
    try:
        with _prefect_env.shared_api() as url:
            with external_cluster(2, env={"PREFECT_API_URL": url}, log_dir=tmp) as c:
                res["external_cluster_startup_s"] = round(c.startup_s, 2)
                problems = _prefect_env.check_dask_workers(c.address, url)
                if problems:
                    raise SystemExit("; ".join(problems))
                for rep in range(a.repeats):
                    order = modes[rep % len(modes):] + modes[:rep % len(modes)]
                    for mode in order:
                        wh = tmp / f"wh-{rep}-{mode.replace(' ', '-')}"
                        load = round(os.getloadavg()[0], 2)
                        t0 = time.perf_counter()
                        if mode == "library":
                            build.build_city(wh, name, osm, cfg, ident.bbox, workers=1)
                        else:
                            fl = flow_build
                            runner = {"flow local 2-worker": runner_for("local:2"),
                                      "flow external": runner_for(c.address)}.get(mode)
                            if runner is not None:
                                fl = flow_build.with_options(task_runner=runner)
                            fl(city=name, osm_path=str(osm), config=cfg.to_dict(), bbox=bbox,
                               warehouse=str(wh))
                        wall = time.perf_counter() - t0
                        v = Warehouse(wh).current(name)
                        info = routes.routes_info(v)
                        row = {"rep": rep, "mode": mode, "wall_s": round(wall, 2),
                               "content_hash": routes.content_hash(v),
                               "routes": info["total"], "builder": info["builder"],
                               "tasks": info.get("n_passes"),
                               "load_avg": load}
                        res["builds"].append(row)
                        print(json.dumps(row), flush=True)
                        shutil.rmtree(wh, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    res["median_wall_s"] = {m: round(statistics.median(b["wall_s"] for b in res["builds"]
                                                        if b["mode"] == m), 2) for m in modes}
    res["same_content_hash"] = len({b["content_hash"] for b in res["builds"]}) == 1
    print(json.dumps({k: res[k] for k in ("median_wall_s", "same_content_hash",
                                          "external_cluster_startup_s")}), flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
