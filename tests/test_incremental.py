"""Incremental builds: OSM changes applied to a published version search again only the start
nodes a change can reach, and publish exactly what a full build of the changed extract
publishes, whichever routes builder (``reuse``: the pass builder with the base's rows, the
default; ``full``: the pass builder over every start node).

Base: the London extract clipped to a ~500 m box (routes up to 15 nodes). Changes are
hand-made osmChange files
on real ways of it."""

from __future__ import annotations

import gzip
import http.server
import json
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from osm_maps import SMALL, osm_way, write_osc

from bsdpipe.build import build_city, resolve_identity
from bsdpipe.core.config import preset
from bsdpipe.core.errors import InputError
from bsdpipe.stages import incremental
from bsdpipe.stages.routes import content_hash
from bsdpipe.store import integrity
from bsdpipe.store.graph_io import load_graph_arrays
from bsdpipe.store.integrity import CHECKSUM
from bsdpipe.store.warehouse import Warehouse
from bsdpipe.update import update_city

LONDON = Path(__file__).resolve().parents[1] / "../shared/data/osm/london-farringdon-stpauls.osm.pbf"
CITY = "lon-inc"
CFG = preset("paper").replace(routes={"max_len": 15})
BBOX = SMALL["london"]
LIMEBURNER = 3996551  # Limeburner Lane, highway=unclassified (car network)
ROSE = 4084617  # Rose Street, highway=pedestrian (not in the car network)

# under xdist one worker runs this module: the base warehouse and the full builds below are
# built once, not once per worker
pytestmark = [pytest.mark.skipif(not LONDON.is_file(), reason="London extract not available"),
              pytest.mark.xdist_group("incremental")]


def _scratch() -> Path:
    from conftest import scratch_dir

    return scratch_dir("bsdpipe-inc-")


_BASE: dict[int, Path] = {}  # base warehouses by bucket_rows, built once per process


def base_build(root: Path, cfg=CFG) -> Warehouse:
    """A warehouse at ``root`` holding the base build of ``cfg`` (a copy of one built once: a
    warehouse's files name each other by relative paths only)."""
    key = cfg.routes.bucket_rows
    if key not in _BASE:
        first = _scratch() / "wh"
        wh = Warehouse(first)
        ident = resolve_identity(wh, CITY, osm=LONDON, bbox=BBOX, cfg=cfg)
        build_city(wh, CITY, LONDON, cfg, BBOX, identity=ident)
        _BASE[key] = first
    shutil.copytree(_BASE[key], root, symlinks=True)
    return Warehouse(root)


_FULL: dict[tuple[str, int], object] = {}  # full builds by (extract sha256, bucket_rows)


def full_build(extract: Path, cfg=CFG):
    """The published version of a full build of ``extract`` with ``cfg`` (built once per
    process for each extract content and bucket size; callers only read it)."""
    import hashlib

    key = (hashlib.sha256(Path(extract).read_bytes()).hexdigest(), cfg.routes.bucket_rows)
    if key not in _FULL:
        wh = Warehouse(_scratch() / "full")
        build_city(wh, CITY, extract, cfg, BBOX)
        _FULL[key] = wh.current(CITY)
    return _FULL[key]


def reclass(tmp: Path, way_id: int, highway: str, name: str) -> Path:
    ver, tags, refs = osm_way(LONDON, way_id)
    return write_osc(tmp / name, modify_ways=[(way_id, ver + 1, refs, {**tags, "highway": highway})])


def building(tmp: Path, lon: float, lat: float, name: str = "bld.osc") -> Path:
    d_lat, d_lon = 3 / 111_320, 3 / (111_320 * np.cos(np.radians(lat)))  # 6 m x 6 m
    pts = [(lon - d_lon, lat - d_lat), (lon + d_lon, lat - d_lat), (lon + d_lon, lat + d_lat),
           (lon - d_lon, lat + d_lat)]
    nodes = {99_000_000_001 + i: p for i, p in enumerate(pts)}
    refs = [*nodes, 99_000_000_001]
    return write_osc(tmp / name, create_nodes=nodes,
                     create_ways=[(99_000_000_001, 1, refs, {"building": "yes"})])


