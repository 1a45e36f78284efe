"""Candidate search: duckdb == numpy == reference (Python loop, BK-tree), ties included; the
tie order on a hand-made graph; every bad input.

The fixture warehouse is a hand-made grid graph (4 directed nodes per location, no U-turns)
with random BSDs drawn from a few values (many ties), its routes written by the real
``bsdpipe.stages.routes`` writer with small buckets / row groups, so that hive and row-group pruning
and several buckets per length are exercised.
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from scale_helpers import search_grid as grid_graph
from scale_helpers import write_warehouse

from bsdpipe import search
from bsdpipe.cli import main as cli_main
from bsdpipe.core.errors import InputError, SchemaError, WarehouseError
from bsdpipe.search import numpy_engine, search_batch
from bsdpipe.search import search as run_search
from bsdpipe.search.reference import BKTreeSearch, python_search
from bsdpipe.stages import routes
from bsdpipe.store import integrity
from bsdpipe.store.warehouse import Version, Warehouse

FIXTURE_M = 10


# -- fixture warehouse ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def fixture_wh(tmp_path_factory) -> Version:
    root = tmp_path_factory.mktemp("search_wh")
    nodes, locations, edges = grid_graph(5, 3, seed=1)
    v = write_warehouse(root, "grid", nodes, locations, edges, FIXTURE_M,
                        bucket_rows=300, row_group_rows=1024)
    search.clear_cache()
    return v


def _keys(frame: pl.DataFrame) -> list[tuple[int, int, int]]:
    return list(zip(frame["start"].to_list(), frame["path"].to_list(), frame["hamming"].to_list()))


def _batch_keys(res, i: int) -> list[tuple[int, int, int]]:
    c = int(res.count[i])
    return list(zip(res.start[i, :c].tolist(), res.path[i, :c].tolist(),
                    res.hamming[i, :c].tolist()))


def random_queries(version: Version, count: int, seed: int, max_len: int,
                   flip: float = 0.25) -> list[tuple[np.ndarray, np.ndarray | None]]:
    """True route descriptors drawn from the warehouse with bits flipped at rate ``flip``;
    the turn filter is the true pattern (1/2), none (1/3) or a random pattern (1/6)."""
    rng = np.random.default_rng(seed)
    info = version.stage_info("routes")
    lengths = sorted(int(n) for n in info["lengths"] if int(n) <= max_len)
    out = []
    tables: dict[int, dict[str, np.ndarray]] = {}
    for _ in range(count):
        n = int(rng.choice(lengths))
        if n not in tables:
            t = routes.routes_table(version, n)
            tables[n] = {c: t.column(c).to_numpy() for c in ("tp", "d0", "d1", "d2")}
        cols = tables[n]
        r = int(rng.integers(len(cols["tp"])))
        row = {c: int(v[r]) for c, v in cols.items()}
        bsd = routes.unpack(row["d0"], row["d1"], row["d2"], n)[0]
        bits = (bsd[:, None] >> np.arange(4)) & 1
        bits ^= (rng.random(bits.shape) < flip).astype(bits.dtype)
        bsd = (bits << np.arange(4)).sum(axis=1).astype(np.uint8)
        u = rng.random()
        if u < 0.5:
            turns = routes.unpack_turns(row["tp"], n)[0]
        elif u < 0.5 + 1 / 3:
            turns = None
        else:
            turns = rng.random(n - 1) < 0.3
        out.append((bsd, turns))
    return out


# -- engines agree --------------------------------------------------------------------------
@pytest.mark.parametrize("chunk", [None, 97])
def test_engines_agree_with_reference(fixture_wh, monkeypatch, chunk):
    """300 random queries: numpy == duckdb == plain-loop reference, same rows, same order."""
    if chunk:  # force many chunks and several query blocks in the full scan
        monkeypatch.setattr(numpy_engine, "SCAN_CHUNK", chunk)
        monkeypatch.setattr(numpy_engine, "SCAN_QUERIES", 3)
    queries = random_queries(fixture_wh, 200 if chunk is None else 60, seed=7, max_len=FIXTURE_M)
    nonempty = ties = 0
    for bsd, turns in queries:
        k = 7
        ref = python_search(fixture_wh, bsd.tolist(), turns, k=k)
        got_np = _keys(run_search(fixture_wh, bsd.tolist(), turns, k=k, engine="numpy"))
        got_db = _keys(run_search(fixture_wh, bsd.tolist(), turns, k=k, engine="duckdb"))
        assert got_np == ref, (bsd, turns)
        assert got_db == ref, (bsd, turns)
        if turns is not None and chunk is None:  # arrays: packed by the kernel, any strides
            assert _keys(run_search(fixture_wh, bsd, turns, k=k)) == ref, (bsd, turns)
            wide = np.repeat(bsd, 2), np.repeat(turns, 2)  # views with a stride of 2
            assert _keys(run_search(fixture_wh, wide[0][::2], wide[1][::2], k=k)) == ref
        nonempty += bool(ref)
        hs = [h for _, _, h in ref]
        ties += len(hs) != len(set(hs))
    assert nonempty > len(queries) // 2
    assert ties > len(queries) // 4  # the fixture really exercises tie ordering


def test_interpreted_answers_equal_compiled(fixture_wh):
    """``answer_interpreted``: the next call answers by numpy calls (query and decode), with
    the compiled kernels' rows, order, node sequences and end locations; later calls compile."""
    for bsd, turns in random_queries(fixture_wh, 120, seed=13, max_len=FIXTURE_M):
        for k in (1, 7, 500):
            want = run_search(fixture_wh, bsd, turns, k=k)
            search.answer_interpreted(1)
            got = run_search(fixture_wh, bsd, turns, k=k)
            assert not got._compiled and want._compiled
            assert got.rows() == want.rows(), (bsd, turns, k)
    search.answer_interpreted(0)
    # in a fresh process the interpreted call decodes from the key view (the CSR and end
    # locations alone, not the whole graph): the same rows
    from bsdpipe.search.onerun import run_query
    from bsdpipe.search.query import quick_query
    from bsdpipe.store.keyview import KeyView

    for bsd, turns in random_queries(fixture_wh, 12, seed=17, max_len=FIXTURE_M):
        want = run_search(fixture_wh, bsd, turns, k=7).rows()
        search.clear_cache()
        search.answer_interpreted(1)
        got = run_search(fixture_wh, bsd, turns, k=7)
        assert isinstance(search.routes_stage(fixture_wh).key_view(), KeyView)
        assert got.rows() == want, (bsd, turns)
        if turns is not None:  # answered from the pattern's run in the bucket file
            n, q, tp = quick_query(np.asarray(bsd, np.uint8), np.asarray(turns, bool))
            s, p, h = run_query(search.routes_stage(fixture_wh), n, q, tp, 7)
            assert list(zip(s.tolist(), p.tolist(), h.tolist())) == \
                [(r[1], r[2], r[4]) for r in want]
    search.clear_cache()
    # a one-bucket index (what an interpreted turn-filtered call reads) answers every pattern
    # of its bucket as the whole index does
    from bsdpipe.search import index as X

    stage = search.routes_stage(fixture_wh)
    n = FIXTURE_M
    whole = X.load_index(stage, n)
    assert stage.n_buckets(n) > 1
    for b in range(stage.n_buckets(n)):
        X.clear_cache()  # (with the whole index cached, load_index returns it)
        part = X.load_index(stage, n, bucket=b)
        mine = [tp for tp in whole.keys.tolist() if search.bucket_for(tp, stage.n_buckets(n)) == b]
        assert part.rows < whole.rows and sorted(part.keys.tolist()) == sorted(mine)
        for tp in mine[:20]:
            q = whole.row_words(*whole.run(tp))[0]
            q = np.r_[q, np.zeros(3 - q.size, np.uint64)]
            for a, c in zip(part.query(q, tp, 5), whole.query(q, tp, 5)):
                assert np.array_equal(a, c)


