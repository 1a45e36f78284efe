"""``bsdpipe stitch``: a synthetic large city from tiles of real extracts (cost benchmarks)."""

from __future__ import annotations

import os
import resource
import time
from typing import Any

from bsdpipe.cli import command


def _handler(args) -> dict[str, Any]:
    from bsdpipe import stitching
    from bsdpipe.core.errors import InputError
    from bsdpipe.stages.routes import content_hash, partition_hash

    if args.workers < 1:
        raise InputError(f"--workers must be an integer >= 1, got {args.workers}.")
    names = [s for s in args.sources.split(",") if s]
    plan = stitching.plan_stitch(args.warehouse, args.city, names, args.tiles, args.cols,
                                 args.memory_mb)
    t0 = time.perf_counter()
    stitching.step_graph(plan)
    stitching.step_routes(plan, workers=args.workers)
    out = stitching.publish(plan, {"total": round(time.perf_counter() - t0, 3)})
    out.update(cpu_s=round(sum(os.times()[:2]), 1), workers=args.workers,
               peak_rss_mb=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1))
    pub = plan.city.current()
    if args.hash:
        t = time.perf_counter()
        out["content_hash"] = content_hash(pub)
        out["hash_s"] = round(time.perf_counter() - t, 2)
    if args.partition_hash:
        t = time.perf_counter()
        out["partition_hash"] = partition_hash(pub, workers=args.workers)
        out["partition_hash_s"] = round(time.perf_counter() - t, 2)
    return out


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
    p.add_argument("--workers", type=int, default=2, help="threads of the route search and writer")
    p.add_argument("--memory-mb", type=int, default=4096, help="routes.memory_mb setting")
    p.add_argument("--hash", action="store_true", help="also compute the content hash (holds "
                   "the largest length's rows in memory: up to 10^8 routes of a length)")
    p.add_argument("--partition-hash", action="store_true",
                   help="also compute the partition hash (streams one file at a time: any size)")
