"""``bsdpipe build``: the whole city build (the library calls the Prefect flow makes)."""

from __future__ import annotations

from pathlib import Path

from bsdpipe.cli import command
from bsdpipe.cli._common import add_config_args, config_from_args, config_given, parse_bbox
from bsdpipe.cli._locking import hold_city_lock


def identity_from_args(args):
    """The city's build identity for ``build`` / ``run`` (one rule for both: see
    :func:`bsdpipe.build.resolve_identity`)."""
    from bsdpipe.build import resolve_identity

    return resolve_identity(args.warehouse, args.city, osm=args.osm, bbox=parse_bbox(args.bbox),
                            preset=args.preset,
                            cfg=config_from_args(args) if config_given(args) else None,
                            new_identity=args.new_identity,
                            refresh=getattr(args, "refresh", False))


def _run(args):
    from bsdpipe.build import build_city

    if args.keep < 1:
        from bsdpipe.core.errors import InputError

        raise InputError(f"--keep {args.keep}: keep at least 1 published version.")
    ident = identity_from_args(args)
    return build_city(args.warehouse, args.city, ident.osm_path, ident.cfg, ident.bbox,
                      workers=args.workers, keep=args.keep, force=args.force, identity=ident)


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


def add_identity_args(p) -> None:
    """--osm / --bbox / --new-identity (the config options come from add_config_args)."""
    p.add_argument("--osm", type=Path, help="OSM extract (.osm/.osm.pbf/.osm.bz2); default: the "
                   "registry city's extract, else the one the city was built from")
    p.add_argument("--bbox", help="clip box W,S,E,N in degrees; default: the registry city's bbox, "
                   "else the one the city was built with (first build: the extract's header "
                   "bbox); a negative west edge needs the = form: "
                   "--bbox=-0.1144,51.5106,-0.0885,51.5223")
    p.add_argument("--new-identity", action="store_true",
                   help="build (and record) a city not in the registry with an --osm / --bbox / "
                   "config other than the one it was built with")


def register(sub) -> None:
    p = command(sub, "build", _run, "build a city's warehouse: OSM -> graph + BSDs -> routes -> publish",
                render_build)
    p.add_argument("--city", required=True, help="city name (a slug, e.g. london)")
    add_identity_args(p)
    p.add_argument("--workers", type=int, default=2, help="parallel route shards (threads)")
    p.add_argument("--keep", type=int, default=3, help="published versions to keep")
    p.add_argument("--force", action="store_true", help="rebuild even if inputs are unchanged")
    p.add_argument("--refresh", action="store_true", help="ask the server for a newer extract "
                   "(conditional request) even within the registry's max_age")
    add_config_args(p)
    hold_city_lock(p, "build")
