"""The pass builder as tasks (``bsdpipe.stages.passtasks``): plan once, any pass in any
order or process, finalize; the files and content hash of the one-process pass builder;
a missing pass is one clear error; a finished pass is skipped on a rerun."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import pytest
from scale_helpers import cfg_m, file_digests, grid_graph, new_version

from bsdpipe.core.errors import WarehouseError
from bsdpipe.stages import passes as P
from bsdpipe.stages import passtasks as PT
from bsdpipe.stages import routes as R


def _pass_in_process(path: str, m: int, index: int) -> str:
    """A pass in a fresh process: the plan (made with a smaller row limit) is read from disk."""
    from bsdpipe.stages import passtasks as PT2
    from bsdpipe.store.warehouse import Version

    return str(PT2.build_pass(Version(path), cfg_m(m, bucket_rows=100), index))


def test_tasks_give_the_one_process_files_in_any_order(tmp_path, monkeypatch):
    ga = grid_graph(4, 3, 3, seed=2)
    cfg = cfg_m(11, bucket_rows=100)
    ref = new_version(tmp_path / "ref", ga)
    P.build_routes(ref, cfg, workers=2)
    total = R.routes_info(ref)["total"]
    limit = total // 6
    monkeypatch.setattr(PT, "pass_rows_limit", lambda cfg: limit)
    v = new_version(tmp_path / "v", ga)
    pl = PT.plan(v, cfg, workers=2)
    n = len(pl["passes"])
    assert n >= 6 and sum(pl["rows_per_length"]) == total
    assert sorted(PT.pass_order(pl)) == list(range(n))
    assert PT.warm_worker(v, cfg)["seconds"] >= 0  # graph and kernel loaded, nothing written
    # passes in reverse order, half of them in other processes (the plan read from disk)
    with ProcessPoolExecutor(2) as ex:
        far = [ex.submit(_pass_in_process, str(v.path), 11, i) for i in range(0, n, 2)]
        near = [PT.build_pass(v, cfg, i) for i in range(n - 1 if n % 2 == 0 else n - 2, 0, -2)]
        folders = sorted([f.result() for f in far] + [str(p) for p in near])
    PT.finalize(v, cfg, folders)
    info = R.routes_info(v)
    assert info["builder"] == "stages.passtasks" and info["n_passes"] == n
    assert info["total"] == total
    assert file_digests(v) == file_digests(ref)
    assert R.content_hash(v) == R.content_hash(ref)
    assert info["max_code_bits"] == R.routes_info(ref)["max_code_bits"]
    assert not v.stage_path(R.WORK_DIR).exists()  # scratch gone after finalize
    # the passes' timeline: every pass once, its process, wall and CPU (bench/pass_timeline.py)
    for tl, passes, pids in ((info["pass_tasks"], n, {2, 3}), (R.routes_info(ref)["pass_tasks"],
                                                               R.routes_info(ref)["n_passes"], {1})):
        assert sorted(t["pass"] for t in tl) == list(range(passes))
        assert sum(t["rows"] for t in tl) == total and len({t["pid"] for t in tl}) in pids
        assert all(t["start"] <= t["end"] and t["usage_start"][0] <= t["usage_end"][0]
                   for t in tl)
    assert all(t["split_wall"]["search"] >= 0 and t["split_cpu"]["write"] >= 0
               for t in info["pass_tasks"])


def test_helper_threads_work_only_while_a_core_is_free(tmp_path, monkeypatch):
    from bsdpipe.stages import coreshare as C

    monkeypatch.setattr(C.tempfile, "gettempdir", lambda: str(tmp_path))
    items = list(range(50))
    assert C.map_shared(lambda x: x * x, items, 2, may_help=lambda: False) == (
        [x * x for x in items], 0)  # the calling thread alone
    out, helped = C.map_shared(lambda x: x * x, items, 3, may_help=lambda: True)
    assert out == [x * x for x in items] and 0 <= helped <= len(items)
    assert C.running_count() == 0
    with C.running():
        assert C.running_count() == 1
        with C.running():  # a second task: no core free on a two-core machine
            monkeypatch.setattr(C, "cores", lambda: 2)
            assert C.running_count() == 2 and not C.core_free()
    dead = C.folder() / "999999999-1"  # a killed task's marker is not counted, and removed
    dead.touch()
    assert C.running_count() == 0 and not dead.exists()


def test_pass_order_is_the_costliest_first():
    # a pass searches every route up to its longest length (1110 routes to length 3, 110 to
    # length 2) and sorts and writes its rows (10 visits each)
    info = {"rows_per_length": [10, 100, 1000],
            "passes": [[[3, 0, 0, 8, 500]], [[2, 0, 0, 8, 100], [1, 0, 0, 8, 10]],
                       [[3, 1, 8, 16, 500]], [[3, 2, 16, 24, 499]]]}
    assert PT.pass_order(info) == [0, 2, 3, 1]


def test_missing_pass_is_one_clear_error_and_done_passes_are_kept(tmp_path, monkeypatch):
    ga = grid_graph(4, 3, 3, seed=5)
    cfg = cfg_m(9, bucket_rows=100)
    v = new_version(tmp_path / "v", ga)
    monkeypatch.setattr(PT, "pass_rows_limit", lambda cfg: 400)
    n = PT.pass_count(v, cfg)
    assert n >= 3
    done = [PT.build_pass(v, cfg, i) for i in range(n - 1)]
    with pytest.raises(WarehouseError, match=f"passes done: {n - 1} of the plan's {n}"):
        PT.finalize(v, cfg, done)
    assert not v.has_stage("routes")
    stamp = (done[0] / "done.json").stat().st_mtime_ns
    assert PT.build_pass(v, cfg, 0) == done[0]  # finished: skipped, not rebuilt
    assert (done[0] / "done.json").stat().st_mtime_ns == stamp
    with pytest.raises(Exception, match="pass index"):
        PT.build_pass(v, cfg, n)
    PT.build_routes(v, cfg)  # resumes: only the last pass runs
    ref = new_version(tmp_path / "ref", ga)
    P.build_routes(ref, cfg)
    assert file_digests(v) == file_digests(ref)


def test_partition_hash_follows_the_rows_not_the_build(tmp_path):
    ga = grid_graph(4, 3, 3, seed=2)
    cfg = cfg_m(9, bucket_rows=100)
    a, b = new_version(tmp_path / "a", ga), new_version(tmp_path / "b", ga)
    P.build_routes(a, cfg, workers=2)
    PT.build_routes(b, cfg)
    assert R.partition_hash(a) == R.partition_hash(b, workers=2)
    c = new_version(tmp_path / "c", grid_graph(4, 3, 3, seed=3))
    P.build_routes(c, cfg)
    assert R.partition_hash(c) != R.partition_hash(a)
    # a file that lost a row no longer matches the manifest: one clear error
    import pyarrow.parquet as pq

    f = R.route_files(a, 9)[0]
    t = pq.read_table(f)
    pq.write_table(t.slice(1), f)
    with pytest.raises(WarehouseError, match=f"{t.num_rows - 1} rows in the files"):
        R.partition_hash(a)
