"""``bsdpipe view``: one self-contained HTML page to step through a localisation."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bsdpipe.cli import command


def view_handler(args: argparse.Namespace) -> Any:
    from bsdpipe.analytics import resolve_version
    from bsdpipe.core.errors import InputError
    from bsdpipe.view import write_view

    if (args.run is None) == (args.locate is None):
        raise InputError("view: pass exactly one of --run RUN (an evaluation run) or --locate DIR "
                         "(the --out folder of `bsdpipe locate`).")
    if args.locate is not None:
        from bsdpipe.view import write_locate_view
        from bsdpipe.view.locate import read_locate_run

        r = read_locate_run(args.locate)
        city = args.city or r.get("city")
        v = resolve_version(warehouse=args.warehouse, city=city,
                            name=args.version or r.get("version"))
        res = write_locate_view(v, r, args.out or Path(args.locate) / "view.html")
    else:
        if args.city is None:
            raise InputError("view --run: give --city.")
        v = resolve_version(warehouse=args.warehouse, city=args.city, name=args.version)
        res = write_view(v, args.run, args.out, args.route, method=args.method,
                         setting=args.setting, criterion=args.criterion, delta=args.delta,
                         max_candidates=args.max_candidates)
    if args.screenshot:
        from bsdpipe.view.browser import screenshot

        shot = screenshot(res["out"], args.screenshot, args.step)
        res["screenshot"] = shot["png"]
        res["page_requests"] = shot["requests"]
    return res


def view_render(r: dict[str, Any]) -> str:
    at = (f"localised at step {r['localised_at']} ({'correct' if r['correct'] else 'wrong'})"
          if r["localised_at"] else "never localised")
    lines = [f"{r['out']} ({r['bytes']:,} bytes): {r['city']}/{r['version']} run {r['run']}, "
             f"route {r['route']}, {r['method']} {r['setting']}, {r['steps']} steps, {at}"]
    if r.get("screenshot"):
        lines.append(f"screenshot: {r['screenshot']}")
    lines.append(r["attribution"])
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "view", view_handler,
                "write one self-contained HTML page (no network needed) to step through a "
                "test route of an evaluation run (any method) or a `bsdpipe locate` run: map, "
                "true route, candidates, best route, localisation step", view_render)
    p.add_argument("--city", help="city name (with --locate: default the run's city)")
    p.add_argument("--version", help="published version (vNNNN) instead of current")
    p.add_argument("--run", help="evaluation run name (eval/<run>/)")
    p.add_argument("--locate", type=Path, metavar="DIR", help="a `bsdpipe locate --out` folder "
                   "(its locate.json) instead of an evaluation run; page default DIR/view.html")
    p.add_argument("--route", type=int,
                   help="test route id (default: the first one the method localised correctly)")
    p.add_argument("--method", help="method of the run (default bsd+turns; the extended "
                   "methods are shown with their best location per step)")
    p.add_argument("--setting", help="setting of the run, e.g. q=0.75 (default: the first)")
    p.add_argument("--criterion", help="localisation criterion (default: the run's)")
    p.add_argument("--delta", type=int, default=2,
                   help="show candidates up to this many bits worse than the best (default 2)")
    p.add_argument("--max-candidates", type=int, default=2000,
                   help="routes decoded per step for the candidate map (default 2000)")
    p.add_argument("--out", type=Path, help="output .html (default ./CITY-RUN-routeI.html)")
    p.add_argument("--screenshot", type=Path, metavar="FILE.png",
                   help="also open the page in headless Chromium and save a PNG")
    p.add_argument("--step", type=int, help="step shown in the screenshot (default: the "
                   "localisation step, else the last)")
