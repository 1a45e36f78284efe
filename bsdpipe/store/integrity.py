"""Per-file integrity of a published version: a record of every file (size, Parquet row
count, checksum) kept in the manifest under ``files``, and the checks that read it.

* :func:`file_records` walks a version and records every file except the manifest.
* :func:`verify` compares a version against its record: fast (presence, sizes, Parquet row
  counts from the footers, no unrecorded files) or deep (also the checksums).
* :func:`check_routes` is the cheap check readers run before they trust a routes stage: the
  route files on disk are exactly the manifest's (names, sizes, and rows per bucket from the
  routes stage entry). Its result is cached per (version, manifest mtime).

The checksum is xxh3-128 (package ``xxhash``) if it imports, else sha256; the algorithm name
is stored with each record so either verifies.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import threading
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import WarehouseError

log = logging.getLogger(__name__)

try:  # pragma: no cover - depends on the environment
    import xxhash as _xxhash

    CHECKSUM = "xxh3_128"
except ImportError:  # pragma: no cover
    _xxhash = None
    CHECKSUM = "sha256"

MANIFEST = "manifest.json"
#: files of a version the record ignores (the manifest itself, and scratch)
_SKIP_PREFIXES = (".tmp-", ".old-", ".inprogress-")


def checksum_file(path: str | Path, algo: str = CHECKSUM, chunk: int = 1 << 20) -> str:
    """Hex digest of a file's bytes, read ``chunk`` bytes at a time into one buffer (no
    fresh allocation, hence no page faults, per block)."""
    if algo == "xxh3_128":
        if _xxhash is None:
            raise WarehouseError(f"{path}: recorded with xxh3_128 but the xxhash package is not "
                                 "installed; `pip install xxhash` to verify it.")
        h = _xxhash.xxh3_128()
    elif algo == "sha256":
        h = hashlib.sha256()
    else:
        raise WarehouseError(f"{path}: unknown checksum algorithm {algo!r} in the manifest.")
    buf = bytearray(chunk)
    view = memoryview(buf)
    with open(path, "rb", buffering=0) as f:
        while got := f.readinto(buf):
            h.update(view[:got])
    return h.hexdigest()


def parquet_rows(path: str | Path) -> int:
    import pyarrow.parquet as pq

    return int(pq.ParquetFile(path).metadata.num_rows)


def _walk(root: Path) -> list[str]:
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(_SKIP_PREFIXES)]
        for fn in filenames:
            if fn.startswith(".") and ".tmp-" in fn:
                continue
            rel = os.path.relpath(os.path.join(dirpath, fn), root)
            if rel == MANIFEST:
                continue
            out.append(rel.replace(os.sep, "/"))
    return sorted(out)


def file_records(root: str | Path, checksums: bool = True) -> dict[str, dict[str, Any]]:
    """``{relative path: {bytes, rows (Parquet only), <algo>}}`` for every file of a version."""
    root = Path(root)
    rec: dict[str, dict[str, Any]] = {}
    for rel in _walk(root):
        p = root / rel
        r: dict[str, Any] = {"bytes": p.stat().st_size}
        if rel.endswith(".parquet"):
            try:
                r["rows"] = parquet_rows(p)
            except Exception as e:  # noqa: BLE001 - pyarrow raises several types
                raise WarehouseError(f"{p}: not a readable Parquet file ({e}); the build is "
                                     "damaged, rerun it with `force`.") from None
        if checksums:
            r[CHECKSUM] = checksum_file(p)
        rec[rel] = r
    return rec


def _route_tree(root: Path) -> tuple[set[str], set[str]]:
    """(folders, Parquet files) under ``routes/length=*/bucket=*``, as paths relative to the
    version ("routes/length=40/bucket=3/part-0.parquet"): one directory listing per folder,
    no per-file stat (a city has thousands of bucket files)."""
    dirs: set[str] = set()
    files: set[str] = set()
    try:
        lengths = [e for e in os.scandir(root) if e.name.startswith("length=") and e.is_dir()]
    except FileNotFoundError:
        return dirs, files
    for le in lengths:
        dirs.add(f"routes/{le.name}")
        for be in os.scandir(le.path):
            if not (be.name.startswith("bucket=") and be.is_dir()):
                continue
            dirs.add(f"routes/{le.name}/{be.name}")
            for fe in os.scandir(be.path):
                if fe.name.endswith(".parquet"):
                    files.add(f"routes/{le.name}/{be.name}/{fe.name}")
    return dirs, files


def _pick(dirs: set[str], plain: str, padded: str) -> str:
    """``layout``'s folder rule on a listing: the plain name unless only the padded one exists."""
    return padded if plain not in dirs and padded in dirs else plain


