"""Find a city's OSM extract: explicit path > ``$BSDPIPE_DATA`` > ``../shared/data/osm`` >
cached download > download (extract URL, or an Overpass API query for the city's bbox).

Downloads go to ``$BSDPIPE_CACHE`` (default ``~/.cache/bsdpipe``) under ``osm/<city>/``. A
download is written to a hidden ``.part`` file, checked (byte count against Content-Length,
the expected sha256 if the registry gives one, and the file's own framing: a ``.osm.pbf`` is
walked blob by blob, ``.osm`` XML must end with ``</osm>`` and carry no Overpass error remark,
``.bz2`` must decompress to its end) and only then renamed into place, with a
``<file>.json`` record of its origin and sha256 beside it. A failed or interrupted download
leaves nothing that a later run would use.
"""

from __future__ import annotations

import bz2
import hashlib
import json
import logging
import math
import os
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from bsdpipe.core.credit import OSM_ATTRIBUTION
from bsdpipe.core.errors import InputError
from bsdpipe.core.progress import Progress
from bsdpipe.core.resources import repo_root
from bsdpipe.ingest.registry import CityEntry, Registry, load_registry
from bsdpipe.store.warehouse import check_city, now_iso, sha256_file

log = logging.getLogger(__name__)

USER_AGENT = "bsdpipe/0.1 (OSM extract fetch; +https://www.openstreetmap.org/copyright)"
OSM_SUFFIXES = (".osm.pbf", ".osm.bz2", ".osm", ".pbf")
_CHUNK = 1 << 16
_counter = 0




def shared_data_dir() -> Path:
    """``../shared/data/osm`` relative to the repository root."""
    return repo_root().parent / "shared" / "data" / "osm"


