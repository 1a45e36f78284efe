"""``bsdpipe robust``: calibrated forward filters beside the paper's bsd+turns, with the
simulator's motion apart from the filter's, thresholds chosen on other routes and 95 %
intervals (``bsdpipe.evaluate.robust``)."""

from __future__ import annotations

from typing import Any

from bsdpipe.cli import command


def _run(args) -> dict[str, Any]:
    from bsdpipe.core.errors import InputError
    from bsdpipe.evaluate.robust import RobustConfig, evaluate_area
    from bsdpipe.evaluate.robust_report import default_run, write_report
    from bsdpipe.store.warehouse import Warehouse

    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    models = tuple(m.strip() for m in args.models.split(",") if m.strip())
    temps = _numbers(args.temperatures, "--temperatures", "numbers (e.g. 1,1.5,2,3)",
                     empty_ok=False)
    sigmas = _numbers(args.odometry_sigmas, "--odometry-sigmas", "metres (e.g. 0.7,1,1.4,2)")
    headings = _numbers(args.heading_sigmas, "--heading-sigmas", "degrees (e.g. 6,8,10,14)")
    floors = _numbers(args.odometry_floors, "--odometry-floors",
                      "numbers in [0, 1) (e.g. 0,0.01,0.03,0.1)")
    try:
        advances = tuple(tuple(float(p) for p in a.split("/")) for a in
                         args.advances.split(",")) if args.advances else ()
        if any(len(a) != 3 for a in advances):
            raise ValueError
    except ValueError:
        raise InputError(f"--advances {args.advances!r}: comma-separated P0/P1/P2 triples "
                         "(e.g. 0.05/0.90/0.05,0.05/0.85/0.10).") from None
    cfg = RobustConfig(motion=args.motion, q=args.q, max_false_pct=args.max_false,
                       false_z=args.false_z,
                       at=args.at, temperatures=temps, radius_m=args.radius, width=args.captures,
                       n_routes=args.routes, n_tune=args.tune_routes, seed=args.seed,
                       folds=args.folds, methods=methods, models=models,
                       calibration=args.calibration, capture=args.capture, tune=args.tune,
                       n_temp=args.n_temp, odometry_sigmas=sigmas,
                       heading_sigmas=headings, advances=advances,
                       odometry_floors=floors)
    v = Warehouse(args.warehouse).current(args.city)
    names = [n.strip() for n in args.estimates.split(",")] if args.estimates else [None]
    out = []
    for name in names:
        s = evaluate_area(v, cfg, estimates=name, test_routes=args.test_routes)
        out.append(write_report(v, s, args.run or default_run(cfg, name)
                                if len(names) == 1 else default_run(cfg, name)))
    return out[0] if len(out) == 1 else {"runs": out}


