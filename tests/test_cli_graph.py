"""``bsdpipe graph``: counts + BSD histogram, publish, capture import, bad input -> exit 2 and
nothing written."""

from __future__ import annotations

import json
import os
from pathlib import Path

import polars as pl
import pytest
from conftest import extract
from graphs import capture_tables
from osm_maps import SMALL, t_junction_map, write_osm

from bsdpipe.cli import main
from bsdpipe.store.warehouse import Warehouse

BBOX = ",".join(str(v) for v in SMALL["london"])


def run(capsys, *argv) -> tuple[int, dict | str, str]:
    rc = main(list(argv))
    out = capsys.readouterr()
    try:
        return rc, json.loads(out.out), out.err
    except json.JSONDecodeError:
        return rc, out.out, out.err


def tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")} if root.exists() else set()


def test_graph_osm_json_and_publish(tmp_path, capsys):
    wh = tmp_path / "wh"
    rc, r, err = run(capsys, "graph", "--osm", str(extract("london")), "--city", "london",
                     f"--bbox={BBOX}", "--warehouse", str(wh), "--json")
    assert rc == 0, err
    for k in ("road_km", "junctions", "buildings", "locations", "nodes", "edges", "bsd_histogram"):
        assert k in r
    assert len(r["bsd_histogram"]) == 16 and sum(r["bsd_histogram"].values()) == r["nodes"]
    assert set(r["bsd_histogram"]) == {format(i, "04b") for i in range(16)}
    assert r["version"] == "v0001" and not r["skipped"]
    v = Warehouse(wh).current("london")
    assert v.has_stage("map") and v.has_stage("graph")
    m = v.manifest()
    assert m["stages"]["graph"]["nodes"] == r["nodes"]
    assert m["inputs"]["osm"]["sha256"] == m["stages"]["map"]["input_sha256"]
    # unchanged inputs + config: kept, not rebuilt
    rc, r2, _ = run(capsys, "graph", "--osm", str(extract("london")), "--city", "london",
                    f"--bbox={BBOX}", "--warehouse", str(wh), "--json")
    assert rc == 0 and r2["skipped"] and r2["version"] == "v0001"
    # service roads: another config, a new version with more locations
    rc, r3, _ = run(capsys, "graph", "--osm", str(extract("london")), "--city", "london",
                    f"--bbox={BBOX}", "--service", "--warehouse", str(wh), "--json")
    assert rc == 0 and r3["version"] == "v0002" and r3["locations"] > r["locations"]
    # turn threshold and spacing reach the graph
    rc, r4, _ = run(capsys, "graph", "--osm", str(extract("london")), "--city", "london",
                    f"--bbox={BBOX}", "--spacing", "5", "--turn-threshold", "30",
                    "--warehouse", str(wh), "--json")
    assert rc == 0 and r4["locations"] > 1.8 * r["locations"]
    assert r4["turn_edges"] / r4["edges"] != pytest.approx(r["turn_edges"] / r["edges"], abs=1e-4)


def test_graph_text_output(tmp_path, capsys):
    rc, out, _ = run(capsys, "graph", "--osm", str(t_junction_map(tmp_path)), "--city", "t",
                     "--warehouse", str(tmp_path / "wh"))
    assert rc == 0
    assert "BSD histogram" in out and "locations          30" in out
    assert "0000" in out and "1111" in out and "OpenStreetMap contributors" in out


@pytest.mark.parametrize("name", ["../x", "a/b", "A", "..", "x y", "/abs"])
def test_bad_city_names_write_nothing(tmp_path, capsys, name):
    wh = tmp_path / "sub" / "wh"
    before = tree(tmp_path)
    rc, _, err = run(capsys, "graph", "--osm", str(extract("nyc")), "--city", name,
                     "--warehouse", str(wh))
    assert rc == 2 and "not a plain slug" in err
    assert tree(tmp_path) == before
    assert not (tmp_path / "x").exists() and not wh.exists()


def _assert_nothing_written(tmp_path: Path, wh: Path, before: set[str]):
    assert tree(tmp_path) == before, tree(tmp_path) - before
    assert not wh.exists()


