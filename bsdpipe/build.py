"""Whole-city build: OSM extract -> map -> graph (+ ground-truth BSDs) -> routes -> published
version. The same step functions are called by ``bsdpipe build`` (sequentially; the route
passes search with a thread pool) and by the Prefect flow ``flows/build_city.py`` (one task
per step, the route passes through Prefect's task runner).

A build is keyed by a digest of the input file's sha256, the bbox and the config. If the
city's published versions already hold that digest the build is skipped; otherwise it runs in
``<city>/.build-<digest>/`` where completed stages survive an interruption (``kill -9``) and
are reused by the next run, and is published atomically as a new version at the end.

What a city is built from (extract, bbox, config) is its identity
(:mod:`bsdpipe.ingest.identity`): :func:`resolve_identity` is the one place the CLI, the flows
and the deployments get it from, and every publish records it in ``<city>/identity.json``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bsdpipe.core.config import Config
from bsdpipe.core.errors import BsdpipeError, InputError, WarehouseError
from bsdpipe.ingest.identity import BUILD_SECTIONS, Identity, record_for_build, resolve
from bsdpipe.store.warehouse import City, Version, Warehouse, check_city, now_iso, sha256_file

log = logging.getLogger(__name__)


@dataclass
class BuildPlan:
    """What a build will do: which city, which input, which folder; ``skip`` if up to date."""

    city: City
    osm_path: Path
    osm_sha256: str
    cfg: Config
    bbox: tuple[float, float, float, float] | None
    digest: str
    skip: bool
    published: Version | None = None
    timings: dict[str, float] = field(default_factory=dict)
    #: the identity record written to ``<city>/identity.json`` at publish (None: from the inputs)
    identity: dict[str, Any] | None = None

    _version: Version | None = field(default=None, repr=False)

    @property
    def version(self) -> Version:
        """The build folder, opened (and cleaned of interrupted writes) once per plan."""
        if self._version is None:
            self._version = self.city.build_dir(self.digest)
        return self._version




def build_digest(osm_sha256: str, cfg: Config, bbox: Any) -> str:
    conf = {k: v for k, v in cfg.to_dict().items() if k in BUILD_SECTIONS}
    blob = json.dumps({"osm": osm_sha256, "config": conf,
                       "bbox": list(bbox) if bbox else None}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def resolve_extract(city: str, osm_path: str | Path | None = None, refresh: bool = False
                    ) -> Path:
    """The OSM extract for ``city``: an explicit path, else the registry city's extract under
    its freshness policy (``bsdpipe.ingest.refresh``: local file, cached copy within
    ``max_age``, or a conditional download; ``refresh`` asks the server regardless). The city
    name is checked first (a slug)."""
    from bsdpipe.ingest.data import locate_extract

    check_city(city)
    if osm_path is not None:
        return Path(locate_extract(city, explicit=osm_path))
    from bsdpipe.ingest.refresh import refresh_extract

    ex, status = refresh_extract(city, refresh=refresh)
    log.info("%s extract: %s", city, status["message"])
    return Path(ex)


def resolve_identity(warehouse: str | Path | Warehouse, city: str,
                     osm: str | Path | None = None,
                     bbox: tuple[float, float, float, float] | None = None,
                     preset: str | None = None, cfg: Config | None = None,
                     new_identity: bool = False, refresh: bool = False,
                     locate: bool = True) -> Identity:
    """The city's build identity (extract, bbox, config) given this build's options (None:
    not given): the registry entry for a registry city, else the identity recorded by the
    city's last published build, else these options (:mod:`bsdpipe.ingest.identity`). A given
    option that differs from the identity is an ``IdentityError`` unless ``new_identity``
    (recorded identities only). ``locate``: also locate / refresh the extract
    (``Identity.osm_path``); without it nothing is downloaded."""
    check_city(city)
    wh = warehouse if isinstance(warehouse, Warehouse) else Warehouse(warehouse)
    ident = resolve(wh.city(city), osm=osm, bbox=bbox, cfg=cfg, preset_name=preset,
                    new_identity=new_identity)
    if not locate:
        return ident
    return ident.located(resolve_extract(city, ident.osm, refresh=refresh))


def default_bbox(city: str, osm_path: str | Path) -> tuple[float, float, float, float] | None:
    """The clip box when none is given: the extract's header bbox, else (for a download with no
    header box, e.g. Overpass XML) the registry city's bbox."""
    from bsdpipe.ingest.osm import header_bbox

    if header_bbox(osm_path) is not None:
        return None  # the ingest clips to the header bbox itself
    try:
        from bsdpipe.ingest.registry import load_registry

        return tuple(load_registry().get(city).bbox)
    except BsdpipeError:  # not a registry city: ingest reports the missing bbox itself
        return None