def beside_a_node(version) -> tuple[float, float]:
    """lon/lat 15 m left of the node nearest the map's centre that has no gap on its left
    (``L`` = 0) and open ground there, a place where a small building makes one."""
    import polars as pl

    from bsdpipe.core.geo import LocalProjection
    from bsdpipe.store import layout

    g = version.stage_path("graph")
    nodes = pl.read_parquet(layout.graph_file(g, "nodes"))
    locs = pl.read_parquet(layout.graph_file(g, "locations"))
    cx, cy = locs["x_m"].mean(), locs["y_m"].mean()
    cand = nodes.filter((pl.col("bsd") & 2) == 0).join(locs, on="location_id").with_columns(
        ((pl.col("x_m") - cx) ** 2 + (pl.col("y_m") - cy) ** 2).alias("d2")).sort("d2")
    import shapely

    from bsdpipe.ingest.mapdata import load_map

    tree = shapely.STRtree(load_map(version.stage_path("map")).building_geoms())
    for n in cand.iter_rows(named=True):  # the first such place 8 m clear of every building
        h = np.radians(n["grid_heading_deg"] - 90)
        x, y = n["x_m"] + 15 * np.sin(h), n["y_m"] + 15 * np.cos(h)
        if tree.query(shapely.Point(x, y), predicate="dwithin", distance=8.0).size == 0:
            break
    lon, lat = LocalProjection(version.stage_info("graph")["crs"]).to_lonlat([x], [y])
    return float(lon[0]), float(lat[0])


def check_equal_to_full(wh: Warehouse, r: dict) -> None:
    v = wh.current(CITY)
    extract = Path(r["change_set"]["source"]["extract"]["path"] if "source" in r["change_set"]
                   else r["change_set"]["replication"]["extract"]["path"])
    fv = full_build(extract)
    assert content_hash(v) == content_hash(fv)
    files = {k: x[CHECKSUM] for k, x in v.manifest()["files"].items() if k.startswith("routes/")}
    ffiles = {k: x[CHECKSUM] for k, x in fv.manifest()["files"].items() if k.startswith("routes/")}
    assert files == ffiles and files  # byte-identical route files
    a, b = v.stage_info("routes"), fv.stage_info("routes")
    for k in ("total", "lengths", "max_code_bits", "max_path_bits", "files", "bytes"):
        assert a[k] == b[k], k


@pytest.mark.parametrize("builder", ["reuse", "full"])
def test_street_leaves_car_network(tmp_path, builder):
    wh = base_build(tmp_path / "wh")
    base = wh.current(CITY)
    osc = reclass(tmp_path, LIMEBURNER, "footway", "limeburner.osc")
    r = update_city(wh, CITY, osc=[osc], routes=builder)
    cs = r["change_set"]
    assert r["version"] == "v0002" and cs["base_version"] == base.name
    assert cs["builder"] == builder
    assert cs["source"]["ways"] == 1 and cs["source"]["ids"]["ways"] == [LIMEBURNER]
    assert cs["nodes"] < cs["base_nodes"]  # its locations left the graph: node ids shift
    assert cs["changed_nodes"] > 0 and cs["base_nodes_gone"] > 0
    assert 0 < cs["affected_start_nodes"] < cs["nodes"]
    ro = cs["routes"]
    assert ro["reused"] + ro["enumerated"] == ro["total"] == base_total(wh)
    if builder == "full":
        assert ro["reused"] == 0
    else:
        assert 0 < ro["reused"] < ro["total"]
    if builder == "reuse":  # only the affected start nodes are searched
        assert cs["rebuilt_start_nodes"] == cs["affected_start_nodes"]
        assert wh.current(CITY).stage_info("routes")["builder"] == "stages.incremental"
    assert wh.current(CITY).manifest()["change_set"]["routes"] == ro
    check_equal_to_full(wh, r)


