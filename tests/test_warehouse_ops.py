"""Operating the warehouse: the per-city writer lock, scratch cleaning by pid, per-file
integrity records (verify fast / deep), readers refusing damaged route files, recovery.

Builds use a small clip of real London (conftest.LONDON_SMALL_BBOX)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import LONDON_SMALL_BBOX, REPO, extract

from bsdpipe.build import build_city
from bsdpipe.cli import main as cli_main
from bsdpipe.core.config import preset
from bsdpipe.core.errors import WarehouseError
from bsdpipe.search import clear_cache
from bsdpipe.search import search as run_search
from bsdpipe.stages import routes
from bsdpipe.store import integrity
from bsdpipe.store.lock import LockBusy, city_lock, may_clean, scratch_pid
from bsdpipe.store.warehouse import Warehouse

BBOX_ARG = ",".join(str(x) for x in LONDON_SMALL_BBOX)
PY = str(Path(sys.executable))
CITY = "london-small"  # the name of the session build (conftest.london_small)


def _dead_pid() -> int:
    p = subprocess.Popen([PY, "-c", "pass"])
    p.wait()
    return p.pid


def _hold_lock_proc(city_path: Path) -> subprocess.Popen:
    code = ("import sys, time\nfrom bsdpipe.store.lock import city_lock\n"
            f"with city_lock({str(city_path)!r}, 'test holder'):\n"
            "    print('held', flush=True)\n    time.sleep(60)\n")
    p = subprocess.Popen([PY, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)
    assert p.stdout.readline().strip() == "held"
    return p


@pytest.fixture(scope="module")
def built(tmp_path_factory, copy_london_small):
    """A warehouse holding a copy of the session's small London build (paper preset)."""
    return copy_london_small(tmp_path_factory.mktemp("whops"))


def _copy_city(src_root: Path, dst_root: Path, name: str = CITY) -> Path:
    shutil.copytree(src_root / name, dst_root / name, symlinks=True)
    return dst_root


def _a_query(v, n=6):
    t = routes.routes_table(v, n)
    row = {c: int(t.column(c)[0].as_py()) for c in ("tp", "d0", "d1", "d2")}
    bsd = routes.unpack(row["d0"], row["d1"], row["d2"], n)[0]
    turns = routes.unpack_turns(row["tp"], n)[0]
    return bsd.tolist(), turns, row


# -- lock --------------------------------------------------------------------------------
def test_lock_busy_no_wait_then_free_after_kill9(tmp_path):
    city = tmp_path / "c"
    holder = _hold_lock_proc(city)
    try:
        with pytest.raises(LockBusy, match=f"pid {holder.pid}"):
            with city_lock(city, "second", wait=False):
                pass
        with pytest.raises(LockBusy, match="still locked"):
            with city_lock(city, "second", wait=True, timeout_s=0.5):
                pass
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    with city_lock(city, "after death", wait=False):  # the OS released the dead holder's lock
        assert json.loads((city / ".lock").read_text())["what"] == "after death"


def test_lock_reentrant_and_cli_no_wait(tmp_path, capsys):
    city = tmp_path / "ldn"
    with city_lock(city, "outer"), city_lock(city, "inner"):
        pass
    holder = _hold_lock_proc(city)
    try:
        rc = cli_main(["build", "--city", "ldn", "--osm", str(extract("london")),
                       f"--bbox={BBOX_ARG}", "--warehouse", str(tmp_path), "--no-wait"])
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    err = capsys.readouterr().err
    assert rc == 2 and "being written by pid" in err and err.count("\n") == 1


def test_scratch_cleaning_spares_live_writers(tmp_path):
    assert scratch_pid(".tmp-routes-123-4") == 123
    assert scratch_pid(".manifest.json.tmp-77") == 77
    assert scratch_pid(".inprogress-shard-0001-of-0004-99-1407") == 99
    assert scratch_pid("routes") is None and not may_clean("routes")
    live = subprocess.Popen([PY, "-c", "import time; time.sleep(30)"])
    dead = _dead_pid()
    try:
        v = Warehouse(tmp_path).city("t").build_dir("d")
        keep = v.path / f".tmp-routes-{live.pid}-1"
        gone = v.path / f".tmp-routes-{dead}-1"
        mine = v.path / f".old-graph-{os.getpid()}-3"
        for p in (keep, gone, mine):
            p.mkdir()
            (p / "x").write_text("x")
        v.clean_tmp()
        assert keep.is_dir() and not gone.exists() and not mine.exists()
        Warehouse(tmp_path).city("t").build_dir("d")  # reopening a build cleans the same way
        assert keep.is_dir()
    finally:
        live.kill()
        live.wait()


# -- integrity ---------------------------------------------------------------------------
def test_manifest_records_every_file(built):
    v = Warehouse(built).current(CITY)
    m = v.manifest()
    files = m["files"]
    on_disk = sorted(str(p.relative_to(v.path)) for p in v.path.rglob("*")
                     if p.is_file() and p.name != "manifest.json")
    assert sorted(files) == on_disk
    parts = [k for k in files if k.startswith("routes/")]
    assert parts and all("rows" in files[k] and integrity.CHECKSUM in files[k] for k in parts)
    assert sum(files[k]["rows"] for k in parts) == m["stages"]["routes"]["total"]
    rep = integrity.verify(v.path, m, deep=True)
    assert rep["ok"], rep["problems"]
    assert rep["checked"]["checksums"] == len(files)


