"""GIS export: every layer readable by geopandas, pyarrow and DuckDB, with the right geometry.

Known answers: node points sit on their location's lon/lat; edge lines join the src and dst
locations; roads reprojected to WGS84 keep their length (geodesic length = the metric length
in the map stage, to 0.2 %); a sampled route's descriptor equals its nodes' BSDs and its turn
string the edges' turn flags; the GraphML has the graph's node and edge counts.
"""

from __future__ import annotations

import json

import duckdb
import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
import shapely

from bsdpipe.cli import main
from bsdpipe.core.errors import InputError
from bsdpipe.export import LAYERS, export_layer
from bsdpipe.store.parquet_meta import read_file_metadata

gpd = pytest.importorskip("geopandas")
nx = pytest.importorskip("networkx")

FORMATS = ("geoparquet", "geojson", "gpkg")
SUFFIX = {"geoparquet": "parquet", "geojson": "geojson", "gpkg": "gpkg"}
TYPES = {"locations": {"Point"}, "nodes": {"Point"}, "edges": {"LineString"},
         "roads": {"LineString", "MultiLineString"}, "buildings": {"Polygon", "MultiPolygon"},
         "routes-sample": {"LineString"}}


@pytest.fixture(scope="module")
def exported(london_small, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    files = {}
    for layer in LAYERS:
        for fmt in FORMATS:
            f = out / f"{layer}.{SUFFIX[fmt]}"
            opts = {"length": 8, "n": 25, "seed": 3} if layer == "routes-sample" else {}
            r = export_layer(london_small, layer, fmt, f, **opts)
            assert r["out"] == str(f) and f.is_file()
            files[layer, fmt] = f
    return files


def _graph(v):
    g = v.stage_path("graph")
    return (pl.read_parquet(g / "locations.parquet"), pl.read_parquet(g / "nodes.parquet"),
            pl.read_parquet(g / "edges.parquet"))


def expected_rows(v, layer):
    locs, nodes, edges = _graph(v)
    m = v.stage_path("map")
    return {"locations": locs.height, "nodes": nodes.height, "edges": edges.height,
            "roads": pq.read_metadata(m / "roads.parquet").num_rows,
            "buildings": pq.read_metadata(m / "buildings.parquet").num_rows,
            "routes-sample": 25}[layer]


@pytest.mark.parametrize("layer", LAYERS)
def test_every_reader_reads_every_layer(exported, london_small, layer):
    n = expected_rows(london_small, layer)
    for fmt in FORMATS:
        f = exported[layer, fmt]
        g = gpd.read_parquet(f) if fmt == "geoparquet" else gpd.read_file(f)
        assert len(g) == n, (layer, fmt)
        assert g.crs is not None and g.crs.equals("OGC:CRS84") or g.crs.to_epsg() == 4326
        assert set(g.geom_type) <= TYPES[layer], (layer, fmt, set(g.geom_type))
        # WGS84 degrees inside the clip's bbox (lon around -0.1, lat around 51.51)
        x0, y0, x1, y1 = g.total_bounds
        assert -0.11 < x0 < x1 < -0.09 and 51.50 < y0 < y1 < 51.52, (layer, fmt)
    f = exported[layer, "geoparquet"]
    t = pq.read_table(f)
    assert t.num_rows == n
    geo = json.loads(t.schema.metadata[b"geo"])
    assert geo["version"] == "1.1.0" and geo["primary_column"] == "geometry"
    col = geo["columns"]["geometry"]
    assert col["encoding"] == "WKB" and col["crs"]["id"] == {"authority": "OGC", "code": "CRS84"}
    assert set(col["geometry_types"]) <= TYPES[layer] and len(col["bbox"]) == 4
    assert col["covering"]["bbox"]["xmin"] == ["bbox", "xmin"]
    b = t.column("bbox").combine_chunks()
    assert np.allclose(b.field("xmin").to_numpy(), shapely.bounds(
        shapely.from_wkb(t.column("geometry").to_numpy(zero_copy_only=False)))[:, 0])
    md = read_file_metadata(f)
    assert "OpenStreetMap" in md["attribution"] and md["kind"] == f"export/{layer}"
    assert md["build_digest"] == london_small.manifest()["build_digest"]
    # DuckDB reads the GeoParquet geometry column as GEOMETRY with the CRS (core, no extension)
    rows = duckdb.sql(f"select count(*), any_value(typeof(geometry)) from read_parquet('{f}')"
                      ).fetchall()
    assert rows[0][0] == n and rows[0][1].startswith("GEOMETRY") and "CRS84" in rows[0][1]


def _spatial():
    con = duckdb.connect()
    try:
        con.execute("load spatial")
    except duckdb.Error:
        try:
            con.execute("install spatial; load spatial")
        except duckdb.Error:
            return None
    return con


def test_duckdb_spatial_functions_if_the_extension_loads(exported, london_small):
    con = _spatial()
    if con is None:
        pytest.skip("DuckDB spatial extension not installable offline for this DuckDB version "
                    "(checked separately with duckdb 1.5.5 + duckdb-extension-spatial)")
    for layer in LAYERS:
        f = exported[layer, "geoparquet"]
        t = con.sql(f"select distinct st_geometrytype(geometry)::varchar from read_parquet('{f}')"
                    ).fetchall()
        assert {r[0] for r in t} <= {x.upper() for x in TYPES[layer]}
        n = con.sql(f"select count(*) from st_read('{exported[layer, 'gpkg']}')").fetchall()[0][0]
        assert n == expected_rows(london_small, layer)


def test_nodes_and_edges_sit_on_their_locations(exported, london_small):
    locs, nodes, edges = _graph(london_small)
    g = gpd.read_parquet(exported["nodes", "geoparquet"]).sort_values("node_id")
    loc = locs.sort("location_id")
    lon = loc["lon"].to_numpy()[g["location_id"].to_numpy()]
    lat = loc["lat"].to_numpy()[g["location_id"].to_numpy()]
    assert np.allclose(g.geometry.x, lon, atol=1e-9) and np.allclose(g.geometry.y, lat, atol=1e-9)
    assert (g["bsd_code"] == [format(int(b), "04b") for b in g["bsd"]]).all()
    b = g["bsd"].to_numpy().astype(np.uint8)
    assert (g["junction_front"].to_numpy() == ((b >> 3) & 1).astype(bool)).all()
    assert (g["gap_right"].to_numpy() == (b & 1).astype(bool)).all()
    e = gpd.read_parquet(exported["edges", "geoparquet"])
    node_loc = nodes.sort("node_id")["location_id"].to_numpy()
    start = shapely.get_coordinates(shapely.get_point(e.geometry.values, 0))
    end = shapely.get_coordinates(shapely.get_point(e.geometry.values, -1))
    assert np.allclose(start[:, 0], loc["lon"].to_numpy()[node_loc[e["src"]]])
    assert np.allclose(end[:, 1], loc["lat"].to_numpy()[node_loc[e["dst"]]])
    assert e["turn"].sum() == edges["turn"].sum()
    # locations are one spacing (10 m) apart along a road; edges join adjacent locations
    assert 5 < e["length_m"].median() < 15


def test_roads_keep_their_length_in_wgs84(exported, london_small):
    from pyproj import Geod

    g = gpd.read_parquet(exported["roads", "geoparquet"])
    geod = Geod(ellps="WGS84")
    km = sum(geod.geometry_length(x) for x in g.geometry) / 1000
    metric = pq.read_table(london_small.stage_path("map") / "roads.parquet",
                           columns=["length_m"]).column("length_m").to_numpy().sum() / 1000
    assert km == pytest.approx(metric, rel=2e-3)
    b = gpd.read_file(exported["buildings", "gpkg"])
    assert b.geometry.is_valid.mean() > 0.99


def test_routes_sample_matches_the_graph(exported, london_small):
    _, nodes, edges = _graph(london_small)
    bsd = nodes.sort("node_id")["bsd"].to_numpy()
    turn = {(a, b): t for a, b, t in edges.iter_rows()}
    r = gpd.read_parquet(exported["routes-sample", "geoparquet"])
    from bsdpipe.stages.routes import decode, load_graph_arrays

    ga = load_graph_arrays(london_small)
    assert len(set(r["key"])) == len(r) == 25 and (r["length"] == 8).all()
    for row in r.itertuples():
        nd = decode(int(row.start), int(row.path), 8, ga.csr)
        assert row.bsd_seq == ",".join(format(int(bsd[i]), "04b") for i in nd)
        assert row.turns == "".join("1" if turn[(int(a), int(b))] else "0"
                                    for a, b in zip(nd[:-1], nd[1:]))
        assert row.end_node == nd[-1] and len(row.geometry.coords) == 8
    # the GeoJSON keeps uint64 columns exactly as decimal strings
    gj = json.loads(exported["routes-sample", "geojson"].read_text())
    assert "OpenStreetMap" in gj["attribution"]
    assert [int(f["properties"]["path"]) for f in gj["features"]] == [int(p) for p in r["path"]]
    # seeded: the same sample again
    again = export_layer(london_small, "routes-sample", "geoparquet",
                         exported["routes-sample", "geoparquet"].with_name("again.parquet"),
                         length=8, n=25, seed=3)
    assert gpd.read_parquet(again["out"])["key"].tolist() == r["key"].tolist()


def test_graphml_opens_in_networkx_with_the_graph_counts(london_small, tmp_path):
    _, nodes, edges = _graph(london_small)
    f = tmp_path / "graph.graphml"
    r = export_layer(london_small, "nodes", "graphml", f)
    assert (r["nodes"], r["edges"]) == (nodes.height, edges.height)
    g = nx.read_graphml(f, node_type=int)
    assert isinstance(g, nx.DiGraph)
    assert g.number_of_nodes() == nodes.height and g.number_of_edges() == edges.height
    n0 = nodes.sort("node_id").row(0, named=True)
    assert g.nodes[0]["bsd"] == n0["bsd"] and g.nodes[0]["bsd_code"] == format(n0["bsd"], "04b")
    assert sum(1 for *_, d in g.edges(data=True) if d["turn"]) == edges["turn"].sum()
    assert "OpenStreetMap" in g.graph["attribution"]


def test_export_cli_and_bad_input(london_small, tmp_path, capsys):
    root = str(london_small.path.parent.parent)
    base = ["export", "--warehouse", root, "--city", "london-small"]
    assert main([*base, "--layer", "edges", "--format", "geojson", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["rows"] == expected_rows(london_small, "edges")
    # beside the city's versions, never inside the published one
    assert r["out"] == str(london_small.path.parent / "exports" / london_small.name /
                           "edges.geojson")
    assert not (london_small.path / "export").exists()
    # graphml of a map layer, options on the wrong layer, a folder as --out: exit 2, one line
    assert main([*base, "--layer", "roads", "--format", "graphml"]) == 2
    assert "directed node graph" in capsys.readouterr().err
    assert main([*base, "--layer", "nodes", "--length", "5"]) == 2
    assert main([*base, "--layer", "nodes", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 2 and "is a folder" in err
    with pytest.raises(InputError, match="lengths 1..40"):
        export_layer(london_small, "routes-sample", "geoparquet", tmp_path / "x.parquet",
                     length=41)
    assert not list(tmp_path.iterdir())
