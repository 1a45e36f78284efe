"""Bounded-memory route build (``bsdpipe.stages.shards``): equal to brute force and to the
frontier builder; content hash AND file bytes independent of the shard plan; the memory
setting bounds a shard's rows; interrupted builds resume to the same result."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from scale_helpers import (
    REPO,
    SMALL_GRAPHS,
    cfg_m,
    file_digests,
    grid_graph,
    new_version,
    stored_rows,
)

from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.stages import routes as R
from bsdpipe.stages import shards as SH


@pytest.mark.parametrize("make,m", SMALL_GRAPHS)
def test_equals_brute_force(tmp_path, make, m):
    ga = make()
    v = new_version(tmp_path, ga)
    SH.build_routes(v, cfg_m(m, bucket_rows=50))
    assert stored_rows(v) == R.brute_force_routes(ga, m)
    info = R.routes_info(v)
    assert info["builder"] == "stages.shards" and info["total"] == len(R.brute_force_routes(ga, m))


def test_same_rows_and_files_as_frontier_builder(tmp_path):
    ga = grid_graph(3, 3, 3, seed=5)
    a = new_version(tmp_path / "a", ga)
    b = new_version(tmp_path / "b", ga)
    cfg = cfg_m(10, bucket_rows=300, shard_start_nodes=17)
    SH.build_routes(a, cfg, workers=2)
    R.write_routes(b, cfg)
    assert R.content_hash(a) == R.content_hash(b)
    assert file_digests(a) == file_digests(b)  # same bytes: same sort, same writer


def test_content_hash_and_bytes_independent_of_shard_plan(tmp_path, monkeypatch):
    ga = grid_graph(4, 3, 3, seed=2)
    cfg = cfg_m(11, bucket_rows=400)
    ref = new_version(tmp_path / "ref", ga)
    SH.build_routes(ref, cfg)
    want_hash, want_files = R.content_hash(ref), file_digests(ref)
    assert len(want_files) > 8  # several buckets per length
    plans = []
    for i, (nodes, rows, workers) in enumerate([(1, 10**9, 1), (7, 10**9, 2), (10**6, 250, 1),
                                                (13, 2000, 2)]):
        monkeypatch.setattr(SH, "shard_rows_limit", lambda cfg, w, r=rows: r)
        v = new_version(tmp_path / f"p{i}", ga)
        c = cfg.replace(routes={"shard_start_nodes": nodes})
        p = SH.plan(v, c, workers)
        plans.append(len(p["ranges"]))
        assert p["max_shard_rows"] <= max(rows, int(SH.count_routes(ga, 11)[0].max()))
        SH.build_routes(v, c, workers=workers)
        assert R.content_hash(v) == want_hash
        assert file_digests(v) == want_files
    assert len(set(plans)) == len(plans) and max(plans) > 20  # really different plans


def test_memory_setting_bounds_shard_rows(tmp_path):
    ga = grid_graph(4, 3, 3, seed=2)
    per_start, per_len = SH.count_routes(ga, 11)
    assert per_start.sum() == per_len.sum() == len(R.brute_force_routes(ga, 11))
    limit = int(per_start.max()) * 3
    ranges = SH.plan_shards(per_start, 10**6, limit)
    assert ranges[0][0] == 0 and ranges[-1][1] == ga.n_nodes
    assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
    assert all(per_start[a:b].sum() <= limit for a, b in ranges)
    # the setting: a quarter of routes.memory_mb over the workers, 48 bytes per row
    assert SH.shard_rows_limit(cfg_m(40, memory_mb=4096), 2) == 4096 * 2**20 // 4 // 2 // 48


def test_fine_ranges_hold_exactly_the_bucket():
    rng = np.random.default_rng(0)
    tp = rng.integers(0, 2**63, 5000, dtype=np.uint64)
    h = R.splitmix64(tp) & np.uint64(SH.FINE - 1)
    fine = np.array([int(format(int(x), f"0{SH.FINE_BITS}b")[::-1], 2) for x in h])
    for nb in (1, 2, 8, 64, 1024, 4096):
        b = R.bucket_of(tp, nb)
        for bucket in sorted({0, min(1, nb - 1), nb // 2, nb - 1}):
            lo, hi = SH.fine_range(bucket, nb)
            assert np.array_equal((fine >= lo) & (fine < hi), b == bucket)


def test_finalize_checks_and_resume(tmp_path, monkeypatch):
    ga = grid_graph(3, 2, 3, seed=3)
    v = new_version(tmp_path, ga)
    cfg = cfg_m(8, shard_start_nodes=20)
    n = SH.shard_count(v, cfg)
    assert n == -(-ga.n_nodes // 20) and n > 2
    folders = [SH.build_shard(v, cfg, i) for i in range(n)]
    stamp = (folders[1] / "done.json").stat().st_mtime_ns
    assert SH.build_shard(v, cfg, 1) == folders[1]  # done: skipped
    assert (folders[1] / "done.json").stat().st_mtime_ns == stamp
    with pytest.raises(WarehouseError, match="build the missing shards"):
        SH.finalize(v, cfg, folders[:-1])
    assert not v.has_stage("routes")
    # a failure while writing keeps the scratch; the rerun only finalizes
    orig = SH.bucket_table
    calls = []

    def failing(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full (simulated)")
        return orig(*a, **k)

    monkeypatch.setattr(SH, "bucket_table", failing)
    with pytest.raises(OSError, match="disk full"):
        SH.finalize(v, cfg, folders)
    assert not v.has_stage("routes") and not list(v.path.glob(".tmp-routes-*"))
    monkeypatch.setattr(SH, "bucket_table", orig)
    monkeypatch.setattr(SH, "_shard_pass", lambda *a: (_ for _ in ()).throw(
        AssertionError("finished shards must not be enumerated again")))
    SH.build_routes(v, cfg)
    assert stored_rows(v) == R.brute_force_routes(ga, 8)
    assert not v.stage_path(R.WORK_DIR).exists()


_KILL = textwrap.dedent("""
    import os, signal, sys
    from bsdpipe.core.config import Config
    from bsdpipe.stages import shards as SH
    from bsdpipe.store.warehouse import Warehouse
    root, kill_at = sys.argv[1], sys.argv[2]
    v = Warehouse(root).city("toy").build_dir("test")
    if kill_at == "shard":
        orig = SH.build_shard
        def shard(version, cfg, i, *a, **k):
            if i == 1:
                os.kill(os.getpid(), signal.SIGKILL)
            return orig(version, cfg, i, *a, **k)
        SH.build_shard = shard
    else:
        orig = SH.bucket_table
        seen = []
        def table(*a, **k):
            seen.append(1)
            if len(seen) == 4:
                os.kill(os.getpid(), signal.SIGKILL)
            return orig(*a, **k)
        SH.bucket_table = table
    SH.build_routes(v, Config().replace(routes={"max_len": 10, "shard_start_nodes": 20,
                                                "bucket_rows": 100}))
