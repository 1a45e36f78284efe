"""Prefect flow: build one city's warehouse. Thin: every task calls one bsdpipe function.

    python flows/build_city.py --city london [--osm FILE] [--preset paper-service] [--config F]
    python flows/build_city.py --city london --dask local:2                # local 2-worker cluster
    python flows/build_city.py --city london --dask tcp://scheduler:8786   # a Dask cluster

Runs offline with no Prefect server configured: ONE temporary local server serves the flow
and, with ``--dask local:N``, every Dask worker (they inherit its PREFECT_API_URL). An
external Dask cluster needs a Prefect server that its workers reach: ``prefect server
start``, then the same ``PREFECT_API_URL`` exported here and on every worker (checked before
the flow starts). Route enumeration runs as parallel shards through the flow's task runner;
the fetch and shard tasks retry with exponential backoff. The flow publishes a markdown
artifact (``build-<city>``) and a table artifact of route counts (``build-<city>-routes``);
bsdpipe's log lines appear in the task run logs.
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
from prefect.artifacts import create_markdown_artifact, create_table_artifact  # noqa: E402
from prefect.tasks import exponential_backoff  # noqa: E402
from prefect.task_runners import ThreadPoolTaskRunner  # noqa: E402

from bsdpipe import build, summaries  # noqa: E402
from bsdpipe.core.config import Config, preset  # noqa: E402
from bsdpipe.core.errors import BsdpipeError  # noqa: E402

RETRY = {"retries": 3, "retry_delay_seconds": exponential_backoff(backoff_factor=5),
         "retry_jitter_factor": 0.5}


@task(**RETRY)
def fetch(city: str, osm_path: str | None, refresh: bool = False) -> Path:
    return build.resolve_extract(city, osm_path, refresh=refresh)


@task
def plan(warehouse: str, city: str, osm_path: Path, config: dict, bbox, force: bool):
    return build.plan_build(warehouse, city, osm_path, Config.from_dict(config),
                            tuple(bbox) if bbox else None, force)


@task
def start(p):
    build.start(p)
    return p


@task
def ingest(p):
    return build.step_map(p)


@task
def graph(p, _map_done):
    return build.step_graph(p)


@task
def shard_count(p, _graph_done) -> int:
    return build.route_shard_count(p)


@task(**RETRY)
def route_shard(p, index: int, n_shards: int):
    return build.step_route_shard(p, index, n_shards)


@task
def finalize_routes(p, shards):
    return build.step_routes_finalize(p, shards)


@task
def timing(p, name: str, t0: float, _after=None) -> None:
    build.record_timing(p, name, time.time() - t0)


@task
def publish(p, _routes_done, keep: int):
    return build.summary(build.step_publish(p, keep), skipped=False)


@task
def report(summary: dict) -> dict:
    key = "build-" + str(summary["city"]).replace("_", "-")
    create_markdown_artifact(markdown=summaries.build_markdown(summary), key=key,
                             description=f"bsdpipe build of {summary['city']}")
    create_table_artifact(table=summaries.build_table(summary), key=f"{key}-routes",
                          description=f"routes per length, {summary['city']} {summary['version']}")
    return summary


@flow(name="build_city", task_runner=ThreadPoolTaskRunner(max_workers=2))
def build_city(city: str, osm_path: str | None = None, config: dict | None = None,
               preset_name: str = "paper", bbox: list[float] | None = None,
               warehouse: str = "warehouse", keep: int = 3, force: bool = False,
               refresh: bool = False) -> dict:
    t0 = time.time()
    cfg = preset(preset_name) if config is None else Config.from_dict(config)
    src = fetch(city, osm_path, refresh)
    p = plan(warehouse, city, src, cfg.to_dict(), bbox, force)
    if p.skip:
        return report(build.summary(p.published, skipped=True))
    p = start(p)
    g = graph(p, ingest(p))
    if p.version.has_stage("routes"):
        done = p.version.stage_path("routes")
    else:
        t_routes = time.time()
        n = shard_count(p, g)
        futures = [route_shard.submit(p, i, n) for i in range(n)]
        done = finalize_routes(p, [f.result() for f in futures])
        timing(p, "routes", t_routes, done)
    timing(p, "total", t0, done)
    return report(publish(p, done, keep))


def runner_for(dask: str | None):
    """``None``: threads; ``local:N``: a local N-worker Dask cluster; else a scheduler address."""
    if not dask:
        return None
    from prefect_dask import DaskTaskRunner

    if dask.startswith("local"):
        n = int(dask.split(":")[1]) if ":" in dask else 2
        return DaskTaskRunner(cluster_kwargs={"n_workers": n, "threads_per_worker": 1,
                                              "dashboard_address": None})
    return DaskTaskRunner(address=dask)


def config_for(preset_name: str, config_file: str | None) -> dict:
    """The preset, with a TOML file's sections merged over it (as `bsdpipe build --config`)."""
    from bsdpipe.cli._common import config_from_args

    ns = argparse.Namespace(preset=preset_name, config=Path(config_file) if config_file else None)
    return config_from_args(ns).to_dict()


def run(a: argparse.Namespace) -> dict:
    from bsdpipe.cli._common import parse_bbox

    bbox = parse_bbox(a.bbox)
    cfg = config_for(a.preset, a.config)
    fl = build_city
    with _prefect_env.shared_api() as url:
        if a.dask and not a.dask.startswith("local"):
            problems = _prefect_env.check_dask_workers(a.dask, url)
            if problems:
                raise SystemExit("build_city: " + "; ".join(problems))
        r = runner_for(a.dask)
        if r is not None:
            fl = build_city.with_options(task_runner=r)
        return fl(city=a.city, osm_path=a.osm, config=cfg, bbox=list(bbox) if bbox else None,
                  warehouse=a.warehouse, keep=a.keep, force=a.force, refresh=a.refresh)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--osm")
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--config", help="TOML file of config sections overriding the preset")
    ap.add_argument("--bbox", help="W,S,E,N; a negative west edge needs --bbox=W,S,E,N")
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--keep", type=int, default=3)
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--refresh", action="store_true",
                    help="ask the server for a newer extract even within the registry's max_age")
    ap.add_argument("--dask", help="Dask scheduler address, or local:N for a local cluster")
    a = ap.parse_args(argv)
    try:
        out = run(a)
    except BsdpipeError as e:  # bad input: one line, not the flow engine's traceback
        print(f"build_city: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
