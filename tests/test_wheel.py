"""A built wheel carries the SQL files and the city registry: installed outside the source
tree, the DuckDB engine answers a search and ``bsdpipe sql`` runs a query."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(REPO),
                        "-w", str(tmp / "dist")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    (whl,) = (tmp / "dist").glob("bsdpipe-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    assert "bsdpipe/sql/search/candidates.sql" in names
    assert sum(n.endswith(".sql") for n in names) == len(list((REPO / "sql").rglob("*.sql")))
    assert "bsdpipe/ingest/cities.toml" in names
    target = tmp / "site"
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                        str(target), str(whl)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return target


def run_installed(target: Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(target)}
    code = ("import sys, bsdpipe; assert not bsdpipe.__file__.startswith(%r), bsdpipe.__file__; "
            "from bsdpipe.cli import main; sys.exit(main(sys.argv[1:]))" % str(REPO))
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          cwd=cwd, env=env)


def test_installed_wheel_serves_duckdb_search_and_sql(installed, london_small, tmp_path):
    wh = str(london_small.path.parent.parent)
    r = run_installed(installed, ["search", "--city", "london-small", "--warehouse", wh,
                                  "--bsd", "0000,0000,0000", "--engine", "duckdb", "-k", "3",
                                  "--json"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout)
    assert res["results"] and res["results"][0]["hamming"] == 0
    r = run_installed(installed, ["sql", "route_counts", "--city", "london-small",
                                  "--warehouse", wh, "--json"], tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)