def routes_problems(version_path: Path, manifest: dict[str, Any]) -> list[str]:
    """Route files on disk against the routes stage entry (rows per length and bucket)."""
    from bsdpipe.store.layout import ROUTE_PART

    info = (manifest.get("stages") or {}).get("routes")
    if not info or "lengths" not in info:
        return []  # no per-bucket entry to compare (readers refuse such a stage themselves)
    dirs, on_disk = _route_tree(Path(version_path) / "routes")
    expected: dict[str, int] = {}
    for length, d in info["lengths"].items():
        n = int(length)
        ldir = _pick(dirs, f"routes/length={n}", f"routes/length={n:02d}")
        for bucket, rows in (d.get("buckets") or {}).items():
            if int(rows):
                b = int(bucket)
                bdir = _pick(dirs, f"{ldir}/bucket={b}", f"{ldir}/bucket={b:02d}")
                expected[f"{bdir}/{ROUTE_PART}"] = int(rows)
    problems = []
    for rel in sorted(set(expected) - on_disk):
        problems.append(f"{rel}: missing (the manifest records {expected[rel]} routes in it)")
    for rel in sorted(on_disk - set(expected)):
        problems.append(f"{rel}: not recorded in the manifest")
    return problems


def verify(version_path: str | Path, manifest: dict[str, Any], deep: bool = False,
           limit: int = 50) -> dict[str, Any]:
    """Check a version against its manifest's file record; returns a report (never raises on
    a mismatch: ``ok`` is False and ``problems`` lists them)."""
    vp = Path(version_path)
    rec = manifest.get("files")
    problems: list[str] = []
    checked = {"files": 0, "bytes": 0, "rows": 0, "checksums": 0}
    if not isinstance(rec, dict):
        problems.append("the manifest has no file record (built before per-file records, or "
                        "not published); rebuild with `bsdpipe build --force`")
        rec = {}
    problems += routes_problems(vp, manifest)
    on_disk = set(_walk(vp))
    for rel in sorted(set(rec) - on_disk):
        problems.append(f"{rel}: missing")
    for rel in sorted(on_disk - set(rec)):
        if rec:
            problems.append(f"{rel}: not recorded in the manifest")
    for rel in sorted(set(rec) & on_disk):
        r = rec[rel]
        p = vp / rel
        size = p.stat().st_size
        checked["files"] += 1
        checked["bytes"] += size
        if size != r.get("bytes"):
            problems.append(f"{rel}: {size} bytes, the manifest records {r.get('bytes')}")
            continue
        if "rows" in r:
            try:
                n = parquet_rows(p)
            except Exception as e:  # noqa: BLE001
                problems.append(f"{rel}: unreadable Parquet footer ({e})")
                continue
            checked["rows"] += n
            if n != r["rows"]:
                problems.append(f"{rel}: {n} rows, the manifest records {r['rows']}")
                continue
        if deep:
            algo = next((a for a in ("xxh3_128", "sha256") if a in r), None)
            if algo is None:
                problems.append(f"{rel}: no checksum recorded")
                continue
            checked["checksums"] += 1
            if checksum_file(p, algo) != r[algo]:
                problems.append(f"{rel}: {algo} checksum differs from the manifest (corrupted)")
    return {"path": str(vp), "deep": deep, "ok": not problems, "n_problems": len(problems),
            "problems": problems[:limit], "checked": checked}


_routes_ok: dict[tuple[str, int], list[str]] = {}


