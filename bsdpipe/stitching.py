"""A stitched city's build (``bsdpipe stitch`` and ``flows/stitch_city.py``): plan the version
from the sources and the tile count, write the stitched graph, build the routes (one process,
or the pass tasks of ``bsdpipe.stages.passtasks`` through any runner), publish.

The version folder is keyed by the sources' build digests, the tile grid and the routes
config, so a killed build resumes in the same folder (a finished graph, plan or pass is
kept) and a rebuild with the same inputs is the same folder.
"""

from __future__ import annotations

import hashlib
import json
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bsdpipe.core.config import Config
from bsdpipe.core.errors import InputError
from bsdpipe.store.warehouse import City, Version, Warehouse, now_iso


@dataclass
class StitchPlan:
    """What a stitched build writes: the city, its build folder, the source versions, the
    grid and the config (``version`` and ``cfg`` as the route steps of ``bsdpipe.build``
    expect of a plan)."""

    city: City
    version: Version
    sources: list[tuple[str, Version]]
    tiles: int
    cols: int | None
    cfg: Config
    digest: str
    #: the published version built from the same inputs, if any (the build is then skipped)
    published: Version | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def skip(self) -> bool:
        return self.published is not None


def plan_stitch(warehouse: str | Path | Warehouse, city: str, sources: list[str], tiles: int,
                cols: int | None = None, memory_mb: int = 4096) -> StitchPlan:
    """The build folder of a stitched city (bad input: one ``InputError``, nothing made)."""
    if not sources:
        raise InputError("`sources`: name at least one city of the warehouse, e.g. "
                         "london,munich,monaco,nyc.")
    if tiles < 1:
        raise InputError(f"`tiles` must be an integer >= 1, got {tiles}.")
    if cols is not None and cols < 1:
        raise InputError(f"`cols` must be an integer >= 1, got {cols}.")
    wh = warehouse if isinstance(warehouse, Warehouse) else Warehouse(warehouse)
    srcs = [(n, wh.current(n)) for n in sources]
    cfg = Config().replace(routes={"memory_mb": memory_mb})
    digest = hashlib.sha256(json.dumps({
        "sources": [(n, v.manifest().get("build_digest"), v.name) for n, v in srcs],
        "tiles": tiles, "cols": cols, "routes": cfg.to_dict()["routes"]},
        sort_keys=True).encode()).hexdigest()[:16]
    c = wh.city(city)
    if (c.path / "current").exists():
        cur = c.current()
        if cur.manifest().get("build_digest") == digest:  # the same inputs: nothing to do
            return StitchPlan(c, cur, srcs, tiles, cols, cfg, digest, cur)
    return StitchPlan(c, c.build_dir(digest), srcs, tiles, cols, cfg, digest)


def step_graph(plan: StitchPlan) -> dict[str, Any]:
    """The stitched graph stage (kept if already written); returns its manifest entry."""
    from bsdpipe.stages import stitch

    if plan.skip:
        return plan.published.manifest()["stages"]["graph"]
    v = plan.version
    if v.has_stage("graph"):
        return v.manifest()["stages"]["graph"]
    t0 = time.perf_counter()
    info = stitch.stitch_stage(v, plan.sources, plan.tiles, plan.cols)
    plan.timings["graph"] = round(time.perf_counter() - t0, 3)
    return info


def step_routes(plan: StitchPlan, workers: int = 1) -> Path:
    """The routes stage in one process (``bsdpipe.stages.passes``)."""
    from bsdpipe.stages import passes

    if plan.skip:
        return plan.published.stage_path("routes")
    t0 = time.perf_counter()
    out = passes.build_routes(plan.version, plan.cfg, workers=workers)
    plan.timings["routes"] = round(time.perf_counter() - t0, 3)
    return out


def publish(plan: StitchPlan, timings: dict[str, float] | None = None) -> dict[str, Any]:
    """Publish the build (keeping one version) and summarise it."""
    if plan.skip:
        return {**summary(plan, plan.published), "skipped": True}
    v = plan.version
    v.require("graph", "routes")
    v.update_manifest(timings={**plan.timings, **(timings or {})}, finished=now_iso(),
                      config={"routes": plan.cfg.to_dict()["routes"]})
    pub = plan.city.publish(v, keep=1)
    return {**summary(plan, pub), "skipped": False}


def summary(plan: StitchPlan, pub: Version) -> dict[str, Any]:
    from bsdpipe.stages.routes import routes_info

    m = pub.manifest()
    info = m["stages"]["graph"]
    ri = routes_info(pub)
    rows = [r for e in ri["lengths"].values() for r in e["buckets"].values()]
    return {"city": plan.city.name, "version": pub.name, "path": str(pub.path),
            "tiles": plan.tiles, "sources": [n for n, _ in plan.sources],
            "locations": info["locations"], "nodes": info["nodes"], "edges": info["edges"],
            "border_links": info["stitched"]["border_links"], "routes": ri["total"],
            "routes_per_length": {n: ri["lengths"][str(n)]["rows"]
                                  for n in (1, 5, 10, 20, 30, 40) if str(n) in ri["lengths"]},
            "bytes": ri["bytes"], "bytes_per_route": ri["bytes_per_route"],
            "files": ri["files"], "rows_per_file_median": int(statistics.median(rows)) if rows
            else 0, "builder": ri.get("builder"), "passes": ri.get("n_passes"),
            "timings_s": m.get("timings"), "split_cpu_s": ri.get("split_cpu_seconds"),
            "count_s": ri.get("count_seconds"), "max_pass_rows": ri.get("max_pass_rows"),
            "memory_mb_setting": plan.cfg.routes.memory_mb}