def base_total(wh: Warehouse) -> int:
    return int(wh.current(CITY).stage_info("routes")["total"])


def test_street_enters_car_network_and_building_added(tmp_path):
    wh = base_build(tmp_path / "wh")
    r = update_city(wh, CITY, osc=[reclass(tmp_path, ROSE, "residential", "rose.osc")])
    cs = r["change_set"]
    assert cs["nodes"] > cs["base_nodes"]
    assert 0 < cs["routes"]["reused"] < cs["routes"]["total"]
    check_equal_to_full(wh, r)
    # then a building beside a road: no road changes, node ids stay, some BSDs change
    r2 = update_city(wh, CITY, osc=[building(tmp_path, *beside_a_node(wh.current(CITY)))])
    cs2 = r2["change_set"]
    assert r2["version"] == "v0003" and cs2["base_version"] == "v0002"
    assert cs2["nodes"] == cs2["base_nodes"] and cs2["base_nodes_gone"] == 0
    assert cs2["changed_nodes"] > 0
    assert 0 < cs2["routes"]["enumerated"] < cs2["routes"]["total"]
    check_equal_to_full(wh, r2)


def test_changed_nodes_hand_made():
    """A route's rows depend on BSDs, out-edge order and turns: each difference marks the node,
    and the start nodes within depth steps of it are affected."""
    from bsdpipe.store.graph_io import graph_arrays

    # a chain 0 -> 1 -> 2 -> 3 -> 4 (one location per node)
    def chain(bsd, turn3=False):
        return graph_arrays(np.arange(5), np.arange(5), np.array(bsd), np.arange(4),
                            np.arange(1, 5), np.array([False, False, turn3, False]))

    a = chain([0, 1, 2, 3, 4])
    ident = np.arange(5)
    assert not incremental.changed_nodes(a, chain([0, 1, 2, 3, 4]), ident, ident).any()
    ch = incremental.changed_nodes(a, chain([0, 1, 2, 3, 5]), ident, ident)
    assert ch.tolist() == [False, False, False, False, True]
    ch = incremental.changed_nodes(a, chain([0, 1, 2, 3, 4], turn3=True), ident, ident)
    assert ch.tolist() == [False, False, True, False, False]
    aff = incremental.affected_starts(a, np.array([False] * 4 + [True]), depth=2)
    assert aff.tolist() == [False, False, True, True, True]


def test_no_change_reuses_everything(tmp_path):
    """A change outside the clip box: every start node's rows are reused."""
    wh = base_build(tmp_path / "wh")
    r = update_city(wh, CITY, osc=[building(tmp_path, -0.1120, 51.5220, "far.osc")])
    cs = r["change_set"]
    assert cs["changed_nodes"] == 0 and cs["affected_start_nodes"] == 0
    assert cs["routes"]["enumerated"] == 0
    assert cs["routes"]["reused"] == cs["routes"]["total"]
    assert content_hash(wh.current(CITY)) == content_hash(wh.city(CITY).versions()[0])


def test_match_survives_id_shift(tmp_path):
    wh = base_build(tmp_path / "wh")
    update_city(wh, CITY, osc=[reclass(tmp_path, LIMEBURNER, "footway", "l.osc")])
    old, new = wh.city(CITY).versions()
    og, ng = load_graph_arrays(old), load_graph_arrays(new)
    o_of_n, n_of_o = incremental.match_nodes(old, new, og, ng)
    m = o_of_n >= 0
    assert m.mean() > 0.95
    assert (np.diff(o_of_n[m]) > 0).all()  # the match keeps the road order
    assert (n_of_o[o_of_n[m]] == np.flatnonzero(m)).all()


def run_cli(*args, root):
    return subprocess.run([sys.executable, "-m", "bsdpipe", *args, "--warehouse", str(root)],
                          capture_output=True, text=True, timeout=300)


