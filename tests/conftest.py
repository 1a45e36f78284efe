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
def data_dir() -> Path:
    return DATA
