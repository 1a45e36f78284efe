"""``bsdpipe export``: a warehouse layer as GeoParquet / GeoJSON / GeoPackage / GraphML."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bsdpipe.cli import command


def export_handler(args: argparse.Namespace) -> Any:
    from bsdpipe.analytics import resolve_version
    from bsdpipe.core.errors import InputError
    from bsdpipe.export import export_layer

    v = resolve_version(warehouse=args.warehouse, city=args.city, name=args.version)
    opts = {}
    if args.layer == "routes-sample":
        if not 0 <= args.seed < 2**63:
            raise InputError(f"--seed {args.seed}: the sampling seed must be an integer in "
                             "0..2^63-1.")
        opts = {"length": args.length, "n": args.n, "seed": args.seed}
    elif (args.length, args.n, args.seed) != (10, 100, 0):
        raise InputError("--length/--n/--seed apply to --layer routes-sample only.")
    return export_layer(v, args.layer, args.format, args.out, **opts)


def export_render(r: dict[str, Any]) -> str:
    size = f"{r['rows']} rows" if "rows" in r else f"{r['nodes']} nodes, {r['edges']} edges"
    return (f"{r['city']}/{r['version']} {r['layer']} -> {r['out']} ({r['format']}, {size}, "
            f"{r['bytes']:,} bytes)\n{r['attribution']}")


def register(sub) -> None:
    from bsdpipe.export import FORMATS, LAYERS

    p = command(sub, "export", export_handler,
                "write a layer of a city's warehouse (WGS84) for GIS tools: GeoParquet 1.1, "
                "GeoJSON, GeoPackage, or the directed node graph as GraphML", export_render)
    p.add_argument("--city", required=True, help="city name (its current version is read)")
    p.add_argument("--version", help="published version (vNNNN) instead of current")
    p.add_argument("--layer", required=True, choices=LAYERS, help="what to export")
    p.add_argument("--format", default="geoparquet", choices=FORMATS,
                   help="file format (default geoparquet); graphml needs --layer nodes|edges")
    p.add_argument("--out", type=Path,
                   help="output file (default <city>/exports/<version>/<layer>.<suffix>, beside the "
                        "versions: a published version is never written)")
    p.add_argument("--length", type=int, default=10, help="routes-sample: route length (nodes)")
    p.add_argument("--n", type=int, default=100, help="routes-sample: number of routes")
    p.add_argument("--seed", type=int, default=0, help="routes-sample: sampling seed")
