"""Prefect flow: evaluate the localiser on a city's test routes. Thin: every task calls one
bsdpipe function (``bsdpipe.evaluate``, ``bsdpipe.evaluate.split``); the logic lives in the
library.

    python flows/evaluate.py --city london                      # 150 routes, q = 0.75
    python flows/evaluate.py --city london --q-sweep --criterion untied
    python flows/evaluate.py --city london --estimates cnn-v1 --test-routes routes.parquet
    python flows/evaluate.py --city london --dask local:3       # one method per Dask worker

Each method runs as its own task (on the flow's task runner: threads, or Dask workers), and
the parts are merged into one run identical to ``bsdpipe evaluate``. The flow publishes the
report as a markdown artifact (``eval-<city>``) and the % localised per method as a table
artifact (``eval-<city>-table``). Runs offline with no Prefect server configured (one
temporary local server, shared with local Dask workers).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _prefect_env  # noqa: E402,I001  (settings before Prefect is imported)

from prefect import flow, task  # noqa: E402
from prefect.artifacts import create_markdown_artifact, create_table_artifact  # noqa: E402
from prefect.cache_policies import NO_CACHE  # noqa: E402
from prefect.task_runners import ThreadPoolTaskRunner  # noqa: E402

from bsdpipe import evaluate, summaries  # noqa: E402
from bsdpipe.core.config import Config  # noqa: E402
from bsdpipe.core.errors import BsdpipeError, InputError  # noqa: E402
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402
from bsdpipe.evaluate.inputs import estimates_path  # noqa: E402
from bsdpipe.evaluate import split as evaluate_split  # noqa: E402
from bsdpipe.store.warehouse import Warehouse  # noqa: E402


@task(cache_policy=NO_CACHE)
def open_version(warehouse: str, city: str):
    return Warehouse(warehouse).current(city)


@task(cache_policy=NO_CACHE)
def prepare(version, cfg: dict, test_routes: str | None, estimates: str | None, sweep: bool):
    return evaluate.prepare(version, Config.from_dict({"localise": cfg}).localise,
                            test_routes, estimates, sweep)


@task(cache_policy=NO_CACHE, task_run_name="run-{method}")
def run_method(part, method: str):
    return evaluate.run_inputs(part, show_progress=False)


@task(cache_policy=NO_CACHE)
def merge(inputs, parts):
    return evaluate_split.merge_results(inputs, parts)


@task(cache_policy=NO_CACHE)
def write(inputs, result, run_name: str | None, figures: bool) -> dict:
    return evaluate.write_run(inputs, result, run_name, figures)


@task(cache_policy=NO_CACHE)
def report(summary: dict) -> dict:
    key = "eval-" + str(summary.get("city")).replace("_", "-")
    create_markdown_artifact(markdown=summaries.evaluation_markdown(summary), key=key,
                             description=f"evaluation {summary.get('run')}")
    create_table_artifact(table=summaries.evaluation_table(summary), key=f"{key}-table",
                          description=f"% localised within L, criterion {summary.get('criterion')}")
    return summary


@flow(name="evaluate-localisation", task_runner=ThreadPoolTaskRunner(max_workers=2))
def evaluate_flow(city: str, warehouse: str = "warehouse", cfg: dict | None = None,
                  test_routes: str | None = None, estimates: str | None = None,
                  sweep: bool = False, run_name: str | None = None, figures: bool = True) -> dict:
    version = open_version(warehouse, city)
    inputs = prepare(version, cfg or {}, test_routes, estimates, sweep)
    parts = [run_method.submit(part, part.cfg.methods[0])
             for part in evaluate_split.split_methods(inputs)]
    result = merge(inputs, [p.result() for p in parts])
    return report(write(inputs, result, run_name, figures))


def check_inputs(warehouse: str, city: str, cfg: dict, test_routes: str | None,
                 estimates: str | None) -> None:
    """What can be checked before the flow starts: the city's published version and its
    stages, the localise options, the test-routes file and the estimates table."""
    version = Warehouse(warehouse).current(city)
    version.require("graph", "routes")
    Config.from_dict({"localise": cfg})
    if test_routes is not None and not Path(test_routes).is_file():
        raise InputError(f"--test-routes {test_routes}: no such file; pass a Parquet file of "
                         "test routes, or leave it out to draw them.")
    if estimates is not None:
        estimates_path(version, estimates)


def main(argv: list[str] | None = None) -> int:
    from build_city import runner_for

    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--config", help="TOML file whose [localise] section sets the evaluation")
    ap.add_argument("--routes", type=int)
    ap.add_argument("--test-routes")
    ap.add_argument("--q", type=float)
    ap.add_argument("--q-sweep", action="store_true")
    ap.add_argument("--estimates")
    ap.add_argument("--methods")
    ap.add_argument("--criterion")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--engine", choices=("numpy", "duckdb"))
    ap.add_argument("--run")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--dask", help="Dask scheduler address, or local:N for a local cluster")
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    cfg: dict = {}
    if a.config:
        import tomllib

        cfg.update(tomllib.loads(Path(a.config).read_text()).get("localise", {}))
    cfg.update({k: v for k, v in (("n_routes", a.routes), ("q", a.q), ("criterion", a.criterion),
                                  ("seed", a.seed), ("engine", a.engine)) if v is not None})
    if a.methods:
        cfg["methods"] = [m for m in a.methods.split(",") if m]
    try:
        check_inputs(a.warehouse, a.city, cfg, a.test_routes, a.estimates)
        fl = evaluate_flow
        with _prefect_env.shared_api():
            r = runner_for(a.dask)
            if r is not None:
                fl = evaluate_flow.with_options(task_runner=r)
            summary = fl(a.city, a.warehouse, cfg, a.test_routes, a.estimates, a.q_sweep, a.run,
                         not a.no_figures)
    except BsdpipeError as e:  # bad input: one line, not the flow engine's traceback
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: summary[k] for k in ("run", "path", "seconds", "criterion")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
