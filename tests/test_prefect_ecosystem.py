"""Prefect done properly: one API for the flow and its Dask workers, bsdpipe's log lines and
the artifacts visible through the API, an evaluation split into a task per method, retries
with backoff on I/O and shard tasks, schedules checked by Prefect's cron parser, settings
applied inside the flows, external Dask workers checked for the API URL."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import pytest
from conftest import LONDON_SMALL_BBOX, REPO, extract

sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "flows"))
import _prefect_env  # noqa: E402,I001  (the flows' settings, before Prefect is imported)


@pytest.fixture
def api(prefect_api):
    """The session's Prefect test harness (conftest)."""
    return prefect_api


def _client():
    from prefect.client.orchestration import get_client

    return get_client(sync_client=True)


def _flow_run(c, flow_name: str, city: str, **params):
    """The one run of ``flow_name`` for ``city`` (and ``params``) on the session's API (other
    test modules run flows on the same API)."""
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    runs = [r for r in c.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(
        any_=[flow_name]))) if r.parameters.get("city") == city
        and all(r.parameters.get(k) == v for k, v in params.items())]
    assert len(runs) == 1, runs
    return runs[0]


def _artifact(c, key: str):
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    arts = c.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[key])))
    assert arts, f"no artifact {key!r}"
    return max(arts, key=lambda a: a.created)  # the newest: other tests share the API


def test_settings_applied_inside_the_flows():
    assert os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] == "false"
    assert int(os.environ["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"]) >= 60
    assert "bsdpipe" in os.environ["PREFECT_LOGGING_EXTRA_LOGGERS"].split(",")
    from flows.build_city import fetch, route_pass

    for t in (fetch, route_pass):  # retries with exponential backoff on I/O and pass tasks
        assert t.retries == 3 and list(t.retry_delay_seconds) == [5, 10, 20]
        assert t.retry_jitter_factor == 0.5


@pytest.mark.slow
def test_dask_build_reports_to_one_api_with_logs_and_artifacts(api, tmp_path, london_small):
    """`python flows/build_city.py --dask local:2` against one server: the pass task runs of
    both workers, bsdpipe's log lines and the artifacts are all on it."""
    from prefect.client.schemas.filters import (
        FlowRunFilter,
        FlowRunFilterId,
        LogFilter,
        LogFilterFlowRunId,
    )
    from scale_helpers import preplan_passes

    from bsdpipe.core.config import Config
    from bsdpipe.stages import routes
    from flows.build_city import config_for

    cfg = tmp_path / "routes.toml"
    cfg.write_text("[routes]\nmax_len = 40\n")
    # several passes planned beforehand (what the flow's config resolves to), so both workers
    # get pass tasks
    preplan_passes(tmp_path / "wh", "eco-dask", extract("london"),
                   Config.from_dict(config_for("paper", str(cfg))), LONDON_SMALL_BBOX, 5)
    env = {**os.environ, "PREFECT_API_URL": api}
    cmd = [sys.executable, str(REPO / "flows" / "build_city.py"), "--city", "eco-dask",
           "--osm", str(extract("london")),
           "--bbox=" + ",".join(str(x) for x in LONDON_SMALL_BBOX), "--config", str(cfg),
           "--warehouse", str(tmp_path / "wh"), "--dask", "local:2"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["version"] == "v0001" and out["routes_total"] == \
        routes.routes_info(london_small)["total"]
    # no process started a server of its own: every one used PREFECT_API_URL
    assert "Starting temporary server" not in r.stdout + r.stderr
    with _client() as c:
        fr = _flow_run(c, "build_city", "eco-dask")
        assert fr.state.is_completed()
        trs = c.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[fr.id])))
        tasks = [t for t in trs if t.name.startswith("route_pass")]
        from bsdpipe.store.warehouse import Warehouse

        n = routes.routes_info(Warehouse(tmp_path / "wh").current("eco-dask"))["n_passes"]
        assert len(tasks) == n >= 5 and all(t.state.is_completed() for t in tasks)
        logs = c.read_logs(log_filter=LogFilter(flow_run_id=LogFilterFlowRunId(any_=[fr.id])))
        names = {lg.name for lg in logs}
        # map and graph were built with the plan (their tasks log "done already" from build)
        for room in ("bsdpipe.build", "bsdpipe.stages.routes"):
            assert any(n.startswith(room) for n in names), (room, names)
        pass_logs = [lg for lg in logs if lg.name.startswith("bsdpipe.stages.routes")
                     and "routes pass " in lg.message]
        assert len(pass_logs) >= n  # logged inside the Dask workers, forwarded to the API
        md = _artifact(c, "build-eco-dask")
        assert md.type == "markdown" and "# eco-dask v0001" in md.data
        assert "OpenStreetMap contributors" in md.data
        tab = _artifact(c, "build-eco-dask-routes")
        rows = json.loads(tab.data) if isinstance(tab.data, str) else tab.data
        assert {row["length"]: row["routes"] for row in rows} == {
            int(k): v for k, v in out["routes_per_length"].items()}


