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
    if args.workers is not None and args.workers < 1:
        from bsdpipe.core.errors import InputError

        raise InputError(f"--workers {args.workers}: the route build needs at least 1 worker "
                         "thread (default 2).")
    if args.osc or args.incremental:
        return _incremental(args)
    ident = identity_from_args(args)
    return build_city(args.warehouse, args.city, ident.osm_path, ident.cfg, ident.bbox,
                      workers=args.workers, keep=args.keep, force=args.force, identity=ident)


def _incremental(args):
    from bsdpipe.core.errors import InputError
    from bsdpipe.update import update_city

    if args.incremental and not args.osm and not args.osc:
        raise InputError("--incremental needs --osm NEWER_EXTRACT (or give --osc FILE).")
    if args.osc and args.osm:
        raise InputError("--osc applies changes to the extract the current version was built "
                         "from; give --osc or --osm NEWER_EXTRACT --incremental, not both "
                         "(--osm-base FILE names another base extract).")
    if args.bbox or config_given(args) or args.new_identity:
        raise InputError("an incremental build keeps the city's bbox and config; drop --bbox / "
                         "config options / --new-identity, or run a full build.")
    return update_city(args.warehouse, args.city, osc=args.osc, osm=args.osm,
                       osm_base=args.osm_base, workers=args.workers, keep=args.keep,
                       wait=not args.no_wait, verify_full=args.verify_full,
                       routes=args.routes_builder)


def render_change_set(cs) -> list[str]:
    """The change set of an incremental build, a few lines."""
    if not cs:
        return []
    out = [f"  incremental from {cs.get('base_version')}:"]
    src = cs.get("source") or {}
    if "nodes" in src:
        out.append(f"    OSM changes: {src['nodes']} nodes, {src['ways']} ways, "
                   f"{src['relations']} relations ({src['deleted']} deleted)")
    rep = cs.get("replication")
    if rep:
        out.append(f"    replication {rep.get('server')}: sequence {rep.get('sequence')}"
                   + (" (up to date)" if rep.get("up_to_date") else
                      f" (from {rep.get('from_sequence')}, newest {rep.get('newest')})"))
    if "routes" in cs:
        r = cs["routes"]
        out.append(f"    changed: {cs['changed_nodes']} nodes ({cs['changed_locations']} "
                   f"locations); start nodes affected {cs['affected_start_nodes']} of "
                   f"{cs['nodes']}")
        out.append(f"    routes builder {cs.get('builder')}; routes enumerated {r['enumerated']}, reused {r['reused']} of "
                   f"{r['total']}; wall {cs.get('wall_seconds')} s")
    return out


def add_routes_builder_arg(p) -> None:
    """``--routes-builder`` of the incremental builds (``build --osc``, ``cities update``)."""
    p.add_argument("--routes-builder", choices=("reuse", "full"), default="reuse",
                   help="incremental build: reuse = search only the start nodes a change can "
                   "reach and take the other rows from the current version (pass builder, the "
                   "default); full = search every start node (pass builder), keeping the change "
                   "set")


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
    lines += render_change_set(r.get("change_set"))
    v = r.get("verify")
    if v:
        lines.append(f"  full rebuild: content hash {'equal' if v['equal'] else 'DIFFERENT'} "
                     f"({v['content_hash'][:16]}), route files "
                     f"{'identical' if v['route_files_identical'] else 'differ'}; full build "
                     f"{v['full_build_seconds']} s")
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
    p.add_argument("--workers", type=int, default=2, help="threads of the route search")
    p.add_argument("--keep", type=int, default=3, help="published versions to keep")
    p.add_argument("--force", action="store_true", help="rebuild even if inputs are unchanged")
    p.add_argument("--refresh", action="store_true", help="ask the server for a newer extract "
                   "(conditional request) even within the registry's max_age")
    p.add_argument("--osc", type=Path, action="append", help="incremental build: apply this OSM "
                   "change file (.osc/.osc.gz; repeatable) to the current version's extract and "
                   "search again only the start nodes whose routes the changes can reach")
    p.add_argument("--incremental", action="store_true", help="with --osm NEWER_EXTRACT: "
                   "search again only the start nodes whose routes can differ from the current "
                   "version's")
    p.add_argument("--osm-base", type=Path, help="with --osc: the extract to apply the changes "
                   "to (default: the one the current version was built from)")
    p.add_argument("--verify-full", action="store_true", help="incremental build: also build "
                   "the same extract whole in a temporary warehouse and compare content hashes")
    add_routes_builder_arg(p)
    add_config_args(p)
    hold_city_lock(p, "build")
