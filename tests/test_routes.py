"""Route enumeration, packing, keys, the route warehouse stage, its CLI. Hand-made graphs with
known answers (and a brute-force recursive enumeration), plus a small clip of real London."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scale_helpers import (
    all_rows,
    cfg_m,
    grid_graph,
    loop_graph,
    new_version,
    random_graph,
    stored_rows,
    toy_graph,
    write_graph_stage,
)

from bsdpipe.core.config import Config
from bsdpipe.core.errors import ConfigError, InputError, SchemaError, WarehouseError
from bsdpipe.stages import routes as R
from bsdpipe.stages.routes import reference as RF
from bsdpipe.stages.routes import write as W
from bsdpipe.store.warehouse import Warehouse

REPO = Path(__file__).resolve().parents[1]

# --------------------------------------------------------------------------------------
# enumeration == brute force
# --------------------------------------------------------------------------------------
def test_loop_counts_known_answer():
    ga = loop_graph(4)
    counts = {b.length: len(b) for b in R.enumerate_routes(ga, 10)}
    assert counts == {1: 8, 2: 8, 3: 8, 4: 8}  # length 5 would revisit the start location


@pytest.mark.parametrize("m", [1, 2, 3, 7, 12])
def test_toy_equals_brute_force(m):
    ga = toy_graph()
    got = all_rows(ga, m)
    assert got == R.brute_force_routes(ga, m)
    if m >= 5:
        # known routes: one-way L3 -> L6 is used, never L6 -> L3; dead end L5 reached
        nodes = {tuple(R.decode(s, p, n, ga).tolist()) for n, s, p, *_ in got}
        assert (4, 6, 11) in nodes and (2, 4, 8, 10) in nodes and (0, 2, 4, 6) in nodes
        assert not any(11 in seq[:-1] for seq in nodes)  # node 11 has no out-edge
        assert (0, 2, 4, 6, 0) not in nodes  # the loop closes on L0: not a route
        assert max(len(s) for s in nodes) == 6  # 6 -> 0 -> 2 -> 4 -> 8 -> 10 (dead end)
        assert (6, 0, 2, 4, 8, 10) in nodes


@pytest.mark.parametrize("seed", range(6))
def test_random_graphs_equal_brute_force(seed):
    ga = random_graph(seed)
    assert all_rows(ga, 9) == R.brute_force_routes(ga, 9)


def test_grid_with_banned_turns_equals_brute_force():
    ga = grid_graph(3, 2, 3, seed=1, drop_every=5)
    assert all_rows(ga, 14) == R.brute_force_routes(ga, 14)


def test_start_subsets_partition_the_routes():
    ga = grid_graph(3, 2, 3)
    whole = all_rows(ga, 10)
    parts = [all_rows(ga, 10, np.arange(lo, hi)) for lo, hi in ((0, 7), (7, 30), (30, ga.n_nodes))]
    assert set().union(*parts) == whole and sum(map(len, parts)) == len(whole)


@pytest.mark.parametrize("max_frontier", [1 << 18, 5])
def test_batches_are_in_depth_first_order(max_frontier):
    ga = grid_graph(3, 2, 3, drop_every=4)
    by_len: dict[int, list] = {}
    for b in R.enumerate_routes(ga, 12, max_frontier=max_frontier):
        assert len(b) <= max(max_frontier, ga.n_nodes)
        by_len.setdefault(b.length, []).append(b)
    assert sorted(by_len) == list(range(1, 13))
    for n, bs in by_len.items():
        nodes = np.concatenate([R.decode_batch(b.start, b.path, n, ga) for b in bs])
        order = np.lexsort(nodes.T[::-1])
        assert np.array_equal(order, np.arange(nodes.shape[0]))


def test_small_frontier_pieces_give_the_same_routes():
    ga = random_graph(11, n_loc=16, n_edges=60)
    assert all_rows(ga, 10) == R.brute_force_routes(ga, 10)
    got = set()
    for b in R.enumerate_routes(ga, 10, max_frontier=3):
        assert len(b) <= 3
        got.update((b.length, *r) for r in zip(*[c.tolist() for c in
                                                  (b.start, b.path, b.tp, b.d0, b.d1, b.d2)]))
    assert got == R.brute_force_routes(ga, 10)


# --------------------------------------------------------------------------------------
# packing, keys, buckets
# --------------------------------------------------------------------------------------
def test_pack_bit_layout():
    d0, d1, d2 = R.pack([1, 2, 15])
    assert (int(d0[0]), int(d1[0]), int(d2[0])) == (0xF21, 0, 0)
    seq = np.arange(40) % 16
    d0, d1, d2 = R.pack(seq)
    assert int(d0[0]) == 0xFEDCBA9876543210 and int(d1[0]) == 0xFEDCBA9876543210
    assert int(d2[0]) == 0x76543210
    assert R.unpack(d0, d1, d2, 40)[0].tolist() == seq.tolist()
    with pytest.raises(InputError, match="0..15"):
        R.pack([16])


def test_turn_pattern_round_trip():
    rng = np.random.default_rng(3)
    t = rng.random((50, 39)) < 0.5
    tp = R.turn_pattern(t)
    assert int(R.turn_pattern([True, False, True])[0]) == 0b101
    assert np.array_equal(R.unpack_turns(tp, 40), t)


def test_decode_round_trip_and_bad_key():
    ga = grid_graph(3, 2, 3)
    batches = list(R.enumerate_routes(ga, 15))
    for b in batches:
        nodes = R.decode_batch(b.start, b.path, b.length, ga)
        rec = R.describe_routes(ga, nodes, b.length)
        assert rec["adjacent"].all() and rec["simple"].all()
        for c in ("tp", "d0", "d1", "d2"):
            assert np.array_equal(rec[c], getattr(b, c)), c
    b = batches[9]
    assert R.decode(int(b.start[3]), int(b.path[3]), 10, ga.csr).tolist() == \
        R.decode_batch(b.start, b.path, 10, ga)[3].tolist()
    # a path code bigger than the route's code space does not describe a route
    with pytest.raises(InputError, match="does not describe a route"):
        R.decode(int(b.start[3]), int(b.radix[3]) + int(b.path[3]), 10, ga)
    # mixed lengths in one batch, padded with -1
    mixed = R.decode_batch([int(batches[0].start[0]), int(b.start[0])],
                           [0, int(b.path[0])], [1, 10], ga)
    assert mixed.shape == (2, 10) and (mixed[0, 1:] == -1).all()


def test_path_code_is_mixed_radix():
    ga = toy_graph()
    # node 4 (L2) has out-edges to 6 and 8 (choice 0, 1); node 6 to 0 and 11; node 9 to 5, 6
    assert R.decode(4, 1, 3, ga).tolist() == [4, 8, 10]  # c0=1, c1=0
    assert R.decode(4, 0 + 1 * 2, 3, ga).tolist() == [4, 6, 11]  # c0=0, c1=1 (radix 2)
    assert R.decode(9, 1 + 0 * 2, 3, ga).tolist() == [9, 6, 0]


def test_path_overflow_is_a_clear_error():
    # chain: node i at location i has edges back to every j < i (all visited when starting at 0)
    # and one forward to i+1: the code space grows like i!, which overflows uint64 at ~21 steps
    n = 30
    src = [i for i in range(n) for j in range(i + 2) if j != i and j < n]
    dst = [j for i in range(n) for j in range(i + 2) if j != i and j < n]
    ga = R.graph_arrays(np.arange(n), np.arange(n), np.zeros(n), src, dst, np.zeros(len(src), bool))
    with pytest.raises(InputError, match="route key overflow"):
        list(R.enumerate_routes(ga, 30, starts=[0]))
    assert len(list(R.enumerate_routes(ga, 20, starts=[0]))) == 20  # 19! < 2^64: fine
    # the route 0..21 (22 nodes) has path code 21! - 1 > 2^64: caught when it is the longest
    with pytest.raises(InputError, match="route key overflow.*length 22"):
        list(R.enumerate_routes(ga, 22, starts=[0]))
    assert len(list(R.enumerate_routes(ga, 21, starts=[0]))) == 21  # 20! - 1 < 2^64


def test_bucket_hash_is_splitmix64():
    def ref(x: int) -> int:  # the published splitmix64 finaliser, in Python ints
        m = (1 << 64) - 1
        z = (x + 0x9E3779B97F4A7C15) & m
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & m
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & m
        return z ^ (z >> 31)

    assert ref(0) == 0xE220A8397B1DCDAF  # first output of splitmix64 seeded with 0
    xs = np.array([0, 1, 5, 2**39 - 1, 2**63 + 7], dtype=np.uint64)
    assert [int(v) for v in R.splitmix64(xs)] == [ref(int(x)) for x in xs]
    assert R.bucket_of(5, 8) == ref(5) % 8
    assert R.bucket_of(xs, 64).tolist() == [ref(int(x)) % 64 for x in xs]


def test_n_buckets_per_length():
    rc = Config().routes
    assert R.n_buckets_for(1, 10_000, rc) == 1  # one possible turn pattern
    assert R.n_buckets_for(3, 10**7, rc) == 4  # 2^(n-1) patterns at most
    assert R.n_buckets_for(40, 1_340_000, rc) == 16
    assert R.n_buckets_for(40, 10**9, rc) == 4096  # capped by routes.max_buckets
    assert R.n_buckets_for(40, 300_000_000, rc) == 4096
    assert R.n_buckets_for(40, 200_000_000, rc) == 2048  # ~98 k rows per bucket


# --------------------------------------------------------------------------------------
# warehouse stage
# --------------------------------------------------------------------------------------
def test_write_routes_stage(tmp_path):
    ga = grid_graph(3, 2, 3, seed=2, drop_every=7)
    v = new_version(tmp_path, ga)
    cfg = cfg_m(12, bucket_rows=200, row_group_rows=1024, shard_start_nodes=25)
    R.write_routes(v, cfg)
    info = R.routes_info(v)
    assert stored_rows(v) == R.brute_force_routes(ga, 12)
    assert info["total"] == sum(e["rows"] for e in info["lengths"].values()) == len(stored_rows(v))
    assert info["max_len"] == 12 and info["bucket_hash"].startswith("splitmix64")
    assert not v.stage_path(R.WORK_DIR).exists()  # scratch removed
    for k, e in info["lengths"].items():
        assert sum(e["buckets"].values()) == e["rows"]
        for b, rows in e["buckets"].items():
            files = R.route_files(v, int(k), int(b))
            assert len(files) == 1
            assert files[0].parent.name == f"bucket={int(b)}"
            assert files[0].parent.parent.name == f"length={int(k)}"
            t = pq.read_table(files[0])
            assert t.schema == R.SCHEMA and t.num_rows == rows
            tp = t.column("tp").to_numpy()
            assert np.all(tp[1:] >= tp[:-1])
            assert (R.bucket_of(tp, e["n_buckets"]) == int(b)).all()
            # rows sorted by (tp, start, path)
            st, pth = t.column("start").to_numpy(), t.column("path").to_numpy()
            assert np.array_equal(np.lexsort((pth, st, tp)), np.arange(t.num_rows))
            md = pq.ParquetFile(files[0]).metadata
            assert md.row_group(0).column(2).statistics.has_min_max
            assert md.row_group(0).column(2).compression == "ZSTD"
    assert any(e["n_buckets"] > 1 for e in info["lengths"].values())
    # rerun with the same graph + config: nothing to do, same content
    h = R.content_hash(v)
    mtime = R.route_files(v, 12)[0].stat().st_mtime_ns
    R.write_routes(v, cfg)
    assert R.content_hash(v) == h and R.route_files(v, 12)[0].stat().st_mtime_ns == mtime


def test_content_hash_independent_of_layout(tmp_path):
    ga = grid_graph(3, 2, 3, seed=4)
    hashes = set()
    for i, kw in enumerate(({}, {"bucket_rows": 50, "shard_start_nodes": 9},
                            {"bucket_rows": 1000, "shard_start_nodes": 1000})):
        v = new_version(tmp_path / str(i), ga)
        R.write_routes(v, cfg_m(10, **kw), workers=2 if i == 1 else 1)
        hashes.add(R.content_hash(v))
    assert len(hashes) == 1
    v2 = new_version(tmp_path / "other", grid_graph(3, 2, 3, seed=5))
    R.write_routes(v2, cfg_m(10))
    assert R.content_hash(v2) not in hashes


def test_shards_skip_and_finalize_checks(tmp_path):
    ga = grid_graph(3, 2, 3)
    v = new_version(tmp_path, ga)
    cfg = cfg_m(8, shard_start_nodes=20)
    n = R.shard_count(v, cfg)
    assert n == -(-ga.n_nodes // 20) and n > 2
    folders = [R.route_shard(v, cfg, i, n) for i in range(n)]
    stamp = (folders[1] / "done.json").stat().st_mtime_ns
    assert R.route_shard(v, cfg, 1, n) == folders[1]  # done: skipped
    assert (folders[1] / "done.json").stat().st_mtime_ns == stamp
    with pytest.raises(WarehouseError, match="cover start nodes"):
        R.finalize_routes(v, cfg, folders[:-1])
    assert not v.has_stage("routes")
    R.finalize_routes(v, cfg, folders)
    assert R.routes_info(v)["total"] == len(R.brute_force_routes(ga, 8))


_KILL_SCRIPT = textwrap.dedent("""
    import os, signal, sys
    from bsdpipe.stages import routes as R
    from bsdpipe.stages.routes import reference as W
    from bsdpipe.core.config import Config
    from bsdpipe.store.warehouse import Warehouse
    root, city, m, kill_at = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    v = Warehouse(root).city(city).build_dir("test")
    orig_write, orig_shard = W.write_length, R.route_shard
    def write(tmp, length, tables, rc):
        out = orig_write(tmp, length, tables, rc)
        if kill_at == "finalize" and length == m // 2:
            os.kill(os.getpid(), signal.SIGKILL)
        return out
    W.write_length = write
    if kill_at == "shard":
        import numpy as np
        orig_enum = R.enumerate_routes
        def enum(ga, mm, starts=None, *args):
            for b in orig_enum(ga, mm, starts, *args):
                if starts is not None and starts[0] > 0 and b.length == 5:
                    os.kill(os.getpid(), signal.SIGKILL)
                yield b
        W.enumerate_routes = enum
    cfg = Config().replace(routes={"max_len": m, "shard_start_nodes": 20, "bucket_rows": 100})
    R.write_routes(v, cfg)