def plan_build(warehouse: str | Path | Warehouse, city: str, osm_path: str | Path, cfg: Config,
               bbox: tuple[float, float, float, float] | None = None,
               force: bool = False, identity: dict[str, Any] | None = None) -> BuildPlan:
    wh = warehouse if isinstance(warehouse, Warehouse) else Warehouse(warehouse)
    c = wh.city(city)
    p = Path(osm_path)
    if not p.is_file():
        raise InputError(f"OSM extract {p}: no such file; pass an existing .osm/.osm.pbf/.osm.bz2 path.")
    sha = sha256_file(p)
    digest = build_digest(sha, cfg, bbox)
    published = c.find_published(digest)
    try:
        current = c.current() if c.has_current() else None
    except WarehouseError as e:  # corrupt / other-schema current manifest
        if not force:
            raise WarehouseError(f"{e} (`bsdpipe build --force` rebuilds over it)") from None
        log.warning("%s: current version unreadable (%s); --force rebuilds over it", city, e)
        current = None
    skip = (not force and published is not None and current is not None
            and current.path == published.path)
    return BuildPlan(c, p.resolve(), sha, cfg, bbox, digest, skip, published if skip else None,
                     identity=identity)


def start(plan: BuildPlan) -> Version:
    v = plan.version
    v.update_manifest(
        inputs={"osm": {"path": str(plan.osm_path), "sha256": plan.osm_sha256,
                        "bytes": plan.osm_path.stat().st_size}},
        config={k: v for k, v in plan.cfg.to_dict().items() if k in BUILD_SECTIONS},
        bbox_arg=list(plan.bbox) if plan.bbox else None,
    )
    return v


def record_timing(plan: BuildPlan, name: str, seconds: float) -> None:
    """Keep a step's wall time on the plan and in the build's manifest (so it survives the
    plan being copied between processes, as Prefect/Dask task runners do)."""
    plan.timings[name] = round(seconds, 3)
    plan.version.update_manifest(timings={name: round(seconds, 3)})


def _timed(plan: BuildPlan, name: str, fn: Callable[[], Any]) -> Any:
    t = time.perf_counter()
    out = fn()
    record_timing(plan, name, time.perf_counter() - t)
    return out


def step_map(plan: BuildPlan) -> Path:
    from bsdpipe.ingest import mapstream

    v = plan.version
    if v.has_stage("map"):
        log.info("map: done already, skipped")
        return v.stage_path("map")
    return _timed(plan, "map", lambda: mapstream.ingest_stage(v, plan.osm_path, plan.cfg, plan.bbox))


def step_graph(plan: BuildPlan) -> Path:
    from bsdpipe.stages import graph

    v = plan.version
    if v.has_stage("graph"):
        log.info("graph: done already, skipped")
        return v.stage_path("graph")
    return _timed(plan, "graph", lambda: graph.graph_stage(v, plan.cfg))


def warm_route_worker() -> dict[str, Any]:
    """Import what a route pass task runs (the pass builder and its compiled kernels' module),
    so that a worker process pays for it while the map and graph are built, not on its first
    pass. Returns this process's id and the seconds it took."""
    import os

    t0 = time.perf_counter()
    from bsdpipe.stages import passtasks  # noqa: F401  (the import is the warm-up)

    return {"pid": os.getpid(), "seconds": round(time.perf_counter() - t0, 3)}


