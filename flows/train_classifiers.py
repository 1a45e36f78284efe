"""Prefect flow: train DETECT_JUNC / DETECT_BGAP on some cities, test on a held-out one, then
classify the held-out city's panoramas into estimates. Thin: each task calls one bsdpipe
function.

    python flows/train_classifiers.py --train munich,monaco,nyc --test london \\
        --set render-default --arch small --arch alexnet

Each architecture gives ``models/<arch>-<set>/`` (weights + metrics.json) in the test city's
version and ``estimates/<arch>-<set>.parquet``. Runs offline with no Prefect server.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _prefect_env  # noqa: E402,F401,I001  (settings before Prefect is imported)

from prefect import flow, task  # noqa: E402

from bsdpipe.core.errors import BsdpipeError, InputError  # noqa: E402
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402
from bsdpipe.core.vision_config import TrainConfig, from_dict  # noqa: E402
from bsdpipe.store.warehouse import Warehouse  # noqa: E402
from bsdpipe.vision.classify import classify_city, train_classifiers  # noqa: E402


@task
def train(warehouse: str, train_cities: list[str], test_city: str, set_name: str | None,
          config: dict, name: str | None) -> dict:
    cfg = from_dict(TrainConfig, config, "train")
    return train_classifiers(warehouse, train_cities, test_city, set_name=set_name, cfg=cfg,
                             name=name)


@task
def classify(warehouse: str, city: str, model: str, set_name: str | None) -> dict:
    return classify_city(warehouse, city, model, set_name=set_name)


@flow(name="train_classifiers")
def train_classifiers_flow(train_cities: list[str], test_city: str, set_name: str | None = None,
                           archs: list[str] | None = None, config: dict | None = None,
                           warehouse: str = "warehouse") -> dict:
    out = {}
    for arch in archs or ["small"]:
        res = train(warehouse, train_cities, test_city, set_name, {**(config or {}), "arch": arch},
                    None)
        est = classify(warehouse, test_city, res["name"], set_name)
        out[res["name"]] = {"metrics": {t: res["metrics"][t]["test_balanced"] for t in ("junc", "bgap")},
                            "model": res["path"], "estimates": est["path"],
                            "bit_accuracy": est["bit_accuracy"]}
    return out


def check_inputs(warehouse: str, train_cities: list[str], test_city: str, config: dict) -> None:
    """What can be checked before the flow starts: every city has a published version and the
    training options are valid."""
    if not train_cities:
        raise InputError("--train: name at least one training city (comma-separated).")
    wh = Warehouse(warehouse)
    for c in [*train_cities, test_city]:
        wh.current(c)
    from_dict(TrainConfig, config, "train")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train", required=True, help="comma-separated training cities")
    ap.add_argument("--test", required=True, help="held-out test city")
    ap.add_argument("--set", help="panorama set, e.g. render-default")
    ap.add_argument("--arch", action="append", choices=["small", "alexnet"])
    ap.add_argument("--epochs", type=int)
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    config = {"epochs": a.epochs} if a.epochs is not None else {}
    train_cities = [c for c in a.train.split(",") if c]
    try:
        check_inputs(a.warehouse, train_cities, a.test, config)
        out = train_classifiers_flow(train_cities=train_cities, test_city=a.test,
                                     set_name=a.set, archs=a.arch, config=config,
                                     warehouse=a.warehouse)
    except BsdpipeError as e:  # bad input: one line, not the flow engine's traceback
        print(f"train_classifiers: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
