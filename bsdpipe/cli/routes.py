"""``bsdpipe routes decode|stats|build``: look inside a city's route warehouse, or build it for
a published graph-only version (an imported capture graph has no OSM behind it)."""

from __future__ import annotations

from typing import Any

from bsdpipe.cli import command
from bsdpipe.store import layout


def _version(args):
    from bsdpipe.store.warehouse import Warehouse

    return Warehouse(args.warehouse).current(args.city)


def _decode(args) -> dict[str, Any]:
    import numpy as np
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from bsdpipe.core.errors import InputError
    from bsdpipe.stages import routes as R

    v = _version(args)
    info = R.routes_info(v)
    n = args.length
    if not 1 <= n <= info["max_len"]:
        raise InputError(f"--length {n}: this warehouse holds routes of 1..{info['max_len']} "
                         "nodes.")
    if args.start < 0 or args.path < 0 or args.path >= 2**64:
        raise InputError("--start and --path must be non-negative (path < 2^64).")
    ga = R.load_graph_arrays(v)
    nodes = R.decode(args.start, args.path, n, ga)
    rec = R.describe_routes(ga, nodes[None, :], n)
    graph = v.stage_path("graph")
    loc_ids = ga.node_location[nodes]
    lonlat = {}
    lp = layout.graph_file(graph, "locations")
    if lp.is_file():
        lt = pq.read_table(lp, columns=["location_id", "lon", "lat"])
        ids = lt.column("location_id").to_numpy()
        pos = {int(i): k for k, i in enumerate(ids)}
        lon, lat = lt.column("lon").to_numpy(), lt.column("lat").to_numpy()
        lonlat = {int(i): (float(lon[pos[int(i)]]), float(lat[pos[int(i)]])) for i in loc_ids
                  if int(i) in pos}
    heading = None
    nschema = pq.read_schema(layout.graph_file(graph, "nodes"))
    if "heading_deg" in nschema.names:
        heading = pq.read_table(layout.graph_file(graph, "nodes"),
                                columns=["heading_deg"]).column(0).to_numpy()
    turns = R.unpack_turns(rec["tp"], n)[0]
    bsds = R.unpack(rec["d0"], rec["d1"], rec["d2"], n)[0]
    steps = []
    for i, node in enumerate(nodes.tolist()):
        li = int(loc_ids[i])
        ll = lonlat.get(li)
        steps.append({
            "step": i, "node_id": node, "location_id": li,
            "lon": ll[0] if ll else None, "lat": ll[1] if ll else None,
            "heading_deg": float(heading[node]) if heading is not None else None,
            "bsd": format(int(bsds[i]), "04b"),
            "turn": None if i == 0 else bool(turns[i - 1]),
        })
    tp = int(rec["tp"][0])
    entry = info["lengths"].get(str(n))
    stored = None
    if entry:
        b = R.bucket_of(tp, entry["n_buckets"])
        for f in R.route_files(v, n, b):
            t = pq.read_table(f, filters=[("tp", "=", tp), ("start", "=", args.start)])
            t = t.filter(pc.equal(t.column("path"), pa_u64(args.path)))
            if t.num_rows:
                stored = {c: int(t.column(c)[0].as_py()) for c in R.COLUMNS}
                stored["bucket"] = int(b)
    computed = {"tp": tp, "d0": int(rec["d0"][0]), "d1": int(rec["d1"][0]), "d2": int(rec["d2"][0])}
    return {
        "city": args.city, "version": v.name, "length": n, "start": args.start, "path": args.path,
        **computed, "turn_pattern": "".join("1" if t else "0" for t in turns),
        "descriptor": ",".join(s["bsd"] for s in steps),
        "in_warehouse": stored is not None,
        "stored_matches": (stored is not None
                           and all(stored[k] == computed[k] for k in ("tp", "d0", "d1", "d2"))),
        "bucket": stored["bucket"] if stored else None,
        "steps": steps,
        "simple": bool(rec["simple"][0]) and bool(np.all(rec["adjacent"])),
    }


def pa_u64(x: int):
    import pyarrow as pa

    return pa.scalar(x, pa.uint64())


