"""One build identity per city: which extract, which clip box, which config.

A city's identity comes from one place:

* a **registry city** (``bsdpipe/ingest/cities.toml`` or ``$BSDPIPE_CITIES``): its entry's
  bbox, preset + ``config`` overrides, and source (the extract is located / refreshed by the
  registry's rules). Changing it means editing the entry; ``--new-identity`` does not apply.
* any other city: the options recorded by its last published build (``<city>/identity.json``,
  or the current version's manifest for versions published before that file existed); the
  first build's options are the identity (``--osm`` needed, ``--bbox`` optional: none means
  the extract's own header box, the config the ``paper`` preset unless given).

Options given to a build are checked against the identity: an option that differs is one
:class:`IdentityError` naming each differing option, both values, and how to change the
identity on purpose (``new_identity=True`` for a recorded identity; an edit of the registry
entry for a registry city). Options left out take the identity's values, so a rerun without
``--bbox`` rebuilds the recorded clip box and ``bsdpipe build --city london`` builds what the
scheduled deployment builds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bsdpipe.core.config import PRESETS, Config, preset
from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store.identity import identity_from_manifest, read_identity
from bsdpipe.store.warehouse import City, sha256_file

#: the config sections a warehouse version depends on (the others tune readers only)
BUILD_SECTIONS = ("map", "graph", "descriptors", "routes")

Bbox = tuple[float, float, float, float]


class IdentityError(InputError):
    """A build's options differ from the city's identity (and the change was not asked for)."""


def build_sections(cfg: Config) -> dict[str, Any]:
    return {k: v for k, v in cfg.to_dict().items() if k in BUILD_SECTIONS}


def overrides_of(cfg: Config, preset_name: str) -> dict[str, dict[str, Any]]:
    """The build-section keys of ``cfg`` that differ from the preset (``Config.replace`` form)."""
    base, mine = build_sections(preset(preset_name)), build_sections(cfg)
    out: dict[str, dict[str, Any]] = {}
    for sect, values in mine.items():
        diff = {k: v for k, v in values.items() if base.get(sect, {}).get(k) != v}
        if diff:
            out[sect] = diff
    return out


def infer_preset(cfg: Config) -> str:
    """The preset ``cfg``'s build sections are closest to (fewest overriding keys)."""
    return min(PRESETS, key=lambda name: (sum(len(v) for v in overrides_of(cfg, name).values()),
                                          name != "paper"))


def config_diff(given: Config, want: Config) -> list[tuple[str, Any, Any]]:
    """(section.key, given value, identity value) for each differing build-section key."""
    a, b = build_sections(given), build_sections(want)
    out = []
    for sect in BUILD_SECTIONS:
        for k in sorted(set(a.get(sect, {})) | set(b.get(sect, {}))):
            x, y = a.get(sect, {}).get(k), b.get(sect, {}).get(k)
            if x != y:
                out.append((f"{sect}.{k}", x, y))
    return out


@dataclass(frozen=True)
class Identity:
    """What a city is built from. ``osm`` None: the registry city's extract (its source and
    freshness policy); ``bbox`` None: the extract's own header box. ``osm_path`` is the
    located extract once :meth:`located` was called."""

    city: str
    origin: str  # "registry" | "recorded" | "new"
    osm: Path | None
    bbox: Bbox | None
    preset: str
    overrides: dict[str, dict[str, Any]]
    cfg: Config
    where: str  # the registry table, the recorded file, or "the options of this build"
    osm_path: Path | None = field(default=None)

    def located(self, osm_path: str | Path) -> Identity:
        return Identity(self.city, self.origin, self.osm, self.bbox, self.preset, self.overrides,
                        self.cfg, self.where, Path(osm_path).resolve())

    def record(self, osm_path: str | Path | None = None) -> dict[str, Any]:
        """The JSON record written to ``<city>/identity.json`` at publish."""
        used = osm_path if osm_path is not None else self.osm_path
        return {
            "city": self.city,
            "origin": "registry" if self.origin == "registry" else "options",
            "registry": self.where if self.origin == "registry" else None,
            "osm": str(Path(used).resolve()) if used is not None else None,
            "osm_from": "registry" if self.origin == "registry" and self.osm is None else "path",
            "bbox": list(self.bbox) if self.bbox is not None else None,
            "preset": self.preset, "overrides": self.overrides,
            "config": build_sections(self.cfg),
        }

    def to_dict(self) -> dict[str, Any]:
        return {"city": self.city, "origin": self.origin, "where": self.where,
                "osm": str(self.osm_path or self.osm) if (self.osm_path or self.osm) else None,
                "bbox": list(self.bbox) if self.bbox is not None else None,
                "preset": self.preset, "overrides": self.overrides}


