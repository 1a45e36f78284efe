"""Prefect settings every bsdpipe flow applies before Prefect is imported, and one Prefect API
for the whole run (the flow's process and every Dask worker).

Environment defaults (an explicit value in the environment wins):

    PREFECT_SERVER_ANALYTICS_ENABLED=false                 no telemetry (offline machines)
    PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=90    a loaded machine needs > 20 s
    PREFECT_LOGGING_EXTRA_LOGGERS=bsdpipe                  bsdpipe's log lines reach the
                                                           flow and task run logs
    BSDPIPE_LOG_LEVEL=INFO                                 ... at INFO, in Dask workers too
    PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW=ignore        library calls outside a flow run
                                                           log locally, without a warning

``shared_api()``: with no Prefect API configured, start ONE temporary Prefect server and
export ``PREFECT_API_URL`` for this process and the processes it starts (a local Dask
cluster's workers inherit it, so their task runs are recorded on the same server instead of
each worker starting a server of its own). With an API configured it exports that one.
``check_dask_workers(address)``: the workers of an external Dask cluster must have the same
``PREFECT_API_URL`` (they do not inherit it): list the ones that do not.
``use_prefect_cron()``: registry schedules are checked by Prefect's own cron parser.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "90",
    "BSDPIPE_LOG_LEVEL": "INFO",
    "PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW": "ignore",
}


def configure() -> None:
    for k, v in DEFAULTS.items():
        os.environ.setdefault(k, v)
    extra = [x for x in os.environ.get("PREFECT_LOGGING_EXTRA_LOGGERS", "").split(",") if x]
    if "bsdpipe" not in extra:
        os.environ["PREFECT_LOGGING_EXTRA_LOGGERS"] = ",".join([*extra, "bsdpipe"])
    import logging

    logging.getLogger("bsdpipe").setLevel(os.environ["BSDPIPE_LOG_LEVEL"].upper())


configure()


def current_api_url() -> str | None:
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value() or None


@contextlib.contextmanager
def shared_api() -> Iterator[str]:
    """Yield the API URL every process of this run uses (see the module docstring)."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    url = current_api_url()
    old = os.environ.get("PREFECT_API_URL")
    server = None
    if url is None:
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()
        server.start()
        url = server.api_url
    os.environ["PREFECT_API_URL"] = url
    try:
        with temporary_settings(updates={PREFECT_API_URL: url}):
            yield url
    finally:
        if old is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = old
        if server is not None:  # send what is queued for the API before it goes
            from prefect.events.worker import EventsWorker
            from prefect.logging.handlers import APILogWorker

            APILogWorker.drain_all(timeout=15)
            EventsWorker.drain_all(timeout=15)
            server.stop()


def check_dask_workers(address: str, api_url: str | None, timeout: float = 20) -> list[str]:
    """Problems with an external Dask cluster's Prefect settings (empty list: all good)."""
    from distributed import Client

    if not api_url:
        return ["no PREFECT_API_URL here: the workers of an external Dask cluster cannot "
                "reach a temporary server; run `prefect server start` and export "
                "PREFECT_API_URL=http://HOST:4200/api here and on every worker"]
    with Client(address, timeout=timeout) as c:
        seen = c.run(lambda: os.environ.get("PREFECT_API_URL"))
    return [f"worker {w}: PREFECT_API_URL={u!r}, this flow uses {api_url!r}; export the same "
            "URL on the worker" for w, u in sorted(seen.items()) if u != api_url]


def prefect_cron(expr: str) -> None:
    """Prefect's own cron check (the one its CronSchedule applies): ValueError if invalid."""
    from prefect.client.schemas.schedules import CronSchedule
    from pydantic import ValidationError

    try:
        CronSchedule(cron=expr)
    except ValidationError as e:
        raise ValueError(e.errors()[0]["msg"]) from None


def use_prefect_cron() -> None:
    from bsdpipe.ingest.registry import set_cron_parser

    set_cron_parser(prefect_cron)
