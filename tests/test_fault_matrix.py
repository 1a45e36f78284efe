"""kill -9 at five points of a city build (inside the map stage, inside the graph stage, in a
route search pass, while the route files are written, between the version's rename and the
``current`` flip): the published version stays current and whole, and the rerun publishes
exactly what a clean build publishes."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import textwrap

import pytest
from conftest import LONDON_SMALL_BBOX, extract

from bsdpipe.build import build_city
from bsdpipe.core.config import preset
from bsdpipe.search import search
from bsdpipe.stages import routes
from bsdpipe.store import integrity
from bsdpipe.store.warehouse import Warehouse

CFG_B = {"graph": {"spacing_m": 12.0}, "routes": {"max_len": 12}}

CHILD = textwrap.dedent("""
    import json, os, signal, sys
    from bsdpipe.build import build_city
    from bsdpipe.core.config import Config
    root, osm, bbox, cfg, point = sys.argv[1:6]
    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    def after(fn):
        def run(*a, **k):
            out = fn(*a, **k)
            die()
        return run
    if point == "map":
        import bsdpipe.ingest.mapstream as m
        m._write_map = after(m._write_map)  # the stage's files written, not yet renamed
    elif point == "graph":
        import bsdpipe.stages.graphstream as g  # the graph stage's last files written
        g.write_nodes_edges = after(g.write_nodes_edges)
    elif point == "pass":  # inside a search pass of the route build (bsdpipe.stages.passes)
        import bsdpipe.stages.passes as ps
        orig = ps.range_pass
        def range_pass(*a, **k):
            if a[9] == 3:  # the writing pass: rows are being placed in the buffer
                die()
            return orig(*a, **k)
        ps.range_pass = range_pass
    elif point == "write":  # some (length, bucket) files written into the stage's temporary folder
        import bsdpipe.stages.passes as ps
        orig_w = ps.write_bucket
        seen = []
        def write_bucket(*a, **k):
            seen.append(1)
            if len(seen) == 6:
                die()
            return orig_w(*a, **k)
        ps.write_bucket = write_bucket
    elif point == "flip":
        from bsdpipe.store.warehouse import City
        City.flip = die  # renamed to vNNNN, current not yet moved
    build_city(root, "london-small", osm, Config.from_dict(json.loads(cfg)),
               tuple(map(float, bbox.split(","))))
    sys.exit(3)  # the kill point was never reached
""")


def cfg_b():
    return preset("paper").replace(**CFG_B)


@pytest.fixture(scope="module")
def clean_b(tmp_path_factory):
    """The content hash of a clean build with config B."""
    root = tmp_path_factory.mktemp("clean")
    build_city(root, "london-small", extract("london"), cfg_b(), LONDON_SMALL_BBOX)
    return routes.content_hash(Warehouse(root).current("london-small"))


@pytest.fixture(scope="module")
def built_a(tmp_path_factory, copy_london_small):
    """A warehouse with one build of config A, the paper preset: the session's small London
    build (copied per test: its files name each other by relative paths only)."""
    return copy_london_small(tmp_path_factory.mktemp("a") / "wh")


@pytest.mark.parametrize("point", ["map", "graph", "pass", "write", "flip"])
def test_kill9_leaves_current_whole_and_rerun_equals_clean_build(point, clean_b, built_a, tmp_path):
    root = tmp_path / "wh"
    shutil.copytree(built_a, root, symlinks=True)  # config A, published
    city = Warehouse(root).city("london-small")
    before = city.current()
    r = subprocess.run([sys.executable, "-c", CHILD, str(root), str(extract("london")),
                        ",".join(map(str, LONDON_SMALL_BBOX)), json.dumps(cfg_b().to_dict()),
                        point], capture_output=True, text=True)
    assert r.returncode == -signal.SIGKILL, (point, r.returncode, r.stderr[-1500:])

    # readers still see the old version, whole
    cur = city.current()
    assert cur.path == before.path
    rep = integrity.verify(cur.path, cur.manifest(), deep=True)
    assert rep["ok"], rep
    assert search(cur, [0, 0, 0], k=1)["hamming"].to_list() == [0]

    # the rerun completes and publishes what a clean build publishes
    build_city(root, "london-small", extract("london"), cfg_b(), LONDON_SMALL_BBOX)
    cur = city.current()
    assert cur.path != before.path
    rep = integrity.verify(cur.path, cur.manifest(), deep=True)
    assert rep["ok"], rep
    assert routes.content_hash(cur) == clean_b
    assert not list(cur.path.glob(".tmp-*")) and not list(cur.path.glob("_routes_work"))
    assert not list(city.path.glob(".build-*")), sorted(p.name for p in city.path.iterdir())
    assert before.path.is_dir() and integrity.verify(before.path, before.manifest())["ok"]
