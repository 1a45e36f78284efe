"""``bsdpipe cities list|fetch NAME``: the city registry and its OSM extracts."""

from __future__ import annotations

import argparse
from typing import Any

from bsdpipe.cli import command, common
from bsdpipe.core.errors import InputError, WarehouseError


def _no_action(args: argparse.Namespace) -> Any:
    raise InputError("give an action: `list`, or `fetch NAME` (see `bsdpipe cities -h`).")


def list_handler(args: argparse.Namespace) -> Any:
    from bsdpipe.ingest.data import cached_extract, city_cache_dir, find_local
    from bsdpipe.ingest.registry import load_registry
    from bsdpipe.store.warehouse import Warehouse

    reg = load_registry(args.registry)
    wh = Warehouse(args.warehouse)
    out = []
    for e in reg:
        local, searched = find_local(e)
        if local is not None:
            extract = {"how": local[0], "path": str(local[1])}
        else:
            cached = cached_extract(e) if e.source.downloadable else None
            if cached is not None:
                extract = {"how": "cache", "path": str(cached.path)}
            elif e.source.downloadable:
                extract = {"how": "download", "path": None, "cache": str(city_cache_dir(e.name))}
            else:
                extract = {"how": "missing", "path": None, "searched": searched}
        c = wh.city(e.name)
        problem = None
        try:
            current = c.current().name if c.has_current() else None
        except WarehouseError as err:  # e.g. another schema_version: reported for this city
            current, problem = None, str(err)
        out.append({**e.to_dict(), "extract": extract, "current": current, "problem": problem,
                    "versions": [v.name for v in c.versions()]})
    return {"registry": str(reg.path), "warehouse": str(wh.root), "cities": out}


def list_render(result: dict[str, Any]) -> str:
    lines = [f"registry {result['registry']}, warehouse {result['warehouse']}",
             (f"{'city':<8} {'bbox (W,S,E,N)':<38} {'preset':<14} {'schedule':<11} "
             f"{'current':<8} extract")]
    for c in result["cities"]:
        bbox = ",".join(f"{x:.5f}" for x in c["bbox"])
        ex = c["extract"]
        where = ex["path"] or ex.get("cache") or "not found"
        lines.append(f"{c['name']:<8} {bbox:<38} {c['preset']:<14} {c['schedule']:<11} "
                     f"{c['current'] or '-':<8} {ex['how']}: {where}")
        if c.get("problem"):
            lines.append(f"         warehouse problem: {c['problem']}")
    lines.append("map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def fetch_handler(args: argparse.Namespace) -> Any:
    from bsdpipe.ingest.data import locate_extract
    from bsdpipe.ingest.registry import load_registry

    if args.refresh and args.no_download:
        raise InputError("bsdpipe cities fetch: --refresh and --no-download contradict each other.")
    reg = load_registry(args.registry)
    ex = locate_extract(args.name, registry=reg, refresh=args.refresh,
                        download=not args.no_download, timeout_s=args.timeout)
    return ex.to_dict()


def fetch_render(r: dict[str, Any]) -> str:
    return (f"{r['city']}: {r['path']} ({r['how']}, {r['bytes']:,} bytes, sha256 {r['sha256']})\n"
            f"origin: {r['origin']}\nmap data (c) OpenStreetMap contributors, ODbL 1.0")


def update_handler(args: argparse.Namespace) -> Any:
    from bsdpipe.update import update_city

    return update_city(args.warehouse, args.city, server=args.server, sequence=args.sequence,
                       workers=args.workers, keep=args.keep, wait=not args.no_wait,
                       max_kb=args.max_kb, routes=args.routes_builder)


def update_render(result: dict[str, Any]) -> str:
    from bsdpipe.cli.build import render_build

    return render_build(result)


def register(sub) -> None:
    p = sub.add_parser("cities", help="the city registry: list cities, fetch their OSM extracts",
                       description="The city registry (bsdpipe/ingest/cities.toml or $BSDPIPE_CITIES).")
    common(p)
    p.set_defaults(_handler=_no_action, render_build=None)
    csub = p.add_subparsers(dest="cities_command", metavar="ACTION")
    lp = command(csub, "list", list_handler, "list registry cities, where each extract is found "
                 "and each city's published warehouse version", list_render)
    lp.add_argument("--registry", help="registry file (default: $BSDPIPE_CITIES or the shipped one)")
    fp = command(csub, "fetch", fetch_handler, "locate a city's extract (explicit > $BSDPIPE_DATA > "
                 "../shared/data/osm > cache > download) and print its path and sha256", fetch_render)
    fp.add_argument("name", help="registry city name")
    fp.add_argument("--registry", help="registry file")
    fp.add_argument("--refresh", action="store_true",
                    help="download again even if a cached copy exists (local files still win)")
    fp.add_argument("--no-download", action="store_true", help="fail instead of downloading")
    fp.add_argument("--timeout", type=float, default=120.0, help="network timeout, seconds")
    up = command(csub, "update", update_handler, "apply the diffs a replication server has after "
                 "the city's current version (pyosmium) and rebuild incrementally", update_render)
    up.add_argument("--city", required=True, help="city name (a slug)")
    up.add_argument("--server", required=True, help="replication base URL (the folder holding "
                    "state.txt, e.g. https://planet.openstreetmap.org/replication/minute)")
    up.add_argument("--sequence", type=int, help="the sequence the current version's extract is "
                    "at (default: recorded by the last update, else the extract's header)")
    up.add_argument("--max-kb", type=int, default=100 * 1024,
                    help="at most this many kB of unpacked diffs per update")
    up.add_argument("--workers", type=int, default=2, help="threads of the route search")
    up.add_argument("--keep", type=int, default=3, help="published versions to keep")
    from bsdpipe.cli.build import add_routes_builder_arg

    add_routes_builder_arg(up)
    from bsdpipe.cli._locking import hold_city_lock

    hold_city_lock(up, "build")
