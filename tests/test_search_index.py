"""The compiled route index and its peers against the obviously-correct reference.

Hand-made grid warehouse (many ties: BSDs from 5 values) and a real London clip: every
answer of ``search_index`` (single, batch, turn-filtered, full scan, several files per
bucket) equals ``search_ref.python_search`` row for row; the per-pattern BK-tree equals it
too; faiss ``IndexBinaryFlat`` returns the same distance lists.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from scale_helpers import search_grid as grid_graph
from scale_helpers import write_warehouse

from bsdpipe import search
from bsdpipe.search import index as search_index
from bsdpipe.search import peers as search_peers
from bsdpipe.search.reference import python_search


@pytest.fixture(scope="module")
def grid_wh(tmp_path_factory):
    nodes, locs, edges = grid_graph(5, 4, seed=3)
    return write_warehouse(tmp_path_factory.mktemp("ix"), "grid", nodes, locs, edges, 8,
                           bucket_rows=64, row_group_rows=1024)


def _queries(v, n, count, seed):
    stage = search.routes_stage(v)
    arr = search.load_length(stage, n)
    from bsdpipe.benchmarks.search import draw_queries

    return draw_queries(arr, count, 0.25, np.random.default_rng(seed))


@pytest.mark.parametrize("n", [1, 2, 5, 8])
@pytest.mark.parametrize("k", [1, 3, 25])
@pytest.mark.parametrize("by_pattern", [False, True])
def test_index_equals_reference(grid_wh, n, k, by_pattern, monkeypatch):
    if by_pattern:  # batches in turn-pattern order, same-pattern queries scanned together
        monkeypatch.setattr(search_index, "SORT_MIN_RUN", 0)
    stage = search.routes_stage(grid_wh)
    ix = search_index.load_index(stage, n)
    bsd, turns = _queries(grid_wh, n, 12, seed=n * 31 + k)
    bsd, turns = np.r_[bsd, bsd[:6]], np.r_[turns, turns[:6]]  # repeated patterns: groups
    qw = search.pack_descriptors(bsd)
    tps = search.pack_turns(turns)
    bs, bp, bh, bc = ix.query_batch(qw, tps, k)
    us, up, uh, uc = ix.query_batch(qw, None, k)
    for i in range(len(bsd)):
        for t, (s0, p0, h0, c0) in ((turns[i], (bs, bp, bh, bc)), (None, (us, up, uh, uc))):
            ref = python_search(grid_wh, bsd[i], t, k=k)
            tp = None if t is None else int(tps[i])
            s, p, h = ix.query(qw[i], tp, k)
            assert list(zip(s.tolist(), p.tolist(), h.tolist())) == ref
            c = int(c0[i])
            assert list(zip(s0[i, :c].tolist(), p0[i, :c].tolist(), h0[i, :c].tolist())) == ref
            assert (h0[i, c:] == -1).all()


def test_scan_block_sizes_agree(grid_wh):
    """The threaded scan merges per-block top-k lists: any block size gives the same rows."""
    stage = search.routes_stage(grid_wh)
    ix = search_index.load_index(stage, 8)
    bsd, _ = _queries(grid_wh, 8, 5, seed=9)
    qw = search.pack_descriptors(bsd)
    for q in qw:
        want = ix.scan(q, 7, block=ix.rows)
        for block in (1, 3, 64, 1000):
            got = ix.scan(q, 7, block=block)
            assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_several_files_per_bucket(grid_wh):
    """Rows of a bucket split over files (in any order) index the same as one file."""
    import pyarrow.parquet as pq

    stage = search.routes_stage(grid_wh)
    n = 6
    files = search.length_files(stage, n)
    parts = []
    for f in files:
        t = pq.read_table(f)
        b = int(f.parent.name.split("=")[1])
        half = t.num_rows // 2
        parts += [(b, t.slice(half)), (b, t.slice(0, half))]  # second half first: unsorted
    ix = search_index.build_index(n, stage.n_buckets(n), parts)
    ref = search_index.load_index(stage, n)
    bsd, turns = _queries(grid_wh, n, 20, seed=4)
    qw, tps = search.pack_descriptors(bsd), search.pack_turns(turns)
    for a, b in zip(ix.query_batch(qw, tps, 5), ref.query_batch(qw, tps, 5)):
        assert np.array_equal(a, b)


def test_bucket_mismatch_is_an_error(grid_wh):
    stage = search.routes_stage(grid_wh)
    n = 6
    nb = stage.n_buckets(n)
    assert nb > 1
    files = search.length_files(stage, n)
    import pyarrow.parquet as pq

    t = pq.read_table(files[0])
    wrong = (int(files[0].parent.name.split("=")[1]) + 1) % nb
    from bsdpipe.core.errors import SchemaError

    with pytest.raises(SchemaError, match="hashes to another bucket"):
        search_index.build_index(n, nb, [(wrong, t)])


def test_bktree_per_pattern_and_faiss_flat(grid_wh):
    stage = search.routes_stage(grid_wh)
    for n in (4, 8):
        ix = search_index.load_index(stage, n)
        bk = search_peers.BKTreeForest(ix)
        ff = search_peers.FaissFlat(ix)
        bsd, turns = _queries(grid_wh, n, 15, seed=n)
        qw, tps = search.pack_descriptors(bsd), search.pack_turns(turns)
        for i in range(len(bsd)):
            ref = python_search(grid_wh, bsd[i], turns[i], k=6)
            s, p, h = bk.query(qw[i], int(tps[i]), 6)
            assert list(zip(s.tolist(), p.tolist(), h.tolist())) == ref
            assert ff.query(qw[i], int(tps[i]), 6).tolist() == [r[2] for r in ref]
            ref_any = python_search(grid_wh, bsd[i], None, k=6)
            assert ff.query(qw[i], None, 6).tolist() == [r[2] for r in ref_any]


def test_faiss_hash_returns_true_distances(grid_wh):
    """Approximate peers: whatever they return has the right distances (subset of truth)."""
    stage = search.routes_stage(grid_wh)
    ix = search_index.load_index(stage, 8)
    exact = search_peers.FaissFlat(ix)
    bsd, _ = _queries(grid_wh, 8, 10, seed=2)
    qw = search.pack_descriptors(bsd)
    for peer in (search_peers.FaissHash(ix, b=8, nflip=2),
                 search_peers.FaissHash(ix, b=8, nflip=1, nhash=3)):
        for q in qw:
            got = peer.query(q, None, 5)
            full = exact.query(q, None, ix.rows)
            assert len(got) <= 5 and np.all(np.diff(got) >= 0)
            assert all(g >= full[0] for g in got)


def test_real_london_clip(london_small):
    """Real data: index == reference at lengths 10 and 40, with and without turns."""
    stage = search.routes_stage(london_small)
    for n in (10, 40):
        if stage.rows(n) == 0:
            continue
        ix = search_index.load_index(stage, n)
        bsd, turns = _queries(london_small, n, 6, seed=n)
        qw, tps = search.pack_descriptors(bsd), search.pack_turns(turns)
        for i in range(len(bsd)):
            for t, tp in ((turns[i], int(tps[i])), (None, None)):
                s, p, h = ix.query(qw[i], tp, 10)
                ref = python_search(london_small, bsd[i], t, k=10)
                assert list(zip(s.tolist(), p.tolist(), h.tolist())) == ref


def test_empty_index():
    ix = search_index.build_index(5, 1, [(0, pa.table({c: pa.array([], pa.uint64()) for c in
                                                      ("path", "tp", "d0", "d1", "d2")})
                                             .add_column(0, "start", pa.array([], pa.uint32())))])
    s, p, h = ix.query(np.zeros(3, np.uint64), 3, 4)
    assert len(s) == 0
    s, p, h, c = ix.query_batch(np.zeros((2, 3), np.uint64), None, 4)
    assert (c == 0).all() and (h == -1).all()


def test_threaded_kernels_equal_serial(grid_wh, monkeypatch):
    """Forcing the threaded builds (any size) gives the serial answers."""
    import numba

    stage = search.routes_stage(grid_wh)
    ix = search_index.load_index(stage, 8)
    bsd, turns = _queries(grid_wh, 8, 40, seed=12)
    qw, tps = search.pack_descriptors(bsd), search.pack_turns(turns)
    want_any = ix.query_batch(qw, None, 6)
    want_tp = ix.query_batch(qw, tps, 6)
    want_one = [ix.query(q, None, 6) for q in qw[:5]]
    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("one CPU: numba has no second thread")
    search_index.set_threads(2)
    monkeypatch.setattr(search_index, "PARALLEL_MIN_ROWS", 0)
    monkeypatch.setattr(search_index, "_PAR_TURNS_MIN_QUERIES", 0)
    for i in range(len(qw)):  # single turn-filtered queries (serial) == the threaded batch
        s, p, h = ix.query(qw[i], int(tps[i]), 6)
        c = int(want_tp[3][i])
        assert np.array_equal(s, want_tp[0][i, :c]) and np.array_equal(h, want_tp[2][i, :c])
    for a, b in zip(ix.query_batch(qw, None, 6), want_any):
        assert np.array_equal(a, b)
    for a, b in zip(ix.query_batch(qw, tps, 6), want_tp):
        assert np.array_equal(a, b)
    for q, w in zip(qw[:5], want_one):
        got = ix.query(q, None, 6)
        assert all(np.array_equal(x, y) for x, y in zip(got, w))
