"""Prefect flow: build a stitched city (tiles of real cities' graphs; cost benchmarks) with its
route passes as tasks. Thin: every task calls one bsdpipe function.

    python flows/stitch_city.py --city stitched-100x --sources london,munich,monaco,nyc \
        --tiles 120 [--dask local:2 | --dask tcp://scheduler:8786] [--partition-hash]

The graph is stitched once; the route stage is planned once (``bsdpipe.stages.passtasks``),
then every pass is a task (retried with exponential backoff; a finished pass is kept, so a
rerun of a killed flow resumes), then one finalize task moves the partitions into the stage
and one publishes. Every task reads and writes the warehouse folder, so the workers of an
external cluster need it at the same path. The files are those of ``bsdpipe stitch`` byte
for byte. Prefect runs offline as in ``flows/build_city.py`` (one temporary server for the
flow and a local cluster's workers).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _prefect_env  # noqa: E402,I001  (settings before Prefect is imported)

from prefect import flow, task  # noqa: E402
from prefect.artifacts import create_markdown_artifact  # noqa: E402
from prefect.task_runners import ThreadPoolTaskRunner  # noqa: E402

from bsdpipe import stitching  # noqa: E402
from bsdpipe.core.errors import BsdpipeError  # noqa: E402
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402
from build_city import (  # noqa: E402
    dask_runner,
    run_passes,
    warm_workers,
)


@task
def graph(p):
    return stitching.step_graph(p)


@task
def publish(p, _routes_done, timings: dict):
    return stitching.publish(p, timings)


@task
def report(summary: dict) -> dict:
    rows = "\n".join(f"| {n} | {r:,} |" for n, r in summary["routes_per_length"].items())
    create_markdown_artifact(
        key="stitch-" + summary["city"].replace("_", "-"),
        description=f"bsdpipe stitched build of {summary['city']}",
        markdown=(f"# {summary['city']} {summary['version']}\n\n{summary['tiles']} tiles of "
                  f"{', '.join(summary['sources'])}: {summary['locations']:,} locations, "
                  f"{summary['routes']:,} routes in {summary['files']:,} files "
                  f"({summary['bytes_per_route']} B/route), {summary['passes']} passes.\n\n"
                  f"| length | routes |\n|---|---|\n{rows}\n\nSynthetic (costs only). Map data "
                  f"(c) OpenStreetMap contributors, ODbL 1.0."))
    return summary


@flow(name="stitch_city", task_runner=ThreadPoolTaskRunner(max_workers=2))
def stitch_city(city: str, sources: list[str], tiles: int, cols: int | None = None,
                memory_mb: int = 4096, warehouse: str = "warehouse") -> dict:
    t0 = time.time()
    p = stitching.plan_stitch(warehouse, city, sources, tiles, cols, memory_mb)
    if p.skip:  # the current version was built from the same inputs
        return report(publish(p, None, {}))
    warm = warm_workers()  # the cluster starts and its workers import while the graph is made
    g = graph(p)
    t1 = time.time()
    done, t_count, t_submit = run_passes(p, g, warm)
    t2 = time.time()
    return report(publish(p, done, {"graph": round(t1 - t0, 3), "routes": round(t2 - t1, 3),
                                    "total": round(t2 - t0, 3),
                                    "routes_counted": round(t_count - t0, 3),
                                    "routes_submitted": round(t_submit - t0, 3),
                                    "start_epoch": round(t0, 3)}))


def run(a: argparse.Namespace) -> dict:
    sources = [s for s in a.sources.split(",") if s]
    stitching.plan_stitch(a.warehouse, a.city, sources, a.tiles, a.cols, a.memory_mb)  # checks
    with _prefect_env.shared_api() as url:
        if a.dask and not a.dask.startswith("local"):
            problems = _prefect_env.check_dask_workers(a.dask, url)
            if problems:
                raise SystemExit("stitch_city: " + "; ".join(problems))
        with dask_runner(a.dask) as r:
            fl = stitch_city.with_options(task_runner=r) if r is not None else stitch_city
            out = fl(city=a.city, sources=sources, tiles=a.tiles, cols=a.cols,
                     memory_mb=a.memory_mb, warehouse=a.warehouse)
    if a.partition_hash:
        from bsdpipe.stages.routes import partition_hash
        from bsdpipe.store.warehouse import Version

        t = time.perf_counter()
        out["partition_hash"] = partition_hash(Version(out["path"]),
                                               workers=min(2, os.cpu_count() or 1))
        out["partition_hash_s"] = round(time.perf_counter() - t, 2)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--sources", default="london,munich,monaco,nyc")
    ap.add_argument("--tiles", type=int, required=True)
    ap.add_argument("--cols", type=int, default=None)
    ap.add_argument("--memory-mb", type=int, default=4096,
                    help="routes.memory_mb: each pass task holds up to half of it")
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--dask", help="Dask scheduler address, or local:N for a local cluster")
    ap.add_argument("--partition-hash", action="store_true",
                    help="also compute the published routes' partition hash")
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    try:
        out = run(a)
    except BsdpipeError as e:
        print(f"stitch_city: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
