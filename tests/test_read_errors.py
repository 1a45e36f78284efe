"""Bad arguments and unreadable files as one clear error; imported estimates seen by SQL;
versions beyond ``keep`` removed at the next build; manifests that check themselves."""

from __future__ import annotations

import json
import shutil

import polars as pl
import pytest

from bsdpipe.build import build_city
from bsdpipe.cli import main
from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.search import clear_cache, search
from bsdpipe.store import integrity
from bsdpipe.store.warehouse import Version, Warehouse

CITY = "london-small"


@pytest.fixture(scope="module")
def root(london_small, tmp_path_factory):
    r = tmp_path_factory.mktemp("errors-wh")
    shutil.copytree(london_small.path.parent, r / CITY, symlinks=True)
    return r


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


@pytest.mark.parametrize("argv, what", [
    (["evaluate", "--seed", "-1", "--routes", "2"], "--seed"),
    (["export", "--layer", "routes-sample", "--seed", "-1"], "--seed -1"),
    (["build", "--workers", "0"], "--workers 0"),
    (["build", "--workers", "-3"], "--workers -3"),
])
def test_bad_arguments_are_one_line(root, capsys, argv, what):
    rc, out, err = _cli(capsys, argv[0], "--warehouse", str(root), "--city", CITY, *argv[1:])
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1, err
    assert what in err and "Traceback" not in err


def test_build_workers_checked_in_the_library(tmp_path):
    with pytest.raises(InputError, match="at least 1 worker"):
        build_city(tmp_path, "x", "unused.osm.pbf", None, workers=0)


def test_huge_k_is_capped_by_the_routes_there_are(root, capsys):
    v = Warehouse(root).current(CITY)
    bsd = pl.read_parquet(v.stage_path("graph") / "nodes.parquet")["bsd"].to_list()[:5]
    clear_cache()
    every = search(v, bsd, k=10**9)
    rows = v.manifest()["stages"]["routes"]["lengths"]["5"]["rows"]
    assert every.height == rows
    assert every.head(7).equals(search(v, bsd, k=7).frame)
    assert search(v, bsd, k=10**9, engine="duckdb")["hamming"].to_list() == \
        every["hamming"].to_list()


def test_duckdb_read_error_is_one_line(root, capsys, monkeypatch):
    """A route file DuckDB cannot decode, with the checksum compare off: still one line."""
    v = Warehouse(root).current(CITY)
    f = sorted((v.path / "routes").glob("length=6/bucket=*/*.parquet"))[0]
    data = f.read_bytes()
    monkeypatch.setenv(integrity.READ_CHECKS_ENV, "0")
    bsd = ",".join(["0101"] * 6)
    try:
        mid = len(data) // 2
        f.write_bytes(data[:mid - 64] + bytes(128) + data[mid + 64:])  # same size
        clear_cache()
        integrity.clear_cache()
        rc, _, err = _cli(capsys, "search", "--warehouse", str(root), "--city", CITY,
                          "--bsd", bsd, "--engine", "duckdb")
        assert rc == 2 and len(err.strip().splitlines()) == 1, err
        assert "Traceback" not in err and "bsdpipe verify" in err and "length=6" in err
    finally:
        f.write_bytes(data)
        clear_cache()


def test_imported_estimates_are_sql_views(root, capsys, tmp_path):
    v = Warehouse(root).current(CITY)
    nodes = pl.read_parquet(v.stage_path("graph") / "nodes.parquet")
    est = nodes.select("node_id", (pl.col("bsd") ^ (pl.col("node_id") % 2)).alias("bsd"))
    est.write_parquet(tmp_path / "half.parquet")
    w = ["--warehouse", str(root), "--city", CITY]
    rc, _, err = _cli(capsys, "estimates", "import", *w, "--name", "half",
                      str(tmp_path / "half.parquet"))
    assert rc == 0, err
    rc, out, err = _cli(capsys, "sql", "bit_agreement", *w, "--param", "estimates=half",
                        "--json")
    assert rc == 0, err
    rows = {r["name"]: r for r in json.loads(out)["rows"]}
    # every odd node has its R bit flipped, nothing else
    n = nodes.height
    assert rows["R"]["agreement"] == pytest.approx((n - n // 2) / n, abs=1e-3)
    assert rows["F"]["agreement"] == pytest.approx(1.0)
    rc, out, err = _cli(capsys, "shell", *w, "-c",
                        "select name, count(*) as n from estimates group by name", "--mode",
                        "csv")
    assert rc == 0 and "half,{}".format(n) in out, (out, err)


def test_versions_beyond_keep_go_at_the_next_build(london_small, tmp_path):
    """A build killed after ``current`` moved but before pruning leaves extra versions: the
    next build removes them (the current one and the newest ``keep`` stay)."""
    from conftest import LONDON_SMALL_BBOX, extract

    from bsdpipe.core.config import preset

    city = tmp_path / CITY
    shutil.copytree(london_small.path.parent, city, symlinks=True)
    for i in (2, 3, 4):  # as publishes whose prune never ran
        shutil.copytree(city / "v0001", city / f"v{i:04d}")
    (city / "current").unlink()
    (city / "current").symlink_to("v0004")
    build_city(tmp_path, CITY, extract("london"), preset("paper"), LONDON_SMALL_BBOX, keep=2)
    c = Warehouse(tmp_path).city(CITY)
    names = [v.name for v in c.versions()]
    assert len(names) == 2 and "v0004" in names and "v0001" not in names, names
    assert c.current().name in names


def test_manifest_checks_itself(root):
    v = Warehouse(root).current(CITY)
    m = v.manifest()
    assert m[integrity.MANIFEST_CHECKSUM] == integrity.manifest_digest(m)
    copy = root / "mcopy" / "v0001"
    copy.mkdir(parents=True)
    text = v.manifest_path.read_text()
    (copy / "manifest.json").write_text(text.replace('"status": "published"',
                                                     '"status": "publishel"'))
    integrity.clear_cache()
    with pytest.raises(WarehouseError, match="does not match its own checksum.*bsdpipe verify"):
        Version(copy).manifest()
    (copy / "manifest.json").write_text(text)
    assert Version(copy).manifest() == m
    legacy = {k: val for k, val in m.items() if k != integrity.MANIFEST_CHECKSUM}
    (copy / "manifest.json").write_text(json.dumps(legacy))  # written before manifests did
    assert Version(copy).manifest() == legacy


def test_page_checksums_written(root, tmp_path):
    import pyarrow.parquet as pq

    v = Warehouse(root).current(CITY)
    for f in (v.path / "graph" / "nodes.parquet",
              sorted((v.path / "routes").glob("length=6/bucket=*/*.parquet"))[0]):
        data = bytearray(f.read_bytes())
        pf = pq.ParquetFile(f)
        rg = pf.metadata.row_group(0).column(0)
        at = rg.data_page_offset + (rg.total_compressed_size // 2)
        data[at] ^= 0xFF  # inside the first column's first data page
        bad = tmp_path / f.name
        bad.write_bytes(bytes(data))
        with pytest.raises(OSError, match="CRC"):
            pq.read_table(bad, page_checksum_verification=True)