""")


@pytest.mark.parametrize("kill_at", ["shard", "finalize"])
def test_kill_9_then_rerun_equals_clean_build(tmp_path, kill_at):
    ga = grid_graph(3, 2, 3, seed=6)
    clean = new_version(tmp_path / "clean", ga)
    cfg = cfg_m(10, shard_start_nodes=20, bucket_rows=100)
    R.write_routes(clean, cfg)
    clean_hash, clean_total = R.content_hash(clean), R.routes_info(clean)["total"]

    v = new_version(tmp_path / "killed", ga)
    R.write_routes(v, cfg_m(6))  # a previous routes stage that must stay readable
    old_hash = R.content_hash(v)
    script = tmp_path / "kill.py"
    script.write_text(_KILL_SCRIPT)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "killed" / "wh"), "toy",
                           "10", kill_at], check=False, capture_output=True, text=True, cwd=REPO,
                          timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert R.content_hash(v) == old_hash and R.routes_info(v)["max_len"] == 6
    work = v.stage_path(R.WORK_DIR)
    if kill_at == "shard":  # shard 0 finished, shard 1 half-written
        assert len(list(work.glob("*/shard-*"))) == 1 and list(work.glob("*/.inprogress-*"))
    else:  # all shards done, the routes stage was half-written into a temporary folder
        assert len(list(work.glob("*/shard-*"))) == R.shard_count(v, cfg)
        assert list(v.path.glob(".tmp-routes-*"))
    v = Warehouse(tmp_path / "killed" / "wh").city("toy").build_dir("test")  # cleans .tmp-*
    R.write_routes(v, cfg)
    assert R.content_hash(v) == clean_hash and R.routes_info(v)["total"] == clean_total
    assert not list(v.path.glob(".tmp-*")) and not work.exists()


def test_exception_mid_finalize_keeps_old_stage(tmp_path, monkeypatch):
    ga = grid_graph(3, 2, 3, seed=8)
    v = new_version(tmp_path, ga)
    R.write_routes(v, cfg_m(5))
    old = R.content_hash(v)
    orig = RF.write_length
    calls = []

    def failing(tmp, length, tables, rc):
        calls.append(length)
        if len(calls) == 3:
            raise OSError("disk full (simulated)")
        return orig(tmp, length, tables, rc)

    monkeypatch.setattr(RF, "write_length", failing)
    with pytest.raises(OSError, match="disk full"):
        R.write_routes(v, cfg_m(9))
    assert R.content_hash(v) == old and R.routes_info(v)["max_len"] == 5
    assert not list(v.path.glob(".tmp-routes-*"))  # write_stage removed its temporary folder
    shards = list(v.stage_path(R.WORK_DIR).glob("*/shard-*"))
    assert shards  # enumeration results kept for the rerun
    monkeypatch.setattr(RF, "write_length", orig)

    def no_enumeration(*a, **k):
        raise AssertionError("finished shards must not be enumerated again")

    monkeypatch.setattr(RF, "enumerate_routes", no_enumeration)
    R.write_routes(v, cfg_m(9))  # every shard was done: only finalize runs
    assert stored_rows(v) == R.brute_force_routes(ga, 9)


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------
def test_bad_graph_tables():
    loc, bsd = [0, 0, 1, 1], [0, 1, 2, 3]
    with pytest.raises(SchemaError, match="dangling edge"):
        R.graph_arrays([0, 1, 2, 3], loc, bsd, [0, 2], [2, 7], [False, True])
    with pytest.raises(SchemaError, match="duplicate node ids"):
        R.graph_arrays([0, 1, 1, 3], loc, bsd, [0], [2], [False])
    with pytest.raises(SchemaError, match="outside 0..15"):
        R.graph_arrays([0, 1, 2, 3], loc, [0, 1, 16, 3], [0], [2], [False])
    with pytest.raises(SchemaError, match="same location"):
        R.graph_arrays([0, 1, 2, 3], loc, bsd, [0], [1], [False])
    with pytest.raises(SchemaError, match="duplicate edge"):
        R.graph_arrays([0, 1, 2, 3], loc, bsd, [0, 0], [2, 2], [False, False])
    with pytest.raises(SchemaError, match="3 problems"):  # all problems reported at once
        R.graph_arrays([0, 1, 1, 3], loc, [0, 1, 99, 3], [0], [9], [False])


@pytest.mark.parametrize("m,match", [(0, "1..48"), (-3, "1..48"), (49, "exceeds 48"),
                                     (64, "exceeds 48"), (65, "1..48")])
def test_bad_max_len(m, match):
    with pytest.raises(ConfigError, match=match):
        R.check_max_len(m)
    with pytest.raises(ConfigError, match=match):
        cfg_m(m)


@pytest.mark.parametrize("bad", ["dangling", "bsd", "duplicate"])
def test_bad_graph_stage_writes_nothing(tmp_path, bad):
    ga = toy_graph()
    v = new_version(tmp_path, ga)
    R.write_routes(v, cfg_m(5))
    before = R.content_hash(v)
    nodes = pq.read_table(v.stage_path("graph") / "nodes.parquet").to_pydict()
    edges = pq.read_table(v.stage_path("graph") / "edges.parquet").to_pydict()
    if bad == "dangling":
        edges = {k: v_ + [v_[0] if k == "turn" else 99] for k, v_ in edges.items()}
    elif bad == "bsd":
        nodes["bsd"][3] = 200
    else:
        nodes["node_id"][3] = 2
    with v.write_stage("graph") as tmp:
        pq.write_table(pa.table(nodes), tmp / "nodes.parquet")
        pq.write_table(pa.table(edges), tmp / "edges.parquet")
    W.GRAPH_CACHE.clear()
    with pytest.raises(SchemaError):
        R.write_routes(v, cfg_m(6))
    assert R.content_hash(v) == before and R.routes_info(v)["max_len"] == 5
    assert not v.stage_path(R.WORK_DIR).exists()


@pytest.mark.parametrize("m", ["0", "49", "65"])
def test_build_cli_rejects_bad_max_len(tmp_path, capsys, m):
    from bsdpipe.cli import main

    wh, _ = published_toy(tmp_path)
    before = R.content_hash(wh.current("toy"))
    osm = tmp_path / "x.osm.pbf"
    osm.write_bytes(b"")
    assert main(["build", "--warehouse", str(wh.root), "--city", "toy", "--osm", str(osm),
                 "--max-len", m]) == 2
    assert "max_len" in capsys.readouterr().err
    assert R.content_hash(wh.current("toy")) == before  # published warehouse untouched


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def published_toy(tmp_path):
    ga = toy_graph()
    wh = Warehouse(tmp_path / "wh")
    v = wh.city("toy").build_dir("test")
    write_graph_stage(v, ga)
    R.write_routes(v, cfg_m(8))
    wh.city("toy").publish(v)
    return wh, ga


def test_cli_decode_and_stats(tmp_path, capsys):
    from bsdpipe.cli import main

    wh, ga = published_toy(tmp_path)
    base = ["--warehouse", str(wh.root), "--city", "toy"]
    assert main(["routes", "decode", *base, "--length", "3", "--start", "4", "--path", "1",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [s["node_id"] for s in out["steps"]] == [4, 8, 10]
    assert [s["location_id"] for s in out["steps"]] == [2, 4, 5]
    assert [s["bsd"] for s in out["steps"]] == ["1000", "0101", "0111"]
    assert [s["turn"] for s in out["steps"]] == [None, True, False]
    assert out["in_warehouse"] is True and out["tp"] == 1
    assert main(["routes", "decode", *base, "--length", "3", "--start", "4", "--path", "1"]) == 0
    text = capsys.readouterr().out
    assert "0101" in text and "OpenStreetMap" in text
    assert main(["routes", "stats", *base, "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st["total"] == len(R.brute_force_routes(ga, 8))
    assert {int(k): r["rows"] for k, r in st["lengths"].items()} == \
        {n: sum(1 for row in R.brute_force_routes(ga, 8) if row[0] == n) for n in range(1, 7)}
    # a key that is no route: exit 2, one line on stderr
    assert main(["routes", "decode", *base, "--length", "3", "--start", "4", "--path", "9"]) == 2
    assert "does not describe a route" in capsys.readouterr().err


# --------------------------------------------------------------------------------------
# real London (small clip, built once per session by conftest's london_small)
# --------------------------------------------------------------------------------------
def test_london_random_rows_decode_to_their_descriptors(london_small):
    v = london_small
    ga = R.load_graph_arrays(v)
    info = R.routes_info(v)
    assert info["max_len"] == 40 and info["total"] > 10_000
    rng = np.random.default_rng(0)
    checked = 0
    for n in (2, 5, 17, 33, 40):
        if str(n) not in info["lengths"]:
            continue
        t = R.routes_table(v, n)
        idx = rng.choice(t.num_rows, size=min(500, t.num_rows), replace=False)
        cols = {c: t.column(c).to_numpy()[idx] for c in R.COLUMNS}
        nodes = R.decode_batch(cols["start"], cols["path"], n, ga)
        rec = R.describe_routes(ga, nodes, n)
        assert rec["adjacent"].all() and rec["simple"].all()
        for c in ("tp", "d0", "d1", "d2"):
            assert np.array_equal(rec[c], cols[c]), (n, c)
        checked += idx.size
    assert checked >= 1000


def test_london_enumeration_equals_brute_force(london_small):
    ga = R.load_graph_arrays(london_small)
    starts = np.arange(0, ga.n_nodes, max(1, ga.n_nodes // 60))
    m = 24
    got = all_rows(ga, m, starts)
    want = {r for r in R.brute_force_routes(ga, m, starts)}
    assert len(got) > 3000 and got == want


def test_london_csr_matches_graph_module(london_small):
    from bsdpipe.stages.graph import load_graph

    ga = R.load_graph_arrays(london_small)
    indptr, dst, turn = load_graph(london_small.stage_path("graph")).csr()
    assert np.array_equal(ga.indptr, indptr) and np.array_equal(ga.dst, dst)
    assert np.array_equal(ga.turn, turn)
    info = R.routes_info(london_small)
    max_path = max(int(R.routes_table(london_small, int(k), columns=["path"])
                       .column(0).to_numpy().max()) for k in info["lengths"])
    assert info["max_path_bits"] == max_path.bit_length() > 0
    assert info["max_code_bits"] >= info["max_path_bits"]


@pytest.mark.slow
def test_full_london_service_warehouse(tmp_path_factory):
    """The whole London extract with service roads (~7 M routes): manifest counts equal the
    files, random rows of every length decode to their stored descriptors and turns."""
    from conftest import extract

    from bsdpipe.build import build_city
    from bsdpipe.core.config import preset

    root = tmp_path_factory.mktemp("wh-full")
    build_city(root, "london-service", extract("london"), preset("paper-service"), workers=2)
    v = Warehouse(root).current("london-service")
    ga = R.load_graph_arrays(v)
    info = R.routes_info(v)
    assert info["max_len"] == 40 and info["total"] > 5_000_000
    assert sorted(int(k) for k in info["lengths"]) == list(range(1, 41))
    rng = np.random.default_rng(1)
    for k, e in info["lengths"].items():
        n = int(k)
        files = R.route_files(v, n)
        assert sum(pq.ParquetFile(f).metadata.num_rows for f in files) == e["rows"]
        assert len(files) == len(e["buckets"]) and e["n_buckets"] <= 64
        t = R.routes_table(v, n)
        idx = rng.choice(t.num_rows, size=min(200, t.num_rows), replace=False)
        cols = {c: t.column(c).to_numpy()[idx] for c in R.COLUMNS}
        rec = R.describe_routes(ga, R.decode_batch(cols["start"], cols["path"], n, ga), n)
        assert rec["adjacent"].all() and rec["simple"].all()
        for c in ("tp", "d0", "d1", "d2"):
            assert np.array_equal(rec[c], cols[c]), (n, c)
    assert info["bytes_per_route"] <= 16