def record_for_build(city: str, osm_path: str | Path, cfg: Config, bbox: Any) -> dict[str, Any]:
    """The identity record of a build given its inputs directly (library callers)."""
    name = infer_preset(cfg)
    return Identity(city, "new", Path(osm_path), tuple(bbox) if bbox else None, name,
                    overrides_of(cfg, name), cfg, "the options of this build").record(osm_path)


def _fmt_bbox(b: Any) -> str:
    return "the extract's own header box (no --bbox)" if b is None else \
        ",".join(f"{float(x):g}" for x in b)


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    return a.is_file() and b.is_file() and a.stat().st_size == b.stat().st_size and \
        sha256_file(a) == sha256_file(b)


def _recorded(city: City) -> dict[str, Any] | None:
    rec = read_identity(city.path)
    if rec is not None or not city.has_current():
        return rec
    try:
        v = city.current()
        return identity_from_manifest(v.manifest(), f"{v.manifest_path} (no identity.json yet)")
    except WarehouseError:
        return None  # an unreadable current version: the build reports / --force rebuilds


def _from_record(city: str, rec: dict[str, Any]) -> Identity:
    name = rec.get("preset")
    if name in PRESETS and isinstance(rec.get("overrides"), dict):
        cfg = preset(name).replace(**rec["overrides"]) if rec["overrides"] else preset(name)
    else:  # read back from a manifest: the build sections as they were
        cfg = preset("paper").replace(**(rec.get("config") or {}))
        name = infer_preset(cfg)
    bbox = rec.get("bbox")
    return Identity(city, "recorded", Path(rec["osm"]) if rec.get("osm") else None,
                    tuple(float(x) for x in bbox) if bbox else None, name, overrides_of(cfg, name),
                    cfg, rec.get("recorded_in", "identity.json"))


def _registry_extract(entry: Any) -> Path | None:
    from bsdpipe.ingest import data

    local, _ = data.find_local(entry)
    if local is not None:
        return Path(local[1])
    cached = data.cached_extract(entry)
    return Path(cached.path) if cached is not None else None


