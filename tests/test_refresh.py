"""Freshness policy against a local HTTP server (threaded, in the test) whose file changes
between runs: unchanged -> build skipped, changed -> new version, server down -> the old
version stays current with a clear message."""

from __future__ import annotations

import datetime as dt
import http.server
import threading
from functools import partial

import pytest
from osm_maps import lonlat, t_junction_map

from bsdpipe.build import build_city, resolve_extract
from bsdpipe.core.config import preset
from bsdpipe.ingest.refresh import refresh_extract
from bsdpipe.ingest.registry import parse_max_age
from bsdpipe.store.warehouse import Warehouse


class _Handler(http.server.SimpleHTTPRequestHandler):
    """SimpleHTTPRequestHandler answers If-Modified-Since (304); ETag added on top."""

    hits: list[tuple[str, int]] = []

    def end_headers(self):
        p = self.translate_path(self.path)
        try:
            import os

            st = os.stat(p)
            self.send_header("ETag", f'"{st.st_size}-{st.st_mtime_ns}"')
        except OSError:
            pass
        super().end_headers()

    def send_head(self):
        import os

        p = self.translate_path(self.path)
        inm = self.headers.get("If-None-Match")
        if inm and os.path.isfile(p):
            st = os.stat(p)
            if inm == f'"{st.st_size}-{st.st_mtime_ns}"':
                _Handler.hits.append((self.path, 304))  # before answering: the client reads it
                self.send_response(304)
                self.end_headers()
                return None
        _Handler.hits.append((self.path, 200))
        return super().send_head()

    def log_message(self, *a):  # quiet
        pass


@pytest.fixture
def server(tmp_path):
    root = tmp_path / "srv"
    root.mkdir()
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), partial(_Handler, directory=str(root)))
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    yield root, httpd
    httpd.shutdown()
    httpd.server_close()


def _registry(tmp_path, url: str, max_age: str = "7d"):
    from bsdpipe.ingest.registry import load_registry

    w, s = lonlat(-400, -400)
    e, n = lonlat(400, 400)
    p = tmp_path / "cities.toml"
    p.write_text(f"""
[cities.srv]
bbox = [{w}, {s}, {e}, {n}]
max_age = "{max_age}"
source = {{ url = "{url}" }}
""")
    return p, load_registry(p)


def test_max_age_parsing():
    assert parse_max_age("7d") == 7 * 86400 and parse_max_age(90) == 90.0
    assert parse_max_age("1.5h") == 5400
    with pytest.raises(ValueError, match="max_age"):
        parse_max_age("soon")


def test_scheduled_rebuild_unchanged_changed_down(tmp_path, server, monkeypatch):
    root, httpd = server
    monkeypatch.setenv("BSDPIPE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("BSDPIPE_DATA", str(tmp_path / "nodata"))
    t_junction_map(root, name="city.osm")
    url = f"http://127.0.0.1:{httpd.server_port}/city.osm"
    reg_path, reg = _registry(tmp_path, url)
    monkeypatch.setenv("BSDPIPE_CITIES", str(reg_path))
    wh = tmp_path / "wh"
    cfg = preset("paper")

    def scheduled(refresh=False):
        osm = resolve_extract("srv", None, refresh=refresh)
        return build_city(wh, "srv", osm, cfg, keep=2)

    r1 = scheduled()
    assert r1["version"] == "v0001" and not r1["skipped"]
    # within max_age: the cached copy, no request at all
    n_hits = len(_Handler.hits)
    ex, st = refresh_extract("srv", registry=reg)
    assert st["action"] == "fresh" and len(_Handler.hits) == n_hits
    # past max_age (a clock 8 days on), unchanged upstream: a conditional request, 304, skipped
    later = dt.datetime.now(dt.UTC) + dt.timedelta(days=8)
    ex, st = refresh_extract("srv", registry=reg, now=later)
    assert st["action"] == "not-modified" and _Handler.hits[-1][1] == 304
    r2 = scheduled(refresh=True)
    assert r2["skipped"] and r2["version"] == "v0001"
    # upstream changed (another map): downloaded, a new version
    t_junction_map(root, extra_b_tags={"name": "New Street"}, name="city.osm")
    import os
    import time

    st_ = os.stat(root / "city.osm")
    os.utime(root / "city.osm", ns=(st_.st_atime_ns, st_.st_mtime_ns + 10**9))  # a newer mtime
    time.sleep(0.01)
    r3 = scheduled(refresh=True)
    assert not r3["skipped"] and r3["version"] == "v0002"
    assert _Handler.hits[-1][1] == 200
    # server down: the cached copy is kept, a clear message, current stays v0002
    httpd.shutdown()
    httpd.server_close()
    ex, st = refresh_extract("srv", registry=reg, refresh=True, timeout_s=2)
    assert st["action"] == "unreachable"
    assert "could not check for a newer extract" in st["message"] and "keeping the cached" in \
        st["message"]
    r4 = scheduled(refresh=True)
    assert r4["skipped"] and r4["version"] == "v0002"
    assert Warehouse(wh).current("srv").name == "v0002"
