"""Prefect flow: build one city's warehouse. Thin: every task calls one bsdpipe function.

    python flows/build_city.py --city london [--osm FILE] [--preset paper-service] [--config F]
    python flows/build_city.py --city london --dask local:2                # local 2-worker cluster
    python flows/build_city.py --city london --dask tcp://scheduler:8786   # a Dask cluster

Runs offline with no Prefect server configured: ONE temporary local server serves the flow
and, with ``--dask local:N``, every Dask worker (they inherit its PREFECT_API_URL). An
external Dask cluster needs a Prefect server that its workers reach: ``prefect server
start``, then the same ``PREFECT_API_URL`` exported here and on every worker (checked before
the flow starts). The route stage runs as parallel tasks through the flow's task runner: one
per pass of ``bsdpipe.stages.passtasks`` (no scratch rows); the fetch and pass tasks retry with
exponential backoff. The flow publishes a markdown
artifact (``build-<city>``) and a table artifact of route counts (``build-<city>-routes``);
bsdpipe's log lines appear in the task run logs.

The city's extract, bbox and config are its build identity, resolved by
``bsdpipe.build.resolve_identity`` exactly as ``bsdpipe build`` resolves them (the registry
entry, else what the city was last built with); an option that differs from it is refused
unless ``--new-identity``. Bad input is reported in one line (exit 2) before the flow starts.
"""

from __future__ import annotations

import argparse
import contextlib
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
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402

RETRY = {"retries": 3, "retry_delay_seconds": exponential_backoff(backoff_factor=5),
         "retry_jitter_factor": 0.5}


@task(**RETRY)
def fetch(city: str, osm_path: str | None, refresh: bool = False) -> Path:
    return build.resolve_extract(city, osm_path, refresh=refresh)


@task
def plan(warehouse: str, city: str, osm_path: Path, config: dict, bbox, force: bool,
         identity: dict | None = None):
    return build.plan_build(warehouse, city, osm_path, Config.from_dict(config),
                            tuple(bbox) if bbox else None, force, identity)


@task
def start(p):
    build.start(p)
    return p


@task
def ingest(p):
    try:
        return build.step_map(p)
    except BsdpipeError:  # bad input (corrupt extract, bbox outside it): no empty build left
        build.drop_empty_build(p)
        raise


@task
def graph(p, _map_done):
    return build.step_graph(p)


@task
def pass_order(p, _graph_done) -> list[int]:
    return build.route_pass_order(p, workers=min(2, os.cpu_count() or 1))


@task
def warm_worker() -> dict:
    return build.warm_route_worker()


@task
def warm_graph(p, _graph_done) -> dict:
    return build.warm_route_graph(p)


#: warm-up tasks a flow submits before its map / graph stage: one per worker of a 2-worker
#: cluster. Prefect's DaskTaskRunner starts a local cluster at the first submit; submitting
#: these first lets the workers start and import the pass builder while the flow's own
#: process builds the graph and counts the routes, instead of after.
WARM_TASKS = 2


def warm_workers() -> list:
    return [warm_worker.submit() for _ in range(WARM_TASKS)]


def warm_graphs(p, g) -> list:
    """One task per worker that loads the graph and the search kernel
    (``build.warm_route_graph``), submitted once the graph is written: they run while the
    flow's own process counts the routes, so each worker's first pass starts searching at once
    (a pass task loads the graph itself where these did not run)."""
    return [warm_graph.submit(p, g) for _ in range(WARM_TASKS)]


def run_passes(p, g, warm: list) -> tuple:
    """The route passes of a flow run: the graph warm-up tasks, the plan (counted in the
    flow's process), one task per pass submitted the costliest first
    (``passtasks.pass_order``: longest processing time first, so the workers finish close
    together), then the finalize task. Returns the finalize result and the epoch seconds at
    which the count ended and the last pass was submitted."""
    warm = warm + warm_graphs(p, g)
    order = pass_order(p, g)
    t_count = time.time()
    futures = [route_pass.submit(p, i) for i in order]
    t_submit = time.time()
    for w in warm:
        w.result()
    return finalize_passes(p, [f.result() for f in futures]), t_count, t_submit


