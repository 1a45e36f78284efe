"""Incremental city builds: OSM changes (a change file, a newer extract, or a replication
server) applied to a published version, searching again only the start nodes whose routes a
change can reach.

:func:`update_city` takes the city's current version as the base:

1. the new extract: the base's extract with ``.osc`` files applied
   (:mod:`bsdpipe.ingest.changes`), or the diffs a replication server has after the base's
   sequence (:mod:`bsdpipe.ingest.replication`), or a newer extract given as is; derived
   extracts are kept under ``<city>/extracts/`` (named by content);
2. the usual build folder for that extract (:func:`bsdpipe.build.plan_build`: same digest as a
   full build of it, so an unchanged result is skipped), map and graph + BSDs built whole;
3. the routes stage by :func:`bsdpipe.stages.incremental.build_routes` (the pass builder;
   only start nodes within M - 1 steps of a changed node are searched again, the other rows
   come from the base), or as ``routes`` names (``full``: every start node searched);
4. the change set (OSM objects, changed nodes and locations, affected start nodes, routes
   enumerated / reused, seconds per step, the replication state) in the manifest's
   ``change_set``, and the usual atomic publish.

``verify_full`` also builds the same extract whole in a temporary warehouse and records both
content hashes and wall times (the equality is also checked by the tests).
"""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bsdpipe.build import (
    drop_empty_build,
    plan_build,
    record_timing,
    resolve_identity,
    start,
    step_graph,
    step_map,
    step_publish,
    summary,
)
from bsdpipe.core.errors import BsdpipeError, InputError, WarehouseError
from bsdpipe.store import layout
from bsdpipe.store.warehouse import Version, Warehouse, sha256_file

log = logging.getLogger(__name__)

#: how :func:`update_city` may build the routes stage of an incremental build
BUILDERS = ("reuse", "full")


def routes_builder(name: str) -> Any:
    """The routes-stage function of builder ``name`` (one of :data:`BUILDERS`): ``reuse``
    :func:`bsdpipe.stages.incremental.build_routes`, ``full``
    :func:`bsdpipe.stages.incremental.build_routes_full`."""
    from bsdpipe.stages import incremental

    return {"reuse": incremental.build_routes, "full": incremental.build_routes_full}[name]


def base_extract(base: Version) -> Path:
    """The extract the base version was built from (checked against its recorded sha256)."""
    rec = (base.manifest().get("inputs") or {}).get("osm") or {}
    p = Path(rec.get("path") or "")
    if not rec.get("path") or not p.is_file():
        raise InputError(f"{base.path}: its extract {rec.get('path')!r} is gone, so changes "
                         "cannot be applied to it; pass the extract with `osm_base` FILE or "
                         "run a full build.")
    if rec.get("sha256") and sha256_file(p) != rec["sha256"]:
        raise InputError(f"{p}: changed since {base.name} was built from it (sha256 differs); "
                         "changes apply to the extract a version was built from: pass "
                         "`osm_base` FILE or run a full build.")
    return p


def replication_state(base: Version, extract: Path) -> dict[str, Any] | None:
    """Where the base extract is in a replication stream: recorded by the base's build, else
    in the extract's header."""
    from bsdpipe.ingest.replication import header_state

    rec = ((base.manifest().get("change_set") or {}).get("replication") or None)
    if rec and rec.get("sequence") is not None:
        return {"server": rec.get("server"), "sequence": int(rec["sequence"])}
    return header_state(extract)


