"""Self-describing Parquet: every file's key-value metadata, and integer-typed partitions.

- Every Parquet file of a built version (map, graph, routes, evaluation) carries the OSM
  credit, a description, the bsdpipe version and the version's build digest.
- A capture graph's files credit the capture, not OpenStreetMap.
- Plain DuckDB, polars and pyarrow read the route partitions' ``length`` and ``bucket`` as
  integers, with the manifest's row counts; versions written with zero-padded folder names
  are still read by bsdpipe.
"""

from __future__ import annotations

import json
import shutil

import duckdb
import polars as pl
import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq
import pytest

from bsdpipe.cli import main
from bsdpipe.store import parquet_meta as PM


@pytest.fixture(scope="module")
def version(london_small):
    root = london_small.path.parent.parent
    assert main(["evaluate", "--warehouse", str(root), "--city", "london-small", "--routes", "4",
                 "--route-len", "10", "--seed", "9", "--run", "meta-test", "--no-figures"]) == 0
    return london_small


def _kind(rel: str) -> str:
    parts = rel.split("/")
    if parts[0] == "routes":
        return "routes"
    if parts[0] == "eval":
        return f"eval/{parts[-1].removesuffix('.parquet')}"
    return f"{parts[0]}/{parts[-1].removesuffix('.parquet')}"


def test_every_parquet_file_describes_itself(version):
    m = version.manifest()
    from bsdpipe.store import artifacts

    run = artifacts.resolve(version, "eval", "meta-test")[0]
    files = sorted(p for p in version.path.rglob("*.parquet") if "/export/" not in str(p))
    files += sorted(run.glob("*.parquet"))  # the run is kept outside the version
    assert len(files) > 40  # map 3 + graph 3 + routes (one per length x bucket) + eval 3
    kinds = set()
    for f in files:
        rel = (f"eval/{f.name}" if f.parent == run else str(f.relative_to(version.path)))
        md = PM.read_file_metadata(f)
        assert md.get("kind") == _kind(rel), rel
        assert md["attribution"].startswith("Map data (c) OpenStreetMap contributors, ODbL 1.0"), rel
        assert md["license"] == "ODbL-1.0"
        assert md["version"] == PM.package_version() != "unknown"
        assert md["build_digest"] == m["build_digest"], rel
        assert md["city"] == "london-small"
        assert len(md["description"]) > 40, rel
        kinds.add(md["kind"])
        if md["kind"] == "routes":
            assert int(md["length"]) == int(f.parent.parent.name.split("=")[1])
            assert "bits [4i, 4i+4)" in md["description"] and "mixed-radix" in md["description"]
    assert {"map/roads", "map/buildings", "map/junctions", "graph/nodes", "graph/edges",
            "graph/locations", "routes", "eval/results", "eval/localisation",
            "eval/test_routes"} <= kinds
    # GeoParquet's own metadata is kept beside ours
    assert b"geo" in pq.read_schema(version.stage_path("map") / "roads.parquet").metadata
    # the packing description is what the bits really are: decode one route by it
    t = pq.read_table(next(version.stage_path("routes").glob("length=3/bucket=*/*.parquet")))
    d0 = t.column("d0")[0].as_py()
    nodes = pl.read_parquet(version.stage_path("graph") / "nodes.parquet").sort("node_id")
    from bsdpipe.stages.routes import decode, load_graph_arrays

    route = decode(t.column("start")[0].as_py(), t.column("path")[0].as_py(), 3,
                   load_graph_arrays(version).csr)
    assert [(d0 >> (4 * i)) & 15 for i in range(3)] == nodes["bsd"].to_numpy()[route].tolist()