def test_key_view_is_the_loaders_csr_or_declines(tmp_path):
    """``keyview.read_key_view``: a graph written in CSR order gives the full loader's CSR,
    node locations and lon / lat; edges in another order (which the full loader sorts) or
    nodes out of id order are left to the full loader (None)."""
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.store.keyview import read_key_view

    nodes, locations, edges = grid_graph(3, 2, seed=4)
    v = Version(tmp_path)
    (tmp_path / "graph").mkdir()

    def write(nd, ed):
        nd.write_parquet(tmp_path / "graph" / "nodes.parquet")
        locations.write_parquet(tmp_path / "graph" / "locations.parquet")
        ed.write_parquet(tmp_path / "graph" / "edges.parquet")

    write(nodes, edges)
    kv, ga = read_key_view(v), load_graph_arrays(v)
    for a in ("indptr", "dst", "node_location", "loc_lon", "loc_lat"):
        assert np.array_equal(getattr(kv, a), getattr(ga, a)), a
    write(nodes, edges.reverse())
    assert read_key_view(v) is None
    write(nodes.reverse(), edges)
    assert read_key_view(v) is None


@pytest.mark.parametrize("per_tp", [True, False])
def test_bktree_agrees(fixture_wh, per_tp):
    bk = BKTreeSearch(fixture_wh, per_tp=per_tp)
    for bsd, turns in random_queries(fixture_wh, 60, seed=11, max_len=FIXTURE_M):
        assert bk.search(bsd, turns, k=5) == python_search(fixture_wh, bsd, turns, k=5)


