"""``bsdpipe shell`` answers piped SQL in-process; the DuckDB macros match the library.

Known answers: bsd_pack / turns_pack equal ``routes.pack`` / ``routes.turn_pattern``;
route_bucket equals ``routes.bucket_of`` and the stored hive bucket for every turn pattern;
route_nodes equals ``routes.decode``; a search written with the macros returns the same top-k
as ``bsdpipe.search.search``.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from bsdpipe.analytics import connect
from bsdpipe.cli import main
from bsdpipe.search import search
from bsdpipe.stages import routes as R


@pytest.fixture(scope="module")
def con(london_small):
    c = connect(london_small)
    yield c
    c.close()


@pytest.fixture(scope="module")
def bucketed(tmp_path_factory):
    """The small London clip with routes split into many buckets (bucket_rows = 300)."""
    from conftest import LONDON_SMALL_BBOX, extract

    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset
    from bsdpipe.store.warehouse import Warehouse

    root = tmp_path_factory.mktemp("whb")
    cfg = preset("paper").replace(routes={"bucket_rows": 300, "max_len": 14})
    build_city(root, "bucketed", extract("london"), cfg, LONDON_SMALL_BBOX)
    return Warehouse(root).current("bucketed")


def test_pack_macros_equal_the_library(con):
    rng = np.random.default_rng(4)
    for n in (1, 3, 16, 17, 40, 48):
        bsd = rng.integers(0, 16, n)
        text = ",".join(format(int(b), "04b") for b in bsd)
        got = con.execute("select bsd_pack($s)", {"s": text}).fetchall()[0][0]
        d0, d1, d2 = (int(w[0]) for w in R.pack(bsd))
        assert got == {"d0": d0, "d1": d1, "d2": d2, "n": n}
        turns = rng.integers(0, 2, max(n - 1, 0)).astype(bool)
        t = "".join("1" if x else "0" for x in turns)
        assert con.execute("select turns_pack($t)", {"t": t}).fetchall()[0][0] == (
            int(R.turn_pattern(turns)[0]) if n > 1 else 0)
    assert con.execute("select bsd_pack('0101,01x1'), bsd_pack(''), turns_pack('012'), "
                       "bsd_code('1000'), bsd_str(13)").fetchall()[0] == (None, None, None, 8,
                                                                           "1101")


def test_route_bucket_and_route_nodes_equal_the_library(con, london_small, bucketed):
    info = bucketed.stage_info("routes")["lengths"]
    n = max(info, key=lambda k: (info[k]["n_buckets"], int(k)))
    n, nb = int(n), info[n]["n_buckets"]
    assert nb >= 8  # a length that is really bucketed
    bcon = connect(bucketed)
    rows = bcon.execute("select tp, route_bucket(tp, $n), min(bucket), max(bucket) from routes "
                       "where length = $n group by tp", {"n": n}).fetchall()
    tps = np.array([r[0] for r in rows], np.uint64)
    want = R.bucket_of(tps, nb)
    assert [r[1] for r in rows] == [r[2] for r in rows] == [r[3] for r in rows] == want.tolist()
    assert len(set(want.tolist())) == nb
    bcon.close()
    ga = R.load_graph_arrays(london_small)
    keys = con.execute("select start, path from routes where length = 12 order by start, path "
                       "limit 30").fetchall()
    for s, p in keys:
        got = con.execute("select node_id from route_nodes($s, $p, 12)", {"s": s, "p": p}
                          ).fetchall()
        assert [r[0] for r in got] == R.decode(s, p, 12, ga.csr).tolist()
    # a key with path code left over describes no route: no rows (decode raises)
    s, p = keys[0]
    assert con.execute("select * from route_nodes($s, $p, 12)",
                       {"s": s, "p": p + 10**12}).fetchall() == []


def test_map_views(con, london_small):
    m = london_small.stage_path("map")
    for name in ("roads", "buildings"):
        assert con.execute(f"select count(*) from {name}").fetchall()[0][0] == \
            pq.read_metadata(m / f"{name}.parquet").num_rows
    typ = con.execute("select any_value(typeof(geometry)) from roads").fetchall()[0][0]
    assert typ.startswith("GEOMETRY")


SEARCH_SQL = """
select start, path, route_hamming(d0, d1, d2, bsd_pack('{bsd}')) as hamming
from routes
where length = {n} and tp = turns_pack('{turns}') and bucket = route_bucket(turns_pack('{turns}'), {n})
order by hamming, start, path limit 5;
"""


def _query(london_small):
    ga = R.load_graph_arrays(london_small)
    nodes = R.decode(*[int(x) for x in pq.read_table(
        next(london_small.stage_path("routes").glob("length=6/bucket=*/*.parquet"))).slice(0, 1)
        .select(["start", "path"]).to_pylist()[0].values()], 6, ga.csr)
    bsd = ga.bsd[nodes]
    bsd[2] ^= 1  # one wrong bit
    indptr, dst, turn = ga.csr
    turns = [bool(turn[indptr[a] + np.flatnonzero(dst[indptr[a]:indptr[a + 1]] == b)[0]])
             for a, b in zip(nodes[:-1], nodes[1:])]
    return ",".join(format(int(b), "04b") for b in bsd), "".join("1" if t else "0" for t in turns)


def test_shell_command_answers_like_search(london_small, capsys):
    bsd, turns = _query(london_small)
    root = str(london_small.path.parent.parent)
    assert main(["shell", "--warehouse", root, "--city", "london-small", "--mode", "csv",
                 "-c", SEARCH_SQL.format(bsd=bsd, turns=turns, n=6)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0] == "start,path,hamming"
    got = [tuple(int(x) for x in ln.split(",")) for ln in lines[1:]]
    want = search(london_small, bsd, turns, k=5)
    assert got == list(zip(want["start"].to_list(), want["path"].to_list(),
                           want["hamming"].to_list()))
    assert got[0][2] <= 1


def test_piped_sql_in_a_subprocess(london_small):
    root = str(london_small.path.parent.parent)
    env = {**os.environ, "PATH": os.path.dirname(sys.executable) + ":/usr/bin:/bin"}
    cmd = [sys.executable, "-m", "bsdpipe", "shell", "--warehouse", root, "--city", "london-small"]
    script = ("select count(*) as n from nodes;\n.mode json\n"
              "select bsd_str(bsd) as p, count(*) as c from nodes group by 1 order by 2 desc, 1 "
              "limit 1;\n.tables\n")
    r = subprocess.run(cmd, input=script, capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr
    n = pq.read_metadata(london_small.stage_path("graph") / "nodes.parquet").num_rows
    out = r.stdout.splitlines()
    assert out[:3] == ["n", "-", str(n)] or (out[0].strip() == "n" and out[2].strip() == str(n))
    assert out[4].startswith('[{"p": "0000", "c": ')
    assert "route_lengths" in out[5] and "roads" in out[5] and "buildings" in out[5]
    bad = subprocess.run(cmd, input="select 1 as ok;\nselect nope from nodes;\nselect 2 as ok;\n",
                         capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 2
    assert bad.stdout.count("(1 row)") == 2  # the script goes on after a failing statement
    errs = [ln for ln in bad.stderr.splitlines() if ln.strip()]
    assert errs[0].startswith("Error: Binder Error") and len(errs) == 2
