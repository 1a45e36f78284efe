"""Prefect flow: bring one city's published version up to date from a replication server.

    python flows/update_city.py --city london --server https://planet.openstreetmap.org/replication/minute/
    python flows/update_city.py --city london            # the registry's source.replication

Thin: one task fetches the server's diffs since the sequence the published version records
(``--sequence N`` overrides it; the registry's ``source.replication_sequence`` is used only
when nothing is recorded, i.e. for the first update),
applies them to its extract and rebuilds only what they touch (``bsdpipe.update.update_city``,
what `bsdpipe cities update` runs); it retries with exponential backoff (the server may be
unreachable for a while). Nothing newer on the server: no new version, the run says so.
A markdown artifact (``update-<city>``) records the change set. The scheduled deployments
(flows/deployments.py) run this flow for every registry city with ``source.replication``.
Runs offline with one temporary local Prefect server when none is configured.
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
from prefect.artifacts import create_markdown_artifact  # noqa: E402
from prefect.tasks import exponential_backoff  # noqa: E402

from bsdpipe import update  # noqa: E402
from bsdpipe.core.errors import BsdpipeError, InputError  # noqa: E402
from bsdpipe.core.logfilter import one_line_input_errors  # noqa: E402
from bsdpipe.ingest.registry import load_registry  # noqa: E402

RETRY = {"retries": 3, "retry_delay_seconds": exponential_backoff(backoff_factor=5),
         "retry_jitter_factor": 0.5}


def server_for(city: str, server: str | None, registry: str | None = None
               ) -> tuple[str, int | None]:
    """The replication server and the first-update sequence: ``server``, else the
    registry's ``source.replication`` and ``source.replication_sequence``."""
    if server:
        return server, None
    reg = load_registry(registry)
    if city not in reg.names():
        raise InputError(f"city {city!r}: not in the registry; pass --server URL.")
    src = reg.get(city).source
    if not src.replication:
        raise InputError(f"city {city!r}: its registry source has no replication server; add "
                         "source.replication = \"URL\" to cities.toml or pass --server URL.")
    return src.replication, src.replication_sequence


@task(**RETRY)
def apply_diffs(warehouse: str, city: str, server: str, sequence: int | None,
                first_sequence: int | None, keep: int, workers: int) -> dict:
    return update.update_city(warehouse, city, server=server, sequence=sequence,
                              first_sequence=first_sequence, keep=keep, workers=workers)


def _markdown(out: dict) -> str:
    cs = out.get("change_set") or {}
    rep = cs.get("replication") or {}
    lines = [f"# {out.get('city')}: replication update", "",
             f"- version: {out.get('version')} ({'unchanged' if out.get('skipped') else 'new'})",
             f"- server: {rep.get('server')}", f"- sequence: {rep.get('sequence')}"]
    if not out.get("skipped"):
        lines += [f"- changed nodes: {cs.get('changed_nodes')}",
                  f"- wall: {cs.get('wall_seconds')} s"]
    lines += ["", "Map data (c) OpenStreetMap contributors, ODbL 1.0"]
    return "\n".join(lines)


@task
def report(out: dict) -> dict:
    create_markdown_artifact(markdown=_markdown(out),
                             key="update-" + str(out.get("city")).replace("_", "-"),
                             description=f"bsdpipe replication update of {out.get('city')}")
    return out


@flow(name="update_city")
def update_city(city: str, server: str, sequence: int | None = None,
                first_sequence: int | None = None, warehouse: str = "warehouse", keep: int = 3,
                workers: int = 1) -> dict:
    """``sequence``: start after it (overrides what the version records); ``first_sequence``:
    start after it only when the version records none (the first update)."""
    return report(apply_diffs(warehouse, city, server, sequence, first_sequence, keep, workers))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--city", required=True)
    ap.add_argument("--server", help="replication server URL (default: the registry's "
                    "source.replication)")
    ap.add_argument("--sequence", type=int, help="the server's sequence the extract is at "
                    "(first update, when its header records none)")
    ap.add_argument("--registry", help="registry file (default: $BSDPIPE_CITIES or the shipped one)")
    ap.add_argument("--warehouse", default=os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))
    ap.add_argument("--keep", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args(argv)
    one_line_input_errors("prefect.task_runs", "prefect.flow_runs")
    try:
        server, first = server_for(a.city, a.server, a.registry)
        with _prefect_env.shared_api():
            out = update_city(city=a.city, server=server, sequence=a.sequence,
                              first_sequence=first, warehouse=a.warehouse, keep=a.keep,
                              workers=a.workers)
    except BsdpipeError as e:
        print(f"update_city: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