def test_evaluation_runs_a_task_per_method_with_artifacts(api, london_small):
    import polars as pl
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    from bsdpipe.core.config import LocaliseConfig
    from bsdpipe.evaluate import evaluate_city
    from flows.evaluate import evaluate_flow

    cfg = {"n_routes": 5, "route_len": 12, "seed": 4}
    root = str(london_small.path.parent.parent)
    out = evaluate_flow("london-small", root, cfg, run_name="eco-flow", figures=False)
    lib = evaluate_city(london_small, LocaliseConfig(**cfg), run="eco-lib", figures=False,
                        show_progress=False)
    for f in ("localisation.parquet", "results.parquet"):
        a = pl.read_parquet(f"{out['path']}/{f}")
        b = pl.read_parquet(f"{lib['path']}/{f}")
        assert a.equals(b), f
    with _client() as c:
        fr = _flow_run(c, "evaluate-localisation", "london-small", run_name="eco-flow")
        names: list[str] = []
        for _ in range(60):  # task runs are recorded from events, a moment after the run
            trs = c.read_task_runs(flow_run_filter=FlowRunFilter(
                id=FlowRunFilterId(any_=[fr.id])))
            names = sorted(t.name for t in trs if t.name.startswith("run-"))
            if len(names) == 3:
                break
            time.sleep(0.5)
        assert names == ["run-bsd", "run-bsd+turns", "run-turns"]
        md = _artifact(c, "eval-london-small")
        assert md.type == "markdown" and "% correctly localised" in md.data
        tab = _artifact(c, "eval-london-small-table")
        rows = json.loads(tab.data) if isinstance(tab.data, str) else tab.data
        assert [r["method"] for r in rows] == ["turns", "bsd", "bsd+turns"]
        want = {r["method"]: r["criteria"][out["criterion"]]["within"]["10"]
                for r in lib["results"]}
        assert {r["method"]: r["within_10"] for r in rows} == want


def test_shared_api_is_inherited_by_child_processes(monkeypatch, api):
    """With no API configured, one temporary server (the session's, registered as Prefect's
    default temporary server); child processes (what a local Dask cluster starts) see its URL."""
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    import httpx
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: None}):
        with _prefect_env.shared_api() as url:
            assert os.environ["PREFECT_API_URL"] == url == PREFECT_API_URL.value()
            child = subprocess.run([sys.executable, "-c",
                                    "import os; print(os.environ['PREFECT_API_URL'])"],
                                   capture_output=True, text=True, check=True)
            assert child.stdout.strip() == url
            assert httpx.get(f"{url}/health", timeout=10).status_code == 200
        assert "PREFECT_API_URL" not in os.environ


def test_external_dask_workers_are_checked():
    from distributed import LocalCluster

    assert "prefect server start" in _prefect_env.check_dask_workers("tcp://x:1", None)[0]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cl:
        probs = _prefect_env.check_dask_workers(cl.scheduler_address, "http://127.0.0.1:1/api")
        assert len(probs) == 1 and "export the same URL on the worker" in probs[0]
        from distributed import Client

        with Client(cl.scheduler_address) as c:
            c.run(lambda: os.environ.__setitem__("PREFECT_API_URL", "http://127.0.0.1:1/api"))
        assert _prefect_env.check_dask_workers(cl.scheduler_address,
                                               "http://127.0.0.1:1/api") == []


def test_registry_schedules_use_prefects_cron_parser():
    from bsdpipe.ingest.registry import check_cron, parse_registry, set_cron_parser

    try:
        _prefect_env.use_prefect_cron()
        assert check_cron("0 3 * * SUN") is None and check_cron("@weekly") is None
        assert "Invalid cron string" in check_cron("61 3 * * *")
        reg = parse_registry({"cities": {"x": {"bbox": [-0.11, 51.51, -0.09, 51.52],
                                               "schedule": "0 3 * * SUN",
                                               "source": {"overpass": True}}}})
        assert reg.get("x").schedule == "0 3 * * SUN"
    finally:
        set_cron_parser(None)
    # the built-in check (no Prefect) accepts the same common forms
    assert check_cron("0 3 * * SUN") is None and check_cron("@weekly") is None
    assert "outside 0-59" in check_cron("61 3 * * *")
