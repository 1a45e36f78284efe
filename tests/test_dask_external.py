"""The build_city flow on an external Dask cluster: a ``dask scheduler`` and two ``dask
worker`` commands started as separate processes on localhost (``flows.dask_cluster``), the
flow given only the scheduler's address (``--dask tcp://...``), the warehouse a folder the
workers write into. The published routes equal the library build of the same clip (same
content hash); the Prefect check of the workers' API setting passes; the cluster's processes
are gone afterwards."""

from __future__ import annotations

import os
import sys
import time

import pytest
from conftest import LONDON_SMALL_BBOX, REPO, extract

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
sys.path.insert(0, str(REPO))

PASSES = 5  # route pass tasks planned beforehand, spread over both workers


@pytest.fixture
def harness(prefect_api):
    """The session's Prefect test harness (conftest)."""
    return prefect_api


@pytest.mark.slow
def test_build_city_on_external_dask_cluster(harness, tmp_path, london_small):
    import psutil
    from distributed import Client, get_task_stream
    from prefect.settings import PREFECT_API_URL
    from scale_helpers import preplan_passes

    from bsdpipe.core.config import preset
    from bsdpipe.stages import routes
    from bsdpipe.store.warehouse import Warehouse
    from flows.build_city import _prefect_env, runner_for
    from flows.build_city import build_city as flow_build
    from flows.dask_cluster import external_cluster

    url = PREFECT_API_URL.value()
    assert url
    cfg = preset("paper")
    n = preplan_passes(tmp_path, "london-small", extract("london"), cfg, LONDON_SMALL_BBOX,
                       PASSES)
    with external_cluster(2, env={"PREFECT_API_URL": url}) as c:
        pids = c.pids
        assert all(psutil.pid_exists(p) for p in pids)
        # a worker without the flow's API would record its task runs elsewhere: checked first
        assert _prefect_env.check_dask_workers(c.address, url) == []
        assert _prefect_env.check_dask_workers(c.address, url + "x") != []
        with Client(c.address) as cl:
            assert len(cl.scheduler_info()["workers"]) == 2
            from flows.dask_cluster import WORKER_MALLOC_ENV

            seen = cl.run(lambda: {k: os.environ.get(k) for k in WORKER_MALLOC_ENV})
            assert list(seen.values()) == [WORKER_MALLOC_ENV] * 2  # not the nanny's 65536
            from flows.dask_cluster import BATCH_DASK_CONFIG

            def batch_config():
                import dask

                return {k: dask.config.get(k) for k in BATCH_DASK_CONFIG}

            assert list(cl.run(batch_config).values()) == [BATCH_DASK_CONFIG] * 2
            with get_task_stream(client=cl) as stream:
                out = flow_build.with_options(task_runner=runner_for(c.address))(
                    city="london-small", osm_path=str(extract("london")), config=cfg.to_dict(),
                    bbox=list(LONDON_SMALL_BBOX), warehouse=str(tmp_path))
        # the flow's tasks ran on the cluster's two worker processes
        ran_on = {t["worker"] for t in stream.data}
        assert len(ran_on) == 2, ran_on
    assert out["skipped"] is False and out["version"] == "v0001"
    v = Warehouse(tmp_path).current("london-small")
    info = routes.routes_info(v)
    assert info["n_passes"] == n >= PASSES
    assert info["total"] == routes.routes_info(london_small)["total"] > 0
    assert routes.content_hash(v) == routes.content_hash(london_small)
    t = time.monotonic() + 15
    while time.monotonic() < t and any(psutil.pid_exists(p) and psutil.Process(p).status()
                                       != psutil.STATUS_ZOMBIE for p in pids):
        time.sleep(0.2)
    assert not [p for p in pids if psutil.pid_exists(p)
                and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
