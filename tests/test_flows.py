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


@pytest.fixture
def harness(prefect_api):
    """The session's Prefect test harness (conftest)."""
    return prefect_api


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


def test_registry_city_flow_builds_the_cli_digest(harness, tmp_path, monkeypatch, capsys):
    """`bsdpipe build --city C` and the scheduled deployment's flow run (its parameters) build
    one digest: the flow run after the CLI build is skipped, at the same version."""
    import json

    from bsdpipe.cli import main
    from bsdpipe.ingest.registry import load_registry
    from bsdpipe.store.warehouse import Warehouse
    from flows.build_city import build_city as flow_build
    from flows.deployments import deployment_specs

    reg = tmp_path / "cities.toml"
    reg.write_text(f"""
[cities.ldn-reg]
bbox = [{", ".join(str(x) for x in LONDON_SMALL_BBOX)}]
source = {{ file = "{extract("london")}" }}
""")
    monkeypatch.setenv("BSDPIPE_CITIES", str(reg))
    wh = tmp_path / "wh"
    assert main(["build", "--city", "ldn-reg", "--warehouse", str(wh), "--json"]) == 0
    cli = json.loads(capsys.readouterr().out)
    (spec,) = deployment_specs(load_registry(reg), ["ldn-reg"], warehouse=wh)
    out = flow_build(**spec["parameters"])
    assert out["skipped"] is True and out["version"] == cli["version"] == "v0001"
    bare = flow_build(city="ldn-reg", warehouse=str(wh))  # no parameters but the city
    assert bare["skipped"] is True and bare["version"] == "v0001"
    assert [x.name for x in Warehouse(wh).city("ldn-reg").versions()] == ["v0001"]


def test_build_flow_failed_ingest_leaves_no_build_folder(harness, tmp_path):
    from bsdpipe.core.errors import InputError
    from flows.build_city import build_city as flow_build

    with pytest.raises(InputError, match="lies outside the data"):
        flow_build(city="c", osm_path=str(extract("nyc")), bbox=[10, 10, 10.1, 10.1],
                   warehouse=str(tmp_path))
    assert not any(Path(tmp_path).iterdir())


def test_update_flow_applies_replication_diffs(harness, tmp_path):
    """The scheduled update (a registry city with source.replication) applies the server's
    diffs after the given sequence and publishes a new version; run again, it publishes
    nothing (the recorded sequence is the newest)."""
    import gzip
    import http.server
    import threading

    from osm_maps import SMALL, osm_way, write_osc

    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset
    from bsdpipe.ingest.registry import load_registry
    from bsdpipe.store.warehouse import Warehouse
    from flows.deployments import deployment_specs
    from flows.update_city import update_city as flow_update

    london = extract("london")
    cfg = preset("paper").replace(routes={"max_len": 8})
    wh = Warehouse(tmp_path / "wh")
    build_city(wh, "ldn-rep", london, cfg, SMALL["london"])
    way = 3996551  # Limeburner Lane (unclassified) leaves the car network
    ver, tags, refs = osm_way(london, way)
    osc = write_osc(tmp_path / "r1.osc", modify_ways=[(way, ver + 1, refs,
                                                        {**tags, "highway": "footway"})])
    root = tmp_path / "repl"
    (root / "000" / "000").mkdir(parents=True)
    with gzip.open(root / "000" / "000" / "001.osc.gz", "wb") as g:
        g.write(osc.read_bytes())
    state = "#t\nsequenceNumber=1\ntimestamp=2026-12-20T00\\:00\\:00Z\n"
    (root / "000" / "000" / "001.state.txt").write_text(state)
    (root / "state.txt").write_text(state)

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), lambda *a, **kw: Quiet(*a, directory=str(root), **kw))
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{srv.server_address[1]}/"
    try:
        reg = tmp_path / "cities.toml"
        reg.write_text(f"""
[cities.ldn-rep]
bbox = [{", ".join(str(x) for x in SMALL["london"])}]
source = {{ file = "{london}", replication = "{url}", replication_sequence = 0 }}
""")
        (spec,) = deployment_specs(load_registry(reg), ["ldn-rep"], warehouse=tmp_path / "wh")
        assert spec["flow"] == "update_city" and spec["name"] == "update-ldn-rep"
        out = flow_update(**spec["parameters"])
        assert out["skipped"] is False and out["version"] == "v0002"
        rep = out["change_set"]["replication"]
        assert (rep["from_sequence"], rep["sequence"]) == (1, 1)
        assert out["change_set"]["changed_nodes"] > 0
        again = flow_update(**spec["parameters"])
        assert again["skipped"] is True and again["version"] == "v0002"
        assert again["change_set"]["replication"]["up_to_date"] is True
    finally:
        srv.shutdown()
        srv.server_close()
