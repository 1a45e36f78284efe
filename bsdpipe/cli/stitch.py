"""``bsdpipe stitch``: a synthetic large city from tiles of real extracts (cost benchmarks)."""

from __future__ import annotations

import hashlib
import json
import os
import resource
import time
from typing import Any

from bsdpipe.cli import command


def _handler(args) -> dict[str, Any]:
    from bsdpipe.core.config import Config
    from bsdpipe.core.errors import InputError
    from bsdpipe.stages import passes, stitch
    from bsdpipe.stages.routes import content_hash, routes_info
    from bsdpipe.store.warehouse import Warehouse, now_iso

    names = [s for s in args.sources.split(",") if s]
    if not names:
        raise InputError("--sources: name at least one city of the warehouse, e.g. "
                         "london,munich,monaco,nyc.")
    if args.tiles < 1:
        raise InputError(f"--tiles must be an integer >= 1, got {args.tiles}.")
    if args.workers < 1:
        raise InputError(f"--workers must be an integer >= 1, got {args.workers}.")
    wh = Warehouse(args.warehouse)
    srcs = [(n, wh.current(n)) for n in names]
    cfg = Config().replace(routes={"memory_mb": args.memory_mb})
    digest = hashlib.sha256(json.dumps({
        "sources": [(n, v.manifest().get("build_digest"), v.name) for n, v in srcs],
        "tiles": args.tiles, "cols": args.cols, "routes": cfg.to_dict()["routes"]},
        sort_keys=True).encode()).hexdigest()[:16]
    city = wh.city(args.city)
    v = city.build_dir(digest)
    t0 = time.perf_counter()
    timings = {}
    if not v.has_stage("graph"):
        info = stitch.stitch_stage(v, srcs, args.tiles, args.cols)
        timings["graph"] = round(time.perf_counter() - t0, 3)
    else:
        info = v.manifest()["stages"]["graph"]
    t1 = time.perf_counter()
    passes.build_routes(v, cfg, workers=args.workers)
    timings["routes"] = round(time.perf_counter() - t1, 3)
    timings["total"] = round(time.perf_counter() - t0, 3)
    v.update_manifest(timings=timings, finished=now_iso(), config={"routes": cfg.to_dict()["routes"]})
    pub = city.publish(v, keep=1)
    ri = routes_info(pub)
    out = {"city": args.city, "version": pub.name, "path": str(pub.path),
           "tiles": args.tiles, "sources": names, "locations": info["locations"],
           "nodes": info["nodes"], "edges": info["edges"],
           "border_links": info["stitched"]["border_links"], "routes": ri["total"],
           "routes_per_length": {n: ri["lengths"][str(n)]["rows"] for n in (1, 5, 10, 20, 30, 40)
                                 if str(n) in ri["lengths"]},
           "bytes": ri["bytes"], "bytes_per_route": ri["bytes_per_route"], "files": ri["files"],
           "rows_per_file_median": _median_rows(ri), "passes": ri.get("n_passes"),
           "timings_s": timings, "split_cpu_s": ri.get("split_cpu_seconds"),
           "count_s": ri.get("count_seconds"), "max_pass_rows": ri.get("max_pass_rows"),
           "cpu_s": round(sum(os.times()[:2]), 1),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
           "memory_mb_setting": args.memory_mb, "workers": args.workers}
    if args.hash:
        t = time.perf_counter()
        out["content_hash"] = content_hash(pub)
        out["hash_s"] = round(time.perf_counter() - t, 2)
    return out


def _median_rows(ri: dict[str, Any]) -> int:
    import statistics

    rows = [r for e in ri["lengths"].values() for r in e["buckets"].values()]
    return int(statistics.median(rows)) if rows else 0


def _render(r: dict[str, Any]) -> str:
    return "\n".join([
        f"{r['city']} {r['version']}: {r['tiles']} tiles of {','.join(r['sources'])} "
        f"({r['border_links']} border links)",
        f"  graph: locations={r['locations']}, nodes={r['nodes']}, edges={r['edges']}",
        f"  routes: {r['routes']:,} in {r['files']} files (median {r['rows_per_file_median']:,} "
        f"rows), {r['bytes_per_route']} B/route, {r['passes']} passes",
        "    " + "  ".join(f"n={k}:{v}" for k, v in r["routes_per_length"].items()),
        f"  wall: {r['timings_s']}  peak RSS {r['peak_rss_mb']:.0f} MB (setting "
        f"{r['memory_mb_setting']} MB)",
        "  synthetic (costs only); map data (c) OpenStreetMap contributors, ODbL 1.0"])


def register(sub) -> None:
    p = command(sub, "stitch", _handler, "a synthetic large city: a grid of tiles of real "
                "cities' graphs (rotated / mirrored, joined at their borders by their cut "
                "road ends), routes built in bounded memory; for cost benchmarks", _render)
    p.add_argument("--city", required=True, help="name of the stitched city")
    p.add_argument("--sources", default="london,munich,monaco,nyc",
                   help="warehouse cities whose graphs are the tiles (need map + graph stages)")
    p.add_argument("--tiles", type=int, required=True, help="number of tiles")
    p.add_argument("--cols", type=int, default=None, help="grid columns (default: square)")
    p.add_argument("--workers", type=int, default=2, help="route shard / finalize threads")
    p.add_argument("--memory-mb", type=int, default=4096, help="routes.memory_mb setting")
    p.add_argument("--hash", action="store_true", help="also compute the content hash")