@pytest.mark.parametrize("engine", ["numpy", "duckdb"])
def test_batch_equals_single(fixture_wh, monkeypatch, engine):
    monkeypatch.setattr(numpy_engine, "SCAN_CHUNK", 200)
    monkeypatch.setattr(numpy_engine, "SCAN_QUERIES", 4)
    monkeypatch.setattr(numpy_engine, "DIRECT_MAX", 500)  # big tp groups through the chunked scan
    rng = np.random.default_rng(3)
    for n in (1, 2, 6, FIXTURE_M):
        qs = random_queries(fixture_wh, 25, seed=n, max_len=FIXTURE_M)
        d = np.stack([rng.integers(0, 16, n).astype(np.uint8) if len(b) != n else b
                      for b, _ in qs])
        t = rng.random((len(d), n - 1)) < 0.4
        t[::3] = False  # repeated patterns: several queries per tp group
        for turns in (None, t):
            res = search_batch(fixture_wh, d, turns, k=6, engine=engine)
            assert res.length == n and len(res) == len(d)
            for i in range(len(d)):
                ti = None if turns is None else turns[i]
                assert _batch_keys(res, i) == python_search(fixture_wh, d[i], ti, k=6)
            long = res.to_polars()
            assert long.height == int(res.count.sum())


def test_result_frame(fixture_wh):
    """Columns per the contract; node_ids decode to routes whose BSDs and turns are the
    stored ones; lon/lat are the end node's location."""
    g = fixture_wh.stage_path("graph")
    nodes = pl.read_parquet(g / "nodes.parquet").sort("node_id")
    locs = pl.read_parquet(g / "locations.parquet").sort("location_id")
    bsd = "0101,0000,1111,0011,1010"
    res = run_search(fixture_wh, bsd, "0100", k=4)
    assert res.columns == ["rank", "start", "path", "length", "hamming", "node_ids",
                           "end_node", "lon", "lat"]
    assert res["rank"].to_list() == list(range(1, res.height + 1))
    q = search.parse_descriptor(bsd)
    edges = pl.read_parquet(g / "edges.parquet")
    turn_of = {(a, b): t for a, b, t in edges.iter_rows()}
    for row in res.iter_rows(named=True):
        ids = row["node_ids"]
        assert len(ids) == 5 and ids[0] == row["start"] and ids[-1] == row["end_node"]
        route_bsd = nodes["bsd"].to_numpy()[ids]
        assert sum(int(a ^ b).bit_count() for a, b in zip(route_bsd, q)) == row["hamming"]
        assert [turn_of[pair] for pair in itertools.pairwise(ids)] == [False, True, False, False]
        loc = nodes["location_id"][ids[-1]]
        assert (row["lon"], row["lat"]) == (locs["lon"][loc], locs["lat"][loc])


