"""Warehouse layout, manifests, versions and atomic stage writes. All path logic lives here.

Layout (a warehouse is a folder; default ``warehouse/`` or ``$BSDPIPE_WAREHOUSE``)::

    <root>/<city>/current -> v0003          symlink, flipped atomically on publish
    <root>/<city>/v0003/manifest.json       inputs + sha256, config, CRS, counts, status
    <root>/<city>/v0003/map/ graph/ routes/ estimates/ panoramas/ models/ eval/
    <root>/<city>/.build-<digest>/          a version being built (resumable, never read)

A stage is written into ``<version>/.tmp-<stage>-<pid>-<n>/`` and renamed into place when
complete, so a reader never sees a half-written stage. A build is published by renaming
``.build-<digest>`` to ``vNNNN`` and then replacing the ``current`` symlink; a reader that
opened the old version keeps reading it (the last ``keep`` versions are kept).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store.lock import city_lock, may_clean, pid_alive

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
CURRENT = "current"
_SLUG = re.compile(r"^[a-z0-9][a-z0-9_-]{0,62}$")
_VERSION = re.compile(r"^v(\d{4,})$")
_counter = 0


def default_root() -> Path:
    return Path(os.environ.get("BSDPIPE_WAREHOUSE", "warehouse"))


def check_city(name: str) -> str:
    """A city name is a plain slug: it can never address a path outside the warehouse."""
    if not isinstance(name, str) or not _SLUG.match(name):
        raise InputError(
            f"city name {name!r} is not a plain slug: use lower-case letters, digits, '-' or '_' "
            "(e.g. 'london'), at most 63 characters, no '/' or '..'."
        )
    return name


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True, default=str)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class Version:
    """One complete (or in-progress) version of a city's warehouse."""

    def __init__(self, path: Path):
        self.path = Path(path).resolve()

    def __repr__(self) -> str:
        return f"Version({str(self.path)!r})"

    @property
    def name(self) -> str:
        return self.path.name

    # -- manifest -----------------------------------------------------------------------
    @property
    def manifest_path(self) -> Path:
        return self.path / MANIFEST

    def manifest(self) -> dict[str, Any]:
        from bsdpipe.store import integrity

        try:
            m = integrity.load_manifest(self.manifest_path)
        except FileNotFoundError:
            raise WarehouseError(
                f"{self.path}: no {MANIFEST}; this is not a warehouse version (or it is "
                "half-written). Rebuild it with `bsdpipe build`."
            ) from None
        if m.get("schema_version") != SCHEMA_VERSION:
            raise WarehouseError(
                f"{self.manifest_path}: schema_version {m.get('schema_version')!r}, this bsdpipe "
                f"reads {SCHEMA_VERSION}; rebuild the city with this version."
            )
        return m

    def update_manifest(self, **updates: Any) -> dict[str, Any]:
        """Merge top-level keys into the manifest (written atomically)."""
        m = self.manifest() if self.manifest_path.exists() else {"schema_version": SCHEMA_VERSION}
        for k, v in updates.items():
            if isinstance(v, dict) and isinstance(m.get(k), dict):
                m[k] = {**m[k], **v}
            else:
                m[k] = v
        m["updated"] = now_iso()
        from bsdpipe.store import integrity

        _write_json_atomic(self.manifest_path, integrity.seal(m))
        return m

    # -- stages -------------------------------------------------------------------------
    def stage_path(self, stage: str) -> Path:
        """``map``, ``graph``, ``routes``, ``estimates``, ``eval/<run>``, ``models/<name>``..."""
        parts = Path(stage).parts
        if not parts or any(p in ("", ".", "..") or p.startswith(".") for p in parts):
            raise InputError(f"stage name {stage!r} is not a plain relative name.")
        return self.path.joinpath(*parts)

    def has_stage(self, stage: str) -> bool:
        return self.stage_path(stage).is_dir()

    def stage_info(self, stage: str) -> dict[str, Any] | None:
        if not self.has_stage(stage):
            return None
        return (self.manifest().get("stages") or {}).get(stage)

    def require(self, *stages: str) -> None:
        missing = [s for s in stages if not self.has_stage(s)]
        if missing:
            hint = {"panoramas": "bsdpipe ingest-panoramas", "renders": "bsdpipe render",
                    "models": "bsdpipe train", "estimates": "bsdpipe classify"}
            cmds = sorted({next((c for k, c in hint.items() if s.startswith(k)), "bsdpipe build")
                           for s in missing})
            raise WarehouseError(
                f"{self.path}: stage(s) {missing} missing; run "
                f"{' and '.join(f'`{c}`' for c in cmds)} for this city first."
            )

    @contextlib.contextmanager
    def write_stage(self, stage: str, info: dict[str, Any] | None = None,
                    overwrite: bool = True) -> Iterator[Path]:
        """Yield a temporary folder; on success it replaces ``stage`` atomically.

        On an exception the temporary folder is removed and the old stage (if any) stays.
        ``info`` (mutable: the body may fill it) is recorded under ``manifest.stages[stage]``.
        """
        global _counter
        final = self.stage_path(stage)
        if final.exists() and not overwrite:
            raise WarehouseError(f"{final} exists; pass overwrite=True to replace it.")
        final.parent.mkdir(parents=True, exist_ok=True)
        _counter += 1
        tmp = final.parent / f".tmp-{final.name}-{os.getpid()}-{_counter}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        info = {} if info is None else info
        try:
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        old = None
        if final.exists():
            old = final.parent / f".old-{final.name}-{os.getpid()}-{_counter}"
            os.rename(final, old)
        os.rename(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        info.setdefault("written", now_iso())
        stages = dict(self.manifest().get("stages") or {}) if self.manifest_path.exists() else {}
        stages[stage] = info
        self.update_manifest(stages=stages)

    def clean_tmp(self) -> list[str]:
        """Remove leftovers of interrupted stage writes (``.tmp-*``, ``.old-*``) that are this
        process's own or whose writer (the pid in the name) is dead; returns what went."""
        removed = []
        for pat in (".tmp-*", ".old-*", ".*.tmp-*"):
            for p in self.path.rglob(pat):
                if not may_clean(p.name):
                    continue
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    with contextlib.suppress(OSError):
                        p.unlink()
                removed.append(str(p.relative_to(self.path)))
        return removed


class City:
    """A city's folder: its versions, the ``current`` pointer and builds in progress."""

    def __init__(self, root: str | Path, name: str):
        self.name = check_city(name)
        self.root = Path(root)
        self.path = self.root / self.name

    def versions(self) -> list[Version]:
        if not self.path.is_dir():
            return []
        vs = [p for p in self.path.iterdir() if p.is_dir() and _VERSION.match(p.name)]
        return [Version(p) for p in sorted(vs, key=lambda p: int(_VERSION.match(p.name)[1]))]

    def current(self) -> Version:
        """The published version (resolved once: the caller keeps reading it across rebuilds)."""
        link = self.path / CURRENT
        if not link.exists():
            if not self.path.exists():
                raise WarehouseError(
                    f"city {self.name!r} has no warehouse under {self.root}: build it with "
                    f"`bsdpipe build --city {self.name} --osm FILE` (or pass `warehouse` DIR)."
                )
            raise WarehouseError(
                f"{self.path}: no published version ('{CURRENT}' missing; a build may have been "
                f"interrupted). Rerun `bsdpipe build --city {self.name}` to complete it."
            )
        v = Version(link.resolve())
        v.manifest()  # validates
        return v

    def has_current(self) -> bool:
        return (self.path / CURRENT).exists()

    def build_dir(self, digest: str) -> Version:
        """The (resumable) build folder for inputs+config ``digest``; created if absent."""
        p = self.path / f".build-{digest}"
        p.mkdir(parents=True, exist_ok=True)
        v = Version(p)
        if not v.manifest_path.exists():
            v.update_manifest(schema_version=SCHEMA_VERSION, city=self.name, status="building",
                              created=now_iso(), build_digest=digest)
        with contextlib.suppress(WarehouseError):
            v.update_manifest(builder_pid=os.getpid())
        v.clean_tmp()
        return v

    def lock(self, what: str = "write", wait: bool = True):
        """The city's exclusive writer lock (:func:`bsdpipe.store.lock.city_lock`)."""
        return city_lock(self.path, what=what, wait=wait)

    def clean_stale_builds(self, keep_digest: str | None = None) -> list[str]:
        """Remove ``.build-*`` folders no live process is writing (their recorded builder pid
        is dead, or absent/unreadable). Called with the writer lock held."""
        removed = []
        if not self.path.is_dir():
            return removed
        for p in self.path.glob(".build-*"):
            if keep_digest is not None and p.name == f".build-{keep_digest}":
                continue
            pid = None
            try:
                pid = int(json.loads((p / MANIFEST).read_text()).get("builder_pid") or 0)
            except (OSError, ValueError, TypeError, AttributeError):
                pid = None
            if pid and pid != os.getpid() and pid_alive(pid):
                continue
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
            log.info("%s: removed stale build folder %s", self.name, p.name)
        return removed

    def find_published(self, digest: str) -> Version | None:
        for v in reversed(self.versions()):
            try:
                if v.manifest().get("build_digest") == digest:
                    return v
            except WarehouseError:
                continue
        return None

    def publish(self, build: Version, keep: int = 3, checksums: bool = True) -> Version:
        """Verify a finished build, record every file (size, rows, checksum) in its manifest,
        rename it to the next ``vNNNN`` and point ``current`` at it (holding the city lock)."""
        from bsdpipe.store import integrity

        if keep < 1:  # checked before anything is renamed: a failed publish publishes nothing
            raise InputError(f"keep must be >= 1, got {keep}.")
        with self.lock("publish"):
            if not build.path.is_dir():
                raise WarehouseError(f"{build.path}: the build folder is gone (published or "
                                     "removed by another writer); rerun the build.")
            m = build.manifest()
            problems = integrity.routes_problems(build.path, m)
            if problems:
                raise WarehouseError(
                    f"{build.path}: refusing to publish, the routes stage does not match its "
                    f"manifest entry: {problems[0]} ({len(problems)} problem(s)); rerun the "
                    "build with `force`.")
            build.clean_tmp()
            files = integrity.file_records(build.path, checksums=checksums)
            existing = self.versions()
            n = int(_VERSION.match(existing[-1].name)[1]) + 1 if existing else 1
            name = f"v{n:04d}"
            build.update_manifest(status="published", version=name, published=now_iso(),
                                  files=files, checksum=integrity.CHECKSUM if checksums else None)
            target = self.path / name
            os.rename(build.path, target)
            self.flip(name)
            self.prune(keep)
            self.clean_stale_builds()
        log.info("published %s/%s", self.name, name)
        return Version(target)

    def flip(self, name: str) -> None:
        """Point ``current`` at version ``name`` (an atomic symlink replace)."""
        tmp_link = self.path / f".{CURRENT}.tmp-{os.getpid()}"
        if tmp_link.is_symlink() or tmp_link.exists():
            tmp_link.unlink()
        os.symlink(name, tmp_link)
        os.replace(tmp_link, self.path / CURRENT)

    def prune(self, keep: int) -> list[str]:
        """Delete all but the newest ``keep`` versions (never the current one)."""
        if keep < 1:
            raise InputError(f"keep must be >= 1, got {keep}.")
        cur = (self.path / CURRENT).resolve() if (self.path / CURRENT).exists() else None
        removed = []
        for v in self.versions()[:-keep]:
            if cur is not None and v.path == cur:
                continue
            shutil.rmtree(v.path, ignore_errors=True)
            removed.append(v.name)
        return removed


class Warehouse:
    def __init__(self, root: str | Path | None = None):
        self.root = Path(root) if root is not None else default_root()

    def city(self, name: str) -> City:
        return City(self.root, name)

    def current(self, name: str) -> Version:
        return self.city(name).current()

    def cities(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if (p / CURRENT).exists())
