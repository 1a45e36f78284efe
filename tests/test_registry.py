"""City registry: the shipped cities.toml, and one clear error for each kind of bad entry."""

from __future__ import annotations

import json

import pytest
from conftest import EXTRACTS

from bsdpipe.cli import main
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.ingest.registry import check_cron, load_registry, parse_registry


def test_shipped_registry_matches_the_shared_extracts():
    r = load_registry()
    assert r.names() == ["london", "monaco", "munich", "nyc"]
    for e in r:
        assert e.source.file == EXTRACTS[e.name]
        w, s, east, n = e.bbox
        assert w < east and s < n
        assert e.config().graph.spacing_m == 10.0
        assert check_cron(e.schedule) is None
    # SOURCES.md header bbox of the London file
    assert r.get("london").bbox == (-0.11416, 51.51073, -0.09317, 51.52326)
    assert r.get("london").source.overpass.startswith("https://overpass-api.de/")
    assert r.get("monaco").source.url.endswith("monaco-latest.osm.pbf")


def test_unknown_city():
    with pytest.raises(InputError, match=r"city 'paris' is not in the registry .*known cities: "
                                         r"london, monaco, munich, nyc"):
        load_registry().get("paris")


def _reg(text: str, tmp_path):
    p = tmp_path / "cities.toml"
    p.write_text(text)
    return load_registry(p)


def test_entry_without_bbox(tmp_path):
    with pytest.raises(ConfigError, match=r"\[cities.paris\]: no bbox; add bbox = \[west, south, east, north\]"):
        _reg('[cities.paris]\nsource = { file = "paris.osm.pbf" }\n', tmp_path)


def test_entry_without_source(tmp_path):
    with pytest.raises(ConfigError, match=r"\[cities.paris\]: no source"):
        _reg("[cities.paris]\nbbox = [2.33, 48.85, 2.36, 48.87]\n", tmp_path)
    with pytest.raises(ConfigError, match="source names no file, url or overpass"):
        _reg("[cities.paris]\nbbox = [2.33, 48.85, 2.36, 48.87]\nsource = { overpass = false }\n",
             tmp_path)


def test_all_problems_reported_at_once(tmp_path):
    text = """
[cities.paris]
bbox = [2.36, 48.85, 2.33, 48.87]
source = { file = "p.osm.pbf", url = "ftp://x" }
preset = "fast"
schedule = "0 25 * * *"
keep = 0
colour = "red"

[cities."../etc"]
bbox = [0, 0, 1, 1]
source = "x.osm"
"""
    with pytest.raises(ConfigError) as ei:
        _reg(text, tmp_path)
    msg = str(ei.value)
    for part in ("west 2.36 must be < east 2.33", "source.url 'ftp://x' must start with",
                 "unknown preset 'fast'", "hour field '25' is outside 0-23", "keep must be an integer >= 1",
                 "unknown key(s) ['colour']", "not a plain slug"):
        assert part in msg, part
    assert "7 problems" in msg


def test_bad_values(tmp_path):
    base = '[cities.x]\nbbox = [0, 0, 1, 1]\nsource = { file = "x.osm" }\n'
    with pytest.raises(ConfigError, match="bbox must be 4 numbers"):
        _reg(base.replace("[0, 0, 1, 1]", "[0, 0, 1]"), tmp_path)
    with pytest.raises(ConfigError, match="sha256 must be 64 hex digits"):
        _reg(base.replace('file = "x.osm"', 'url = "http://h/x.osm.pbf", sha256 = "abc"'), tmp_path)
    with pytest.raises(ConfigError, match="source.sha256 checks the file downloaded from source.url"):
        _reg(base.replace('file = "x.osm"', 'file = "x.osm", sha256 = "' + "a" * 64 + '"'), tmp_path)
    with pytest.raises(ConfigError, match=r"config: .*spacing_m must be > 0"):
        _reg(base + "config.graph = { spacing_m = -5.0 }\n", tmp_path)
    with pytest.raises(ConfigError, match="not valid TOML"):
        _reg("[cities.x\n", tmp_path)
    with pytest.raises(InputError, match="no such file"):
        load_registry(tmp_path / "missing.toml")


def test_overrides_and_defaults(tmp_path):
    r = _reg('[defaults]\nschedule = "30 4 * * 6"\nkeep = 5\n'
             '[cities.x]\nbbox = [0, 0, 1, 1]\nsource = { overpass = "http://127.0.0.1:9/api" }\n'
             'preset = "paper-service"\nconfig.graph = { spacing_m = 5.0 }\n', tmp_path)
    e = r.get("x")
    assert e.schedule == "30 4 * * 6" and e.keep == 5
    assert e.config().graph.spacing_m == 5.0 and "service" in e.config().map.road_classes
    assert e.source.overpass == "http://127.0.0.1:9/api"


