"""Analytics queries against hand-computed answers on a tiny hand-made warehouse.

The warehouse (written through bsdpipe.store.warehouse, in the CONTRACTS.md layout) has 6 nodes,
two estimates tables and routes of lengths 1, 2 and 33 (33 steps reach the d1 and d2 words).
Every expected number below is worked out by hand in the comments.
"""

from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from warehouses import ROUTES, make_version, write_table

from bsdpipe import analytics
from bsdpipe.analytics import bind_params, connect, load_query, pack_descriptor, run_sql
from bsdpipe.cli import main
from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store.warehouse import Warehouse


@pytest.fixture()
def wh(tmp_path):
    w = Warehouse(tmp_path / "wh")
    make_version(w)
    return w


@pytest.fixture()
def version(wh):
    return wh.current("tiny")


def rows(name, version, **params):
    return run_sql(name, version, params).rows()


# -- every query against its hand-computed answer ---------------------------------------------
def test_bsd_histogram_truth_vs_estimates(version):
    r = rows("bsd_histogram", version, estimates="sim")
    assert [x["pattern"] for x in r] == [f"{i:04b}" for i in range(16)]
    truth = {x["pattern"]: x["truth"] for x in r if x["truth"]}
    est = {x["pattern"]: x["estimated"] for x in r if x["estimated"]}
    assert truth == {"0000": 2, "1000": 1, "0100": 1, "0011": 1, "1111": 1}
    assert est == {"0000": 2, "0001": 1, "1000": 2, "0011": 1, "0111": 1}  # 7 rows incl. node 99
    by = {x["pattern"]: x for x in r}
    assert by["0000"]["truth_share"] == pytest.approx(round(2 / 6, 4))
    assert by["1000"]["estimated_share"] == pytest.approx(round(2 / 7, 4))
    assert by["0110"]["truth"] == 0 and by["0110"]["estimated"] == 0


def test_bsd_histogram_truth_only_and_matched(version):
    r = rows("bsd_histogram", version)
    assert sum(x["truth"] for x in r) == 6
    assert all(x["estimated"] is None for x in r)
    m = rows("bsd_histogram", version, estimates="partial", matched=True)
    assert {x["pattern"]: x["truth"] for x in m if x["truth"]} == {"0000": 1, "1000": 1}
    assert {x["pattern"]: x["estimated"] for x in m if x["estimated"]} == {"1111": 1, "1000": 1}


def test_bit_agreement(version):
    r = {x["name"]: x for x in rows("bit_agreement", version, estimates="sim")}
    assert list(r) == ["F", "B", "L", "R", "FBLR"]
    # F: truth 001001, est 001100 -> tp 1 (n2) fp 1 (n3) fn 1 (n5) tn 3
    assert (r["F"]["tp"], r["F"]["fp"], r["F"]["fn"], r["F"]["tn"]) == (1, 1, 1, 3)
    assert r["F"]["agreement"] == pytest.approx(0.6667)
    assert r["F"]["precision"] == pytest.approx(0.5) and r["F"]["recall"] == pytest.approx(0.5)
    # B: truth 000101, est 000001 -> tp 1 fp 0 fn 1 tn 4
    assert (r["B"]["tp"], r["B"]["fp"], r["B"]["fn"], r["B"]["tn"]) == (1, 0, 1, 4)
    assert r["B"]["precision"] == 1.0 and r["B"]["recall"] == 0.5
    # L: identical; R: one false positive (n1)
    assert r["L"]["agreement"] == 1.0
    assert (r["R"]["tp"], r["R"]["fp"], r["R"]["fn"], r["R"]["tn"]) == (2, 1, 0, 3)
    assert r["R"]["precision"] == pytest.approx(0.6667)
    # all four bits: n0, n2, n4 -> 3 / 6; node 99 is not in the graph
    assert r["FBLR"]["nodes"] == 6 and r["FBLR"]["agreement"] == 0.5
    assert all(x["unmatched"] == 1 for x in r.values())
    assert all(x["truth_rate"] == pytest.approx(0.3333) for k, x in r.items() if k != "FBLR")