def test_bad_osc_exits_2_and_publishes_nothing(tmp_path):
    wh = base_build(tmp_path / "wh")
    bad = tmp_path / "bad.osc"
    bad.write_text("<osmChange version='0.6'><modify><way id='1' version='2'>")  # cut short
    before = sorted(p.name for p in (tmp_path / "wh" / CITY).iterdir())
    p = run_cli("build", "--city", CITY, "--osc", str(bad), root=tmp_path / "wh")
    assert p.returncode == 2, p.stderr
    lines = [x for x in p.stderr.strip().splitlines() if x.strip()]
    assert len(lines) == 1 and "bad.osc" in lines[0] and "osmChange" in lines[0], p.stderr
    assert sorted(p.name for p in (tmp_path / "wh" / CITY).iterdir()) == before
    assert wh.current(CITY).name == "v0001"
    with pytest.raises(InputError, match="no such file"):
        update_city(wh, CITY, osc=[tmp_path / "missing.osc"])
    empty = write_osc(tmp_path / "empty.osc")
    with pytest.raises(InputError, match="holds no node, way or relation change"):
        update_city(wh, CITY, osc=[empty])


def test_cli_osc_json(tmp_path):
    base_build(tmp_path / "wh")
    osc = reclass(tmp_path, LIMEBURNER, "footway", "lime.osc")
    p = run_cli("build", "--city", CITY, "--osc", str(osc), "--json", "-q", root=tmp_path / "wh")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["version"] == "v0002" and out["change_set"]["routes"]["enumerated"] > 0
    assert out["change_set"]["builder"] == "reuse"
    p = run_cli("build", "--city", CITY, "--osc", str(osc), root=tmp_path / "wh")
    assert p.returncode == 0, p.stderr  # the same change again: the result is v0002's extract
    assert "v0002" in p.stdout


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *a):
        pass


@pytest.fixture
def replication_server(tmp_path, base_wh):
    """A local replication server: state.txt + 000/000/00N.osc.gz + .state.txt (N = 1, 2)."""
    root = tmp_path / "repl"
    d = root / "000" / "000"
    d.mkdir(parents=True)
    files = [reclass(tmp_path, LIMEBURNER, "footway", "r1.osc"),
             building(tmp_path, *beside_a_node(base_wh.current(CITY)), "r2.osc")]
    for n, f in enumerate(files, 1):
        with gzip.open(d / f"{n:03d}.osc.gz", "wb") as g:
            g.write(f.read_bytes())
        (d / f"{n:03d}.state.txt").write_text(
            f"#test\nsequenceNumber={n}\ntimestamp=2026-12-15T0{n}\\:00\\:00Z\n")
    shutil.copy(d / "002.state.txt", root / "state.txt")

    def handler(*a, **kw):
        return _Quiet(*a, directory=str(root), **kw)

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    yield f"http://127.0.0.1:{srv.server_address[1]}/", files
    srv.shutdown()
    srv.server_close()


@pytest.fixture
def base_wh(tmp_path):
    return base_build(tmp_path / "wh")


def test_replication_update(tmp_path, base_wh, replication_server):
    url, files = replication_server
    wh = base_wh
    with pytest.raises(InputError, match="`sequence`"):
        update_city(wh, CITY, server=url)  # the London extract's header has no sequence
    r = update_city(wh, CITY, server=url, sequence=0)
    rep = r["change_set"]["replication"]
    assert (rep["from_sequence"], rep["sequence"], rep["newest"]) == (1, 2, 2)
    assert rep["timestamp"] == "2026-12-15T02:00:00Z"
    assert 0 < r["change_set"]["routes"]["reused"] < r["change_set"]["routes"]["total"]
    assert wh.current(CITY).manifest()["change_set"]["replication"]["sequence"] == 2
    # the same as both change files applied at once, and as a full build of that extract
    r_files = update_city(base_build(tmp_path / "wh2"), CITY, osc=files)
    assert content_hash(wh.current(CITY)) == content_hash(Warehouse(tmp_path / "wh2").current(CITY))
    check_equal_to_full(wh, r)
    assert r_files["version"] == "v0002"
    # nothing newer: no new version; the recorded sequence is where the next update starts
    p = run_cli("cities", "update", "--city", CITY, "--server", url, "--json",
                root=tmp_path / "wh")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert out["skipped"] and out["change_set"]["replication"]["up_to_date"]
    assert wh.current(CITY).name == "v0002"