def test_search_result_answers_like_its_frame(fixture_wh):
    """The result's own answers (rows, dicts, sizes, arrays) equal its polars frame's; frame
    methods pass through; it pickles; a key of another graph fails when decoded."""
    import pickle

    from bsdpipe.search.result import SearchResult
    from bsdpipe.store import graph_io

    for turns in ("0100", None):
        res = run_search(fixture_wh, "0101,0000,1111,0011,1010", turns, k=6)
        f = res.frame
        assert isinstance(f, pl.DataFrame) and res.to_polars() is f
        assert list(res.iter_rows(named=True)) == list(f.iter_rows(named=True))
        assert res.rows() == f.rows() and res.to_dicts() == f.to_dicts()
        assert (len(res), res.height, res.shape, res.columns) == (f.height, f.height, f.shape,
                                                                  f.columns)
        assert res.to_dict(as_series=False) == f.to_dict(as_series=False)
        for c in ("rank", "start", "path", "hamming", "end_node", "lon", "lat"):
            assert np.array_equal(getattr(res, c), f[c].to_numpy())
        assert res.node_ids.tolist() == f["node_ids"].to_list()
        assert f["length"].to_list() == [res.length] * f.height
        assert res.filter(pl.col("hamming") <= 99).equals(f) and res.equals(f)
        back = pickle.loads(pickle.dumps(res))
        assert back.equals(res) and back.node_ids.tolist() == res.node_ids.tolist()
    ga = graph_io.load_graph_arrays(fixture_wh)
    bad = SearchResult(3, np.array([0], np.uint32), np.array([10**12], np.uint64),
                       np.array([0], np.int32), ga)
    assert bad.hamming.tolist() == [0]
    with pytest.raises(SchemaError, match="do not decode"):
        _ = bad.node_ids


def test_decode_small_and_large_paths_agree(fixture_wh):
    """The one decoder (Python ints for a few keys, numpy for many) gives the same node
    sequences both ways, and search reports keys of another graph as a broken warehouse."""
    from bsdpipe.store import graph_io

    ga = graph_io.load_graph_arrays(fixture_wh)
    t = routes.routes_table(fixture_wh, FIXTURE_M)
    start, path = t.column("start").to_numpy(), t.column("path").to_numpy()
    want = routes.decode_batch(start, path, FIXTURE_M, ga.csr)  # numpy path (a tuple csr)
    assert start.size * FIXTURE_M > graph_io.DECODE_PY_MAX
    assert np.array_equal(graph_io.decode_batch(start, path, FIXTURE_M, ga), want)
    assert np.array_equal(graph_io.decode_batch(start[:20], path[:20], FIXTURE_M, ga), want[:20])
    with pytest.raises(SchemaError, match="do not decode"):
        search.decode_keys(ga, start[:3], path[:3] + np.uint64(10**12), FIXTURE_M)


# -- tie order on a hand-made graph ---------------------------------------------------------
@pytest.fixture(scope="module")
def line_wh(tmp_path_factory) -> Version:
    """Locations A-B-C on a line. Nodes: 0=A east, 1=B east, 2=C east, 3=A west, 4=B west,
    5=C west. Edges 0->1, 1->2, 1->5 (turn), 4->3, 5->4. BSDs all 0000 except node 1 (0001)."""
    nodes = pl.DataFrame({"node_id": np.arange(6, dtype=np.int32),
                          "location_id": np.array([0, 1, 2, 0, 1, 2], np.int32),
                          "bsd": np.array([0, 1, 0, 0, 0, 0], np.uint8)})
    locations = pl.DataFrame({"location_id": np.arange(3, dtype=np.int32),
                              "lon": [0.0, 0.001, 0.002], "lat": [51.0, 51.0, 51.0]})
    edges = pl.DataFrame({"src": np.array([0, 1, 1, 4, 5], np.int32),
                          "dst": np.array([1, 2, 5, 3, 4], np.int32),
                          "turn": [False, False, True, False, False]})
    root = tmp_path_factory.mktemp("line_wh")
    return write_warehouse(root, "line", nodes, locations, edges, 3)


@pytest.mark.parametrize("engine", ["numpy", "duckdb"])
def test_tie_order_pinned(line_wh, engine):
    # Routes of 2 nodes (start, path): (0,0)=[0,1] (1,0)=[1,2] (1,1)=[1,5] (4,0)=[4,3]
    # (5,0)=[5,4]. Query 0000,0000: [0,1] has 0001 at step 1, [1,*] 0001 at step 0 -> 1.
    res = run_search(line_wh, "0000,0000", None, k=10, engine=engine)
    assert _keys(res) == [(4, 0, 0), (5, 0, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1)]
    assert res["node_ids"].to_list() == [[4, 3], [5, 4], [0, 1], [1, 2], [1, 5]]
    assert res["lon"].to_list() == [0.0, 0.001, 0.001, 0.002, 0.002]
    # k cuts inside a tie: the smaller (start, path) wins
    assert _keys(run_search(line_wh, "0000,0000", None, k=3, engine=engine)) == \
        [(4, 0, 0), (5, 0, 0), (0, 0, 1)]
    # turn filter: only the B->C-west route turns
    assert _keys(run_search(line_wh, "0000,0000", "1", k=10, engine=engine)) == [(1, 1, 1)]
    assert _keys(run_search(line_wh, "0001,0000", "0", k=3, engine=engine)) == \
        [(1, 0, 0), (4, 0, 1), (5, 0, 1)]
    # a pattern no route has: empty, not an error
    assert run_search(line_wh, "0000,0000,0000", "11", k=3, engine=engine).height == 0
    b = search_batch(line_wh, np.zeros((2, 2), np.uint8), np.array([[True], [False]]), k=3,
                     engine=engine)
    assert b.count.tolist() == [1, 3] and b.hamming[0].tolist() == [1, -1, -1]


