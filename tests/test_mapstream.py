"""The map stage in bounded memory (``ingest.mapstream``) against the in-memory reader
(``osm.read_osm``), on real extracts, with blocks of ways and buildings and junction parts
small enough that every seam is crossed many times."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import LONDON_SMALL_BBOX, extract
from osm_maps import t_junction_map

from bsdpipe.core.config import Config
from bsdpipe.core.errors import InputError
from bsdpipe.ingest import mapstream, nodelocs, osm
from bsdpipe.ingest.mapdata import load_map, write_map
from bsdpipe.store.warehouse import Warehouse


@pytest.mark.parametrize("city,bbox,way_block,building_block,part,nodes_out_of_core", [
    ("london", LONDON_SMALL_BBOX, 700, 300, 4000, True),
    ("munich", None, 2000, 500, 5000, False),
])
def test_streamed_map_stage_equals_read_osm(tmp_path, monkeypatch, city, bbox, way_block,
                                            building_block, part, nodes_out_of_core):
    monkeypatch.setattr(mapstream, "WAY_BLOCK", way_block)
    monkeypatch.setattr(mapstream, "BUILDING_BLOCK", building_block)
    monkeypatch.setattr(mapstream, "JUNCTION_PART", part)
    monkeypatch.setattr(mapstream, "ROW_GROUP", 29)
    if nodes_out_of_core:  # node locations joined out of core: 5 parts, many blocks of ways
        monkeypatch.setattr(mapstream, "LOCATIONS_IN_MEMORY", 0)
        monkeypatch.setattr(nodelocs, "LOCATION_BLOCK", 3000)
        monkeypatch.setattr(nodelocs, "NODE_PART", 10000)
        monkeypatch.setattr(nodelocs, "TEXT_CHUNK", 5000)
        seen = []
        real = nodelocs.locate
        monkeypatch.setattr(nodelocs, "locate", lambda *a: seen.append(a[2:]) or real(*a))
    cfg = Config()
    v = Warehouse(tmp_path / "wh").city(city).build_dir("d")
    mapstream.ingest_stage(v, extract(city), cfg, bbox=bbox)
    ref = osm.read_osm(extract(city), cfg.map, bbox)
    got = load_map(v.stage_path("map"))
    for name in ("roads", "junctions", "buildings"):
        assert getattr(got, name).equals(getattr(ref, name)), name
    assert got.crs == ref.crs and got.bbox == ref.bbox
    assert got.info == {**ref.info, "input_sha256": got.info["input_sha256"]}
    info = v.manifest()["stages"]["map"]
    assert {k: info[k] for k in ref.counts()} == json.loads(json.dumps(ref.counts()))
    folder = v.stage_path("map")
    write_map(ref, tmp_path / "ref")
    for name in ("roads", "buildings"):  # written a block at a time, with the whole bounds
        f = pq.ParquetFile(folder / f"{name}.parquet")
        assert f.metadata.num_row_groups > 1
        md = f.schema_arrow.metadata
        ref_md = pq.read_schema(tmp_path / "ref" / f"{name}.parquet").metadata
        assert md[b"geo"] == ref_md[b"geo"] and md[b"bsdpipe"] == ref_md[b"bsdpipe"]
    assert not (folder / "_work").exists()
    if nodes_out_of_core:
        (n_nodes, n_blocks), = seen
        assert n_nodes > 4 * 10000 and n_blocks > 10  # parts of the join, blocks of ways


def test_opl_way_nodes_reads_node_lists():
    text = (b"w1 Thighway=x,name=n1%20%n N\n"
            b"w2 T Nn12,n-3,n45\n"
            b"w3 Tbuilding=yes,note=n5 Nn7,n100000000001\n")
    counts, ids = nodelocs.opl_way_nodes(text)
    assert counts.tolist() == [0, 3, 2]
    assert ids.tolist() == [12, -3, 45, 7, 100000000001]


def test_vertex_layers_across_parts(tmp_path, monkeypatch):
    """A tunnel under a T junction: the nodes where layers meet, resolved part by part."""
    cfg = Config()
    p = t_junction_map(tmp_path, {"tunnel": "yes", "layer": "-1"})
    monkeypatch.setattr(mapstream, "WAY_BLOCK", 1)
    monkeypatch.setattr(mapstream, "JUNCTION_PART", 1)
    v = Warehouse(tmp_path / "wh").city("t").build_dir("d")
    mapstream.ingest_stage(v, p, cfg)
    got, ref = load_map(v.stage_path("map")), osm.read_osm(p, cfg.map)
    for name in ("roads", "junctions", "buildings"):
        assert getattr(got, name).equals(getattr(ref, name)), name


def test_streamed_stage_errors_leave_nothing(tmp_path):
    cfg = Config()
    v = Warehouse(tmp_path / "wh").city("c").build_dir("d")
    with pytest.raises(InputError, match="no roads of the selected classes .* inside the bbox"):
        mapstream.ingest_stage(v, extract("london"), cfg, bbox=(-0.1010, 51.5125, -0.1009, 51.5126))
    assert not v.has_stage("map")
    assert not [q for q in v.path.iterdir() if q.name.startswith(".tmp")]


def test_junction_keys_find_every_layer():
    keys = mapstream._Junctions(np.array([5, 3, 5, 9]), np.array([1, 0, -1, 0]),
                                np.zeros(0, np.int64), np.zeros(0, np.int64))
    got = keys.flags(np.array([5, 5, 5, 3, 3, 9, 4, 10]), np.array([1, -1, 0, 0, 1, 0, 0, 0]))
    assert got.tolist() == [True, True, False, True, False, True, False, False]
