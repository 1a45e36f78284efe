"""Weighted (log-likelihood) route scoring: numpy and SQL agree exactly with a Python
reference; signed turns derived from route keys match the routes' node sequences."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from extended_helpers import enumerate_routes, route_arrays, street_grid

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond.likelihood import (
    RouteTable,
    decode_signed,
    duckdb_scores,
    pack_bits,
    pack_query,
    posterior_step,
    reference_cost,
    score,
    search_weighted,
    signed_pattern,
    weighted_cost,
)
from bsdpipe.localise.beyond.observation import (
    BitConfusion,
    ObservationModel,
    route_signs,
    soft_terms,
)
from bsdpipe.stages.routes import bucket_of

N_BUCKETS = 3


@pytest.fixture(scope="module")
def grid():
    return street_grid(3, 3, seed=8)


@pytest.fixture(scope="module")
def routes_dir(grid, tmp_path_factory):
    """A routes folder in the warehouse layout (length=NN/bucket=BB/part-0.parquet)."""
    root = tmp_path_factory.mktemp("routes")
    tables = {}
    for n in (1, 5, 9, 14):
        cols = route_arrays(grid, n)
        tables[n] = cols
        b = bucket_of(cols["tp"], N_BUCKETS)
        for bb in range(N_BUCKETS):
            sel = b == bb
            if not sel.any():
                continue
            d = root / f"length={n:02d}" / f"bucket={bb:02d}"
            d.mkdir(parents=True)
            pq.write_table(pa.table({c: cols[c][sel] for c in
                                     ("start", "path", "tp", "d0", "d1", "d2")}),
                           d / "part-0.parquet")
    return root, tables


MODELS = [
    ObservationModel.symmetric(0.75),
    ObservationModel(BitConfusion(0.1, 0.35), BitConfusion(0.3, 0.15)),
    ObservationModel(BitConfusion(0.02, 0.4), BitConfusion(0.25, 0.05)),
]


@pytest.mark.parametrize("mi", range(len(MODELS)))
def test_numpy_sql_reference_agree(grid, routes_dir, mi):
    root, tables = routes_dir
    model = MODELS[mi]
    rng = np.random.default_rng(mi)
    glob = str(root / "length=*" / "bucket=*" / "*.parquet")
    import duckdb

    con = duckdb.connect()
    for n, cols in tables.items():
        table = RouteTable.from_columns(cols, n, grid)
        for _ in range(4):
            qb = rng.integers(0, 16, n)
            q = pack_query(qb)
            if rng.random() < 0.5:
                terms = model.terms()
            else:  # soft probabilities -> quantised per-bit terms
                # terms carry their own per-bit masks; q stays the random query
                _, terms = soft_terms(rng.random((n, 4)), levels=int(rng.integers(1, 5)))
            ref = np.array([reference_cost((cols["d0"][i], cols["d1"][i], cols["d2"][i]), q,
                                           terms, n) for i in range(cols["start"].size)])
            num = weighted_cost((cols["d0"], cols["d1"], cols["d2"]), q, terms, n)
            np.testing.assert_array_equal(num, ref)
            # SQL over all rows and over one turn pattern, against the reference
            sql = duckdb_scores(glob, n, None, None, q, terms, con=con)
            order = np.lexsort((cols["path"], cols["start"], ref))
            np.testing.assert_array_equal(sql["cost"], ref[order])
            np.testing.assert_array_equal(sql["start"], cols["start"][order])
            np.testing.assert_array_equal(sql["path"], cols["path"][order])
            tp = int(cols["tp"][rng.integers(cols["tp"].size)])
            sql = duckdb_scores(glob, n, bucket_of(tp, N_BUCKETS), tp, q, terms, k=7, con=con)
            s = score(table, q, terms, tp, None)
            np.testing.assert_array_equal(sql["cost"], s.cost[:7])
            np.testing.assert_array_equal(sql["start"], table.start[s.rows[:7]])
            np.testing.assert_array_equal(sql["path"], table.path[s.rows[:7]])


def test_symmetric_model_ranks_as_hamming(grid, routes_dir):
    _, tables = routes_dir
    cols = tables[9]
    rng = np.random.default_rng(5)
    terms = ObservationModel.symmetric(0.75).terms()
    for _ in range(5):
        q = pack_query(rng.integers(0, 16, 9))
        cost = weighted_cost((cols["d0"], cols["d1"], cols["d2"]), q, terms, 9)
        ham = sum(np.bitwise_count(cols[c] ^ np.uint64(w)).astype(np.int64)
                  for c, w in zip(("d0", "d1", "d2"), q))
        w = terms[0].w_miss
        np.testing.assert_array_equal(cost, w * ham)


def test_asymmetric_weights_differ_from_hamming():
    """A missed junction costs more than a false one when false alarms are common."""
    m = ObservationModel(BitConfusion(p_fp=0.3, p_fn=0.05), BitConfusion(0.2, 0.2))
    t = {x.name: x for x in m.terms()}
    # true 1, estimated 0 is unlikely (p_fn small): expensive
    assert t["junction"].w_miss > t["junction"].w_false > 0
    q = pack_query([0b0000])
    d_junc = pack_query([0b1000])  # route has a front junction, query says none
    q2 = pack_query([0b1000])
    d_none = pack_query([0b0000])
    miss = reference_cost(d_junc, q, m.terms(), 1)
    false = reference_cost(d_none, q2, m.terms(), 1)
    assert miss == t["junction"].w_miss and false == t["junction"].w_false


def test_signed_turns_from_route_keys(grid):
    for n in (2, 6, 11):
        rows = enumerate_routes(grid, n)
        start = np.array([r[0] for r in rows], dtype=np.uint32)
        path = np.array([r[1] for r in rows], dtype=np.uint64)
        rt, end = decode_signed(start, path, n, grid, chunk=17)
        for k, (_, _, seq) in enumerate(rows):
            s = route_signs(grid, np.array(seq))
            assert signed_pattern(s)[1] == int(rt[k])
            assert end[k] == seq[-1]


def test_signed_filter_is_exact_and_refines_tp(grid, routes_dir):
    _, tables = routes_dir
    n = 14
    cols = tables[n]
    table = RouteTable.from_columns(cols, n, grid)
    seqs = {(int(s), int(p)): seq for s, p, seq in enumerate_routes(grid, n)}
    rng = np.random.default_rng(2)
    for _ in range(10):
        i = int(rng.integers(cols["start"].size))
        seq = seqs[(int(cols["start"][i]), int(cols["path"][i]))]
        signs = route_signs(grid, np.array(seq))
        tp, rt = signed_pattern(signs)
        rows = table.candidates(tp, rt)
        assert rows.size <= table.candidates(tp, None).size
        for r in rows:
            s2 = route_signs(grid, np.array(seqs[(int(table.start[r]), int(table.path[r]))]))
            np.testing.assert_array_equal(s2, signs)
        # the route itself is found with cost 0 at q = 1
        res = search_weighted(table, grid.bsd[seq], ObservationModel.symmetric(1.0).terms(),
                              signs=signs, k=50)
        assert res["cost"][0] == 0
        hit = (res["start"] == cols["start"][i]) & (res["path"] == cols["path"][i])
        assert hit.any() and res["cost"][hit][0] == 0


def test_q1_unique_routes_posterior_localises(grid, routes_dir):
    """q = 1, signed turns: a route whose (descriptor, signed turns) is unique gets posterior
    ~1 at its true end location and no tie."""
    _, tables = routes_dir
    n = 14
    cols = tables[n]
    table = RouteTable.from_columns(cols, n, grid)
    seqs = {(int(s), int(p)): seq for s, p, seq in enumerate_routes(grid, n)}
    terms = ObservationModel.symmetric(1.0).terms()
    keys = list(zip(cols["tp"].tolist(), cols["d0"].tolist()))
    seen: dict = {}
    for k in keys:
        seen[k] = seen.get(k, 0) + 1
    checked = 0
    for i in range(0, cols["start"].size, 7):
        seq = seqs[(int(cols["start"][i]), int(cols["path"][i]))]
        signs = route_signs(grid, np.array(seq))
        res = posterior_step(table, grid.bsd[seq], terms, signs, grid.node_location)
        if seen[keys[i]] == 1:
            checked += 1
            assert res["best_loc"] == grid.node_location[seq[-1]]
            assert res["confidence"] > 0.999 and not res["tie_elsewhere"]
    assert checked > 20


def test_bad_queries(grid, routes_dir):
    _, tables = routes_dir
    table = RouteTable.from_columns(tables[5], 5, grid)
    terms = ObservationModel.symmetric(0.75).terms()
    with pytest.raises(InputError, match="query has 3 BSDs"):
        search_weighted(table, [1, 2, 3], terms)
    with pytest.raises(InputError, match="signed turns"):
        search_weighted(table, [1, 2, 3, 4, 5], terms, signs=[0, 2, 0, 0])
    with pytest.raises(InputError, match="BSD values"):
        pack_query([1, 16])
    with pytest.raises(ConfigError, match="terms"):
        weighted_cost((tables[5]["d0"],), pack_query([1]), [], 1)
    assert pack_bits([True, False, True]) == 5