def test_route_counts(version):
    r = rows("route_counts", version, length=2)
    assert [(x["length"], x["bucket"], x["routes"], x["patterns"], x["share"]) for x in r] == [
        (2, 0, 3, 1, 0.5), (2, 1, 3, 1, 0.5), (2, None, 6, 2, 1.0)]
    allr = rows("route_counts", version)
    totals = {x["length"]: x["routes"] for x in allr if x["bucket"] is None}
    assert totals == {1: 6, 2: 6, 33: 3}


def test_turn_selectivity(version):
    r = {x["length"]: x for x in rows("turn_selectivity", version)}
    assert r[1]["patterns"] == 1 and r[1]["expected_candidates"] == 6.0 and r[1]["filter_share"] == 1.0
    # length 2: two patterns with 3 routes each -> sum(c^2)/sum(c) = 18/6 = 3
    assert (r[2]["patterns"], r[2]["routes"], r[2]["min_rows"], r[2]["max_rows"]) == (2, 6, 3, 3)
    assert r[2]["median_rows"] == 3 and r[2]["expected_candidates"] == 3.0
    assert r[2]["filter_share"] == 0.5
    assert list(r) == [1, 2, 33]


def test_descriptor_uniqueness(version):
    r = {x["length"]: x for x in rows("descriptor_uniqueness", version, max_length=2)}
    assert list(r) == [1, 2]
    # length 1: bsds 0,0,8,4,3,15 -> 5 descriptors, 4 routes unique
    assert (r[1]["routes"], r[1]["descriptors"], r[1]["max_group"]) == (6, 5, 2)
    assert r[1]["unique_share"] == pytest.approx(4 / 6, abs=1e-6)
    assert r[1]["mean_p_r_given_s"] == pytest.approx(5 / 6, abs=1e-6)
    # length 2: 0x00 x3 (r1 r2 r6), 0x48, 0x84, 0xF3 -> 4 descriptors, 3 unique
    assert (r[2]["descriptors"], r[2]["max_group"]) == (4, 3)
    assert r[2]["unique_share"] == 0.5
    # with turns r6 separates from r1/r2: 5 keys, 4 unique, largest group 2
    assert (r[2]["descriptors_tp"], r[2]["max_group_tp"]) == (5, 2)
    assert r[2]["unique_share_tp"] == pytest.approx(4 / 6, abs=1e-6)
    assert r[2]["mean_p_r_given_s_tp"] == pytest.approx(5 / 6, abs=1e-6)
    only33 = rows("descriptor_uniqueness", version, min_length=3)
    assert [x["length"] for x in only33] == [33]


def test_hamming_histogram(version):
    r = rows("hamming_histogram", version, query="0000,0000")
    # r1 0, r2 0, r6 0, r3 popcount(0x48)=2, r4 2, r5 popcount(0xF3)=6
    assert [(x["hamming"], x["routes"], x["cumulative"]) for x in r] == [(0, 3, 3), (2, 2, 5), (6, 1, 6)]
    assert not any(x["true_route"] for x in r)
    t = rows("hamming_histogram", version, query="0000,0000", turns="1", start=3, path=0)
    assert [(x["hamming"], x["routes"], x["true_route"]) for x in t] == [(0, 1, False), (2, 2, True)]
    # 33 steps: query step 16 = 0001 (d1), step 32 = 1111 (d2)
    q = ["0000"] * 33
    q[16], q[32] = "0001", "1111"
    assert pack_descriptor(tuple(int(x, 2) for x in q)) == (0, 1, 0xF)
    h = rows("hamming_histogram", version, query=",".join(q))
    assert [(x["hamming"], x["routes"]) for x in h] == [(0, 1), (5, 1), (64, 1)]