def resolve(city: City, osm: str | Path | None = None, bbox: Bbox | None = None,
            cfg: Config | None = None, preset_name: str | None = None,
            new_identity: bool = False, registry: Any = None) -> Identity:
    """The identity to build ``city`` with, given the options of this build (None: not
    given). Raises :class:`IdentityError` when a given option differs from the identity
    (module docstring). Nothing is downloaded: the extract is located afterwards."""
    from bsdpipe.ingest.registry import load_registry

    if preset_name is not None and preset_name not in PRESETS:
        raise InputError(f"`preset` {preset_name!r}: unknown config preset; choose from "
                         f"{sorted(PRESETS)}.")
    given_cfg = cfg if cfg is not None else (preset(preset_name) if preset_name else None)
    osm_p = Path(osm).expanduser() if osm is not None else None
    if osm_p is not None and not osm_p.is_file():
        raise InputError(f"`osm` {osm_p}: no such file; pass an existing .osm / .osm.pbf / "
                         ".osm.bz2 path, or leave `osm` out to use the city's recorded or "
                         "registry extract.")
    bbox = tuple(float(x) for x in bbox) if bbox is not None else None
    reg = registry if registry is not None else load_registry()
    entry = reg.cities.get(city.name)

    if entry is not None:
        where = f"[cities.{entry.name}] of {reg.path}"
        want = Identity(city.name, "registry", None, tuple(entry.bbox), entry.preset,
                        overrides_of(entry.config(), entry.preset), entry.config(), where)
        conflicts = _conflicts(want, osm_p, bbox, given_cfg, preset_name, "registry",
                               registry_file=_registry_extract(entry) if osm_p else None)
        if conflicts:
            raise IdentityError(
                f"city {city.name!r}: {'; '.join(conflicts)}"
                f" -- its identity is the registry entry {where}. Leave "
                f"{'these options' if len(conflicts) > 1 else 'this option'} out to build the "
                f"registry's identity, or edit {where} (the scheduled rebuild reads it too) "
                "or build under another city name; `new_identity` does not apply to a "
                "registry city.")
        return want if osm_p is None else Identity(
            want.city, want.origin, osm_p, want.bbox, want.preset, want.overrides, want.cfg,
            want.where)

    rec = _recorded(city)
    if rec is None or new_identity:
        base = _from_record(city.name, rec) if rec is not None else None
        c = given_cfg if given_cfg is not None else (base.cfg if base else preset("paper"))
        name = preset_name or (base.preset if base is not None and given_cfg is None
                               else infer_preset(c))
        return Identity(city.name, "new", osm_p if osm_p is not None else
                        (base.osm if base is not None else None),
                        bbox if bbox is not None else (base.bbox if base is not None else None),
                        name, overrides_of(c, name), c, "the options of this build")
    want = _from_record(city.name, rec)
    conflicts = _conflicts(want, osm_p, bbox, given_cfg, preset_name, "recorded",
                           registry_file=None)
    if conflicts:
        raise IdentityError(
            f"city {city.name!r}: {'; '.join(conflicts)} -- the identity recorded in "
            f"{want.where}. Rerun without {'these options' if len(conflicts) > 1 else 'it'} "
            "to rebuild the recorded identity, or add `new_identity` to build (and record) "
            "the new one.")
    if given_cfg is not None:  # same build sections; keep the given reader sections
        want = Identity(want.city, want.origin, want.osm, want.bbox, want.preset,
                        want.overrides, given_cfg, want.where)
    return want


def _conflicts(want: Identity, osm: Path | None, bbox: Bbox | None, cfg: Config | None,
               preset_name: str | None, label: str, registry_file: Path | None) -> list[str]:
    """One ``--option GIVEN (LABEL VALUE)`` text per given option that differs."""
    out = []
    if osm is not None:
        ref = registry_file if want.origin == "registry" else want.osm
        if ref is None and want.origin == "registry":
            out.append(f"`osm` {osm} (registry: its extract, not downloaded yet; run "
                       f"`bsdpipe cities fetch {want.city}` to compare, or leave --osm out)")
        elif ref is not None and not _same_file(osm, ref):
            out.append(f"`osm` {osm} ({label} {ref})")
    if bbox is not None and bbox != want.bbox:
        out.append(f"`bbox` {_fmt_bbox(bbox)} ({label} {_fmt_bbox(want.bbox)})")
    if cfg is not None:
        if preset_name is not None and preset_name != want.preset:
            out.append(f"`preset` {preset_name} ({label} {want.preset})")
        else:
            diff = config_diff(cfg, want.cfg)
            if diff:
                out.append("config " + ", ".join(f"{k} {x!r} ({label} {y!r})"
                                                 for k, x, y in diff[:6])
                           + (f" and {len(diff) - 6} more" if len(diff) > 6 else ""))
    return out
