"""The build_city flow on a local 2-worker Dask cluster (prefect-dask DaskTaskRunner, what
``python flows/build_city.py --dask local:2`` runs) builds the same warehouse content as the
library build with the default runner, and leaves no Dask worker processes behind."""

from __future__ import annotations

import os
import sys
import time

import pytest
from conftest import LONDON_SMALL_BBOX, REPO, extract

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
sys.path.insert(0, str(REPO))

# The small clip's route stage planned in several passes beforehand (scale_helpers.preplan_passes),
# so that its pass tasks spread over both Dask workers; the plan is not part of the routes
# content: the rows must be identical to the one-pass library build.
PASSES = 5


@pytest.fixture
def harness(prefect_api):
    """The session's Prefect test harness (conftest)."""
    return prefect_api


def _children() -> dict[int, str]:
    import psutil

    out = {}
    for c in psutil.Process().children(recursive=True):
        try:
            out[c.pid] = " ".join(c.cmdline())
        except psutil.Error:  # exited meanwhile
            pass
    return out


class _Sampler:
    """Records the child processes that appear while the flow runs (polled every 0.1 s)."""

    def __init__(self):
        import threading

        self.before = set(_children())
        self.seen: dict[int, str] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            for p, c in _children().items():
                if p not in self.before:
                    self.seen.setdefault(p, c)
            self._stop.wait(0.1)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def _wait_gone(pids: set[int], timeout: float = 15.0) -> set[int]:
    import psutil

    t = time.monotonic() + timeout
    alive = set(pids)
    while alive and time.monotonic() < t:
        alive = {p for p in alive if psutil.pid_exists(p)
                 and psutil.Process(p).status() != psutil.STATUS_ZOMBIE}
        time.sleep(0.2)
    return alive


@pytest.mark.slow
def test_build_city_on_local_dask_cluster_matches_default_runner(harness, tmp_path, london_small):
    from scale_helpers import preplan_passes

    from bsdpipe.core.config import preset
    from bsdpipe.stages import routes
    from bsdpipe.store.warehouse import Warehouse
    from flows.build_city import build_city as flow_build
    from flows.build_city import runner_for

    cfg = preset("paper")
    n = preplan_passes(tmp_path, "london-small", extract("london"), cfg, LONDON_SMALL_BBOX,
                       PASSES)
    runner = runner_for("local:2")
    assert type(runner).__name__ == "DaskTaskRunner"
    with _Sampler() as s:
        out = flow_build.with_options(task_runner=runner)(
            city="london-small", osm_path=str(extract("london")), config=cfg.to_dict(),
            bbox=list(LONDON_SMALL_BBOX), warehouse=str(tmp_path))
    assert out["skipped"] is False and out["version"] == "v0001"

    v = Warehouse(tmp_path).current("london-small")
    info = routes.routes_info(v)
    assert info["n_passes"] == n >= PASSES  # really cut into pass tasks
    assert routes.routes_info(london_small)["n_passes"] == 1  # the one-process build
    assert info["total"] == routes.routes_info(london_small)["total"] > 0
    assert routes.content_hash(v) == routes.content_hash(london_small)

    # the flow really ran on 2 worker processes, and closed the cluster: none is left running
    # (Dask's nannies spawn each worker via multiprocessing; the interpreter's one
    # multiprocessing resource_tracker helper lives until pytest exits, by design)
    workers = {p: c for p, c in s.seen.items() if "multiprocessing.spawn" in c}
    assert len(workers) >= 2, f"expected 2 Dask worker processes, saw {s.seen}"
    left = _wait_gone(set(workers))
    assert not left, f"processes left after the Dask flow: {[workers[p] for p in left]}"