# -- parameters -------------------------------------------------------------------------------
def test_parameter_type_errors(version):
    with pytest.raises(InputError, match=r"parameter 'length' \(integer\) expects an integer, got 'abc'"):
        run_sql("route_counts", version, {"length": "abc"})
    with pytest.raises(InputError, match="expects an integer, got 2.5"):
        run_sql("route_counts", version, {"length": 2.5})
    with pytest.raises(InputError, match="expects an integer, got True"):
        run_sql("route_counts", version, {"length": True})
    with pytest.raises(InputError, match="expects a string"):
        run_sql("bit_agreement", version, {"estimates": 3})
    with pytest.raises(InputError, match="expects true or false"):
        run_sql("bsd_histogram", version, {"matched": "maybe"})
    with pytest.raises(InputError, match="route descriptor"):
        run_sql("hamming_histogram", version, {"query": "0000,012"})
    with pytest.raises(InputError, match="in 0..2\\^64-1"):
        run_sql("hamming_histogram", version, {"query": "0000", "path": -1, "start": 0})
    with pytest.raises(InputError, match="'turns' has 2 turn\\(s\\), the 2-step descriptor 'query' needs 1"):
        run_sql("hamming_histogram", version, {"query": "0000,0000", "turns": "01"})
    with pytest.raises(InputError, match="unknown parameter\\(s\\) \\['lenght'\\]"):
        run_sql("route_counts", version, {"lenght": 2})
    with pytest.raises(InputError, match="parameter 'estimates' is required"):
        run_sql("bit_agreement", version, {})
    with pytest.raises(InputError, match="analytics query 'nope' not found"):
        load_query("nope")


def test_cli_strings_convert_like_python(version):
    shown, bound = bind_params(load_query("hamming_histogram"),
                               {"query": "1000 0100", "turns": "1", "path": "5", "start": "3"})
    assert bound["query_d0"] == 0x48 and bound["query_len"] == 2
    assert bound["turns_tp"] == 1 and bound["path"] == 5
    assert shown["query"] == "1000,0100" and shown["turns"] == "1"
    shown, bound = bind_params(load_query("bsd_histogram"), {"estimates": "null", "matched": "yes"})
    assert bound == {"estimates": None, "matched": True}
    with pytest.raises(InputError, match="'estimates' is required and cannot be null"):
        bind_params(load_query("bit_agreement"), {"estimates": "NULL"})


def test_every_query_file_is_listed_with_a_description():
    qs = analytics.list_queries()
    names = {q.name for q in qs}
    assert {"bsd_histogram", "bit_agreement", "route_counts", "turn_selectivity",
            "descriptor_uniqueness", "hamming_histogram"} <= names
    assert all(q.description and not q.description.startswith("-") for q in qs)


def test_bad_query_file_rejected(tmp_path, version):
    f = tmp_path / "x.sql"
    f.write_text("-- uses an undeclared parameter\nselect $n as x\n")
    with pytest.raises(InputError, match=r"uses \$n without a '-- param' declaration"):
        load_query(f)
    f.write_text("-- fine\n-- param n: integer\nselect $n::INTEGER * 2 as x\n")
    assert run_sql(f, version, {"n": 21}).rows() == [{"x": 42}]
    # a syntax error: DuckDB's multi-line message becomes one line
    f.write_text("-- typo\nselec nonsense from\n")
    with pytest.raises(InputError, match="failed: Parser Error") as e:
        run_sql(f, version)
    assert "\n" not in str(e.value)
    # an unknown table is not a missing warehouse stage
    f.write_text("-- unknown table\nselect * from no_such_table\n")
    with pytest.raises(InputError, match="no table or view 'no_such_table'; the views are"):
        run_sql(f, version)


# -- missing stages, snapshots ----------------------------------------------------------------
def test_missing_routes_stage_is_a_clear_error(tmp_path):
    w = Warehouse(tmp_path / "wh2")
    make_version(w, routes=None)
    with pytest.raises(WarehouseError, match="needs the 'routes' view.*no routes stage"):
        run_sql("route_counts", w.current("tiny"))
    assert len(rows("bsd_histogram", w.current("tiny"))) == 16  # graph-level queries still work


