"""Prefect flow: evaluate the localiser on a city's test routes. Thin: every task calls one
bsdpipe function (``bsdpipe.evaluate``); the logic lives in the library.

    python flows/evaluate.py --city london                      # 150 routes, q = 0.75
    python flows/evaluate.py --city london --q-sweep --criterion untied
    python flows/evaluate.py --city london --estimates cnn-v1 --test-routes routes.parquet

Runs offline with no Prefect server configured (Prefect starts a temporary local one).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

from prefect import flow, task  # noqa: E402
from prefect.cache_policies import NO_CACHE  # noqa: E402

from bsdpipe import evaluate  # noqa: E402
from bsdpipe.core.config import Config  # noqa: E402
from bsdpipe.core.errors import BsdpipeError, InputError  # noqa: E402
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402
from bsdpipe.evaluate.inputs import estimates_path  # noqa: E402
from bsdpipe.store.warehouse import Warehouse  # noqa: E402


@task(cache_policy=NO_CACHE)
def open_version(warehouse: str, city: str):
    return Warehouse(warehouse).current(city)


@task(cache_policy=NO_CACHE)
def prepare(version, cfg: dict, test_routes: str | None, estimates: str | None, sweep: bool):
    return evaluate.prepare(version, Config.from_dict({"localise": cfg}).localise,
                            test_routes, estimates, sweep)


@task(cache_policy=NO_CACHE)
def run(inputs):
    return evaluate.run_inputs(inputs)


@task(cache_policy=NO_CACHE)
def write(inputs, result, run_name: str | None, figures: bool) -> dict:
    return evaluate.write_run(inputs, result, run_name, figures)


@flow(name="evaluate-localisation")
def evaluate_flow(city: str, warehouse: str = "warehouse", cfg: dict | None = None,
                  test_routes: str | None = None, estimates: str | None = None,
                  sweep: bool = False, run_name: str | None = None, figures: bool = True) -> dict:
    version = open_version(warehouse, city)
    inputs = prepare(version, cfg or {}, test_routes, estimates, sweep)
    result = run(inputs)
    return write(inputs, result, run_name, figures)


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
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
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
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    cfg = {k: v for k, v in (("n_routes", a.routes), ("q", a.q), ("criterion", a.criterion),
                             ("seed", a.seed), ("engine", a.engine)) if v is not None}
    if a.methods:
        cfg["methods"] = [m for m in a.methods.split(",") if m]
    try:
        check_inputs(a.warehouse, a.city, cfg, a.test_routes, a.estimates)
        summary = evaluate_flow(a.city, a.warehouse, cfg, a.test_routes, a.estimates, a.q_sweep,
                                a.run, not a.no_figures)
    except BsdpipeError as e:  # bad input: one line, not the flow engine's traceback
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: summary[k] for k in ("run", "path", "seconds", "criterion")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