def test_bad_inputs_exit_2_and_write_nothing(tmp_path, capsys):
    wh = tmp_path / "wh"
    trunc = tmp_path / "trunc.osm.pbf"
    trunc.write_bytes(extract("london").read_bytes()[:300_000])
    nob = write_osm(tmp_path / "nob.osm", {1: (0, 0), 2: (50, 0)},
                    [(10, [1, 2], {"highway": "residential"})])
    noroad = write_osm(tmp_path / "nor.osm", {1: (0, 0), 2: (50, 0)},
                       [(10, [1, 2], {"highway": "footway"})])
    cases = [
        (["--osm", str(tmp_path / "missing.osm.pbf")], "does not exist"),
        (["--osm", str(trunc)], "truncated or corrupt"),
        (["--osm", str(nob)], "no buildings"),
        (["--osm", str(noroad)], "no roads"),
        (["--osm", str(extract("nyc")), "--bbox", "10,10,10.1,10.1"], "outside the data"),
        (["--osm", str(extract("nyc")), "--bbox", "1,2,3"], "four finite numbers"),
        (["--osm", str(extract("nyc")), "--spacing", "-5"], "spacing_m must be > 0"),
        (["--osm", str(extract("nyc")), "--turn-threshold", "0"], "turn_threshold_deg"),
    ]
    before = tree(tmp_path)
    for extra, msg in cases:
        rc, _, err = run(capsys, "graph", "--city", "c", "--warehouse", str(wh), *extra)
        assert rc == 2, (extra, err)
        assert msg in err, (extra, err)
        assert err.count("\n") == 1  # one clear line
        _assert_nothing_written(tmp_path, wh, before)
    # the explicit override accepts the extract without buildings
    rc, r, err = run(capsys, "graph", "--city", "c", "--warehouse", str(wh), "--osm", str(nob),
                     "--allow-no-buildings", "--json")
    assert rc == 0, err
    assert r["buildings"] == 0 and r["bsd_histogram"]["0000"] + r["bsd_histogram"]["1000"] + \
        r["bsd_histogram"]["0100"] + r["bsd_histogram"]["1100"] == r["nodes"]


def test_failed_rebuild_keeps_published_version(tmp_path, capsys):
    wh = tmp_path / "wh"
    p = t_junction_map(tmp_path)
    assert run(capsys, "graph", "--osm", str(p), "--city", "t", "--warehouse", str(wh))[0] == 0
    before = tree(wh)
    bad = tmp_path / "bad.osm"
    bad.write_text(p.read_text()[:300])
    rc, _, err = run(capsys, "graph", "--osm", str(bad), "--city", "t", "--warehouse", str(wh))
    assert rc == 2 and "truncated or corrupt" in err
    assert tree(wh) == before
    assert Warehouse(wh).current("t").name == "v0001"


def test_capture_import_csv_and_parquet(tmp_path, capsys):
    nodes, edges = capture_tables()
    nodes.write_csv(tmp_path / "nodes.csv")
    edges.write_parquet(tmp_path / "edges.parquet")
    wh = tmp_path / "wh"
    rc, r, err = run(capsys, "graph", "--nodes", str(tmp_path / "nodes.csv"), "--edges",
                     str(tmp_path / "edges.parquet"), "--city", "cap", "--warehouse", str(wh),
                     "--json")
    assert rc == 0, err
    assert (r["locations"], r["nodes"], r["edges"], r["turn_edges"]) == (3, 6, 4, 2)
    assert r["source"] == "capture" and r["bsd_histogram"]["0101"] == 1
    v = Warehouse(wh).current("cap")
    assert v.has_stage("graph") and not v.has_stage("map")
    g = pl.read_parquet(v.stage_path("graph") / "nodes.parquet")
    assert g["node_id"].to_list() == list(range(6))
    # capture with no positions
    nodes.with_columns(pl.lit(None).alias("lon"), pl.lit(None).alias("lat")).write_csv(
        tmp_path / "nopos.csv")
    rc, r, err = run(capsys, "graph", "--nodes", str(tmp_path / "nopos.csv"), "--edges",
                     str(tmp_path / "edges.parquet"), "--city", "cap2", "--warehouse", str(wh),
                     "--json")
    assert rc == 0, err


