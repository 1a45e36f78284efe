"""``bsdpipe build``: the whole city build (the library calls the Prefect flow makes)."""

from __future__ import annotations

from pathlib import Path

from bsdpipe.cli import command
from bsdpipe.cli._common import add_config_args, config_from_args, parse_bbox
from bsdpipe.cli._locking import hold_city_lock


def _run(args):
    from bsdpipe.build import build_city, default_bbox, resolve_extract

    cfg = config_from_args(args)
    osm_path = resolve_extract(args.city, args.osm, refresh=args.refresh)
    if args.keep < 1:
        from bsdpipe.core.errors import InputError

        raise InputError(f"--keep {args.keep}: keep at least 1 published version.")
    bbox = parse_bbox(args.bbox) or default_bbox(args.city, osm_path)
    return build_city(args.warehouse, args.city, osm_path, cfg, bbox,
                      workers=args.workers, keep=args.keep, force=args.force)


def render_build(r) -> str:
    lines = [f"{r['city']} {r['version']}{' (unchanged: build skipped)' if r['skipped'] else ''}",
             f"  path: {r['path']}"]
    for sect in ("map", "graph"):
        kv = ", ".join(f"{k}={v}" for k, v in r[sect].items() if k not in ("written",))
        lines.append(f"  {sect}: {kv}")
    lines.append(f"  routes: {r['routes_total']} in all")
    per = r.get("routes_per_length") or {}
    if per:
        lines.append("    " + "  ".join(f"n={k}:{v}" for k, v in sorted(per.items(), key=lambda kv: int(kv[0]))
                                      if int(k) in (1, 5, 10, 20, 30, 40)))
    if r.get("timings_s"):
        lines.append("  seconds: " + ", ".join(f"{k}={v}" for k, v in r["timings_s"].items()))
    lines.append("  map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "build", _run, "build a city's warehouse: OSM -> graph + BSDs -> routes -> publish",
                render_build)
    p.add_argument("--city", required=True, help="city name (a slug, e.g. london)")
    p.add_argument("--osm", type=Path, help="OSM extract (.osm/.osm.pbf/.osm.bz2); default: located "
                   "via $BSDPIPE_DATA, ../shared/data/osm, or downloaded for the registry city")
    p.add_argument("--bbox", help="clip box W,S,E,N in degrees (default: the extract's header bbox); a "
                   "negative west edge needs the = form: --bbox=-0.1144,51.5106,-0.0885,51.5223")
    p.add_argument("--workers", type=int, default=2, help="parallel route shards (threads)")
    p.add_argument("--keep", type=int, default=3, help="published versions to keep")
    p.add_argument("--force", action="store_true", help="rebuild even if inputs are unchanged")
    p.add_argument("--refresh", action="store_true", help="ask the server for a newer extract "
                   "(conditional request) even within the registry's max_age")
    add_config_args(p)
    hold_city_lock(p, "build")