# -- bad input ------------------------------------------------------------------------------
@pytest.mark.parametrize("descriptor, match", [
    ("0101,010", "BSD token 2 is '010'"),
    ("0101,01a1", "BSD token 2 is '01a1'"),
    ("", "BSD token 1 is ''"),
    ([], "query descriptor is empty"),
    ([3, 16], "BSD 2 is 16"),
    ([3, 2.5], "BSD 2 is 2.5"),
])
def test_bad_descriptor(fixture_wh, descriptor, match):
    with pytest.raises(InputError, match=match):
        run_search(fixture_wh, descriptor)


@pytest.mark.parametrize("turns, match", [
    ("01", "turn pattern has 2 entries but the query has 4 BSDs: it needs n-1 = 3"),
    ("0101", "turn pattern has 4 entries"),
    ("01x", r"characters \['x'\] are not 0/1"),
    ([True, 2, False], "entry 2 is 2"),
])
def test_bad_turns(fixture_wh, turns, match):
    with pytest.raises(InputError, match=match):
        run_search(fixture_wh, "0000,0001,0010,0011", turns)


def test_bad_descriptor_array(fixture_wh, tmp_path):
    """A uint8 array with a BSD above 15 (packed by the kernel, which declines it) gets the
    parser's error, before a missing warehouse's."""
    bad = np.array([3, 16, 0], np.uint8), np.array([True, False])
    with pytest.raises(InputError, match="BSD 2 is 16"):
        run_search(fixture_wh, *bad)
    with pytest.raises(InputError, match="BSD 2 is 16"):
        run_search(tmp_path / "missing", *bad)
    with pytest.raises(WarehouseError):
        run_search(tmp_path / "missing", bad[0] % 16, bad[1])


@pytest.mark.parametrize("engine", ["numpy", "duckdb"])
def test_length_not_in_warehouse(fixture_wh, engine):
    too_long = ",".join(["0101"] * (FIXTURE_M + 1))
    with pytest.raises(InputError, match=rf"query length {FIXTURE_M + 1}: .* 1..M = {FIXTURE_M}"):
        run_search(fixture_wh, too_long, engine=engine)
    with pytest.raises(InputError, match=rf"query length {FIXTURE_M + 1}"):
        search_batch(fixture_wh, np.zeros((2, FIXTURE_M + 1), np.uint8), engine=engine)


def test_bad_arguments(fixture_wh):
    with pytest.raises(InputError, match="search engine 'sqlite' unknown"):
        run_search(fixture_wh, "0101", engine="sqlite")
    with pytest.raises(InputError, match="k = 0"):
        run_search(fixture_wh, "0101", k=0)
    with pytest.raises(InputError, match=r"expected a \(Q, n\) array"):
        search_batch(fixture_wh, np.zeros(4, np.uint8))
    with pytest.raises(InputError, match="BSDs must be integers 0..15"):
        search_batch(fixture_wh, np.full((2, 3), 16))
    with pytest.raises(InputError, match=r"turns: expected shape \(Q, n-1\) = \(2, 2\)"):
        search_batch(fixture_wh, np.zeros((2, 3), np.uint8), np.zeros((2, 3), bool))


def _copy_version(v: Version, dst: Path) -> Version:
    shutil.copytree(v.path, dst, symlinks=True)
    search.clear_cache()
    return Version(dst)