@pytest.mark.slow
def test_stitch_flow_runs_its_passes_on_dask_with_the_one_process_files(harness, tmp_path,
                                                                        london_small,
                                                                        monkeypatch):
    """``flows/stitch_city.py --dask local:2``: the pass tasks (a plan of several passes, made
    beforehand with a small row limit and read from disk by the workers) give the files,
    content hash and partition hash of ``bsdpipe stitch`` in one process (one pass)."""
    import shutil

    from scale_helpers import file_digests

    from bsdpipe import stitching
    from bsdpipe.stages import passtasks
    from bsdpipe.stages import routes as R
    from bsdpipe.store.warehouse import Version
    from flows.build_city import dask_runner
    from flows.stitch_city import stitch_city

    wh = {k: tmp_path / k for k in ("one", "dask")}  # one city name: the files name it
    for w in wh.values():
        shutil.copytree(london_small.path.parent, w / "london-small", symlinks=True)
    one = stitching.plan_stitch(wh["one"], "st", ["london-small"], 4)
    stitching.step_graph(one)
    stitching.step_routes(one, workers=2)
    ref = stitching.publish(one)
    assert ref["passes"] == 1 and ref["routes"] > 4 * R.routes_info(london_small)["total"]

    p = stitching.plan_stitch(wh["dask"], "st", ["london-small"], 4)
    stitching.step_graph(p)
    monkeypatch.setattr(passtasks, "pass_rows_limit", lambda cfg: ref["routes"] // 5)
    n = len(passtasks.plan(p.version, p.cfg)["passes"])
    assert n >= 5
    with _Sampler() as s, dask_runner("local:2") as runner:  # the cluster starts in the background
        out = stitch_city.with_options(task_runner=runner)(
            city="st", sources=["london-small"], tiles=4, warehouse=str(wh["dask"]))
    assert out["passes"] == n and out["builder"] == "stages.passtasks"
    tasks = R.routes_info(Version(out["path"]))["pass_tasks"]
    assert sorted(t["pass"] for t in tasks) == list(range(n))
    assert os.getpid() not in {t["pid"] for t in tasks}  # every pass ran on a worker
    assert out["routes"] == ref["routes"] and out["files"] == ref["files"]
    a, b = Version(out["path"]), Version(ref["path"])
    assert file_digests(a) == file_digests(b)
    assert R.content_hash(a) == R.content_hash(b)
    assert R.partition_hash(a, workers=2) == R.partition_hash(b)
    workers = {q: c for q, c in s.seen.items() if "multiprocessing.spawn" in c}
    assert len(workers) >= 2, f"expected 2 Dask worker processes, saw {s.seen}"


def test_local_cluster_workers_start_with_the_malloc_thresholds_fixed():
    """A nanny's default MALLOC_TRIM_THRESHOLD_=65536 turns glibc's sliding mmap threshold off
    (every pass-task temporary over 128 KB mapped and unmapped): the flows' local clusters
    spawn their workers with WORKER_MALLOC_ENV instead, and the external helper's workers
    get it in their environment (checked on the workers in test_dask_external)."""
    import dask

    from flows.build_city import runner_for
    from flows.dask_cluster import WORKER_MALLOC_ENV

    runner_for("local:2")
    env = dask.config.get("distributed.nanny.pre-spawn-environ")  # set in spawned workers
    assert {k: str(env.get(k)) for k in WORKER_MALLOC_ENV} == WORKER_MALLOC_ENV
    assert int(WORKER_MALLOC_ENV["MALLOC_TRIM_THRESHOLD_"]) > 65536
    assert env["OMP_NUM_THREADS"] == 1  # Dask's other settings kept


def test_local_cluster_runs_without_the_profiler_and_with_slow_admin_loops():
    """The flows' local clusters set BATCH_DASK_CONFIG (profiler off, admin loops slowed)
    where their nannies read it; the external helper passes the same as DASK_* variables,
    which Dask reads back as the same config."""
    import dask

    from flows.build_city import runner_for
    from flows.dask_cluster import BATCH_DASK_CONFIG, batch_dask_env

    runner_for("local:2")
    assert {k: dask.config.get(k) for k in BATCH_DASK_CONFIG} == BATCH_DASK_CONFIG
    assert dask.config.get("distributed.worker.profile.enabled") is False
    back = dask.config.collect_env(batch_dask_env())
    assert {k: dask.config.get(k, config=back) for k in BATCH_DASK_CONFIG} == BATCH_DASK_CONFIG
