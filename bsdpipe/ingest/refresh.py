"""The freshness policy of a city's downloaded extract.

A registry city with a download source (``source.url`` / ``overpass``) and no local file:

- no cached copy: download it (``action = "downloaded"``);
- a cached copy checked less than ``max_age`` ago (registry key ``max_age``, e.g. ``"7d"``;
  absent: never stale) and no ``refresh``: use it (``"fresh"``);
- otherwise ask the server with a conditional request (``If-None-Match`` with the recorded
  ETag, ``If-Modified-Since`` with the recorded Last-Modified): 304 -> keep the copy
  (``"not-modified"``, the check time is recorded), 200 -> the new file replaces it
  (``"downloaded"``; its sha256 decides whether a build publishes a new version);
- the server unreachable or failing: keep the cached copy (``"unreachable"``, with a message
  that says so); with no cached copy that is an error.

A local file (explicit path, ``$BSDPIPE_DATA``, ``../shared/data/osm``) always wins
(``"local"``), as in :func:`bsdpipe.ingest.data.locate_extract`.
"""

from __future__ import annotations

import datetime as dt
import logging
from typing import Any

from bsdpipe.core.errors import InputError
from bsdpipe.ingest import data
from bsdpipe.ingest.registry import Registry, load_registry
from bsdpipe.store.warehouse import now_iso

log = logging.getLogger(__name__)


def _age_s(rec: dict[str, Any], now: dt.datetime) -> float | None:
    t = rec.get("checked") or rec.get("fetched")
    try:
        return (now - dt.datetime.fromisoformat(t)).total_seconds()
    except (TypeError, ValueError):
        return None


def refresh_extract(city: str, *, registry: Registry | None = None, refresh: bool = False,
                    timeout_s: float = 120.0, now: dt.datetime | None = None
                    ) -> tuple[data.Extract, dict[str, Any]]:
    """(extract, status) for registry ``city`` under its freshness policy (module docstring).
    ``status``: action, message, and the cached copy's age in seconds where known."""
    reg = registry if registry is not None else load_registry()
    entry = reg.get(city)
    local, _ = data.find_local(entry)
    if local is not None or not entry.source.downloadable:
        ex = data.locate_extract(city, registry=reg, download=False)
        return ex, {"action": "local", "message": f"local file {ex.path}"}
    now = now or dt.datetime.now(dt.UTC)
    cached = data.cached_extract(entry)
    if cached is None:
        ex = data.fetch(entry, timeout_s=timeout_s)
        return ex, {"action": "downloaded", "message": f"downloaded {ex.origin}"}
    rec_path, rec = data.read_record(cached.path)
    age = _age_s(rec, now)
    if not refresh and (entry.max_age_s is None or (age is not None and age < entry.max_age_s)):
        return cached, {"action": "fresh", "age_s": age,
                        "message": f"cached copy checked {age:.0f} s ago (max_age "
                                   f"{entry.max_age_s})" if age is not None else "cached copy"}
    headers = {}
    if rec.get("etag"):
        headers["If-None-Match"] = rec["etag"]
    if rec.get("last_modified"):
        headers["If-Modified-Since"] = rec["last_modified"]
    try:
        ex = data.fetch(entry, timeout_s=timeout_s, conditional=headers)
    except data.NotModified:
        rec["checked"] = now_iso()
        data.write_record(rec_path, rec)
        return cached, {"action": "not-modified", "age_s": age,
                        "message": f"{cached.origin}: not modified since {rec.get('fetched')}"}
    except InputError as e:
        msg = (f"city {city!r}: could not check for a newer extract ({e}); keeping the cached "
               f"copy {cached.path} (sha256 {cached.sha256[:12]}), so the current version "
               "stays as it is")
        log.warning("%s", msg)
        return cached, {"action": "unreachable", "age_s": age, "message": msg}
    changed = ex.sha256 != cached.sha256
    return ex, {"action": "downloaded", "changed": changed, "age_s": age,
                "message": f"downloaded {ex.origin} ({'new content' if changed else 'same content'})"}