def test_reader_keeps_its_version_across_a_rebuild(wh):
    old = wh.current("tiny")
    con = connect(old)
    before = run_sql("route_counts", old, {"length": 1}, con=con).rows()
    make_version(wh, routes=ROUTES[:3], digest="d2")  # a rebuild publishes v0002
    assert wh.current("tiny").name == "v0002"
    again = run_sql("route_counts", old, {"length": 1}, con=con).rows()
    assert again == before and before[-1]["routes"] == 6
    new = rows("route_counts", wh.current("tiny"), length=1)
    assert new[-1]["routes"] == 3


# -- CLI --------------------------------------------------------------------------------------
def test_cli_sql_json_csv_parquet(wh, tmp_path, capsys):
    base = ["--warehouse", str(wh.root), "--city", "tiny"]
    assert main(["sql", "route_counts", *base, "--param", "length=2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["version"] == "v0001" and out["row_count"] == 3 and out["rows"][2]["routes"] == 6
    assert main(["sql", "bsd_histogram", *base, "--param", "estimates=sim", "--format", "csv"]) == 0
    csv_out = capsys.readouterr().out.splitlines()
    assert csv_out[0] == "pattern,bsd,truth,truth_share,estimated,estimated_share"
    assert csv_out[1].startswith("0000,0,2,")
    pq_out = tmp_path / "h.parquet"
    assert main(["sql", "hamming_histogram", *base, "--param", "query=0000,0000",
                 "--format", "parquet", "--out", str(pq_out)]) == 0
    assert pq.read_table(pq_out).column("routes").to_pylist() == [3, 2, 1]
    assert main(["sql", "--list"]) == 0
    assert "descriptor_uniqueness" in capsys.readouterr().out


def test_cli_sql_errors(wh, capsys):
    base = ["--warehouse", str(wh.root)]
    assert main(["sql", "route_counts", *base, "--city", "tiny", "--param", "length=x"]) == 2
    assert "expects an integer" in capsys.readouterr().err
    assert main(["sql", "route_counts", *base, "--city", "paris"]) == 2
    assert "no warehouse" in capsys.readouterr().err
    assert main(["sql", "route_counts", *base, "--city", "tiny", "--param", "length"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err


def test_cli_extra_estimates_and_shell_init(wh, tmp_path, capsys):
    f = tmp_path / "mine.parquet"
    write_table(f, {"node_id": [0, 1], "bsd": [15, 15]}, {"node_id": pa.int32(), "bsd": pa.uint8()})
    base = ["--warehouse", str(wh.root), "--city", "tiny"]
    assert main(["sql", "bit_agreement", *base, "--estimates", f"mine={f}",
                 "--param", "estimates=mine", "--json"]) == 0
    r = {x["name"]: x for x in json.loads(capsys.readouterr().out)["rows"]}
    assert r["F"]["fp"] == 2 and r["FBLR"]["agreement"] == 0.0
    assert main(["shell", *base, "--print-init"]) == 0
    init = capsys.readouterr().out
    assert "CREATE OR REPLACE VIEW routes" in init and "estimates_sim" in init


def test_figures(version, tmp_path):
    from bsdpipe.analytics import plot_result

    png = plot_result(run_sql("bsd_histogram", version, {"estimates": "sim"}), tmp_path / "f4.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    res = run_sql("hamming_histogram", version, {"query": "0000,0000", "start": 3, "path": 0})
    assert plot_result(res, tmp_path / "f8.png").stat().st_size > 10_000
    with pytest.raises(InputError, match="no figure for analytics query route_counts"):
        plot_result(run_sql("route_counts", version), tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_unknown_or_malformed_estimates_table(version, tmp_path):
    with pytest.raises(InputError, match="estimates table 'cnn' not found .*available: partial, sim"):
        run_sql("bit_agreement", version, {"estimates": "cnn"})
    bad = tmp_path / "bad.parquet"
    write_table(bad, {"node": [0], "bits": [1]}, {"node": pa.int32(), "bits": pa.uint8()})
    from bsdpipe.core.errors import SchemaError

    with pytest.raises(SchemaError, match="cannot define a view .*node_id, bsd"):
        run_sql("bsd_histogram", version, {}, extra_estimates={"bad": bad})
