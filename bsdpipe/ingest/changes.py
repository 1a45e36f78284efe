"""OSM change files (``.osc`` / ``.osc.gz``) applied to an extract with pyosmium.

:func:`apply_changes` merges one or more change files into a base extract
(``osmium.MergeInputReader``, the objects sorted by type, id and version as in the base file)
and writes the result as a new ``.osm.pbf`` that keeps the base's header box (the map stage
clips to it) and records the replication state when one is given. The result is written to a
temporary name and renamed into place; a change file that cannot be read is one
:class:`InputError` and nothing is written.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import osmium
import osmium.io as oio

from bsdpipe.core.errors import InputError
from bsdpipe.store.warehouse import sha256_file

log = logging.getLogger(__name__)

CHANGE_SUFFIXES = (".osc", ".osc.gz", ".osc.bz2")
#: ids listed per object type in a change summary (the counts are complete)
LIST_IDS = 50


def check_change_path(path: str | Path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"OSM change file {p}: no such file; pass an existing .osc or .osc.gz "
                         "file (an osmChange document).")
    if not p.name.lower().endswith(CHANGE_SUFFIXES):
        raise InputError(f"OSM change file {p}: the name must end in .osc, .osc.gz or .osc.bz2 "
                         "(pyosmium picks the format from it); rename the file.")
    return p


def summarize(paths: Sequence[str | Path]) -> dict[str, Any]:
    """Objects in the change files: counts per type and action (``deleted`` or not) and the
    first ids of each type; raises ``InputError`` naming a file that cannot be parsed or holds
    no change at all."""
    out: dict[str, Any] = {"files": [], "nodes": 0, "ways": 0, "relations": 0, "deleted": 0,
                           "ids": {"nodes": [], "ways": [], "relations": []}}
    for path in paths:
        p = check_change_path(path)
        n = 0
        try:
            for obj in osmium.FileProcessor(str(p)):
                kind = ("nodes" if obj.is_node() else "ways" if obj.is_way() else
                        "relations" if obj.is_relation() else None)
                if kind is None:
                    continue
                n += 1
                out[kind] += 1
                out["deleted"] += int(obj.deleted)
                if len(out["ids"][kind]) < LIST_IDS:
                    out["ids"][kind].append(int(obj.id))
        except RuntimeError as e:
            raise InputError(f"OSM change file {p}: cannot be read as an osmChange document "
                             f"({e}); pass a valid .osc/.osc.gz file.") from None
        if n == 0:
            raise InputError(f"OSM change file {p}: holds no node, way or relation change; "
                             "pass an osmChange document with <create>/<modify>/<delete>.")
        out["files"].append({"path": str(p.resolve()), "sha256": sha256_file(p), "objects": n})
    return out


def merge_into(merge: osmium.MergeInputReader, base: str | Path, out: str | Path,
               headers: dict[str, str] | None = None) -> Path:
    """Apply the changes held by ``merge`` to ``base``, writing ``out`` (.osm.pbf) atomically;
    the base header's box is kept, ``headers`` are added."""
    base, out = Path(base), Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.osm.pbf")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        reader = oio.Reader(str(base))
        try:
            h = oio.Header()
            box = reader.header().box()
            if box.valid():
                h.add_box(box)
            h.set("generator", "bsdpipe (pyosmium)")
            for k, v in (headers or {}).items():
                h.set(k, str(v))
            writer = oio.Writer(oio.File(str(tmp)), h)
            try:
                merge.apply_to_reader(reader, writer, False)
            finally:
                writer.close()
        finally:
            reader.close()
        os.replace(tmp, out)
    except RuntimeError as e:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise InputError(f"applying OSM changes to {base}: {e}; check the extract and the "
                         "change files.") from None
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return out


def apply_changes(base: str | Path, changes: Sequence[str | Path], out_dir: str | Path,
                  headers: dict[str, str] | None = None) -> tuple[Path, dict[str, Any]]:
    """(new extract, change summary): ``changes`` applied to ``base``; the new file is named by
    its content (``<sha256[:16]>.osm.pbf`` under ``out_dir``)."""
    summary = summarize(changes)
    merge = osmium.MergeInputReader()
    for c in changes:
        merge.add_file(str(c))
    out_dir = Path(out_dir)
    staged = merge_into(merge, base, out_dir / f".staged-{os.getpid()}.osm.pbf", headers)
    sha = sha256_file(staged)
    final = out_dir / f"{sha[:16]}.osm.pbf"
    os.replace(staged, final)
    summary["base"] = str(Path(base).resolve())
    summary["extract"] = {"path": str(final), "sha256": sha}
    log.info("applied %d change object(s) (%d deleted) to %s -> %s", sum(
        f["objects"] for f in summary["files"]), summary["deleted"], base, final)
    return final, summary
