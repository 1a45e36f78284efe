"""Prefect deployments: one scheduled job per registry city: a rebuild (flows/build_city.py),
or, for a city whose source names a replication server, an update from the server's diffs
(flows/update_city.py).

    python flows/deployments.py list                      # what would be served (no server)
    python flows/deployments.py serve                     # every registry city, its own cron
    python flows/deployments.py serve --city london --dask tcp://scheduler:8786

Schedules come from the registry (``schedule``, cron in UTC; weekly by default). A rebuild
runs only when the extract (sha256) or the config changed: otherwise the build is skipped and
the published version stays. An update applies the diffs after the sequence the published
version records (``source.replication_sequence`` for the first one) and publishes nothing when
the server has nothing newer. Each city's deployment allows one run at a time.

Scheduled runs need a Prefect server (an ephemeral one cannot schedule)::

    prefect server start                                   # terminal 1 (healthy after ~12 s)
    export PREFECT_API_URL=http://127.0.0.1:4200/api       # terminal 2
    python flows/deployments.py serve
    prefect deployment run 'build_city/rebuild-london'     # a run now, outside the schedule
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _prefect_env  # noqa: E402,I001  (settings before Prefect is imported)

from build_city import build_city, runner_for  # noqa: E402
from update_city import update_city  # noqa: E402

from bsdpipe.ingest.registry import Registry, load_registry

log = logging.getLogger("bsdpipe.deployments")


def deployment_specs(registry: Registry, cities: list[str] | None = None,
                     warehouse: str | Path = "warehouse") -> list[dict[str, Any]]:
    """Name, flow, cron and flow parameters of each city's deployment (plain data, testable)."""
    names = cities or registry.names()
    wh = str(Path(warehouse).resolve())
    out = []
    for name in names:
        e = registry.get(name)
        if e.source.replication:
            out.append({
                "name": f"update-{e.name}", "flow": "update_city",
                "cron": e.schedule, "timezone": "UTC",
                "parameters": {"city": e.name, "server": e.source.replication,
                               "first_sequence": e.source.replication_sequence, "warehouse": wh,
                               "keep": e.keep},
                "tags": ["bsdpipe", "update", e.name],
                "description": f"Apply {e.name}'s ({e.title}) replication diffs from "
                               f"{e.source.replication} to its published version.",
            })
            continue
        out.append({
            "flow": "build_city",
            "name": f"rebuild-{e.name}",
            "cron": e.schedule,
            "timezone": "UTC",
            "parameters": {"city": e.name, "config": e.config().to_dict(), "bbox": list(e.bbox),
                           "warehouse": wh, "keep": e.keep},
            "tags": ["bsdpipe", "rebuild", e.name],
            "description": f"Rebuild {e.name} ({e.title}) when its OSM extract or config changed; "
                           f"source: {e.source.describe()}.",
        })
    return out


def deployments(registry: Registry, cities: list[str] | None = None,
                warehouse: str | Path = "warehouse", dask: str | None = None) -> list:
    from prefect.schedules import Cron

    flows = {"build_city": build_city, "update_city": update_city}
    runner = runner_for(dask)
    if runner is not None:
        flows["build_city"] = build_city.with_options(task_runner=runner)
    return [
        flows[s["flow"]].to_deployment(name=s["name"],
                                       schedules=[Cron(s["cron"], timezone=s["timezone"])],
                                       parameters=s["parameters"], tags=s["tags"],
                                       description=s["description"], concurrency_limit=1)
        for s in deployment_specs(registry, cities, warehouse)
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("list", "serve"))
    ap.add_argument("--city", action="append", help="only this registry city (repeatable)")
    ap.add_argument("--registry", help="registry file (default: $BSDPIPE_CITIES or the shipped one)")
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--dask", help="run the route pass tasks on a Dask cluster: a scheduler address "
                    "(tcp://host:8786) or local:N")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    _prefect_env.use_prefect_cron()  # schedules are checked by Prefect's own cron parser
    reg = load_registry(a.registry)
    if a.action == "list":
        specs = deployment_specs(reg, a.city, a.warehouse)
        if a.json:
            print(json.dumps(specs, indent=2))
        else:
            for s in specs:
                what = (f"bbox {s['parameters']['bbox']}" if s["flow"] == "build_city"
                        else f"server {s['parameters']['server']}")
                print(f"{s['flow']}/{s['name']:<16} cron '{s['cron']}' {s['timezone']}  "
                      f"{what}  keep {s['parameters']['keep']}")
        return 0
    if not os.environ.get("PREFECT_API_URL"):
        log.warning("PREFECT_API_URL is not set: an ephemeral Prefect server cannot run schedules. "
                    "Start `prefect server start` and export "
                    "PREFECT_API_URL=http://127.0.0.1:4200/api first.")
    from prefect import serve

    serve(*deployments(reg, a.city, a.warehouse, a.dask))
    return 0


if __name__ == "__main__":
    sys.exit(main())
