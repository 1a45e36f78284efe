"""``bsdpipe search``: the top-k routes for one observed BSD sequence (and turn pattern)."""

from __future__ import annotations

import time
from typing import Any

from bsdpipe.cli import command


def _handler(args) -> dict[str, Any]:
    from bsdpipe.search import answer_interpreted, parse_descriptor, parse_turns, search
    from bsdpipe.store.warehouse import Warehouse

    bsd = parse_descriptor(args.bsd)  # errors before touching the warehouse
    turns = parse_turns(args.turns, len(bsd))
    version = Warehouse(args.warehouse).current(args.city)
    answer_interpreted(1)  # one query in this process: numpy calls, no JIT start-up
    try:
        t0 = time.perf_counter()
        res = search(version, bsd, turns, k=args.k, engine=args.engine)
        seconds = time.perf_counter() - t0
    finally:
        answer_interpreted(0)  # (a duckdb-engine call leaves it unspent; a caller's later calls compile)
    rows = []
    for r in res.iter_rows(named=True):
        rows.append({"rank": r["rank"], "route_key": f"{r['start']}:{r['path']}",
                     "start": r["start"], "path": r["path"], "length": r["length"],
                     "hamming": r["hamming"], "end_node": r["end_node"],
                     "lon": r["lon"], "lat": r["lat"], "node_ids": r["node_ids"]})
    return {
        "city": args.city, "version": version.name, "engine": args.engine,
        "query": {"bsd": args.bsd, "turns": args.turns, "length": len(bsd), "k": args.k},
        "seconds": round(seconds, 6), "results": rows,
        "tie_order": "hamming, start, path ascending",
    }


def render_build(out: dict[str, Any]) -> str:
    q = out["query"]
    head = (f"{out['city']} {out['version']}: top {q['k']} routes of {q['length']} nodes for "
            f"{q['bsd']}" + (f" with turns {q['turns']}" if q["turns"] is not None else
                             " (no turn filter)") + f"  [{out['engine']}, "
            f"{out['seconds'] * 1000:.1f} ms]")
    if not out["results"]:
        return head + "\nno route of this length has this turn pattern."
    cols = (f"{'rank':>4}  {'route key (start:path)':<24} {'end lon':>11} {'end lat':>11}"
            f" {'hamming':>7}")
    lines = [head, cols]
    for r in out["results"]:
        lines.append(f"{r['rank']:>4}  {r['route_key']:<24} {r['lon']:>11.6f} {r['lat']:>11.6f}"
                     f" {r['hamming']:>7}")
    lines.append("map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "search", _handler,
                "top-k routes by Hamming distance of the BSD sequence (exact turn pattern "
                "with --turns)", render_build)
    p.add_argument("--city", required=True, help="city name in the warehouse, e.g. london")
    p.add_argument("--bsd", required=True,
                   help="observed BSDs, oldest first, comma separated FBLR tokens: 0000,0101,...")
    p.add_argument("--turns", default=None,
                   help="turn pattern, one 0/1 per step between BSDs (n-1 characters), e.g. "
                        "0100; omit for no turn filter")
    p.add_argument("-k", type=int, default=5, help="routes to return (default 5)")
    p.add_argument("--engine", choices=["numpy", "duckdb"], default="numpy",
                   help="search engine (same answers; default numpy)")