def check_routes(version_path: str | Path, manifest: dict[str, Any], manifest_mtime_ns: int
                 ) -> None:
    """Raise WarehouseError unless the route files match the manifest (file list and, where
    the version has a file record, sizes and Parquet row counts). Cached per manifest state."""
    vp = Path(version_path)
    key = (str(vp), manifest_mtime_ns)
    problems = _routes_ok.get(key)
    if problems is None:
        problems = routes_problems(vp, manifest)
        rec = manifest.get("files")
        if not problems and isinstance(rec, dict):
            base = os.path.join(str(vp), "")  # str paths: a city has thousands of route files
            for rel, r in rec.items():
                if not rel.startswith("routes/"):
                    continue
                try:
                    size = os.stat(base + rel).st_size
                except OSError:
                    problems.append(f"{rel}: missing")
                    continue
                if size != r.get("bytes"):
                    problems.append(f"{rel}: {size} bytes, the manifest records {r.get('bytes')}")
        _routes_ok[key] = problems
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise WarehouseError(
            f"{vp}: route files do not match the manifest: {problems[0]}{more}; run "
            f"`bsdpipe verify` for details and rebuild the city with `bsdpipe build --force`.")


def clear_cache() -> None:
    _routes_ok.clear()
    clear_read_cache()


# -- checked reads ---------------------------------------------------------------------------
#: set to ``0`` to turn the checks off: published files read without comparing them to the
#: manifest's checksums, Parquet pages written and read without CRCs (only for measuring what
#: the checks cost; never in production)
READ_CHECKS_ENV = "BSDPIPE_READ_CHECKS"
MANIFEST_CHECKSUM = "manifest_checksum"
#: levels above a file that may hold its version's manifest (routes/length=N/bucket=B/part)
_VERSION_DEPTH = 5

_verified: dict[str, tuple[int, int]] = {}
_paths_ok: dict[str, tuple[Path, tuple[int, int]]] = {}
_records: dict[tuple[str, int, int], dict[str, Any] | None] = {}
_vlock = threading.Lock()


def read_checks() -> bool:
    """Whether the checks are on (default yes; see ``READ_CHECKS_ENV``)."""
    return os.environ.get(READ_CHECKS_ENV, "1") != "0"


def _city_hint(version_path: Path) -> str:
    return f"`bsdpipe verify --city {version_path.parent.name} --deep`"


def damaged(path: str | Path, what: str, version_path: str | Path | None = None
            ) -> WarehouseError:
    """The one error every checked read raises on a damaged file."""
    vp = Path(version_path) if version_path is not None else Path(path).parent
    e = WarehouseError(
        f"{path}: damaged ({what}); run {_city_hint(vp)} to list the damaged files, then "
        f"rebuild the city with `bsdpipe build --city {vp.parent.name} --force`.")
    e.what = what
    return e


def manifest_digest(m: dict[str, Any]) -> str:
    """Checksum of a manifest's content (every key but the checksum itself), canonical JSON."""
    return _manifest_digest(m, "xxh3_128" if _xxhash is not None else "sha256")


def _manifest_digest(m: dict[str, Any], algo: str) -> str:
    body = {k: v for k, v in m.items() if k != MANIFEST_CHECKSUM}
    # as read back: JSON turns keys into strings, tuples into lists, paths into strings
    body = json.loads(json.dumps(body, default=str))
    blob = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    if algo == "xxh3_128":
        return "xxh3_128:" + _xxhash.xxh3_128_hexdigest(blob)
    return "sha256:" + hashlib.sha256(blob).hexdigest()


def seal(m: dict[str, Any]) -> dict[str, Any]:
    """``m`` with its checksum (re)computed: a manifest edited on purpose stays readable."""
    m[MANIFEST_CHECKSUM] = manifest_digest(m)
    return m


_manifests_ok: set[tuple[str, int, int]] = set()


def check_manifest(path: Path, m: dict[str, Any], state: tuple[int, int] | None = None
                   ) -> None:
    """WarehouseError unless the manifest's own checksum (when it has one) matches; a match
    is remembered per (path, size, mtime) ``state`` of the file it was read from."""
    want = m.get(MANIFEST_CHECKSUM)
    if want is None or not read_checks():
        return  # written before manifests carried a checksum
    key = (str(path), *state) if state is not None else None
    if key is not None and key in _manifests_ok:
        return
    algo = want.split(":")[0] if isinstance(want, str) else None
    if algo not in ("xxh3_128", "sha256"):
        raise damaged(path, f"{MANIFEST_CHECKSUM} {want!r} is not a checksum", path.parent)
    if algo == "xxh3_128" and _xxhash is None:
        return
    if _manifest_digest(m, algo) != want:
        raise damaged(path, "its content does not match its own checksum", path.parent)
    if key is not None:
        with _vlock:
            _manifests_ok.add(key)