def test_flipped_byte_caught_by_deep_verify(built, tmp_path, capsys):
    root = _copy_city(built, tmp_path)
    v = Warehouse(root).current(CITY)
    part = max(v.path.glob("routes/length=*/bucket=*/*.parquet"), key=lambda p: p.stat().st_size)
    b = bytearray(part.read_bytes())
    mid = len(b) // 2
    b[mid:mid + 64] = bytes(x ^ 0xFF for x in b[mid:mid + 64])
    part.write_bytes(bytes(b))
    assert cli_main(["verify", "--city", CITY, "--warehouse", str(root)]) == 0  # same size/rows
    capsys.readouterr()
    assert cli_main(["verify", "--city", CITY, "--warehouse", str(root), "--deep", "--json"]) == 1
    rep = json.loads(capsys.readouterr().out)
    rel = str(part.relative_to(v.path))
    assert not rep["ok"] and any(rel in p and "checksum" in p for p in rep["problems"])


@pytest.mark.parametrize("engine", ["numpy", "duckdb"])
def test_deleted_bucket_file_caught_by_verify_engines_and_sql(built, tmp_path, capsys, engine):
    root = _copy_city(built, tmp_path)
    v = Warehouse(root).current(CITY)
    bsd, turns, row = _a_query(v)
    clear_cache()
    integrity.clear_cache()
    ok = run_search(v, bsd, turns, k=3, engine=engine)
    assert ok.height >= 1 and int(ok["hamming"][0]) == 0
    n_b = v.manifest()["stages"]["routes"]["lengths"]["6"]["n_buckets"]
    b = int(routes.bucket_of(np.array([row["tp"]], dtype=np.uint64), n_b)[0]) if n_b > 1 else 0
    part = v.path / "routes" / "length=6" / f"bucket={b}" / "part-0.parquet"
    assert part.is_file()
    part.unlink()
    clear_cache()
    integrity.clear_cache()
    with pytest.raises(WarehouseError, match="do not match the manifest.*missing"):
        run_search(v, bsd, turns, k=3, engine=engine)
    capsys.readouterr()
    assert cli_main(["verify", "--city", CITY, "--warehouse", str(root)]) == 1
    assert "length=6/" in capsys.readouterr().out
    assert cli_main(["sql", "route_counts", "--city", CITY, "--warehouse", str(root)]) == 2
    assert "do not match the manifest" in capsys.readouterr().err


def test_publish_refuses_routes_that_do_not_match(built, tmp_path):
    wh = Warehouse(tmp_path)
    city = wh.city(CITY)
    src = Warehouse(built).current(CITY)
    b = city.build_dir("x")
    shutil.rmtree(b.path)
    shutil.copytree(src.path, b.path)
    m = json.loads(b.manifest_path.read_text())
    m.update(status="building", build_digest="x")
    m.pop("files")
    b.manifest_path.write_text(json.dumps(integrity.seal(m)))
    next(b.path.glob("routes/length=10/bucket=*/*.parquet")).unlink()
    with pytest.raises(WarehouseError, match="refusing to publish"):
        city.publish(b)
    assert not city.has_current() and city.versions() == []


# -- recovery ----------------------------------------------------------------------------
def test_force_rebuild_over_corrupt_current_and_stale_build_removed(built, tmp_path, capsys):
    root = _copy_city(built, tmp_path)
    city = Warehouse(root).city(CITY)
    cur = city.current()
    cur.manifest_path.write_text("{ not json")
    stale = city.path / ".build-0123456789abcdef"
    stale.mkdir()
    (stale / "manifest.json").write_text(json.dumps({"builder_pid": _dead_pid()}))
    args = ["build", "--city", CITY, "--osm", str(extract("london")), f"--bbox={BBOX_ARG}",
            "--warehouse", str(root)]
    assert cli_main(args) == 2
    assert "--force" in capsys.readouterr().err
    assert cli_main([*args, "--force"]) == 0
    assert city.current().name == "v0002" and city.current().manifest()["status"] == "published"
    assert not stale.exists()


def test_orphan_version_is_flipped_not_rebuilt(built, tmp_path):
    root = _copy_city(built, tmp_path)
    city = Warehouse(root).city(CITY)
    cur = city.current()
    shutil.copytree(cur.path, city.path / "v0002")  # renamed, then killed before the flip
    r = build_city(root, CITY, extract("london"), preset("paper"), LONDON_SMALL_BBOX)
    assert r["skipped"] and r["version"] == "v0002" and city.current().name == "v0002"


# -- the race ----------------------------------------------------------------------------
def test_two_builds_race_with_reader(built, tmp_path):
    root = _copy_city(built, tmp_path)
    v0 = Warehouse(root).current(CITY)
    bsd, turns, _ = _a_query(v0)
    cmd = [PY, "-m", "bsdpipe", "build", "--city", CITY, "--osm", str(extract("london")),
           f"--bbox={BBOX_ARG}", "--warehouse", str(root), "--force", "--keep", "2"]
    procs = [subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    reads = fails = 0
    while any(p.poll() is None for p in procs):
        try:
            v = Warehouse(root).current(CITY)
            res = run_search(v, bsd, turns, k=1, engine="numpy")
            assert int(res["hamming"][0]) == 0
            reads += 1
        except Exception:  # noqa: BLE001 - every failure counts
            fails += 1
        time.sleep(0.02)
    errs = [p.stderr.read() for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    assert any("waiting for the writer lock" in e for e in errs)
    assert reads > 0 and fails == 0
    cur = Warehouse(root).current(CITY)
    assert cur.name == "v0003" and cur.manifest()["status"] == "published"
    assert integrity.verify(cur.path, cur.manifest(), deep=True)["ok"]
    assert not list((root / CITY).glob(".build-*"))
