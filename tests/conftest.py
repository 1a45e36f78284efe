"""Shared fixtures. Real OSM extracts are read from ../shared/data/osm (or $BSDPIPE_DATA)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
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


@pytest.fixture(scope="session")
def prefect_api():
    """One Prefect test harness (a temporary local API server, ~10-15 s to start) for the whole
    test run, started when a test first needs it; yields the API URL."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield PREFECT_API_URL.value()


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