def test_cron_checks():
    assert check_cron("0 3 * * 0") is None
    assert check_cron("*/15 0-6,22 1 1-12/2 7") is None
    assert "has 4 fields; a cron expression has 5" in check_cron("0 3 * *")
    assert "range start after end" in check_cron("0 5-3 * * *")
    assert "step 0" in check_cron("*/0 * * * *")


def test_parse_registry_rejects_unknown_tables():
    with pytest.raises(ConfigError, match="unknown top-level table"):
        parse_registry({"city": {}})


def test_cli_cities_list(capsys):
    assert main(["cities", "list", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    by = {c["name"]: c for c in out["cities"]}
    assert set(by) == {"london", "monaco", "munich", "nyc"}
    assert by["london"]["extract"]["how"] == "shared"
    assert by["london"]["extract"]["path"].endswith("london-farringdon-stpauls.osm.pbf")
    assert main(["cities", "fetch", "paris"]) == 2
    assert "not in the registry" in capsys.readouterr().err


def test_deployments_one_per_registry_city():
    import inspect
    import sys

    from conftest import REPO

    sys.path.insert(0, str(REPO / "flows"))
    import deployments

    reg = load_registry()
    specs = deployments.deployment_specs(reg, warehouse="wh")
    assert [s["name"] for s in specs] == ["rebuild-london", "rebuild-monaco", "rebuild-munich",
                                          "rebuild-nyc"]
    assert all(check_cron(s["cron"]) is None for s in specs)
    flow_params = set(inspect.signature(deployments.build_city.fn).parameters)
    for s in specs:
        assert set(s["parameters"]) <= flow_params  # the flow accepts what the schedule passes
        assert s["parameters"]["bbox"] == list(reg.get(s["parameters"]["city"]).bbox)
    (d,) = deployments.deployments(reg, ["nyc"], warehouse="wh")
    assert d.name == "rebuild-nyc" and d.concurrency_limit == 1
    assert d.schedules[0].schedule.cron == "0 3 * * 3"
    assert d.schedules[0].schedule.timezone == "UTC"
    assert d.parameters["config"] == reg.get("nyc").config().to_dict()


def test_replication_source(tmp_path):
    box = "bbox = [2.33, 48.85, 2.36, 48.87]\n"
    r = _reg("[cities.paris]\n" + box + 'source = { file = "p.osm.pbf", replication = '
             '"https://planet.openstreetmap.org/replication/minute/", replication_sequence = 42 }\n',
             tmp_path)
    src = r.get("paris").source
    assert src.replication.endswith("/minute/") and src.replication_sequence == 42
    assert "replication https://planet" in src.describe()
    for bad, msg in (('replication = "ftp://x"', "source.replication must be"),
                     ('replication = "https://x/", replication_sequence = -1',
                      "replication_sequence must be an integer"),
                     ("replication_sequence = 3", "there is no source.replication")):
        with pytest.raises(ConfigError, match=msg):
            _reg("[cities.paris]\n" + box + f'source = {{ file = "p.osm.pbf", {bad} }}\n',
                 tmp_path)


def test_replicated_city_gets_an_update_deployment(tmp_path):
    import inspect
    import sys

    from conftest import REPO

    sys.path.insert(0, str(REPO / "flows"))
    import deployments

    reg = _reg('[cities.paris]\nbbox = [2.33, 48.85, 2.36, 48.87]\nschedule = "*/10 * * * *"\n'
               'source = { file = "p.osm.pbf", replication = "https://r.example/minute/" }\n'
               '[cities.rome]\nbbox = [12.4, 41.8, 12.5, 41.9]\nsource = { file = "r.osm.pbf" }\n',
               tmp_path)
    specs = {s["name"]: s for s in deployments.deployment_specs(reg, warehouse="wh")}
    assert set(specs) == {"update-paris", "rebuild-rome"}
    up = specs["update-paris"]
    assert up["flow"] == "update_city" and up["cron"] == "*/10 * * * *"
    assert up["parameters"]["server"] == "https://r.example/minute/"
    assert up["parameters"]["first_sequence"] is None
    assert set(up["parameters"]) <= set(inspect.signature(deployments.update_city.fn).parameters)
    assert specs["rebuild-rome"]["flow"] == "build_city"
    d = {x.name: x for x in deployments.deployments(reg, warehouse="wh")}
    assert d["update-paris"].concurrency_limit == 1
    assert d["update-paris"].schedules[0].schedule.cron == "*/10 * * * *"