""")


@pytest.mark.parametrize("kill_at", ["shard", "finalize"])
def test_kill_9_then_rerun_equals_clean_build(tmp_path, kill_at):
    ga = grid_graph(3, 2, 3, seed=6)
    cfg = cfg_m(10, shard_start_nodes=20, bucket_rows=100)
    clean = new_version(tmp_path / "clean", ga)
    SH.build_routes(clean, cfg)
    v = new_version(tmp_path / "killed", ga)
    script = tmp_path / "kill.py"
    script.write_text(_KILL)
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "killed" / "wh"),
                           kill_at], check=False, capture_output=True, text=True, cwd=REPO,
                          timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not v.has_stage("routes")
    SH.build_routes(v, cfg)
    assert R.content_hash(v) == R.content_hash(clean)
    assert file_digests(v) == file_digests(clean)


def test_overflow_is_a_clear_error(tmp_path):
    # a complete digraph on 40 locations: the radix 39^13 of a 14-node route overflows uint64,
    # so extending it to 15 nodes is an error (found on the first deep branch)
    k = 40
    src, dst = np.nonzero(~np.eye(k, dtype=bool))
    ga = R.graph_arrays(np.arange(k), np.arange(k), np.zeros(k), src, dst, np.zeros(src.size))
    with pytest.raises(InputError, match="route key overflow"):
        SH.count_routes(ga, 15)
