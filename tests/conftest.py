"""Shared fixtures. Real OSM extracts are read from ../shared/data/osm (or $BSDPIPE_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Two test workers share the machine's cores, and the tests' OpenMP regions (numba's threaded
# kernels, torch) are short: idle OpenMP threads sleep instead of spinning on a core the other
# worker needs (~5 % of the wall time of the kernel-heavy files, 3 pairs). Set before numba or
# torch load the OpenMP runtime; the workers inherit it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
DATA = Path(os.environ.get("BSDPIPE_DATA", REPO.parent / "shared" / "data" / "osm"))

EXTRACTS = {
    "london": "london-farringdon-stpauls.osm.pbf",
    "munich": "munich-altstadt.osm.pbf",
    "monaco": "monaco.osm.pbf",
    "nyc": "nyc-west-village.osm.pbf",
}


def extract(name: str) -> Path:
    p = DATA / EXTRACTS[name]
    if not p.exists():
        pytest.fail(f"real OSM extract {p} missing: tests need ../shared/data/osm (or $BSDPIPE_DATA)")
    return p


# The Prefect API server of a run with xdist workers: started by the controller in the
# background before the workers collect (its ~10-15 s start overlaps their imports), one for
# the whole run; tests that use it are kept on one worker (group "prefect").
PREFECT_URL_ENV = "BSDPIPE_TEST_PREFECT_API"


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pytest_configure(config):
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    if os.environ.get(PREFECT_URL_ENV):
        return
    import importlib.util
    import subprocess
    import sys
    import tempfile

    spec = importlib.util.find_spec("prefect")
    if spec is None or spec.origin is None:
        return
    home = Path(tempfile.mkdtemp(prefix="bsdpipe-prefect-"))
    port = _free_port()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_UI_ENABLED": "0",
           "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_SERVER_DATABASE_CONNECTION_URL": f"sqlite+aiosqlite:///{home / 'prefect-test.db'}"}
    log = open(home / "server.log", "wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--app-dir", str(Path(spec.origin).parent.parent),
         "--factory", "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port",
         str(port), "--log-level", "error", "--lifespan", "on"],
        env=env, stdout=log, stderr=subprocess.STDOUT)
    config._bsdpipe_prefect = (proc, log)
    os.environ[PREFECT_URL_ENV] = f"http://127.0.0.1:{port}/api"


_SCRATCH: list[str] = []


def scratch_dir(prefix: str) -> Path:
    """A temporary folder that lives as long as the test process (for what a module builds
    once and copies into each test's ``tmp_path``); removed when the run ends."""
    import tempfile

    d = tempfile.mkdtemp(prefix=prefix)
    _SCRATCH.append(d)
    return Path(d)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    import shutil

    for d in _SCRATCH:
        shutil.rmtree(d, ignore_errors=True)
    _SCRATCH.clear()
    if hasattr(config, "workerinput"):
        # an xdist worker: its results went to the controller when its session finished.
        # Leave without the interpreter's teardown (joining Prefect's service threads, then
        # freeing torch's, numba's and the tests' objects: 5-8 s a worker at the end of a
        # run, which the controller waits for).
        import sys

        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    started = getattr(config, "_bsdpipe_prefect", None)
    if started is None:
        return
    proc, log = started
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except Exception:
        proc.kill()
    log.close()
    os.environ.pop(PREFECT_URL_ENV, None)


# Under xdist (--dist loadgroup) a group's tests run on one worker. Besides the Prefect
# tests: the tests of a module that share a module-scoped fixture (built once, not once per
# worker), and the modules that mark themselves (those compiling a family of numba kernels:
# one worker compiles them while the other runs other tests, instead of both compiling the
# same kernels at once). Groups go out largest first; ungrouped tests fill in after them.
def _module_scoped(item) -> bool:
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs.values() if info is not None else ()
    return any(d.scope in ("module", "class") for fd in defs for d in fd)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "prefect_api" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.xdist_group("prefect"))
        elif item.get_closest_marker("xdist_group") is None and _module_scoped(item):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


def _wait_healthy(url: str, timeout_s: float) -> None:
    import time
    import urllib.request

    t0 = time.monotonic()
    while True:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=5) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        if time.monotonic() - t0 > timeout_s:
            pytest.fail(f"the test Prefect API server at {url} did not answer /health in {timeout_s:.0f} s")
        time.sleep(0.2)


@pytest.fixture(scope="session")
def prefect_api():
    """A Prefect API server for the whole test run; yields the API URL. Under xdist the
    controller's background server (see ``pytest_configure``); in one process a Prefect test
    harness (a temporary local API server, ~10-15 s to start) started when a test first needs it."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    url = os.environ.get(PREFECT_URL_ENV)
    if not url:
        from prefect.settings import PREFECT_API_URL
        from prefect.testing.utilities import prefect_test_harness

        with prefect_test_harness(server_startup_timeout=120):
            yield PREFECT_API_URL.value()
        return
    import inspect

    import prefect.context
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from prefect.utilities.asyncutils import run_coro_as_sync

    async def drain() -> None:  # as the harness does before its server stops
        try:
            result = APILogWorker.instance().drain()
            if inspect.isawaitable(result):
                await result
        except RuntimeError:
            pass
        result = EventsWorker.drain_all()
        if inspect.isawaitable(result):
            await result

    from prefect.server.api.server import SubprocessASGIServer

    _wait_healthy(url, 120)
    # as the harness does: code that asks for the default temporary server gets this one
    server = SubprocessASGIServer(port=int(url.rsplit(":", 1)[1].split("/")[0]))
    server.running = True
    SubprocessASGIServer._instances[None] = server
    with temporary_settings(updates={PREFECT_API_URL: url}):
        with prefect.context._temporary_global_settings_context(prefect.context.get_settings_context()):
            yield url
            run_coro_as_sync(drain())


@pytest.fixture(scope="session")
def data_dir() -> Path:
    return DATA


# A small real-London bbox (around St Paul's / Cheapside), ~450 m x 330 m. Session fixtures
# build it once; tests that need a whole warehouse (graph + routes) share it.
LONDON_SMALL_BBOX = (-0.1010, 51.5125, -0.0945, 51.5155)


@pytest.fixture(scope="session")
def london_small(tmp_path_factory):
    """A published warehouse Version of a small clip of real London (car roads, M = 40)."""
    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset
    from bsdpipe.store.warehouse import Warehouse

    root = tmp_path_factory.mktemp("wh")
    build_city(root, "london-small", extract("london"), preset("paper"), LONDON_SMALL_BBOX)
    return Warehouse(root).current("london-small")


@pytest.fixture(scope="session")
def copy_london_small(london_small):
    """``copy(root)``: the session's ``london-small`` city as built (its identity and its one
    published version, v0001; none of the artifacts or scratch other tests left beside it) in
    the warehouse at ``root``, for tests that write to it; a city's files name each other by
    relative paths only. Returns ``root``."""
    import shutil

    keep = {"identity.json", "current", ".lock", london_small.name}
    assert london_small.name == "v0001"

    def copy(root: Path) -> Path:
        shutil.copytree(london_small.path.parent, Path(root) / "london-small", symlinks=True,
                        ignore=lambda d, names: [] if Path(d) != london_small.path.parent
                        else [n for n in names if n not in keep])
        return Path(root)

    return copy