@pytest.mark.parametrize("engine", ["numpy", "duckdb"])
def test_missing_and_half_written(fixture_wh, tmp_path, engine):
    with pytest.raises(WarehouseError, match="does not exist"):
        run_search(tmp_path / "nowhere", "0101", engine=engine)
    (tmp_path / "empty").mkdir()
    with pytest.raises(WarehouseError, match="no manifest.json"):
        run_search(tmp_path / "empty", "0101", engine=engine)
    with pytest.raises(WarehouseError, match="has no warehouse"):
        Warehouse(tmp_path / "root").current("london")

    # routes stage absent
    v = _copy_version(fixture_wh, tmp_path / "a")
    shutil.rmtree(v.stage_path("routes"))
    with pytest.raises(WarehouseError, match="no routes stage"):
        run_search(v, "0101", engine=engine)
    # an interrupted write: only the temporary folder is there
    (v.path / "_routes_work").mkdir()  # route shards of an interrupted build
    with pytest.raises(WarehouseError, match="half-written .*_routes_work"):
        run_search(v, "0101", engine=engine)
    (v.path / ".tmp-routes-123-1").mkdir()  # an interrupted stage write
    with pytest.raises(WarehouseError, match=r"half-written \(.tmp-routes-123-1"):
        run_search(v, "0101", engine=engine)

    # routes folder present but never recorded as complete in the manifest
    v = _copy_version(fixture_wh, tmp_path / "b")
    m = json.loads(v.manifest_path.read_text())
    del m["stages"]["routes"]
    v.manifest_path.write_text(json.dumps(integrity.seal(m)))
    with pytest.raises(WarehouseError, match="records no completed routes stage"):
        run_search(v, "0101", engine=engine)


def test_files_do_not_match_manifest(fixture_wh, tmp_path):
    v = _copy_version(fixture_wh, tmp_path / "c")
    files = sorted((v.stage_path("routes") / "length=6").glob("bucket=*/*.parquet"))
    files[0].unlink()
    with pytest.raises(WarehouseError, match="the manifest records"):
        run_search(v, "0101,0101,0101,0101,0101,0101")
    v = _copy_version(fixture_wh, tmp_path / "d")
    f = min((v.stage_path("routes") / "length=3").glob("bucket=*/*.parquet"))
    t = pq.read_table(f)
    pq.write_table(t.set_column(0, "start", t.column("start").cast("int64")), f)
    with pytest.raises(WarehouseError, match="bytes, the manifest records"):  # size changed
        run_search(v, "0101,0101,0101")
    m = json.loads(v.manifest_path.read_text())  # a consistent record of a wrong-typed file
    m["files"][str(f.relative_to(v.path))].update(
        bytes=f.stat().st_size, **{integrity.CHECKSUM: integrity.checksum_file(f)})
    v.manifest_path.write_text(json.dumps(integrity.seal(m)))
    with pytest.raises(SchemaError, match="column types do not match"):
        run_search(v, "0101,0101,0101")
    # a file without a column (consistent record): the same error, naming it, from the index
    # and from the one-shot call's run in its bucket file
    pq.write_table(pq.read_table(f).drop_columns(["d0"]), f)
    m["files"][str(f.relative_to(v.path))].update(
        bytes=f.stat().st_size, **{integrity.CHECKSUM: integrity.checksum_file(f)})
    v.manifest_path.write_text(json.dumps(integrity.seal(m)))
    stage = search.routes_stage(v)
    b = int(f.parent.name.split("=")[1])
    turns = next(t for t in ("00", "01", "10", "11") if search.bucket_for(
        int(search.pack_turns(search.parse_turns(t, 3)[None, :])[0]), stage.n_buckets(3)) == b)
    for interpreted in (0, 1):
        search.clear_cache()
        search.answer_interpreted(interpreted)
        with pytest.raises(SchemaError, match="d0: missing"):
            run_search(v, "0101,0101,0101", turns if interpreted else None)
    search.answer_interpreted(0)


