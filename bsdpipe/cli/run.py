"""``bsdpipe run``: the main job. Build the city's warehouse (skipped when unchanged) and run
the batch evaluation (150 test routes, q = 0.75, methods turns / bsd / bsd+turns)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from bsdpipe.cli import command
from bsdpipe.cli._common import add_config_args, config_from_args, parse_bbox


def _run(args):
    from bsdpipe.build import build_city, default_bbox, resolve_extract
    from bsdpipe.evaluate.run import evaluate_city
    from bsdpipe.store.warehouse import Warehouse

    cfg = config_from_args(args)
    # checked before the build, so that a bad --q / --routes does not wait for one
    lc = dataclasses.replace(cfg.localise, n_routes=args.routes, q=args.q, seed=args.seed)
    osm_path = resolve_extract(args.city, args.osm)
    bbox = parse_bbox(args.bbox) or default_bbox(args.city, osm_path)
    built = build_city(args.warehouse, args.city, osm_path, cfg, bbox, workers=args.workers)
    version = Warehouse(args.warehouse).current(args.city)
    ev = evaluate_city(version, lc, sweep=False)
    return {"build": built, "evaluation": ev}


def render_build(r) -> str:
    from bsdpipe.cli.build import render_build as build_render

    ev = r["evaluation"]
    out = [build_render(r["build"]), "", f"evaluation: {ev.get('path')}"]
    report = Path(ev["path"]) / "report.md" if ev.get("path") else None
    if report and report.exists():
        out.append(report.read_text())
    return "\n".join(out)


def register(sub) -> None:
    p = command(sub, "run", _run, "the main job: build the city (if changed) and evaluate "
                "localisation on test routes", render_build)
    p.add_argument("--city", default="london", help="registry city (default london)")
    p.add_argument("--osm", type=Path, help="OSM extract (default: located for the city)")
    p.add_argument("--bbox", help="clip box W,S,E,N in degrees (default: the registry's bbox); a negative "
                   "west edge needs the = form: --bbox=-0.1144,51.5106,-0.0885,51.5223")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--routes", type=int, default=150, help="test routes (default 150)")
    p.add_argument("--q", type=float, default=0.75, help="simulated classifier accuracy")
    p.add_argument("--seed", type=int, default=0)
    add_config_args(p)
