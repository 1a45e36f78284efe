"""Flow smoke tests under a Prefect test harness: the flow builds the same warehouse content
as the library call, and a rerun with unchanged inputs is skipped."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
from conftest import LONDON_SMALL_BBOX, REPO, extract

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
sys.path.insert(0, str(REPO))


@pytest.fixture(scope="module")
def harness():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


def test_build_city_flow_matches_library_and_skips_rerun(harness, tmp_path, london_small):
    from bsdpipe.stages import routes
    from bsdpipe.store.warehouse import Warehouse
    from flows.build_city import build_city as flow_build

    out = flow_build(city="london-small", osm_path=str(extract("london")),
                     bbox=list(LONDON_SMALL_BBOX), warehouse=str(tmp_path))
    assert out["skipped"] is False and out["version"] == "v0001"
    v = Warehouse(tmp_path).current("london-small")
    # same content as the library build of the same inputs (session fixture)
    assert routes.content_hash(v) == routes.content_hash(london_small)
    again = flow_build(city="london-small", osm_path=str(extract("london")),
                       bbox=list(LONDON_SMALL_BBOX), warehouse=str(tmp_path))
    assert again["skipped"] is True and again["version"] == "v0001"
    assert [x.name for x in Warehouse(tmp_path).city("london-small").versions()] == ["v0001"]


def test_build_flow_bad_city_fails_cleanly(harness, tmp_path):
    from flows.build_city import build_city as flow_build

    with pytest.raises(Exception, match="not a plain slug"):
        flow_build(city="../x", osm_path=str(extract("london")), warehouse=str(tmp_path))
    assert not any(Path(tmp_path).iterdir())