# -- CLI ------------------------------------------------------------------------------------
def test_cli_search(fixture_wh, capsys):
    root = str(fixture_wh.path.parents[1])
    args = ["search", "--warehouse", root, "--city", "grid", "--bsd", "0101,0000,1111",
            "--turns", "01", "-k", "3"]
    assert cli_main(args + ["--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    ref = python_search(fixture_wh, "0101,0000,1111", "01", k=3)
    assert [(r["start"], r["path"], r["hamming"]) for r in out["results"]] == ref
    assert out["query"]["length"] == 3 and out["query"]["turns"] == "01"
    assert all(len(r["node_ids"]) == 3 for r in out["results"])
    assert cli_main(args + ["--engine", "duckdb"]) == 0
    text = capsys.readouterr().out
    assert "hamming" in text and f"{ref[0][0]}:{ref[0][1]}" in text
    assert cli_main(["search", "--warehouse", root, "--city", "grid", "--bsd", "0101,012"]) == 2
    assert "BSD token 2 is '012'" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_search_runs(fixture_wh, capsys):
    """The benchmark command runs end to end and its engines agree (no timing asserted)."""
    root = str(fixture_wh.path.parents[1])
    assert cli_main(["bench", "search", "--warehouse", root, "--city", "grid", "--lengths",
                     "3,10", "--queries", "6", "--bk-queries", "2", "--batch", "8",
                     "--bandwidth-mb", "8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for n in ("3", "10"):
        for mode in ("turns", "any"):
            m = out["lengths"][n][mode]
            assert m["engine_mismatches"] == 0 and m["batch"]["identical"]
            assert m["numpy"]["n"] == 6 and m["floor_ms"] >= 0
            exact = [p for p in m["peers"] if "hash" not in p]
            assert exact and all(m["peers"][p]["agree"] == "2/2" for p in exact)
    assert "numpy_any_vs_floor_at_10" in out["targets"]


def test_packing_matches_routes_module():
    rng = np.random.default_rng(5)
    for n in (1, 2, 15, 16, 17, 33, 40, 48):
        bsd = rng.integers(0, 16, (50, n)).astype(np.uint8)
        assert np.array_equal(search.pack_descriptors(bsd), np.stack(routes.pack(bsd), axis=1))
        t = rng.random((50, n - 1)) < 0.5
        want = routes.turn_pattern(t) if n > 1 else np.zeros(50, np.uint64)
        assert np.array_equal(search.pack_turns(t), want)


def test_sql_files_bind_parameters():
    """The queries exist as files and take every value as a bound parameter."""
    for name in ("candidates", "candidates_any", "candidates_batch", "candidates_any_batch"):
        sql = search.load_sql(f"search/{name}.sql")
        assert "$length" in sql and "$k" in sql and "{" not in sql.replace("{'", "")
    assert search.sql_path("search/candidates.sql").parent.name == "search"


# -- real London (a small clip, built once per session by conftest.london_small) -----------
def test_london_engines_agree(london_small):
    """Random queries of lengths 1..M on real London, with and without turns: numpy ==
    duckdb == plain-loop reference (ties included); batches equal single queries."""
    info = london_small.stage_info("routes")
    m = int(info["max_len"])
    assert m == 40 and info["total"] > 10_000
    queries = random_queries(london_small, 200, seed=2026, max_len=m)
    ties = 0
    for bsd, turns in queries:
        ref = python_search(london_small, bsd, turns, k=5)
        assert _keys(run_search(london_small, bsd, turns, k=5, engine="numpy")) == ref
        assert _keys(run_search(london_small, bsd, turns, k=5, engine="duckdb")) == ref
        hs = [h for _, _, h in ref]
        ties += len(hs) != len(set(hs))
    assert ties > 20
    # batches of one length, mixed turn patterns, both engines
    by_len: dict[int, list] = {}
    for bsd, turns in queries:
        if turns is not None:
            by_len.setdefault(len(bsd), []).append((bsd, turns))
    group = max(by_len.values(), key=len)
    d = np.stack([b for b, _ in group])
    t = np.stack([tt for _, tt in group])
    for engine in ("numpy", "duckdb"):
        for tarr in (t, None):
            res = search_batch(london_small, d, tarr, k=5, engine=engine)
            for i in range(len(d)):
                ti = None if tarr is None else tarr[i]
                assert _batch_keys(res, i) == python_search(london_small, d[i], ti, k=5)
    # the paper's BK-tree on a few
    bk = BKTreeSearch(london_small)
    for bsd, turns in queries[:20]:
        assert bk.search(bsd, turns, k=5) == python_search(london_small, bsd, turns, k=5)


def test_london_duckdb_prunes(london_small):
    """A turn-filtered query reads one bucket's file and, inside it, few row groups."""
    n = 40
    t = routes.routes_table(london_small, n)
    tp = t.column("tp")[0].as_py()
    bsd = routes.unpack(*(t.column(c)[0].as_py() for c in ("d0", "d1", "d2")), n)[0]
    plan = search.explain(london_small, bsd, routes.unpack_turns(tp, n)[0], k=5)
    nb = london_small.stage_info("routes")["lengths"][str(n)]["n_buckets"]
    assert ("Scanning Files: 1/" in plan) if nb > 1 else ("Total Files Read: 1" in plan)
    assert "tp = " in plan