@pytest.mark.slow
def test_london_whole_incremental_equals_full(tmp_path):
    """The registry bbox, routes to 40 nodes: a street leaves the car network."""
    wh = Warehouse(tmp_path / "wh")
    ident = resolve_identity(wh, "london")
    build_city(wh, "london", ident.osm_path, ident.cfg, ident.bbox, identity=ident)
    r = update_city(wh, "london", osc=[reclass(tmp_path, LIMEBURNER, "footway", "l.osc")],
                    workers=2, verify_full=True)
    assert r["verify"]["equal"] and r["verify"]["route_files_identical"]
    assert 0 < r["change_set"]["routes"]["reused"] < r["change_set"]["routes"]["total"]


def test_base_rows_bucket_hash_matches_the_route_files():
    """Reused rows follow the new bucket count: the hash in the gather kernel is the files'."""
    from bsdpipe.stages.routes import bucket_of

    rng = np.random.default_rng(0)
    tp = rng.integers(0, 2**63, 5000, dtype=np.int64).astype(np.uint64)
    z = np.zeros(tp.size, np.uint64)
    start = np.arange(tp.size, dtype=np.int64)
    keep_all = np.ones(tp.size, bool)
    for nb in (2, 8, 64):
        for b in (0, 1, nb - 1):
            rows = incremental.gather_rows(start, z, tp, z, z, z, start, keep_all, b, True, nb)
            assert np.array_equal(rows[:, 2], tp[bucket_of(tp, nb) == b])
    half = np.arange(tp.size) % 2 == 0
    rows = incremental.gather_rows(start, z, tp, z, z, z, start[::-1].copy(), half, 0, False, 1)
    assert np.array_equal(rows[:, 0], start[::-1][half[start[::-1]]])


def test_newer_extract_incremental(tmp_path):
    """``--osm NEWER --incremental``: a newer extract given as is (here: the base with a
    change file applied by hand)."""
    from bsdpipe.ingest.changes import apply_changes

    wh = base_build(tmp_path / "wh")
    newer, _ = apply_changes(LONDON, [reclass(tmp_path, LIMEBURNER, "footway", "n.osc")],
                             tmp_path / "newer")
    p = run_cli("build", "--city", CITY, "--osm", str(newer), "--incremental", "--json", "-q",
                root=tmp_path / "wh")
    assert p.returncode == 0, p.stderr
    cs = json.loads(p.stdout)["change_set"]
    assert cs["source"] == {"extract": str(newer.resolve())}
    assert 0 < cs["routes"]["reused"] < cs["routes"]["total"]
    fv = full_build(newer)
    assert content_hash(wh.current(CITY)) == content_hash(fv)
    p = run_cli("build", "--city", CITY, "--incremental", root=tmp_path / "wh")
    assert p.returncode == 2 and "--incremental needs --osm" in p.stderr


@pytest.mark.parametrize(("way", "highway"), [(LIMEBURNER, "footway"), (ROSE, "residential")])
def test_bucket_count_changes(tmp_path, way, highway):
    """~100 rows a bucket: removing a street halves some length's bucket count (the new bucket
    is two old files, sorted whole), adding one doubles another's (the rows of one old file
    taken by bucket); the files still equal a full build's."""
    cfg = CFG.replace(routes={"bucket_rows": 100})
    wh = base_build(tmp_path / "wh", cfg)
    base = wh.current(CITY)
    r = update_city(wh, CITY, osc=[reclass(tmp_path, way, highway, "c.osc")])
    nb = {k: e["n_buckets"] for k, e in base.stage_info("routes")["lengths"].items()}
    nb2 = {k: e["n_buckets"] for k, e in wh.current(CITY).stage_info("routes")["lengths"].items()}
    fewer = [k for k in nb if nb2[k] < nb[k]]
    more = [k for k in nb if nb2[k] > nb[k]]
    assert (fewer and not more) if highway == "footway" else (more and not fewer), (nb, nb2)
    cs = r["change_set"]
    assert (cs["passes"]["sorted_whole"] > 0) == bool(fewer)
    v = wh.current(CITY)
    fv = full_build(Path(cs["source"]["extract"]["path"]), cfg)
    assert content_hash(v) == content_hash(fv)
    files = {k: x[CHECKSUM] for k, x in v.manifest()["files"].items() if k.startswith("routes/")}
    ffiles = {k: x[CHECKSUM] for k, x in fv.manifest()["files"].items() if k.startswith("routes/")}
    assert files == ffiles and files