def test_capture_import_errors_write_nothing(tmp_path, capsys):
    nodes, edges = capture_tables()
    nodes.with_columns(pl.Series("node_id", [100, 100, 102, 103, 104, 105])).write_csv(
        tmp_path / "dup.csv")
    nodes.with_columns(pl.Series("heading_deg", [0.0, 400.0, 0, 180, 90, 270])).write_csv(
        tmp_path / "head.csv")
    edges.write_csv(tmp_path / "edges.csv")
    wh = tmp_path / "wh"
    before = tree(tmp_path)
    for f, msg in (("dup.csv", "duplicate id"), ("head.csv", "outside [0, 360)"),
                   ("missing.csv", "no such file")):
        rc, _, err = run(capsys, "graph", "--nodes", str(tmp_path / f), "--edges",
                         str(tmp_path / "edges.csv"), "--city", "cap", "--warehouse", str(wh))
        assert rc == 2 and msg in err, err
        _assert_nothing_written(tmp_path, wh, before)
    rc, _, err = run(capsys, "graph", "--nodes", str(tmp_path / "dup.csv"), "--city", "cap",
                     "--warehouse", str(wh))
    assert rc == 2 and "both --nodes FILE and --edges FILE" in err


def test_warehouse_env_default(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("BSDPIPE_WAREHOUSE", str(tmp_path / "envwh"))
    monkeypatch.chdir(tmp_path)
    # the default is read when the parser is built
    rc, r, err = run(capsys, "graph", "--osm", str(t_junction_map(tmp_path)), "--city", "t", "--json")
    assert rc == 0, err
    assert Path(r["path"]).is_relative_to((tmp_path / "envwh").resolve())
    assert os.path.isdir(tmp_path / "envwh" / "t" / "v0001")


@pytest.mark.slow
def test_bench_graph_smoke(capsys):
    """One repetition on the small NYC extract (not a timing assertion: the fields exist and
    the child process really ran the stages)."""
    rc, r, err = run(capsys, "bench", "graph", "--osm", str(extract("nyc")), "--car-only",
                     "--runs", "1", "--json")
    assert rc == 0, err
    assert r["counts"]["locations"] > 1000 and r["peak_rss_mb"] > 50
    assert 0 < r["median_stages_s"] < r["median_process_s"]


def test_build_bad_input_and_bad_keep_write_nothing(tmp_path, capsys):
    """A build that fails on its input (corrupt extract, bbox outside it) or on --keep 0 leaves
    no empty build folder or city folder behind, and --keep 0 publishes nothing."""
    wh = tmp_path / "wh"
    trunc = tmp_path / "trunc.osm.pbf"
    trunc.write_bytes(extract("nyc").read_bytes()[:5000])
    cases = [(["build", "--city", "c", "--osm", str(trunc)], "truncated or corrupt"),
             (["build", "--city", "c", "--osm", str(extract("nyc")), "--bbox", "10,10,10.1,10.1"],
              "outside the data"),
             (["build", "--city", "c", "--osm", str(extract("nyc")), "--keep", "0"], "--keep 0"),
             (["graph", "--city", "c", "--osm", str(extract("nyc")), "--keep", "0"], "--keep 0")]
    for argv, msg in cases:
        rc, _, err = run(capsys, *argv, "--warehouse", str(wh))
        assert rc == 2 and msg in err and err.count("\n") == 1, (argv, err)
        assert tree(wh) == set(), (argv, tree(wh))


def test_publish_keep_0_publishes_nothing(tmp_path):
    from bsdpipe.core.errors import InputError

    city = Warehouse(tmp_path).city("t")
    v = city.build_dir("abc")
    with pytest.raises(InputError, match="keep must be >= 1"):
        city.publish(v, keep=0)
    assert not city.has_current() and city.versions() == []


def test_usage_errors_are_one_line_and_json_is_strict(tmp_path, capsys):
    """argparse errors: one line naming the problem, exit 2; --json never writes NaN."""
    from bsdpipe.core.jsonio import to_jsonable

    for argv, msg in ((["search", "--city", "x"], "required: --bsd"),
                      (["routes", "decode", "--city", "x"], "required"),
                      (["bench", "search", "--city", "x", "--queries", "y"], "invalid int")):
        with pytest.raises(SystemExit) as e:
            main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2 and msg in err and err.count("\n") == 1, err
    out = to_jsonable({"a": float("nan"), "b": [1.5, float("inf")], "c": (2, None)}, strict=True)
    assert out == {"a": None, "b": [1.5, None], "c": [2, None]}
    json.dumps(out, allow_nan=False)


@pytest.mark.parametrize("argv,msg", [
    (["bench", "search", "--city", "x", "--queries", "0"], "--queries must be an integer >= 1"),
    (["bench", "search", "--city", "x", "--flip", "2"], "--flip must be a bit flip rate"),
    (["bench", "hmm", "--city", "x", "--repeats", "0"], "--repeats must be an integer >= 1"),
    (["bench", "hmm", "--city", "x", "--tiles", "a"], "--tiles 'a': expected comma separated"),
    (["render", "--city", "x", "--n", "0"], "--n 0: render at least 1"),
    (["extended", "--city", "x", "--tune-routes", "0"], "--tune-routes must be an integer >= 1"),
    (["extended", "--city", "x", "--max-false", "200"], "--max-false must be a percentage"),
])
def test_bad_numeric_options_exit_2(tmp_path, capsys, argv, msg):
    rc, _, err = run(capsys, *argv, "--warehouse", str(tmp_path / "wh"))
    assert rc == 2 and msg in err and err.count("\n") == 1, err
    assert not (tmp_path / "wh").exists()


def test_graph_does_not_replace_a_full_build(tmp_path, capsys):
    """`bsdpipe graph` on a city whose current version is a full build (with routes) refuses
    (search would fail on a graph-only version) unless --force."""
    wh = tmp_path / "wh"
    p = t_junction_map(tmp_path)
    rc, r, err = run(capsys, "build", "--osm", str(p), "--city", "t", "--warehouse", str(wh),
                     "--max-len", "5", "--json")
    assert rc == 0, err
    rc, _, err = run(capsys, "graph", "--osm", str(p), "--city", "t", "--warehouse", str(wh),
                     "--service")
    assert rc == 2 and "is a full build" in err and err.count("\n") == 1, err
    assert Warehouse(wh).current("t").name == r["version"]
    rc, _, err = run(capsys, "graph", "--osm", str(p), "--city", "t", "--warehouse", str(wh),
                     "--service", "--force")
    assert rc == 0, err
    assert not Warehouse(wh).current("t").has_stage("routes")


def test_file_system_errors_are_one_line(tmp_path, capsys):
    """--warehouse naming a file (or any refusal by the file system): one line, exit 2."""
    f = tmp_path / "not-a-folder"
    f.write_text("x")
    rc, _, err = run(capsys, "graph", "--osm", str(t_junction_map(tmp_path)), "--city", "t",
                     "--warehouse", str(f))
    assert rc == 2 and "Not a directory" in err and err.count("\n") == 1, err


def test_capture_graph_gets_a_route_warehouse_and_search(tmp_path, capsys):
    """An imported capture graph (no OSM) -> `routes build` -> exact search finds its routes."""
    from bsdpipe.search import search
    from bsdpipe.stages import routes as R

    nodes, edges = capture_tables()
    nodes.write_parquet(tmp_path / "nodes.parquet")
    edges.write_parquet(tmp_path / "edges.parquet")
    wh = tmp_path / "wh"
    assert run(capsys, "graph", "--nodes", str(tmp_path / "nodes.parquet"), "--edges",
               str(tmp_path / "edges.parquet"), "--city", "cap", "--warehouse", str(wh))[0] == 0
    rc, r, err = run(capsys, "routes", "build", "--city", "cap", "--warehouse", str(wh), "--json")
    assert rc == 0, err
    v = Warehouse(wh).current("cap")
    ga = R.load_graph_arrays(v)
    assert r["total"] == len(R.brute_force_routes(ga, 40)) > 0
    # every 2-node route is found at Hamming 0 by its own descriptor and turn
    for row in R.routes_table(v, 2).to_pylist():
        seq = R.decode(row["start"], row["path"], 2, ga)
        res = search(v, ga.bsd[seq].tolist(), R.unpack_turns(row["tp"], 2)[0].tolist(), k=5)
        assert res["hamming"][0] == 0
    # a second build is a no-op; a missing city is one clear error
    assert run(capsys, "routes", "build", "--city", "cap", "--warehouse", str(wh))[0] == 0
    rc, _, err = run(capsys, "routes", "build", "--city", "nowhere", "--warehouse", str(wh))
    assert rc == 2 and "nowhere" in err
