"""Artifacts of a city kept outside its versions: models, estimates, panorama sets and
evaluation runs and tables derived from a version (``derived``: e.g. the BSD field), in
``<city>/artifacts/<kind>/<name>/`` (names in :mod:`bsdpipe.store.layout`).

A rebuild publishes a new version and pruning (``keep``) deletes old ones; artifacts stay.
Each artifact folder holds ``artifact.json``: its kind and name, the city, the version it was
made on (name, build digest, graph digest), the inputs it was made from and free-form info.
A reader compares that origin with the city's current version (:func:`staleness`): an
artifact made on an older version is still read, with a warning (node ids refer to the
graph of its version; when the graph digest differs they may not match the current graph).

Writes are atomic: the artifact is written into a hidden ``.tmp-<name>-<pid>-<n>`` sibling and
renamed into place; a replaced artifact is renamed aside first and removed after.

Older builds kept these inside the version (``<version>/models/<name>``,
``<version>/estimates/<name>.parquet``, ``<version>/panoramas[-<set>]``,
``<version>/eval/<run>``); :func:`resolve` still finds them there.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import InputError
from bsdpipe.store import layout
from bsdpipe.store.warehouse import City, Version, now_iso

log = logging.getLogger(__name__)

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._=+-]{0,127}$")
_counter = 0
WHAT = {"models": "model", "estimates": "estimates table", "panoramas": "panorama set",
        "eval": "evaluation run", "derived": "derived table"}


def check_name(kind: str, name: str) -> str:
    if kind not in layout.ARTIFACT_KINDS:
        raise InputError(f"artifact kind {kind!r}: known kinds {list(layout.ARTIFACT_KINDS)}.")
    if not isinstance(name, str) or not _NAME.match(name) or ".." in name:
        raise InputError(f"{kind} name {name!r}: use letters, digits and . _ = + - (at most "
                         "128 characters, no '/' and no leading dot).")
    return name


def city_of(version: Version) -> City:
    """The city a published version (``<root>/<city>/vNNNN``) belongs to."""
    p = Path(version.path)
    return City(p.parent.parent, p.parent.name)


def origin(version: Version) -> dict[str, Any]:
    """What identifies the version an artifact is made on."""
    m = version.manifest()
    routes = (m.get("stages") or {}).get("routes") or {}
    return {"version": version.name, "build_digest": m.get("build_digest"),
            "graph_digest": routes.get("graph_digest")}


def staleness(meta: dict[str, Any] | None, current: Version, what: str) -> dict[str, Any] | None:
    """``None`` when the artifact was made on ``current``; else a record with a warning line."""
    if not meta:
        return None
    made = meta.get("origin") or {}
    now = origin(current)
    if not made.get("version") or made.get("version") == now["version"]:
        return None
    same_graph = (made.get("graph_digest") is not None
                  and made.get("graph_digest") == now["graph_digest"])
    note = ("its graph is the same as the current one" if same_graph else
            "the graph changed since: node ids may not match the current graph; remake it")
    return {"artifact": what, "made_on": made.get("version"),
            "made_on_build": made.get("build_digest"), "current": now["version"],
            "current_build": now["build_digest"], "same_graph": same_graph,
            "warning": f"{what} was made on {made.get('version')} (build "
                       f"{made.get('build_digest')}), the current version is {now['version']} "
                       f"(build {now['build_digest']}); {note}."}


class Artifacts:
    """The artifact areas of one city."""

    def __init__(self, city: City):
        self.city = city

    @classmethod
    def of(cls, version: Version) -> Artifacts:
        return cls(city_of(version))

    def path(self, kind: str, name: str) -> Path:
        return layout.artifact_dir(self.city.path, kind, check_name(kind, name))

    def exists(self, kind: str, name: str) -> bool:
        return (self.path(kind, name) / layout.ARTIFACT_META).is_file()

    def meta(self, kind: str, name: str) -> dict[str, Any] | None:
        p = self.path(kind, name) / layout.ARTIFACT_META
        try:
            return json.loads(p.read_text())
        except (OSError, ValueError):
            return None

    def names(self, kind: str) -> list[str]:
        root = self.city.path / layout.ARTIFACTS_DIR / kind
        if not root.is_dir():
            return []
        return sorted(p.name for p in root.iterdir()
                      if not p.name.startswith(".") and (p / layout.ARTIFACT_META).is_file())

    def list(self, kind: str) -> list[dict[str, Any]]:
        out = []
        for n in self.names(kind):
            m = self.meta(kind, n) or {}
            out.append({**m, "name": n, "path": str(self.path(kind, n))})
        return out

    @contextlib.contextmanager
    def write(self, kind: str, name: str, version: Version | None,
              inputs: dict[str, Any] | None = None,
              info: dict[str, Any] | None = None) -> Iterator[Path]:
        """Yield a temporary folder; on success it becomes ``artifacts/<kind>/<name>/`` (with
        its ``artifact.json``). ``info`` (mutable: the body may fill it) is recorded in it."""
        global _counter
        final = self.path(kind, name)
        final.parent.mkdir(parents=True, exist_ok=True)
        _counter += 1
        tmp = layout.artifact_tmp(final, _counter)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        info = {} if info is None else info
        try:
            yield tmp
            meta = {"kind": kind, "name": name, "city": self.city.name, "created": now_iso(),
                    "origin": origin(version) if version is not None else None,
                    "inputs": inputs or {}, "info": info}
            scratch = layout.scratch_file(tmp / layout.ARTIFACT_META)
            scratch.write_text(json.dumps(meta, indent=2, sort_keys=True, default=str))
            os.replace(scratch, tmp / layout.ARTIFACT_META)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        old = None
        if final.exists():
            old = final.with_name(f".old-{final.name}-{os.getpid()}-{_counter}")
            os.rename(final, old)
        os.rename(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        log.info("%s: wrote %s/%s", self.city.name, kind, name)


def resolve(version: Version, kind: str, name: str) -> tuple[Path | None, dict[str, Any] | None]:
    """(folder or file, artifact meta) of ``<kind>/<name>`` for the city of ``version``: the
    artifact area first, then the version's own folder (older builds); (None, None) if neither.
    For estimates the path is the table file."""
    arts = Artifacts.of(version)
    if arts.exists(kind, name):
        p = arts.path(kind, name)
        return (p / layout.ESTIMATES_FILE if kind == "estimates" else p), arts.meta(kind, name)
    legacy = layout.legacy_artifact(version.path, kind, check_name(kind, name))
    if legacy.exists():
        return legacy, {"kind": kind, "name": name, "legacy": True,
                        "origin": {"version": version.name}}
    return None, None


def available(version: Version, kind: str) -> list[str]:
    """Names of ``kind`` in the area plus those still inside ``version`` (older builds)."""
    names = set(Artifacts.of(version).names(kind))
    if kind == "estimates":
        d = version.path / "estimates"
        names |= {p.stem for p in d.glob("*.parquet")} if d.is_dir() else set()
    elif kind == "panoramas":
        names |= {"default" if p.name == "panoramas" else p.name[len("panoramas-"):]
                  for p in version.path.glob("panoramas*") if p.is_dir()}
    else:
        d = version.path / kind
        names |= {p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith(".")} \
            if d.is_dir() else set()
    return sorted(names)


def warn_stale(version: Version, kind: str, name: str, meta: dict[str, Any] | None
               ) -> dict[str, Any] | None:
    """:func:`staleness` against the city's current version, logged as a warning."""
    try:
        current = city_of(version).current()
    except Exception:  # noqa: BLE001 - no current version: nothing to compare with
        return None
    s = staleness(meta, current, f"{WHAT.get(kind, kind)} {name!r}")
    if s is not None:
        log.warning("%s", s["warning"])
    return s