#: threads each route pass task searches, sorts and writes with (the search kernel, the sort
#: and the Parquet writer release the GIL). Two: a pass running while the other worker of a
#: 2-worker cluster is idle (the last pass, the gap while the next task is dispatched) uses
#: both cores; while both run, each pass's second thread waits (``bsdpipe.stages.coreshare``:
#: it works only while fewer passes run on the machine than it has cores), so two threads,
#: not four, share the two cores.
PASS_THREADS = 2


@task(**RETRY)
def route_pass(p, index: int):
    return build.step_route_pass(p, index, workers=PASS_THREADS)


@task
def finalize_passes(p, passes):
    return build.step_routes_finalize_passes(p, passes)


@task
def timing(p, name: str, t0: float, _after=None, t1: float | None = None) -> None:
    """Record ``name``: the seconds from ``t0`` to ``t1`` (default: now)."""
    build.record_timing(p, name, (t1 if t1 is not None else time.time()) - t0)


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
               preset_name: str | None = None, bbox: list[float] | None = None,
               warehouse: str = "warehouse", keep: int = 3, force: bool = False,
               refresh: bool = False, new_identity: bool = False) -> dict:
    t0 = time.time()
    ident = identity(warehouse, city, osm_path, config, preset_name, bbox, new_identity)
    src = fetch(city, str(ident.osm) if ident.osm else None, refresh)
    p = plan(warehouse, city, src, ident.cfg.to_dict(), ident.bbox, force, ident.record())
    if p.skip:
        return report(build.summary(p.published, skipped=True))
    p = start(p)
    warm = [] if p.version.has_stage("routes") else warm_workers()
    g = graph(p, ingest(p))
    if p.version.has_stage("routes"):
        done = p.version.stage_path("routes")
    else:
        t_routes = time.time()
        done, t_count, t_submit = run_passes(p, g, warm)
        timing(p, "routes", t_routes, done)
        timing(p, "routes_counted", t0, done, t_count)
        timing(p, "routes_submitted", t0, done, t_submit)
    timing(p, "total", t0, done)
    return report(publish(p, done, keep))


def identity(warehouse: str, city: str, osm_path: str | None, config: dict | None,
             preset_name: str | None, bbox, new_identity: bool) -> build.Identity:
    """The city's build identity from the flow's parameters (None: not given); nothing is
    downloaded here (``fetch`` locates the extract)."""
    return build.resolve_identity(
        warehouse, city, osm=osm_path, bbox=tuple(bbox) if bbox else None, preset=preset_name,
        cfg=Config.from_dict(config) if config is not None else None,
        new_identity=new_identity, locate=False)


def check_inputs(a: argparse.Namespace) -> list[float] | None:
    """Everything about the command line that can be checked before the flow starts (so that a
    bad city, file, bbox or option is one line, with no flow run and no build folder)."""
    from bsdpipe.cli._common import parse_bbox
    from bsdpipe.core.errors import InputError

    if a.keep < 1:
        raise InputError(f"--keep {a.keep}: keep at least 1 published version.")
    if a.preset is not None:
        preset(a.preset)
    bbox = parse_bbox(a.bbox)
    cfg = config_for(a.preset or "paper", a.config) if a.config else None
    ident = identity(a.warehouse, a.city, a.osm, cfg, a.preset, bbox, a.new_identity)
    if ident.origin != "registry":  # a path (checked) or, for a city without one, the error
        src = build.resolve_extract(a.city, ident.osm)
        if ident.bbox is not None:
            from bsdpipe.ingest.osm import header_bbox

            hdr = header_bbox(src)  # also reports an unreadable extract
            w, s, e, n = ident.bbox
            if hdr is not None and (e < hdr[0] or w > hdr[2] or n < hdr[1] or s > hdr[3]):
                raise InputError(f"bbox {ident.bbox} lies outside the header box {hdr} of "
                                 f"{src}; pass a bbox inside the extract.")
    return list(bbox) if bbox else None