def _render(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate.robust_report import render_text

    runs = r["runs"] if "runs" in r else [r]
    return "\n\n".join(render_text(x) for x in runs)


def register(sub) -> None:
    p = command(sub, "robust", _run,
                "calibrated forward filters (confusion / Markov errors / temperature) beside the "
                "paper's bsd+turns, motion simulated apart from the filter's assumptions, "
                "thresholds chosen on tuning routes, 95 %% intervals", _render)
    p.add_argument("--city", required=True, help="city in the warehouse")
    p.add_argument("--estimates", help="estimates table(s) in the version's estimates/ "
                   "(comma-separated: one evaluation each); a capture graph needs "
                   "--test-routes; on a map's graph without them, routes are drawn and "
                   "captured as for simulated estimates, and each capture gets the table's "
                   "estimate of its node")
    p.add_argument("--test-routes", help="published test routes (route_id, step, node_id), split "
                   "into --folds for cross-fitting")
    p.add_argument("--routes", type=int, default=150, help="drawn test routes (simulated "
                   "estimates; default 150)")
    p.add_argument("--tune-routes", type=int, default=300,
                   help="drawn tuning routes, seed + 1000 (default 300)")
    p.add_argument("--q", type=float, default=0.75,
                   help="simulated per-bit accuracy, and the 'assumed' model's (default 0.75)")
    p.add_argument("--seed", type=int, default=0, help="seed (routes, flips, motion noise)")
    p.add_argument("--motion", default="standard", choices=("standard", "exact"),
                   help="standard: simulator and filter motion deliberately different; exact: "
                        "one node per capture, known to the filter")
    p.add_argument("--methods", default="hmm+heading,hmm+odometry",
                   help="forward filters: hmm+heading, hmm+odometry, hmm+odometry+compass "
                        "(a compass bearing per capture), hmm+edge, hmm+field (positions "
                        "along the edges; hmm+field scores them against the map's BSD field)")
    p.add_argument("--models", default="assumed,confusion,markov",
                   help="observation models: assumed (symmetric --q), confusion, markov")
    p.add_argument("--max-false", type=float, default=1.0,
                   help="threshold rule: largest %% false on the tuning routes (default 1)")
    p.add_argument("--false-z", type=float, default=1.0,
                   help="threshold rule: the tuning false rate must meet --max-false with "
                        "one-sided confidence, Wilson upper bound at this z (default 1 = 84 %%; "
                        "0: the rate itself)")
    p.add_argument("--at", type=int, default=20,
                   help="threshold rule: most correct within this many captures (default 20)")
    p.add_argument("--temperatures", default="0.7,1,1.4,2",
                   help="temperatures tried on the tuning routes (default 0.7,1,1.4,2)")
    p.add_argument("--odometry-sigmas",
                   help="odometry sigmas (metres) the filter may assume, chosen on the first "
                        "--n-temp tuning routes before the temperature (e.g. 0.7,1,1.4,2; "
                        "default: the motion preset's)")
    p.add_argument("--heading-sigmas",
                   help="heading-change sigmas (degrees) the filter may assume, chosen after "
                        "the odometry sigma on the same routes (e.g. 6,8,10,14; default: the "
                        "motion preset's)")
    p.add_argument("--odometry-floors",
                   help="floors added to the odometry Gaussian (a wider tail) the node filters "
                        "may assume, chosen after the heading sigma (e.g. 0,0.01,0.03,0.1; "
                        "default 0)")
    p.add_argument("--advances",
                   help="advance probabilities P0/P1/P2 (0, 1, 2 nodes per capture) the node "
                        "filters may assume, chosen after the heading sigma (e.g. "
                        "0.05/0.90/0.05,0.05/0.85/0.10; default: the motion preset's)")
    p.add_argument("--n-temp", type=int, default=300,
                   help="tuning routes the temperature is chosen on (the first N; default 300)")
    p.add_argument("--calibration", default="tuning-routes", choices=("tuning-routes", "off-routes"),
                   help="what the observation model is fitted on: the tuning routes' captures "
                        "(default) or the locations off the reported routes")
    p.add_argument("--radius", type=float, default=None,
                   help="correctness (= confidence) radius in metres (default: 0, the location "
                        "itself, on the map's locations; 15 off them)")
    p.add_argument("--capture", default="on", choices=("on", "off"),
                   help="captures on the map's locations (default) or between them "
                        "(spacing 6-14 m, position noise 1.5 m; methods hmm+edge, hmm+field)")
    p.add_argument("--tune", default="drawn", choices=("drawn", "folds"),
                   help="with --test-routes: tune on routes drawn on the same graph (default) "
                        "or cross-fit over --folds of the published routes")
    p.add_argument("--captures", type=int, default=40, help="captures per route (default 40)")
    p.add_argument("--folds", type=int, default=2, help="cross-fitting folds of --test-routes")
    p.add_argument("--run", help="run name (default: derived from the settings)")


def _numbers(value: str | None, flag: str, what: str, empty_ok: bool = True
             ) -> tuple[float, ...]:
    """A comma-separated option as floats (() when not given and ``empty_ok``); one clear
    error otherwise."""
    from bsdpipe.core.errors import InputError

    if not value and empty_ok:
        return ()
    try:
        return tuple(float(x) for x in (value or "").split(","))
    except ValueError:
        raise InputError(f"{flag} {value!r}: comma-separated {what}.") from None