def cache_dir() -> Path:
    env = os.environ.get("BSDPIPE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "bsdpipe"


@dataclass(frozen=True)
class Extract:
    """A located OSM extract. ``how``: explicit, env, shared, cache or download."""

    path: Path
    how: str
    sha256: str
    bytes: int
    city: str | None = None
    bbox: tuple[float, float, float, float] | None = None
    origin: str = ""

    def __fspath__(self) -> str:
        return str(self.path)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["path"] = str(self.path)
        d["bbox"] = list(self.bbox) if self.bbox else None
        return d


def _looks_like_path(s: str) -> bool:
    return "/" in s or os.sep in s or s.endswith(OSM_SUFFIXES) or s.startswith(".")


def locate_extract(city_or_path: str | Path | None = None, *, osm: str | Path | None = None,
                   explicit: str | Path | None = None, registry: Registry | None = None,
                   download: bool = True, refresh: bool = False,
                   timeout_s: float = 120.0) -> Extract:
    """Locate (or fetch) the extract for a registry city, or check an explicit path.

    ``locate_extract("london")`` searches the registry's ``source.file`` in ``$BSDPIPE_DATA``,
    then ``../shared/data/osm``, then the download cache, then downloads (unless
    ``download=False``). ``locate_extract("x.osm.pbf")`` or ``osm=PATH`` (alias ``explicit``)
    uses that file; the city then need not be in the registry. ``refresh=True`` downloads again
    even when a cached copy exists (the old copy stays until the new one is complete and
    verified). The result is path-like (``Path(extract)``, ``open(extract)`` work).
    """
    if osm is not None and explicit is not None and Path(osm) != Path(explicit):
        raise InputError(f"two extract paths given ({osm} and {explicit}); pass one.")
    explicit = osm if osm is not None else explicit
    city: str | None = None
    if city_or_path is not None:
        s = str(city_or_path)
        if isinstance(city_or_path, Path) or _looks_like_path(s):
            if explicit is not None:
                raise InputError(f"two extract paths given ({s} and {explicit}); pass one.")
            explicit = s
        else:
            city = check_city(s)
    if explicit is not None:
        p = Path(explicit).expanduser()
        if not p.is_file():
            raise InputError(f"OSM extract {p}: no such file; pass an existing "
                             ".osm / .osm.pbf / .osm.bz2 path, or leave the path out to use "
                             "the registry city's extract (`bsdpipe cities list`).")
        entry = None
        if city is not None:
            reg = registry if registry is not None else _try_registry()
            entry = reg.cities.get(city) if reg is not None else None
        ex = _found(p, "explicit", entry, f"path {p}")
        return ex if entry is not None or city is None else Extract(**{**vars(ex), "city": city})
    if city is None:
        raise InputError("no city and no extract path given; pass a registry city name "
                         "(`bsdpipe cities list`) or `osm` FILE.")
    entry = (registry or load_registry()).get(city)

    local, searched = find_local(entry)
    if local is not None:
        how, p = local
        return _found(p, how, entry, f"file {p}")

    if not entry.source.downloadable:
        raise InputError(
            f"city {entry.name!r}: extract {entry.source.file!r} not found (searched "
            f"{', '.join(searched)}) and the registry gives no url or overpass source to download "
            "it from; set $BSDPIPE_DATA to the folder holding it, or pass `osm` FILE."
        )
    if not refresh:
        cached = cached_extract(entry)
        if cached is not None:
            return cached
    if not download:
        raise InputError(
            f"city {entry.name!r}: no local extract (searched {', '.join(searched) or 'nothing'}) "
            f"and no cached download in {city_cache_dir(entry.name)}; run "
            f"`bsdpipe cities fetch {entry.name}` (needs the network) or pass `osm` FILE."
        )
    return fetch(entry, timeout_s=timeout_s)


def find_local(entry: CityEntry) -> tuple[tuple[str, Path] | None, list[str]]:
    """The entry's ``source.file`` in $BSDPIPE_DATA, then ../shared/data/osm (no hashing):
    ((how, path) or None, the paths searched)."""
    searched: list[str] = []
    if not entry.source.file:
        return None, searched
    f = Path(entry.source.file).expanduser()
    if f.is_absolute():
        candidates = [("explicit", f)]
    else:
        candidates = []
        env = os.environ.get("BSDPIPE_DATA")
        if env:
            candidates.append(("env", Path(env) / f))
        candidates.append(("shared", shared_data_dir() / f))
    for how, p in candidates:
        if p.is_file():
            return (how, p), searched
        searched.append(str(p))
    return None, searched


def _try_registry() -> Registry | None:
    try:
        return load_registry()
    except (InputError, ValueError):
        return None


def _found(p: Path, how: str, entry: CityEntry | None, origin: str) -> Extract:
    p = p.resolve()
    return Extract(path=p, how=how, sha256=sha256_file(p), bytes=p.stat().st_size,
                   city=entry.name if entry else None, bbox=entry.bbox if entry else None,
                   origin=origin)


# -- cache -----------------------------------------------------------------------------------
def city_cache_dir(city: str) -> Path:
    return cache_dir() / "osm" / check_city(city)


def _record_path(p: Path) -> Path:
    return p.with_name(p.name + ".json")


def read_record(p: Path) -> tuple[Path, dict[str, Any]]:
    """(path, content) of a cached extract's download record (content ``{}`` if unreadable)."""
    rp = _record_path(Path(p))
    try:
        return rp, json.loads(rp.read_text())
    except (OSError, ValueError):
        return rp, {}


def write_record(p: Path, rec: dict[str, Any]) -> None:
    _write_record(p, rec)


def download_spec(entry: CityEntry) -> dict[str, Any]:
    """What would be downloaded for ``entry``: url + method + body + cache file stem."""
    if entry.source.url:
        name = urllib.parse.urlsplit(entry.source.url).path.rsplit("/", 1)[-1] or entry.name
        return {"kind": "url", "url": entry.source.url, "body": None, "stem": _strip_suffix(name),
                "sha256": entry.source.sha256}
    query = overpass_query(entry.bbox)
    qd = hashlib.sha256(query.encode()).hexdigest()[:10]
    return {"kind": "overpass", "url": entry.source.overpass, "body": query,
            "stem": f"{entry.name}-overpass-{qd}", "sha256": None}


def _strip_suffix(name: str) -> str:
    for suf in OSM_SUFFIXES:
        if name.endswith(suf):
            return name[: -len(suf)]
    return name


def cached_extract(entry: CityEntry) -> Extract | None:
    """The verified cached download for ``entry``'s current source spec, or None."""
    spec = download_spec(entry)
    d = city_cache_dir(entry.name)
    if not d.is_dir():
        return None
    for rec_path in sorted(d.glob(f"{spec['stem']}.*.json")):
        try:
            rec = json.loads(rec_path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        p = rec_path.with_name(rec_path.name[: -len(".json")])
        if rec.get("url") != spec["url"] or rec.get("body_sha256") != _body_sha(spec["body"]):
            continue
        if not p.is_file() or p.stat().st_size != rec.get("bytes"):
            continue
        sha = sha256_file(p)
        if sha != rec.get("sha256"):
            log.warning("cached extract %s does not match its recorded sha256; ignoring it", p)
            continue
        return Extract(path=p.resolve(), how="cache", sha256=sha, bytes=p.stat().st_size,
                       city=entry.name, bbox=entry.bbox, origin=f"{spec['kind']} {spec['url']}")
    return None


def _body_sha(body: str | None) -> str | None:
    return hashlib.sha256(body.encode()).hexdigest() if body is not None else None


# -- download --------------------------------------------------------------------------------
def overpass_query(bbox: tuple[float, float, float, float], margin_m: float = 150.0,
                   timeout_s: int = 300) -> str:
    """Overpass QL for the roads and buildings of ``bbox`` (+ a margin so that junctions and
    buildings just outside it, which the descriptors see, are included); whole ways, with
    their nodes and the members of building multipolygons."""
    w, s, e, n = bbox
    dlat = margin_m / 111_320.0
    dlon = margin_m / (111_320.0 * max(0.1, math.cos(math.radians((s + n) / 2))))
    box = f"{s - dlat:.6f},{w - dlon:.6f},{n + dlat:.6f},{e + dlon:.6f}"
    return (
        f"[out:xml][timeout:{timeout_s}];\n"
        "(\n"
        f"  way[\"highway\"]({box});\n"
        f"  way[\"building\"]({box});\n"
        f"  way[\"building:part\"]({box});\n"
        f"  relation[\"building\"]({box});\n"
        f"  relation[\"type\"=\"multipolygon\"][\"building\"]({box});\n"
        ");\n"
        "(._;>;);\n"
        "out body;\n"
    )


class NotModified(Exception):
    """The server answered 304 to a conditional request: the cached copy is current."""


def fetch(entry: CityEntry, timeout_s: float = 120.0,
          conditional: dict[str, str] | None = None) -> Extract:
    """Download ``entry``'s extract into the cache (verified, atomically) and return it.
    ``conditional``: request headers (If-None-Match / If-Modified-Since); a 304 answer raises
    :class:`NotModified` and leaves the cache as it is."""
    spec = download_spec(entry)
    d = city_cache_dir(entry.name)
    d.mkdir(parents=True, exist_ok=True)
    body = urllib.parse.urlencode({"data": spec["body"]}).encode() if spec["body"] else None
    log.info("downloading %s extract for %s from %s", spec["kind"], entry.name, spec["url"])
    if spec["kind"] == "overpass":  # the server may think for up to the query's [timeout:300]
        timeout_s = max(timeout_s, 330.0)
    got: dict[str, str] = {}
    path, sha, nbytes = download(spec["url"], d, spec["stem"], body=body,
                                 expected_sha256=spec["sha256"], timeout_s=timeout_s,
                                 what=f"city {entry.name!r} ({spec['kind']} download)",
                                 headers=conditional, response_headers=got)
    rec = {"url": spec["url"], "kind": spec["kind"], "body_sha256": _body_sha(spec["body"]),
           "query": spec["body"], "sha256": sha, "bytes": nbytes, "fetched": now_iso(),
           "checked": now_iso(), "etag": got.get("ETag"),
           "last_modified": got.get("Last-Modified"),
           "city": entry.name, "bbox": list(entry.bbox),
           "license": OSM_ATTRIBUTION}
    _write_record(_record_path(path), rec)
    return Extract(path=path.resolve(), how="download", sha256=sha, bytes=nbytes, city=entry.name,
                   bbox=entry.bbox, origin=f"{spec['kind']} {spec['url']}")


def _write_record(p: Path, rec: dict[str, Any]) -> None:
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(rec, indent=2, sort_keys=True))
    os.replace(tmp, p)


def download(url: str, folder: Path, stem: str, *, body: bytes | None = None,
             expected_sha256: str | None = None, timeout_s: float = 120.0,
             what: str = "download", headers: dict[str, str] | None = None,
             response_headers: dict[str, str] | None = None) -> tuple[Path, str, int]:
    """Download ``url`` (POST ``body`` if given) into ``folder/<stem><ext>``; the extension
    comes from the content (.osm.pbf / .osm / .osm.bz2). Returns (path, sha256, bytes).

    The data goes to a hidden ``.part`` file first; it is renamed into place only when the
    byte count, the expected sha256 and the format check pass. On any failure it is removed
    and an :class:`InputError` says what happened; an older cached file stays as it was.
    """
    global _counter
    _counter += 1
    tmp = folder / f".{stem}.part-{os.getpid()}-{_counter}"
    req = urllib.request.Request(url, data=body,
                                 headers={"User-Agent": USER_AGENT, **(headers or {})})
    h = hashlib.sha256()
    got = 0
    expected_len: int | None = None
    try:
        try:
            resp = urllib.request.urlopen(req, timeout=timeout_s)
        except urllib.error.HTTPError as e:
            if e.code == 304:
                raise NotModified(url) from None
            raise InputError(f"{what}: {url} answered HTTP {e.code} {e.reason}; nothing was "
                             "cached. Retry later (Overpass rate-limits with 429/504), fix the "
                             "registry's source, or pass `osm` FILE.") from None
        except (urllib.error.URLError, OSError) as e:
            reason = getattr(e, "reason", e)
            raise InputError(f"{what}: cannot reach {url} ({reason}); nothing was cached. This "
                             "machine may be offline: set $BSDPIPE_DATA to a folder holding the "
                             "extract, or pass `osm` FILE.") from None
        with resp:
            if response_headers is not None:
                response_headers.update({k: v for k in ("ETag", "Last-Modified")
                                         if (v := resp.headers.get(k))})
            cl = resp.headers.get("Content-Length")
            expected_len = int(cl) if cl and cl.isdigit() else None
            prog = Progress(expected_len // 1024 if expected_len else None,
                            f"download {stem} (KiB)")
            with open(tmp, "wb") as f:
                while True:
                    try:
                        block = resp.read(_CHUNK)
                    except (OSError, ValueError) as e:  # reset, timeout, IncompleteRead
                        raise InputError(
                            f"{what}: {url} failed after {got} bytes ({type(e).__name__}: {e}); "
                            "the partial file was removed and nothing was cached. Retry, or pass "
                            "`osm` FILE.") from None
                    if not block:
                        break
                    f.write(block)
                    h.update(block)
                    got += len(block)
                    prog.update(len(block) // 1024)
                f.flush()
                os.fsync(f.fileno())
            prog.close()
        if expected_len is not None and got != expected_len:
            raise InputError(
                f"{what}: {url} closed the connection after {got} of {expected_len} bytes; the "
                "partial file was removed and nothing was cached. Retry, or pass `osm` FILE.")
        if got == 0:
            raise InputError(f"{what}: {url} sent an empty body; nothing was cached.")
        sha = h.hexdigest()
        if expected_sha256 and sha != expected_sha256:
            raise InputError(
                f"{what}: {url} gave a file with sha256 {sha}, the registry expects "
                f"{expected_sha256}; nothing was cached. Update source.sha256 if the extract was "
                "legitimately replaced, otherwise retry.")
        ext = check_extract_file(tmp, what=f"{what}: {url}")
        final = folder / f"{stem}{ext}"
        os.replace(tmp, final)
        return final, sha, got
    finally:
        if tmp.exists():
            tmp.unlink()


# -- format checks ---------------------------------------------------------------------------
def sniff_format(head: bytes) -> str | None:
    """'.osm.pbf', '.osm.bz2', '.osm' from the first bytes of a file, or None."""
    if len(head) >= 16 and head[4] == 0x0A and b"OSMHeader" in head[:32]:
        return ".osm.pbf"
    if head.startswith(b"BZh"):
        return ".osm.bz2"
    s = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if s.startswith((b"<?xml", b"<osm")):
        return ".osm"
    return None


def check_extract_file(path: Path, what: str = "") -> str:
    """Check that ``path`` is a complete OSM extract; return its extension. Raises InputError."""
    what = what or str(path)
    with open(path, "rb") as f:
        head = f.read(64)
    fmt = sniff_format(head)
    if fmt is None:
        preview = head[:40].decode("utf-8", "replace").replace("\n", " ")
        raise InputError(f"{what}: the content is not an OSM extract (starts {preview!r}: an "
                         "HTML error page?); nothing was cached.")
    if fmt == ".osm.pbf":
        _check_pbf(path, what)
    elif fmt == ".osm.bz2":
        _check_bz2(path, what)
    else:
        _check_xml(path, what)
    return fmt


def _varint(b: bytes, i: int) -> tuple[int, int]:
    shift = result = 0
    while True:
        if i >= len(b):
            raise ValueError("truncated varint")
        c = b[i]
        i += 1
        result |= (c & 0x7F) << shift
        if not c & 0x80:
            return result, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _blob_datasize(header: bytes) -> int:
    """Field 3 (datasize) of an OSM PBF BlobHeader message."""
    i, datasize = 0, None
    while i < len(header):
        key, i = _varint(header, i)
        field_no, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(header, i)
            if field_no == 3:
                datasize = v
        elif wire == 2:
            n, i = _varint(header, i)
            i += n
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
    if datasize is None or i != len(header):
        raise ValueError("no datasize")
    return datasize


def _check_pbf(path: Path, what: str) -> None:
    size = path.stat().st_size
    pos = blobs = 0
    with open(path, "rb") as f:
        while pos < size:
            hl = f.read(4)
            if len(hl) < 4:
                raise InputError(f"{what}: truncated .osm.pbf (ends inside blob {blobs}'s length "
                                 "prefix); nothing was cached.")
            n = int.from_bytes(hl, "big")
            if n > 64 * 1024:
                raise InputError(f"{what}: corrupt .osm.pbf (blob header of {n} bytes at offset "
                                 f"{pos}); nothing was cached.")
            hdr = f.read(n)
            try:
                if len(hdr) < n:
                    raise ValueError("short header")
                datasize = _blob_datasize(hdr)
            except ValueError:
                raise InputError(f"{what}: truncated or corrupt .osm.pbf (blob {blobs} header at "
                                 f"offset {pos}); nothing was cached.") from None
            pos += 4 + n + datasize
            if pos > size:
                raise InputError(f"{what}: truncated .osm.pbf (blob {blobs} needs {pos} bytes, the "
                                 f"file has {size}); nothing was cached.")
            f.seek(pos)
            blobs += 1


def _check_bz2(path: Path, what: str) -> None:
    d = bz2.BZ2Decompressor()
    try:
        with open(path, "rb") as f:
            while block := f.read(_CHUNK):
                while block:
                    if d.eof:  # a multi-stream file: the next stream starts here
                        d = bz2.BZ2Decompressor()
                    d.decompress(block)
                    block = d.unused_data if d.eof else b""
    except (OSError, EOFError) as e:
        raise InputError(f"{what}: corrupt .osm.bz2 ({e}); nothing was cached.") from None
    if not d.eof:
        raise InputError(f"{what}: truncated .osm.bz2 (the compressed stream does not end); "
                         "nothing was cached.")


def _check_xml(path: Path, what: str) -> None:
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - 8192))
        tail = f.read()
    if b"<remark>" in tail and b"error" in tail.lower():
        i = tail.find(b"<remark>")
        msg = tail[i + 8: tail.find(b"</remark>", i)].decode("utf-8", "replace").strip()
        raise InputError(f"{what}: the Overpass server reported an error ({msg[:200]}); nothing "
                         "was cached. Retry later or use a smaller bbox.")
    if not tail.rstrip().endswith(b"</osm>"):
        raise InputError(f"{what}: truncated .osm XML (no closing </osm>); nothing was cached.")