def route_pass_count(plan: BuildPlan, workers: int = 1) -> int:
    """Passes of the task-cut pass builder (``bsdpipe.stages.passtasks``; planned once, the
    counts searched with ``workers`` threads)."""
    from bsdpipe.stages import passtasks

    return passtasks.pass_count(plan.version, plan.cfg, workers=workers)


def route_pass_order(plan: BuildPlan, workers: int = 1) -> list[int]:
    """The passes of the task-cut pass builder (planned once, as :func:`route_pass_count`),
    the costliest first (``passtasks.pass_order``): the order to hand them to a cluster."""
    from bsdpipe.stages import passtasks

    return passtasks.pass_order(passtasks.plan(plan.version, plan.cfg, workers=workers))


def warm_route_graph(plan: BuildPlan) -> dict[str, Any]:
    """Load the build's graph arrays and the route search kernel into this process
    (``passtasks.warm_worker``), so that a worker's first pass task starts searching at once."""
    from bsdpipe.stages import passtasks

    return passtasks.warm_worker(plan.version, plan.cfg)


def step_route_pass(plan: BuildPlan, index: int, workers: int = 1) -> Path:
    from bsdpipe.stages import passtasks

    return passtasks.build_pass(plan.version, plan.cfg, index, workers=workers)


def step_routes_finalize_passes(plan: BuildPlan, pass_paths: list[Path]) -> Path:
    from bsdpipe.stages import passtasks

    return passtasks.finalize(plan.version, plan.cfg, pass_paths)


def step_routes(plan: BuildPlan, workers: int = 1) -> Path:
    """The routes stage in one process, without scratch files (``bsdpipe.stages.passes``:
    the same files as the pass tasks + finalize that distributed flows run)."""
    from bsdpipe.stages import passes

    return passes.build_routes(plan.version, plan.cfg, workers=workers)


def step_publish(plan: BuildPlan, keep: int = 3, checksums: bool = True) -> Version:
    from bsdpipe.stages import routes

    v = plan.version
    v.require("map", "graph", "routes")
    routes.drop_work(v)  # scratch left if a build was killed right after the routes stage
    m = v.manifest()
    timings = {**(m.get("timings") or {}), **plan.timings}
    v.update_manifest(timings=timings, finished=now_iso())
    with plan.city.lock("publish"):
        out = plan.city.publish(v, keep=keep, checksums=checksums)
        record_identity(plan, out)
    return out


def record_identity(plan: BuildPlan, version: Version) -> Path:
    """Write the plan's identity (with the version it made) to ``<city>/identity.json``,
    atomically, holding the city's writer lock."""
    from bsdpipe.store.identity import write_identity

    rec = dict(plan.identity) if plan.identity is not None else \
        record_for_build(plan.city.name, plan.osm_path, plan.cfg, plan.bbox)
    rec.update(osm=str(plan.osm_path), bbox=list(plan.bbox) if plan.bbox else None,
               version=version.name, build_digest=plan.digest, recorded=now_iso())
    with plan.city.lock("publish"):
        return write_identity(plan.city.path, rec)


def drop_empty_build(plan: BuildPlan, city_existed: bool = False) -> None:
    """Remove the build folder of a failed build if no stage of it completed (and the city
    folder, if this build created it, or ``city_existed`` is False, and nothing but the lock
    file is in it)."""
    import shutil

    v = plan.version
    try:
        done = bool(v.manifest().get("stages"))
    except BsdpipeError:
        done = False
    if done:
        return
    shutil.rmtree(v.path, ignore_errors=True)
    p = plan.city.path
    if not city_existed and p.is_dir() and not [q for q in p.iterdir() if q.name != ".lock"]:
        shutil.rmtree(p, ignore_errors=True)  # the lock file goes with it (we hold the lock)