def test_capture_graph_files_credit_the_capture(tmp_path):
    from bsdpipe.core.config import GraphConfig
    from bsdpipe.stages.graph import import_capture_graph, write_graph

    nodes = pl.DataFrame({"node_id": [1, 2, 3, 4], "location_id": [7, 7, 8, 8],
                          "lon": [-0.1, -0.1, -0.1, -0.1], "lat": [51.5, 51.5, 51.5001, 51.5001],
                          "heading_deg": [0.0, 180.0, 0.0, 180.0], "bsd": [0, 15, 5, 10]})
    edges = pl.DataFrame({"src": [1, 4], "dst": [3, 2]})
    g = import_capture_graph(nodes, edges, GraphConfig(), name="street-walk")
    cap = tmp_path / "cap"  # a hand-made version folder: manifest + graph stage
    cap.mkdir()
    (cap / "manifest.json").write_text(json.dumps({"schema_version": 1,
                                                   "build_digest": "abc123"}))
    write_graph(g, cap / "graph")
    md = PM.read_file_metadata(cap / "graph" / "nodes.parquet")
    assert "capture graph 'street-walk'" in md["attribution"]
    assert "OpenStreetMap" not in md["attribution"].replace("not OpenStreetMap data", "")
    assert "license" not in md and md["build_digest"] == "abc123"
    # outside a warehouse: no digest, still the credit and version
    f = tmp_path / "loose.parquet"
    PM.write_table(pa.table({"x": [1]}), f, "sql")
    md = PM.read_file_metadata(f)
    assert "build_digest" not in md and "OpenStreetMap" in md["attribution"]


def test_plain_readers_type_partitions_as_integers(version):
    lengths = {int(k): e["rows"] for k, e in version.stage_info("routes")["lengths"].items()}
    root = version.stage_path("routes")
    glob = str(root / "**" / "*.parquet")
    # DuckDB, no hive_types given
    rows = duckdb.sql(f"select typeof(length), typeof(bucket), length, count(*) from read_parquet("
                      f"'{glob}', hive_partitioning = true) group by all order by length"
                      ).fetchall()
    assert {(r[0], r[1]) for r in rows} == {("BIGINT", "BIGINT")}
    assert {r[2]: r[3] for r in rows} == lengths
    assert duckdb.sql(f"select count(*) from read_parquet('{glob}', hive_partitioning = true) "
                      "where length = 5 and bucket >= 0").fetchall()[0][0] == lengths[5]
    # polars
    lf = pl.scan_parquet(glob, hive_partitioning=True)
    schema = lf.collect_schema()
    assert schema["length"] == pl.Int64 and schema["bucket"] == pl.Int64
    got = lf.group_by("length").len().collect()
    assert dict(zip(got["length"].to_list(), got["len"].to_list())) == lengths
    # pyarrow
    d = ds.dataset(root, format="parquet", partitioning="hive")
    assert pa.types.is_integer(d.schema.field("length").type)
    assert pa.types.is_integer(d.schema.field("bucket").type)
    assert d.count_rows(filter=ds.field("length") == 7) == lengths[7]


def test_zero_padded_versions_are_still_read(version, tmp_path):
    from bsdpipe.search import clear_cache, search
    from bsdpipe.stages.routes import route_files, routes_table
    from bsdpipe.store.warehouse import Version

    copy = tmp_path / "v0001"
    shutil.copytree(version.path, copy, ignore=shutil.ignore_patterns("eval", "export"))
    for d in sorted(copy.glob("routes/length=*/bucket=*")):
        d.rename(d.parent / f"bucket={int(d.name.split('=')[1]):02d}")
    for d in sorted(copy.glob("routes/length=*")):
        d.rename(d.parent / f"length={int(d.name.split('=')[1]):02d}")
    # an older build recorded its (padded) file names in the manifest's file record
    import re

    mpath = copy / "manifest.json"
    m = json.loads(mpath.read_text())
    pad = lambda k: re.sub(r"length=(\d+)/bucket=(\d+)",  # noqa: E731
                           lambda g: f"length={int(g[1]):02d}/bucket={int(g[2]):02d}", k)
    if isinstance(m.get("files"), dict):
        m["files"] = {pad(k): v for k, v in m["files"].items()}
    m.pop("manifest_checksum", None)  # nor did its manifest carry a checksum of its own
    mpath.write_text(json.dumps(m))
    old = Version(copy)
    assert (copy / "routes" / "length=05").is_dir()
    assert len(route_files(old, 5)) == len(route_files(version, 5)) > 0
    assert routes_table(old, 9).num_rows == routes_table(version, 9).num_rows
    q = pl.read_parquet(version.stage_path("graph") / "nodes.parquet")["bsd"].to_list()[:6]
    for engine in ("numpy", "duckdb"):
        clear_cache()
        a = search(version, q, "00000", k=5, engine=engine)
        b = search(old, q, "00000", k=5, engine=engine)
        assert a.select("start", "path", "hamming").equals(b.select("start", "path", "hamming"))
