"""Extract locator: explicit > $BSDPIPE_DATA > ../shared/data/osm > cache > download.

Downloads are tested against a local HTTP server on 127.0.0.1 (this machine has no internet)
that serves real extracts from ../shared/data/osm, completely or cut off half-way.
"""

from __future__ import annotations

import http.server
import json
import shutil
import threading
import urllib.parse
from pathlib import Path

import osmium
import pytest
from conftest import extract

from bsdpipe.cli import main
from bsdpipe.core.errors import InputError
from bsdpipe.ingest import data
from bsdpipe.ingest.data import locate_extract, overpass_query
from bsdpipe.ingest.registry import parse_registry
from bsdpipe.store.warehouse import sha256_file

LONDON_SHA = "7495f6978eb64ba9da1af34aca1a3716e562f79105fa40b765b52e929c7641ff"


class _Server:
    """Serves /ok/<name>, /half/<name> (Content-Length, then half the bytes and a close),
    /half-nolen/<name> (no length, half the bytes), /flaky/<name> (ok unless .fail is set),
    /html, /busy (HTTP 429) and POST /api/interpreter (Overpass: returns .osm XML)."""

    def __init__(self, files: dict[str, bytes], overpass_xml: bytes):
        self.files, self.overpass_xml = files, overpass_xml
        self.hits: list[str] = []
        self.posts: list[str] = []
        self.fail = False
        srv = self

        class H(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):  # keep test output clean
                pass

            def _send(self, body: bytes, length: int | None = None, ctype="application/octet-stream"):
                self.send_response(200)
                self.send_header("Content-Type", ctype)
                if length is not None:
                    self.send_header("Content-Length", str(length))
                self.end_headers()
                self.wfile.write(body)
                self.wfile.flush()

            def do_GET(self):
                srv.hits.append(self.path)
                kind, _, name = self.path.strip("/").partition("/")
                body = srv.files.get(name)
                if kind == "busy":
                    self.send_error(429, "Too Many Requests")
                elif kind == "html":
                    self._send(b"<html><body>rate limited</body></html>", 38, "text/html")
                elif body is None:
                    self.send_error(404)
                elif kind == "ok" or (kind == "flaky" and not srv.fail):
                    self._send(body, len(body))
                elif kind in ("half", "flaky"):
                    self._send(body[: len(body) // 2], len(body))  # then the connection closes
                elif kind == "half-nolen":
                    self._send(body[: len(body) // 2], None)
                else:
                    self.send_error(404)

            def do_POST(self):
                n = int(self.headers.get("Content-Length", 0))
                form = urllib.parse.parse_qs(self.rfile.read(n).decode())
                srv.posts.append(form["data"][0])
                self._send(srv.overpass_xml, len(srv.overpass_xml), "application/osm3s+xml")

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5)


@pytest.fixture(scope="module")
def nyc_xml(tmp_path_factory) -> bytes:
    """The real NYC extract rewritten as .osm XML (what an Overpass query returns)."""
    out = tmp_path_factory.mktemp("xml") / "nyc.osm"
    w = osmium.SimpleWriter(str(out))
    try:
        for obj in osmium.FileProcessor(str(extract("nyc"))):
            if obj.is_node():
                w.add_node(obj)
            elif obj.is_way():
                w.add_way(obj)
            else:
                w.add_relation(obj)
    finally:
        w.close()
    return out.read_bytes()


@pytest.fixture(scope="module")
def server(nyc_xml):
    s = _Server({"london.osm.pbf": extract("london").read_bytes()}, nyc_xml)
    yield s
    s.close()


@pytest.fixture(autouse=True)
def isolated(tmp_path, monkeypatch):
    monkeypatch.setenv("BSDPIPE_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("BSDPIPE_DATA", raising=False)


def registry(source: str, name: str = "x", bbox="[-0.11416, 51.51073, -0.09317, 51.52326]"):
    import tomllib

    return parse_registry(tomllib.loads(f"[cities.{name}]\nbbox = {bbox}\nsource = {source}\n"))


def cache_files(tmp_path) -> list[str]:
    root = tmp_path / "cache"
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()) if root.exists() else []


# -- local files ------------------------------------------------------------------------------
def test_order_explicit_env_shared(tmp_path, monkeypatch):
    reg = registry('{ file = "nyc-west-village.osm.pbf" }')
    ex = locate_extract("x", registry=reg)
    assert ex.how == "shared" and ex.path == extract("nyc").resolve()
    assert ex.sha256 == sha256_file(extract("nyc")) and ex.bbox[0] == -0.11416
    env = tmp_path / "data"
    env.mkdir()
    shutil.copy(extract("nyc"), env / "nyc-west-village.osm.pbf")
    monkeypatch.setenv("BSDPIPE_DATA", str(env))
    assert locate_extract("x", registry=reg).how == "env"
    mine = tmp_path / "mine.osm.pbf"
    shutil.copy(extract("nyc"), mine)
    ex = locate_extract("x", osm=mine, registry=reg)
    assert ex.how == "explicit" and ex.path == mine.resolve() and ex.city == "x"
    assert locate_extract(str(mine)).how == "explicit"  # a path instead of a city
    # a city outside the registry is fine with an explicit path; the result is path-like
    ex = locate_extract("paris", explicit=mine, registry=reg)
    assert ex.city == "paris" and ex.bbox is None and Path(ex) == mine.resolve()
    with pytest.raises(InputError, match="two extract paths given"):
        locate_extract(str(mine), osm=extract("nyc"))


def test_missing_file_without_download_source(tmp_path):
    reg = registry('{ file = "nowhere.osm.pbf" }')
    with pytest.raises(InputError, match=r"extract 'nowhere.osm.pbf' not found \(searched .*shared/data/osm/nowhere.osm.pbf\) and the registry gives no url"):
        locate_extract("x", registry=reg)
    with pytest.raises(InputError, match="OSM extract .*missing.osm.pbf: no such file"):
        locate_extract("x", osm=tmp_path / "missing.osm.pbf", registry=reg)
    with pytest.raises(InputError, match="not in the registry"):
        locate_extract("paris", registry=reg)


# -- downloads --------------------------------------------------------------------------------
def test_download_real_extract_then_cache(server, tmp_path):
    reg = registry(f'{{ file = "absent.osm.pbf", url = "{server.url}/ok/london.osm.pbf", sha256 = "{LONDON_SHA}" }}')
    n0 = len(server.hits)
    ex = locate_extract("x", registry=reg, timeout_s=10)
    assert ex.how == "download" and ex.sha256 == LONDON_SHA and ex.bytes == 798549
    assert ex.path.name == "london.osm.pbf" and ex.path.parent == tmp_path / "cache" / "osm" / "x"
    assert sha256_file(ex.path) == LONDON_SHA
    rec = json.loads((ex.path.parent / "london.osm.pbf.json").read_text())
    assert rec["sha256"] == LONDON_SHA and rec["bytes"] == 798549 and rec["kind"] == "url"
    again = locate_extract("x", registry=reg)
    assert again.how == "cache" and again.path == ex.path and len(server.hits) == n0 + 1
    # a cached file that was altered afterwards is not used: it is downloaded again
    with open(ex.path, "r+b") as f:
        f.write(b"\0\0\0\0")
    assert locate_extract("x", registry=reg).how == "download"
    assert len(server.hits) == n0 + 2
    with pytest.raises(InputError, match="no cached download"):
        locate_extract("x", registry=registry(f'{{ url = "{server.url}/ok/other.osm.pbf" }}'),
                       download=False)


def test_download_cut_off_halfway_leaves_nothing(server, tmp_path):
    reg = registry(f'{{ url = "{server.url}/half/london.osm.pbf" }}')
    with pytest.raises(InputError, match=r"closed the connection after 399274 of 798549 bytes; "
                                         r"the partial file was removed and nothing was cached"):
        locate_extract("x", registry=reg, timeout_s=10)
    assert cache_files(tmp_path) == []


def test_download_cut_off_without_length_is_caught_by_the_pbf_check(server, tmp_path):
    reg = registry(f'{{ url = "{server.url}/half-nolen/london.osm.pbf" }}')
    with pytest.raises(InputError, match=r"truncated .osm.pbf .*nothing was cached"):
        locate_extract("x", registry=reg, timeout_s=10)
    assert cache_files(tmp_path) == []


def test_failed_refresh_keeps_the_old_copy(server, tmp_path):
    reg = registry(f'{{ url = "{server.url}/flaky/london.osm.pbf" }}')
    good = locate_extract("x", registry=reg, timeout_s=10)
    server.fail = True
    try:
        with pytest.raises(InputError, match="closed the connection"):
            locate_extract("x", registry=reg, refresh=True, timeout_s=10)
    finally:
        server.fail = False
    assert cache_files(tmp_path) == ["osm/x/london.osm.pbf", "osm/x/london.osm.pbf.json"]
    kept = locate_extract("x", registry=reg)
    assert kept.how == "cache" and kept.sha256 == good.sha256 == LONDON_SHA


def test_sha_mismatch_html_and_http_errors(server, tmp_path):
    bad_sha = "0" * 64
    with pytest.raises(InputError, match=f"sha256 {LONDON_SHA}, the registry expects {bad_sha}"):
        locate_extract("x", registry=registry(
            f'{{ url = "{server.url}/ok/london.osm.pbf", sha256 = "{bad_sha}" }}'), timeout_s=10)
    with pytest.raises(InputError, match="not an OSM extract .*HTML error page"):
        locate_extract("x", registry=registry(f'{{ url = "{server.url}/html/x" }}'), timeout_s=10)
    with pytest.raises(InputError, match="answered HTTP 429"):
        locate_extract("x", registry=registry(f'{{ url = "{server.url}/busy/x" }}'), timeout_s=10)
    with pytest.raises(InputError, match="answered HTTP 404"):
        locate_extract("x", registry=registry(f'{{ url = "{server.url}/ok/none.osm.pbf" }}'), timeout_s=10)
    assert cache_files(tmp_path) == []


def test_unreachable_server(tmp_path):
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens on this port now
    with pytest.raises(InputError, match="cannot reach .*may be offline"):
        locate_extract("x", registry=registry(f'{{ url = "http://127.0.0.1:{port}/a.osm.pbf" }}'),
                       timeout_s=5)


def test_overpass_download_for_the_bbox(server, tmp_path):
    bbox = "[-74.01369, 40.73302, -73.99960, 40.73969]"
    reg = registry(f'{{ overpass = "{server.url}/api/interpreter" }}', name="nyc2", bbox=bbox)
    ex = locate_extract("nyc2", registry=reg, timeout_s=20)
    assert ex.how == "download" and ex.path.suffix == ".osm"
    assert ex.path.name.startswith("nyc2-overpass-")
    q = server.posts[-1]
    assert q == overpass_query((-74.01369, 40.73302, -73.99960, 40.73969))
    assert 'way["highway"](40.731' in q and "(._;>;);" in q
    # the cached XML is a real extract osmium reads completely
    ways = sum(1 for o in osmium.FileProcessor(str(ex.path), osmium.osm.WAY))
    assert ways > 1000
    assert locate_extract("nyc2", registry=reg).how == "cache"
    n = len(server.posts)
    # a different bbox is a different query: not served from the old cache entry
    reg2 = registry(f'{{ overpass = "{server.url}/api/interpreter" }}', name="nyc2",
                    bbox="[-74.01, 40.733, -74.0, 40.739]")
    assert locate_extract("nyc2", registry=reg2).how == "download" and len(server.posts) == n + 1


def test_truncated_overpass_xml_rejected(tmp_path):
    p = tmp_path / "t.osm"
    p.write_bytes(b"<?xml version='1.0'?>\n<osm version='0.6'>\n<node id='1' lat='0' lon='0'/>\n")
    with pytest.raises(InputError, match="truncated .osm XML"):
        data.check_extract_file(p)
    p.write_bytes(b"<?xml version='1.0'?>\n<osm>\n<remark> runtime error: Query timed out </remark>\n</osm>\n")
    with pytest.raises(InputError, match="Overpass server reported an error \\(runtime error: Query timed out\\)"):
        data.check_extract_file(p)


def test_cli_fetch(server, tmp_path, monkeypatch, capsys):
    reg = tmp_path / "cities.toml"
    reg.write_text(f'[cities.x]\nbbox = [0, 0, 1, 1]\nsource = {{ url = "{server.url}/ok/london.osm.pbf" }}\n')
    assert main(["cities", "fetch", "x", "--registry", str(reg), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["how"] == "download" and out["sha256"] == LONDON_SHA
    reg.write_text(f'[cities.x]\nbbox = [0, 0, 1, 1]\nsource = {{ url = "{server.url}/half/london.osm.pbf" }}\n')
    assert main(["cities", "fetch", "x", "--registry", str(reg), "--refresh"]) == 2
    assert "closed the connection" in capsys.readouterr().err
    assert Path(out["path"]).is_file()  # the earlier good copy is untouched


def test_failing_download_keeps_the_published_version(server, tmp_path, monkeypatch, capsys):
    """`bsdpipe build` for a registry city whose download fails: one clear error, exit 2, and
    the city's current version stays published and readable."""
    from warehouses import make_version

    from bsdpipe.analytics import run_sql
    from bsdpipe.store.warehouse import Warehouse

    wh = Warehouse(tmp_path / "wh")
    make_version(wh, city="tiny")
    reg = tmp_path / "cities.toml"
    reg.write_text("[cities.tiny]\nbbox = [-0.11416, 51.51073, -0.09317, 51.52326]\n"
                   f'source = {{ url = "{server.url}/half/london.osm.pbf" }}\n')
    monkeypatch.setenv("BSDPIPE_CITIES", str(reg))
    assert main(["build", "--city", "tiny", "--warehouse", str(wh.root)]) == 2
    assert "closed the connection after 399274 of 798549 bytes" in capsys.readouterr().err
    assert wh.current("tiny").name == "v0001"
    assert [v.name for v in wh.city("tiny").versions()] == ["v0001"]
    assert run_sql("route_counts", wh.current("tiny"), {"length": 1}).rows()[-1]["routes"] == 6
    assert cache_files(tmp_path) == []