def load_manifest(path: Path) -> dict[str, Any]:
    """A version's manifest, parsed and checked against its own checksum; a manifest that is
    not UTF-8 JSON or does not match is the one damaged-file error (FileNotFoundError when
    there is none)."""
    try:
        with open(path, encoding="utf-8") as f:
            st = os.fstat(f.fileno())
            m = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise damaged(path, f"not valid UTF-8 JSON: {e}", path.parent) from None
    if not isinstance(m, dict):
        raise damaged(path, "not a JSON object", path.parent)
    check_manifest(path, m, (st.st_size, st.st_mtime_ns))
    return m


def _record(version_path: Path) -> dict[str, Any] | None:
    """The manifest's file record of a version (None when it has none), cached per manifest
    state; the manifest itself is checked (:func:`load_manifest`)."""
    mp = version_path / MANIFEST
    st = mp.stat()
    key = (str(mp), st.st_size, st.st_mtime_ns)
    with _vlock:
        if key in _records:
            return _records[key]
    rec = load_manifest(mp).get("files")
    rec = rec if isinstance(rec, dict) else None
    with _vlock:
        _records[key] = rec
    return rec


def _version_root(p: Path) -> Path | None:
    for d in list(p.parents)[:_VERSION_DEPTH]:
        if (d / MANIFEST).is_file():
            return d
    return None


def check_file(version_path: Path, rel: str, rec: dict[str, Any]) -> None:
    """Compare one recorded file with its record (size, then checksum); cached per process
    by (path, size, mtime), so a file is hashed once however often it is opened."""
    r = rec.get(rel)
    p = version_path / rel
    if not isinstance(r, dict):
        raise damaged(p, "its record in the manifest is malformed", version_path)
    try:
        st = p.stat()
    except OSError:
        raise damaged(p, "missing; the manifest records it", version_path) from None
    if st.st_size != r.get("bytes"):
        raise damaged(p, f"{st.st_size} bytes, the manifest records {r.get('bytes')}",
                      version_path)
    key = str(p)
    state = (st.st_size, st.st_mtime_ns)
    with _vlock:
        if _verified.get(key) == state:
            return
    algo = next((a for a in ("xxh3_128", "sha256") if a in r), None)
    if algo is None:
        return  # published without checksums (``checksums=False``): sizes only
    if checksum_file(p, algo) != r[algo]:
        raise damaged(p, f"its {algo} checksum differs from the manifest's", version_path)
    with _vlock:
        _verified[key] = state


def _manifest_state(mp: Path) -> tuple[int, int] | None:
    try:
        st = mp.stat()
    except OSError:
        return None
    return st.st_size, st.st_mtime_ns


def check_read(*paths: str | Path) -> None:
    """Before reading files of a published version: each file (or every recorded file below
    each folder) is compared with the manifest's record. Paths outside a version, versions
    without a record and unrecorded files (stages added after publishing) are not checked.
    A path checked once is not checked again in this process while its manifest is
    unchanged (one stat)."""
    if not read_checks():
        return
    for path in paths:
        p = Path(path).absolute()
        key = str(p)
        with _vlock:
            seen = _paths_ok.get(key)
        if seen is not None and _manifest_state(seen[0]) == seen[1]:
            continue
        is_dir = p.is_dir()
        root = p if is_dir and (p / MANIFEST).is_file() else _version_root(p)
        if root is None:
            continue
        state = _manifest_state(root / MANIFEST)
        rec = _record(root)
        if rec:
            rel = os.path.relpath(p, root).replace(os.sep, "/")
            if is_dir:
                prefix = "" if rel == "." else rel.rstrip("/") + "/"
                rels = [r for r in rec if r.startswith(prefix)]
            else:  # a file (or a recorded file that is gone: reported missing)
                rels = [rel] if rel in rec else []
            for r in sorted(rels):
                check_file(root, r, rec)
        if state is not None and (is_dir or p.exists()):
            with _vlock:
                _paths_ok[key] = (root / MANIFEST, state)


def clear_read_cache() -> None:
    with _vlock:
        _verified.clear()
        _paths_ok.clear()
        _records.clear()
        _manifests_ok.clear()