def _render_decode(r: dict[str, Any]) -> str:
    lines = [(f"{r['city']} {r['version']}: route length {r['length']}, start {r['start']}, "
              f"path {r['path']}"),
             (f"  turn pattern {r['turn_pattern'] or '-'} (tp={r['tp']}), in warehouse: "
              f"{'yes, bucket ' + str(r['bucket']) if r['in_warehouse'] else 'NO'}"
              + ("" if not r["in_warehouse"] or r["stored_matches"] else " (STORED ROW DIFFERS)")),
             (f"  {'step':>4} {'node':>7} {'loc':>6} {'lon':>11} {'lat':>10} {'head':>6} "
              f"{'FBLR':>4} turn")]
    for s in r["steps"]:
        lon = f"{s['lon']:.6f}" if s["lon"] is not None else "-"
        lat = f"{s['lat']:.6f}" if s["lat"] is not None else "-"
        hd = f"{s['heading_deg']:.1f}" if s["heading_deg"] is not None else "-"
        turn = "" if s["turn"] is None else ("turn" if s["turn"] else "-")
        lines.append(f"  {s['step']:>4} {s['node_id']:>7} {s['location_id']:>6} {lon:>11} "
                     f"{lat:>10} {hd:>6} {s['bsd']:>4} {turn}")
    lines.append("  map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def _stats(args) -> dict[str, Any]:
    from bsdpipe.stages import routes as R

    v = _version(args)
    info = R.routes_info(v)
    lengths = {k: {"rows": e["rows"], "n_buckets": e["n_buckets"],
                   "nonempty_buckets": len(e["buckets"]), "bytes": e.get("bytes"),
                   "bytes_per_route": round(e["bytes"] / e["rows"], 3) if e.get("bytes") else None}
               for k, e in sorted(info["lengths"].items(), key=lambda kv: int(kv[0]))}
    return {"city": args.city, "version": v.name, "max_len": info["max_len"],
            "total": info["total"], "bytes": info.get("bytes"),
            "bytes_per_route": info.get("bytes_per_route"), "files": info.get("files"),
            "max_path_bits": info.get("max_path_bits"), "bucket_hash": info["bucket_hash"],
            "lengths": lengths}


def _render_stats(r: dict[str, Any]) -> str:
    lines = [(f"{r['city']} {r['version']}: {r['total']:,} routes of 1..{r['max_len']} nodes, "
              f"{r['bytes'] or 0:,} bytes ({r['bytes_per_route']} B/route), {r['files']} files, "
              f"path codes up to {r['max_path_bits']} bits"),
             f"  {'n':>3} {'routes':>12} {'buckets':>8} {'B/route':>8}"]
    for k, e in r["lengths"].items():
        lines.append(f"  {k:>3} {e['rows']:>12,} {e['nonempty_buckets']:>3}/{e['n_buckets']:<4} "
                     f"{e['bytes_per_route'] if e['bytes_per_route'] is not None else '-':>8}")
    lines.append("  map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def _build(args) -> dict[str, Any]:
    from bsdpipe.cli._common import config_from_args
    from bsdpipe.stages import routes as R
    from bsdpipe.store.warehouse import Warehouse

    v = Warehouse(args.warehouse).current(args.city)
    v.require("graph")
    cfg = config_from_args(args)
    from bsdpipe.stages.passes import build_routes

    build_routes(v, cfg, workers=args.workers)  # atomic stage; skipped if already built
    info = R.routes_info(v)
    return {"city": args.city, "version": v.name, "max_len": info.get("max_len"),
            "total": info.get("total"),
            "per_length": {k: d.get("rows") for k, d in (info.get("lengths") or {}).items()}}


def _render_build(r: dict[str, Any]) -> str:
    per = r["per_length"]
    show = "  ".join(f"n={k}:{per[k]}" for k in sorted(per, key=int) if int(k) in (1, 5, 10, 20, 30, 40))
    return f"{r['city']} {r['version']}: {r['total']} routes of 1..{r['max_len']} nodes\n  {show}"


def register(sub) -> None:
    p = sub.add_parser("routes", help="inspect a city's route warehouse (decode, stats)",
                       description="Inspect a city's route warehouse.")
    rsub = p.add_subparsers(dest="routes_command", metavar="COMMAND")
    d = command(rsub, "decode", _decode, "decode a route key (length, start, path) into its "
                "node sequence with locations, BSDs and turns", _render_decode)
    d.add_argument("--city", required=True, help="city name")
    d.add_argument("--length", type=int, required=True, help="route length n (nodes)")
    d.add_argument("--start", type=int, required=True, help="start node id")
    d.add_argument("--path", type=int, required=True, help="path code (mixed radix)")
    b = command(rsub, "build", _build, "build the route warehouse of the city's published version "
                "(e.g. an imported capture graph); skipped if it has one", _render_build)
    b.add_argument("--city", required=True, help="city name")
    b.add_argument("--max-len", type=int, help="longest route M (default 40)")
    b.add_argument("--workers", type=int, default=1, help="threads of the route search and writer")
    b.set_defaults(preset="paper", config=None)
    from bsdpipe.cli._locking import hold_city_lock

    hold_city_lock(b, "routes build", create=False)
    s = command(rsub, "stats", _stats, "route counts, buckets and bytes per length", _render_stats)
    s.add_argument("--city", required=True, help="city name")