def test_merge_base_hand_made():
    """The merge of mapped base rows and enumerated rows is the (tp, start, path) order of
    their union, as a full sort gives it; unmapped base starts are left out, and with a
    bucket count only that bucket's base rows are kept."""
    from bsdpipe.stages.routedfs import sorted_columns
    from bsdpipe.stages.routes import bucket_of

    rng = np.random.default_rng(1)
    n_old = 50
    keep_map = np.full(n_old, -1, np.int64)
    kept = np.sort(rng.choice(n_old, 30, replace=False))
    new_ids = np.sort(rng.choice(60, 30, replace=False))  # order-keeping, ids shift
    keep_map[kept] = new_ids
    others = np.setdiff1d(np.arange(60), new_ids)  # the enumerated (affected) start nodes

    def rows(starts, k):
        r = np.zeros((k, 6), np.uint64)
        r[:, 0] = rng.choice(starts, k)
        r[:, 1] = rng.integers(0, 40, k)
        r[:, 2] = rng.integers(0, 6, k)  # few turn patterns: many (tp, start) ties
        r[:, 3:] = rng.integers(0, 2**63, (k, 3))
        _, u = np.unique(r[:, :2], axis=0, return_index=True)  # (start, path) unique
        return r[u]

    base = rows(np.arange(n_old), 400)
    bcols = sorted_columns(base, 10)
    aff = rows(others, 300)
    acols = sorted_columns(aff, 10)
    for hashed, nb, want in ((False, 1, 0), (True, 4, 1), (True, 4, 3)):
        out = [np.empty(len(base) + len(aff), np.uint32)] + [
            np.empty(len(base) + len(aff), np.uint64) for _ in range(5)]
        k = incremental._merge_base(*bcols, keep_map, want, hashed, nb, *acols, *out)
        keep = keep_map[base[:, 0].astype(np.int64)] >= 0
        if hashed:
            keep &= bucket_of(base[:, 2], nb) == want
        mapped = base[keep].copy()
        mapped[:, 0] = keep_map[mapped[:, 0].astype(np.int64)].astype(np.uint64)
        want_cols = sorted_columns(np.concatenate([mapped, aff]), 10)
        assert k == len(mapped) + len(aff)
        for got, exp in zip(out, want_cols, strict=True):
            assert np.array_equal(got[:k], exp)
    bad = keep_map[:10].copy()  # a base start outside the map: an error, not a row
    assert incremental._merge_base(*bcols, bad, 0, False, 1, *acols, *out) < 0


def test_base_routes_of_another_graph_refused(tmp_path):
    """A base whose routes stage records another graph digest is not reused: one error, and
    nothing is published."""
    from bsdpipe.core.errors import WarehouseError

    wh = base_build(tmp_path / "wh")
    base = wh.current(CITY)
    m = json.loads(base.manifest_path.read_text())
    m["stages"]["routes"]["graph_digest"] = "0" * 16
    base.manifest_path.write_text(json.dumps(integrity.seal(m)))
    with pytest.raises(WarehouseError, match="built from another graph"):
        update_city(wh, CITY, osc=[reclass(tmp_path, LIMEBURNER, "footway", "l.osc")],
                    checksums=False)
    assert wh.current(CITY).name == "v0001"
