"""``bsdpipe run``: the main job. Build the city's warehouse (skipped when unchanged) and run
the batch evaluation (the ``paper`` experiment preset: 150 test routes, q = 0.75, methods
turns / bsd / bsd+turns)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from bsdpipe.cli import command
from bsdpipe.cli._common import add_config_args, config_from_args
from bsdpipe.core.defaults import Q


def _run(args):
    from bsdpipe.build import build_city
    from bsdpipe.cli.build import identity_from_args
    from bsdpipe.evaluate import experiment
    from bsdpipe.store.warehouse import Warehouse

    cfg = config_from_args(args)
    # checked before the build, so that a bad --q / --routes does not wait for one
    dataclasses.replace(cfg.localise, n_routes=args.routes, q=args.q, seed=args.seed)
    ident = identity_from_args(args)
    lc = dataclasses.replace(ident.cfg.localise, n_routes=args.routes, q=args.q, seed=args.seed)
    built = build_city(args.warehouse, args.city, ident.osm_path, ident.cfg, ident.bbox,
                       workers=args.workers, identity=ident)
    version = Warehouse(args.warehouse).current(args.city)
    exp = experiment.resolve("paper", overrides={"routes.count": lc.n_routes, "world.q": lc.q,
                                                 "routes.seed": lc.seed})
    ev = experiment.run(version, exp, base=ident.cfg)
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
    from bsdpipe.cli.build import add_identity_args

    p = command(sub, "run", _run, "the main job: build the city (if changed) and evaluate "
                "localisation on test routes", render_build)
    p.add_argument("--city", default="london", help="registry city (default london)")
    add_identity_args(p)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--routes", type=int, default=150, help="test routes (default 150)")
    p.add_argument("--q", type=float, default=Q, help=f"simulated classifier accuracy (default {Q})")
    p.add_argument("--seed", type=int, default=0)
    add_config_args(p)
