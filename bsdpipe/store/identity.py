"""A city's recorded build identity: ``<city>/identity.json``.

The identity is what a build of the city is made from besides the extract's content: the
extract's path (or that it comes from the registry), the clip box and the config (preset and
the build-section keys that differ from it). It is written at every publish, atomically and
under the city's writer lock, so that a later build given none of these options rebuilds the
same thing. A city published before the file existed has its identity read back from the
current version's manifest (``inputs.osm.path``, ``bbox_arg``, ``config``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from bsdpipe.core.errors import WarehouseError

IDENTITY_FILE = "identity.json"
IDENTITY_SCHEMA = 1


def identity_path(city_path: str | Path) -> Path:
    return Path(city_path) / IDENTITY_FILE


def read_identity(city_path: str | Path) -> dict[str, Any] | None:
    """The recorded identity of the city folder, or None if none was recorded. An unreadable
    file is a WarehouseError naming it (a build never guesses past it)."""
    p = identity_path(city_path)
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise WarehouseError(f"{p}: unreadable build identity ({e}); delete it and rebuild "
                             "with `osm`/`bbox`/`preset` as wanted.") from None
    if not isinstance(data, dict) or data.get("schema") != IDENTITY_SCHEMA:
        raise WarehouseError(f"{p}: not a build identity of schema {IDENTITY_SCHEMA}; delete it "
                             "and rebuild with `osm`/`bbox`/`preset` as wanted.")
    data["recorded_in"] = str(p)
    return data


def identity_from_manifest(manifest: dict[str, Any], where: str) -> dict[str, Any] | None:
    """The identity a published version was built with (versions older than identity.json)."""
    osm = ((manifest.get("inputs") or {}).get("osm") or {}).get("path")
    if not osm or not isinstance(manifest.get("config"), dict):
        return None
    bbox = manifest.get("bbox_arg")
    return {"schema": IDENTITY_SCHEMA, "origin": "build", "osm": osm,
            "bbox": list(bbox) if bbox else None, "preset": None,
            "config": manifest["config"], "recorded_in": where}


def write_identity(city_path: str | Path, record: dict[str, Any]) -> Path:
    """Write the identity atomically (a scratch file renamed into place). The caller holds
    the city's writer lock."""
    p = identity_path(city_path)
    tmp = p.with_name(f".{p.name}.tmp-{os.getpid()}")
    data = {k: v for k, v in record.items() if k != "recorded_in"}
    data["schema"] = IDENTITY_SCHEMA
    try:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, p)
    finally:
        tmp.unlink(missing_ok=True)
    return p
