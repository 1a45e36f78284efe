"""An external Dask cluster on this machine: a ``dask scheduler`` and N ``dask worker``
processes started as separate commands (what an operator runs on a cluster's hosts), for the
build flow's ``--dask tcp://HOST:PORT`` path, its test and its benchmark.

    with external_cluster(2, env={"PREFECT_API_URL": url}) as c:
        python flows/build_city.py --city london --dask c.address

Every process gets ``env`` on top of this one's environment, :data:`WORKER_MALLOC_ENV` and
:data:`BATCH_DASK_CONFIG` (as ``DASK_*`` variables),
``PYTHONPATH`` with the repository root and ``flows/`` (the workers import the flow's task
functions by module), one thread per worker, no dashboard. On exit the workers, then the scheduler, are stopped by their
own process ids (terminate, then kill after ``grace`` seconds).
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

#: glibc malloc settings of every Dask worker process of the flows. Dask's nanny starts its
#: workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``),
#: and setting any malloc threshold turns off glibc's sliding mmap threshold: every block over
#: 128 KB is then mapped, faulted in page by page and unmapped when freed, for each partition
#: a pass task sorts and writes (stitched 20x London, 3 passes in one process: 17.5 M page
#: faults and 28.1 s of system time with it, 0.11 M and 2.2-4.8 s without, 0.05 M and 5.5 s
#: with these values: docs/RESULTS.md). These are the sliding threshold's own ceilings (mmap
#: 32 MB, trim twice that), fixed; an operator's ``dask worker`` needs them in its
#: environment too (a nanny takes a variable set there over its config).
WORKER_MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "33554432", "MALLOC_TRIM_THRESHOLD_": "67108864"}


#: Dask settings of the flows' clusters, for batch builds without a dashboard: the workers'
#: statistical profiler off (it samples every worker thread's stack every 10 ms for the
#: dashboard's profile page) and the admin loops slowed (event-loop tick 20 ms -> 1 s: it
#: only warns of a blocked loop; system monitor 500 ms -> 5 s; memory monitor 100 ms -> 1 s:
#: a nanny reacts to a worker over its memory limit within 1 s). Measured on an idle local
#: 2-worker cluster over 30 s (docs/RESULTS.md): the flow's process 1.1 s user + 0.24 s sys
#: -> 0.2 + 0.04, each worker ~1.0 + 0.1 -> 0.08 + 0.02, i.e. ~5 % of a core less for the
#: whole build.
BATCH_DASK_CONFIG = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}


def batch_dask_env() -> dict[str, str]:
    """:data:`BATCH_DASK_CONFIG` as ``DASK_*`` environment variables (what a ``dask
    scheduler`` / ``dask worker`` command reads)."""
    return {"DASK_" + k.upper().replace(".", "__").replace("-", "_"): str(v)
            for k, v in BATCH_DASK_CONFIG.items()}


def use_batch_dask_config() -> None:
    """Set :data:`BATCH_DASK_CONFIG` in this process (a local cluster's scheduler and
    nannies run here; the nannies hand their config to the workers they spawn)."""
    import dask

    dask.config.set(BATCH_DASK_CONFIG)


def use_worker_malloc_env() -> None:
    """Make the workers that nannies of this process spawn (a local cluster's) start with
    :data:`WORKER_MALLOC_ENV` (Dask config ``distributed.nanny.pre-spawn-environ``)."""
    import dask

    dask.config.set({f"distributed.nanny.pre-spawn-environ.{k}": v
                     for k, v in WORKER_MALLOC_ENV.items()})


@contextlib.contextmanager
def background_local_cluster(n_workers: int = 2, timeout: float = 120) -> Iterator[str]:
    """A local cluster of ``n_workers`` single-thread worker processes (nannies and scheduler
    in this process, no dashboard, :data:`WORKER_MALLOC_ENV`, :data:`BATCH_DASK_CONFIG`)
    started in a background thread: yields its scheduler address at once, so that what the
    caller does next (a flow's graph stage) runs while the workers start, instead of waiting
    for them; closed on exit. A failed start is raised on exit."""
    import threading

    from distributed import LocalCluster

    use_worker_malloc_env()
    use_batch_dask_config()
    port = free_port()
    box: dict = {}

    def start() -> None:
        try:
            box["cluster"] = LocalCluster(n_workers=n_workers, threads_per_worker=1,
                                          processes=True, host="127.0.0.1",
                                          scheduler_port=port, dashboard_address=None)
        except Exception as e:  # raised in the caller's thread on exit
            box["error"] = e

    t = threading.Thread(target=start, name="bsdpipe-local-cluster", daemon=True)
    t.start()
    try:
        yield f"tcp://127.0.0.1:{port}"
    finally:
        t.join(timeout)
        if box.get("cluster") is not None:
            box["cluster"].close()
    if "error" in box:
        raise box["error"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _dask_cli() -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "dask"]


@dataclass
class ExternalCluster:
    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)
    startup_s: float = 0.0

    @property
    def pids(self) -> list[int]:
        return [self.scheduler.pid, *(w.pid for w in self.workers)]


def _stop(p: subprocess.Popen, grace: float) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(grace)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(grace)


@contextlib.contextmanager
def external_cluster(n_workers: int = 2, env: dict[str, str] | None = None,
                     timeout: float = 120, grace: float = 10, log_dir: Path | None = None
                     ) -> Iterator[ExternalCluster]:
    """Start the scheduler and ``n_workers`` worker commands; yield once all are connected."""
    from distributed import Client

    t0 = time.perf_counter()
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    e = dict(os.environ)
    e.update(WORKER_MALLOC_ENV)
    e.update(batch_dask_env())
    e.update(env or {})
    e["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "flows"),
                                       *filter(None, [e.get("PYTHONPATH")])])

    def out(name: str):
        if log_dir is None:
            return subprocess.DEVNULL
        return open(Path(log_dir) / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)

    sched = subprocess.Popen([*_dask_cli(), "scheduler", "--host", "127.0.0.1", "--port",
                              str(port), "--no-dashboard"], env=e, cwd=REPO,
                             stdout=out("scheduler"), stderr=subprocess.STDOUT)
    cluster = ExternalCluster(address, sched)
    try:
        for i in range(n_workers):
            cluster.workers.append(subprocess.Popen(
                [*_dask_cli(), "worker", address, "--nthreads", "1", "--nworkers", "1",
                 "--no-dashboard", "--name", f"bsdpipe-{i}"],
                env=e, cwd=REPO, stdout=out(f"worker-{i}"), stderr=subprocess.STDOUT))
        deadline = time.monotonic() + timeout
        while True:  # the scheduler may not listen yet
            try:
                with Client(address, timeout=5) as c:
                    c.wait_for_workers(n_workers, timeout=max(1.0, deadline - time.monotonic()))
                break
            except OSError:
                if time.monotonic() > deadline or sched.poll() is not None:
                    raise
                time.sleep(0.5)
        cluster.startup_s = time.perf_counter() - t0
        yield cluster
    finally:
        for w in cluster.workers:
            _stop(w, grace)
        _stop(sched, grace)