def update_city(warehouse: str | Path | Warehouse, city: str, *,
                osc: Sequence[str | Path] | None = None, osm: str | Path | None = None,
                server: str | None = None, sequence: int | None = None,
                first_sequence: int | None = None,
                osm_base: str | Path | None = None, workers: int = 1, keep: int = 3,
                wait: bool = True, checksums: bool = True, verify_full: bool = False,
                max_kb: int = 100 * 1024, routes: str = "reuse") -> dict[str, Any]:
    """Apply OSM changes to ``city``'s current version (module docstring). Exactly one of
    ``osc`` (change files), ``osm`` (a newer extract) or ``server`` (replication URL).
    Replication starts after ``sequence``, else after the sequence the version (or its
    extract's header) records, else after ``first_sequence`` (a scheduled job's fallback for
    the first update). ``routes``: how the routes stage is built (:data:`BUILDERS`):
    ``reuse`` (the pass builder, base rows for the start nodes no change reaches) or ``full``
    (the pass builder over every start node)."""
    given = [x for x in (osc, osm, server) if x]
    if len(given) != 1:
        raise InputError("give exactly one of `osc` FILE(s), `osm` NEWER_EXTRACT or `server` "
                         "URL: the changes to apply.")
    if routes not in BUILDERS:
        raise InputError(f"routes builder {routes!r}: not one of {', '.join(BUILDERS)}; pass "
                         "one of those.")
    if keep < 1:
        raise InputError(f"`keep` {keep}: keep at least 1 published version.")
    wh = warehouse if isinstance(warehouse, Warehouse) else Warehouse(warehouse)
    c = wh.city(city)
    with c.lock("build", wait=wait):
        c.prune(keep)  # versions beyond keep left by a kill between publishing and pruning
        if not c.has_current():
            raise WarehouseError(f"city {city!r} has no published version under {wh.root}: an "
                                 f"incremental build starts from one; run `bsdpipe build "
                                 f"--city {city}` first.")
        base = c.current()
        ident = resolve_identity(wh, city, locate=False)
        t0 = time.perf_counter()
        change: dict[str, Any] = {"base_version": base.name}
        if osm:
            new_pbf = Path(osm)
            if not new_pbf.is_file():
                raise InputError(f"OSM extract {new_pbf}: no such file; pass an existing "
                                 ".osm.pbf.")
            change["source"] = {"extract": str(new_pbf.resolve())}
        else:
            from bsdpipe.ingest.changes import apply_changes
            from bsdpipe.ingest.replication import fetch_update

            src = Path(osm_base) if osm_base else base_extract(base)
            out_dir = layout.extracts_dir(c.path)
            if osc:
                new_pbf, change["source"] = apply_changes(src, list(osc), out_dir)
            else:
                state = replication_state(base, src)
                seq = sequence if sequence is not None else (state or {}).get("sequence")
                if seq is None:
                    seq = first_sequence
                if seq is None:
                    raise InputError(f"{src}: no replication sequence recorded (no earlier "
                                     "update and none in the extract's header); pass "
                                     "`sequence` N, the server's sequence the extract is at.")
                got = fetch_update(server, int(seq), src, out_dir, max_kb=max_kb)
                if got is None:
                    out = summary(base, skipped=True)
                    out["change_set"] = {"base_version": base.name, "replication": {
                        "server": server, "sequence": int(seq), "up_to_date": True}}
                    return out
                new_pbf, change["replication"] = got
        change["apply_seconds"] = round(time.perf_counter() - t0, 3)
        return _build(wh, city, base, Path(new_pbf), ident, change, workers, keep, checksums,
                      verify_full, t0, routes)


def _build(wh: Warehouse, city: str, base: Version, new_pbf: Path, ident: Any,
           change: dict[str, Any], workers: int, keep: int, checksums: bool, verify_full: bool,
           t0: float, routes: str = "reuse") -> dict[str, Any]:
    from bsdpipe.stages import incremental

    plan = plan_build(wh, city, new_pbf, ident.cfg, ident.bbox, identity=ident.record(new_pbf))
    if plan.skip:
        log.info("%s: %s already holds this extract; nothing to rebuild", city, plan.published.name)
        out = summary(plan.published, skipped=True)
        out["change_set"] = change
        return out
    plan.city.clean_stale_builds(keep_digest=plan.digest)
    try:
        start(plan)
        step_map(plan)
    except BsdpipeError:
        drop_empty_build(plan, city_existed=True)
        raise
    step_graph(plan)
    why = incremental.compatible(base, plan.cfg)
    if why is not None:
        raise WarehouseError(f"{base.path}: its routes cannot be reused ({why}); run a full "
                             f"`bsdpipe build --city {city} --osm {new_pbf} --force`.")
    if not plan.version.has_stage("routes"):
        t = time.perf_counter()
        change.update(routes_builder(routes)(plan.version, plan.cfg, base, workers=workers))
        record_timing(plan, "routes", time.perf_counter() - t)
    record_timing(plan, "total", time.perf_counter() - t0)
    change["wall_seconds"] = round(time.perf_counter() - t0, 3)
    plan.version.update_manifest(change_set=change)
    v = step_publish(plan, keep, checksums=checksums)
    out = summary(v, skipped=False)
    out["change_set"] = change
    if verify_full:
        out["verify"] = verify_against_full(v, new_pbf, ident, workers)
        v.update_manifest(change_set={**change, "verify": out["verify"]})
    return out


def verify_against_full(v: Version, new_pbf: Path, ident: Any, workers: int) -> dict[str, Any]:
    """Build ``new_pbf`` whole in a temporary warehouse; both content hashes, wall times and
    whether every route file is byte-identical."""
    from bsdpipe.build import build_city
    from bsdpipe.stages.routes import content_hash
    from bsdpipe.store.integrity import CHECKSUM

    m = v.manifest()
    city = m["city"]
    with tempfile.TemporaryDirectory(prefix="bsdpipe-verify-") as tmp:
        t = time.perf_counter()
        build_city(tmp, city, new_pbf, ident.cfg, ident.bbox, workers=workers, keep=1)
        full_s = time.perf_counter() - t
        fv = Warehouse(tmp).current(city)
        a, b = content_hash(v), content_hash(fv)
        fa = {k: r.get(CHECKSUM) for k, r in (m.get("files") or {}).items()
              if k.startswith("routes/")}
        fb = {k: r.get(CHECKSUM) for k, r in (fv.manifest().get("files") or {}).items()
              if k.startswith("routes/")}
    return {"content_hash": a, "full_content_hash": b, "equal": a == b,
            "route_files_identical": fa == fb and bool(fa), "full_build_seconds": round(full_s, 3),
            "incremental_seconds": (m.get("change_set") or {}).get("wall_seconds")}