def build_city(warehouse: str | Path | Warehouse, city: str, osm_path: str | Path, cfg: Config,
               bbox: tuple[float, float, float, float] | None = None, workers: int = 1,
               keep: int = 3, force: bool = False, wait: bool = True,
               checksums: bool = True, identity: Identity | None = None) -> dict[str, Any]:
    """Run the whole build in-process (the same steps the Prefect flow runs as tasks),
    holding the city's writer lock (``wait=False``: fail at once if another writer has it).
    ``identity`` (from :func:`resolve_identity`) is what the publish records; without it the
    inputs given are recorded. Versions beyond the newest ``keep`` (left by a build killed
    between publishing and pruning) are removed first."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers = {workers!r}: the route build needs at least 1 worker "
                         "thread.")
    wh = warehouse if isinstance(warehouse, Warehouse) else Warehouse(warehouse)
    c = wh.city(city)
    city_existed = c.path.exists()
    with c.lock("build", wait=wait):
        removed = c.prune(keep)
        if removed:
            log.info("%s: removed versions beyond keep=%d: %s", city, keep, ", ".join(removed))
        return _build_locked(wh, city, osm_path, cfg, bbox, workers, keep, force, checksums,
                             city_existed, identity.record(osm_path) if identity else None)


def _build_locked(wh: Warehouse, city: str, osm_path: str | Path, cfg: Config, bbox: Any,
                  workers: int, keep: int, force: bool, checksums: bool,
                  city_existed: bool, identity: dict[str, Any] | None) -> dict[str, Any]:
    t0 = time.perf_counter()
    plan = plan_build(wh, city, osm_path, cfg, bbox, force, identity)
    if not plan.skip and not force:
        orphan = plan.city.find_published(plan.digest)
        vs = plan.city.versions()
        cur = plan.city.path / "current"
        if orphan is not None and vs and orphan.path == vs[-1].path and (
                not cur.exists() or cur.resolve() != orphan.path):
            # the newest version, renamed but never made current (killed before the flip)
            from bsdpipe.store import integrity

            rep = integrity.verify(orphan.path, orphan.manifest())
            if rep["ok"]:
                log.info("%s: %s holds these inputs but was never made current; "
                         "flipping to it", city, orphan.name)
                plan.city.flip(orphan.name)
                record_identity(plan, orphan)
                return summary(orphan, skipped=True)
    if plan.skip:
        log.info("%s: inputs and config unchanged since %s; build skipped", city,
                 plan.published.name)
        from bsdpipe.store.identity import identity_path

        if not identity_path(plan.city.path).is_file():  # published before identities existed
            record_identity(plan, plan.published)
        return summary(plan.published, skipped=True)
    plan.city.clean_stale_builds(keep_digest=plan.digest)
    try:
        start(plan)
        step_map(plan)
    except BsdpipeError:  # bad input (corrupt extract, bbox outside it): leave no empty build
        drop_empty_build(plan, city_existed)
        raise
    step_graph(plan)
    if not plan.version.has_stage("routes"):
        t = time.perf_counter()
        step_routes(plan, workers)
        record_timing(plan, "routes", time.perf_counter() - t)
    record_timing(plan, "total", time.perf_counter() - t0)
    v = step_publish(plan, keep, checksums=checksums)
    return summary(v, skipped=False)


def summary(v: Version, skipped: bool) -> dict[str, Any]:
    m = v.manifest()
    stages = m.get("stages") or {}
    routes = stages.get("routes") or {}
    return {
        "city": m.get("city"), "version": v.name, "path": str(v.path), "skipped": skipped,
        "map": {k: val for k, val in (stages.get("map") or {}).items() if not isinstance(val, (dict, list))},
        "graph": {k: val for k, val in (stages.get("graph") or {}).items() if not isinstance(val, (dict, list))},
        "routes_total": routes.get("total"),
        "routes_per_length": {k: d.get("rows") for k, d in (routes.get("lengths") or {}).items()},
        "timings_s": m.get("timings"),
    }
