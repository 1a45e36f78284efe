"""The graph stage in bounded memory (``stages.graphstream``) against the in-memory graph and
the untiled descriptors, on real extracts, with blocks and tiles small enough that every
seam is crossed many times."""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import shapely
from conftest import LONDON_SMALL_BBOX, extract
from osm_maps import t_junction_map

from bsdpipe.core.config import Config
from bsdpipe.core.errors import InputError
from bsdpipe.ingest.mapdata import load_map
from bsdpipe.ingest.mapstream import ingest_stage
from bsdpipe.stages import descriptors, graphstream, spillsort
from bsdpipe.stages.graph import build_graph, graph_stage, load_graph
from bsdpipe.store.warehouse import Warehouse


def in_memory(v, cfg):
    """``build_graph`` + ``compute_bsd`` in one tile: the reference."""
    md = load_map(v.stage_path("map"))
    g = build_graph(md, cfg.graph)
    x, y = g.node_xy()
    seg = g.locations["segment_id"].to_numpy()[g.nodes["location_id"].to_numpy()]
    bsd = descriptors.compute_bsd(
        x, y, g.nodes["grid_heading_deg"].to_numpy(), md.junctions_xy(), md.building_geoms(),
        cfg.descriptors, node_layer=md.roads["layer"].to_numpy()[seg],
        junction_layers=md.junctions["layers"].to_list(), tile_m=None)
    return g.with_bsd(bsd)


@pytest.mark.parametrize("city,bbox,block,tile_m", [
    ("london", LONDON_SMALL_BBOX, 7, 80.0),
    ("munich", None, 101, 250.0),
])
def test_streamed_stage_equals_in_memory_untiled(tmp_path, monkeypatch, city, bbox, block,
                                                 tile_m):
    cfg = Config()
    v = Warehouse(tmp_path / "wh").city(city).build_dir("d")
    ingest_stage(v, extract(city), cfg, bbox=bbox)
    monkeypatch.setattr(graphstream, "ROAD_BLOCK", block)
    monkeypatch.setattr(graphstream, "BUILDING_BATCH", 97)
    monkeypatch.setattr(graphstream, "PAIR_CHUNK", 40)
    monkeypatch.setattr(spillsort, "SORT_BATCH", 64)  # sorted spills read back in many batches
    monkeypatch.setattr(descriptors, "TILE_M", tile_m)
    graph_stage(v, cfg)
    ref = in_memory(v, cfg)
    got = load_graph(v.stage_path("graph"))
    for name in ("locations", "nodes", "edges"):
        assert getattr(got, name).equals(getattr(ref, name)), name
    assert got.meta == ref.meta and got.crs == ref.crs
    info = v.manifest()["stages"]["graph"]
    assert info["bsd_histogram"] == ref.bsd_histogram()
    assert {k: info[k] for k in ref.counts()} == ref.counts()
    f = pq.ParquetFile(v.stage_path("graph") / "locations.parquet")
    assert f.metadata.num_row_groups > 3  # written a block at a time
    assert not (v.stage_path("graph") / "_work").exists()
    assert (ref.nodes["bsd"].to_numpy() & 8).any() and (ref.nodes["bsd"].to_numpy() & 2).any()
    assert ref.edges["turn"].any()


def test_stage_on_a_hand_made_map_and_errors(tmp_path, monkeypatch):
    """One block per segment: the T junction's edges across its vertex are all there; a
    building that is not a polygon is one InputError and nothing is written."""
    cfg = Config()
    v = Warehouse(tmp_path / "wh").city("t").build_dir("d")
    ingest_stage(v, t_junction_map(tmp_path), cfg)
    monkeypatch.setattr(graphstream, "ROAD_BLOCK", 1)
    graph_stage(v, cfg)
    ref = in_memory(v, cfg)
    got = load_graph(v.stage_path("graph"))
    assert got.edges.equals(ref.edges) and got.nodes.equals(ref.nodes)
    path = v.stage_path("map") / "buildings.parquet"
    t = pq.read_table(path)
    wkb = t.column("geometry").to_pylist()
    wkb[-1] = shapely.to_wkb(shapely.LineString([(0, 0), (1, 1)]))
    pq.write_table(t.set_column(t.schema.get_field_index("geometry"), "geometry",
                                pa.array(wkb, t.schema.field("geometry").type)), path)
    with pytest.raises(InputError, match=rf"buildings\[{len(wkb) - 1}\] is a LineString"):
        graph_stage(v, cfg)
    assert load_graph(v.stage_path("graph")).edges.equals(ref.edges)  # the old stage stays
    assert [p.name for p in v.path.iterdir() if p.name.startswith(".tmp-")] == []


def test_sorted_spills_by_key_range_and_whole_keys(tmp_path, monkeypatch):
    """A spill sorted by DuckDB and read back in small batches: whole keys per run, key
    ranges per cursor call, every row once; rows out of order are one SchemaError."""
    import numpy as np

    from bsdpipe.core.errors import SchemaError

    monkeypatch.setattr(spillsort, "SORT_BATCH", 7)
    key = np.random.default_rng(1).integers(0, 40, 500)
    schema = pa.schema([("key", pa.int64()), ("v", pa.int64())])
    spill = tmp_path / "s.parquet"

    def write():
        pq.write_table(pa.table({"key": key, "v": np.arange(500)}, schema=schema), spill)

    sorter = spillsort.Sorter(tmp_path)
    try:
        write()
        runs = list(spillsort.whole_keys(sorter.sorted(spill, "by_key.sql", "key")))
        assert len(runs) > 5 and not spill.exists()
        ends = [r.column("key").to_numpy() for r in runs]
        assert all(a[-1] < b[0] for a, b in zip(ends, ends[1:]))  # no key split
        assert sorted(np.concatenate([r.column("v").to_numpy() for r in runs])) == list(range(500))
        write()
        cur = spillsort.KeyCursor(sorter.sorted(spill, "by_key.sql", "key"), schema)
        got = [cur.until(b).column("key").to_numpy() for b in (0, 3, 3, 17, 40)]
        assert [len(g) for g in got] == [0, (key < 3).sum(), 0, ((key >= 3) & (key < 17)).sum(),
                                         (key >= 17).sum()]
        assert all((np.diff(g) >= 0).all() for g in got) and cur.rest() == 0
        out = tmp_path / "s-sorted.parquet"
        pq.write_table(pa.table({"key": [3, 1], "v": [0, 1]}, schema=schema), out)
        with pytest.raises(SchemaError, match="not sorted by key"):
            list(spillsort.KeyCursor(spillsort.read_sorted(out, "key", 7), schema).until(9))
    finally:
        sorter.close()