def runner_for(dask: str | None):
    """``None``: threads; ``local:N``: a local N-worker Dask cluster (its workers started with
    ``dask_cluster.WORKER_MALLOC_ENV``, the cluster with ``dask_cluster.BATCH_DASK_CONFIG``);
    else a scheduler address."""
    if not dask:
        return None
    from prefect_dask import DaskTaskRunner

    if dask.startswith("local"):
        from dask_cluster import use_batch_dask_config, use_worker_malloc_env

        use_worker_malloc_env()  # the workers' malloc settings (see dask_cluster)
        use_batch_dask_config()  # no profiler, slower admin loops (see dask_cluster)
        n = int(dask.split(":")[1]) if ":" in dask else 2
        return DaskTaskRunner(cluster_kwargs={"n_workers": n, "threads_per_worker": 1,
                                              "dashboard_address": None})
    return DaskTaskRunner(address=dask)


@contextlib.contextmanager
def dask_runner(dask: str | None):
    """The task runner of a flow run for ``--dask`` (as :func:`runner_for`), except that a
    local cluster is started now, in the background (``dask_cluster.background_local_cluster``):
    its workers start and import while the flow makes the graph, instead of at the first
    route pass (Prefect's DaskTaskRunner starts its own cluster at the first submit). Closed
    on exit."""
    if not dask or not dask.startswith("local"):
        yield runner_for(dask)
        return
    from dask_cluster import background_local_cluster
    from prefect_dask import DaskTaskRunner

    n = int(dask.split(":")[1]) if ":" in dask else 2
    with background_local_cluster(n) as address:
        yield DaskTaskRunner(address=address)


def config_for(preset_name: str, config_file: str | None) -> dict:
    """The preset, with a TOML file's sections merged over it (as `bsdpipe build --config`)."""
    from bsdpipe.cli._common import config_from_args

    ns = argparse.Namespace(preset=preset_name, config=Path(config_file) if config_file else None)
    return config_from_args(ns).to_dict()


def run(a: argparse.Namespace, bbox: list[float] | None) -> dict:
    cfg = config_for(a.preset or "paper", a.config) if a.config else None
    fl = build_city
    with _prefect_env.shared_api() as url:
        if a.dask and not a.dask.startswith("local"):
            problems = _prefect_env.check_dask_workers(a.dask, url)
            if problems:
                raise SystemExit("build_city: " + "; ".join(problems))
        with dask_runner(a.dask) as r:
            if r is not None:
                fl = build_city.with_options(task_runner=r)
            return fl(city=a.city, osm_path=a.osm, config=cfg, preset_name=a.preset,
                      bbox=bbox, warehouse=a.warehouse, keep=a.keep, force=a.force,
                      refresh=a.refresh, new_identity=a.new_identity)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--osm")
    ap.add_argument("--preset", help="config preset (default: the city's registry entry or its "
                    "recorded one; paper for a first build)")
    ap.add_argument("--bbox", help="W,S,E,N (default: the city's registry or recorded bbox); a "
                    "negative west edge needs --bbox=W,S,E,N")
    ap.add_argument("--new-identity", action="store_true",
                    help="build a non-registry city with an --osm / --bbox / --preset other "
                    "than the one it was built with")
    ap.add_argument("--config", help="TOML file of config sections overriding the preset")
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--keep", type=int, default=3)
    ap.add_argument("--force", action="store_true")
    ap.add_argument("--refresh", action="store_true",
                    help="ask the server for a newer extract even within the registry's max_age")
    ap.add_argument("--dask", help="Dask scheduler address, or local:N for a local cluster")
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    try:
        bbox = check_inputs(a)
    except BsdpipeError as e:
        print(f"build_city: error: {e}", file=sys.stderr)
        return 2
    try:
        out = run(a, bbox)
    except BsdpipeError as e:  # failed inside the flow: one line here as well
        print(f"build_city: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
