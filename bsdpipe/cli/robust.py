"""``bsdpipe robust``: calibrated forward filters beside the paper's bsd+turns, with the
simulator's motion apart from the filter's, thresholds chosen on other routes and 95 %
intervals (``bsdpipe.evaluate.robust``)."""

from __future__ import annotations

from typing import Any

from bsdpipe.cli import command


def flags() -> list:
    from bsdpipe.cli._experiment import names, numbers

    def nums(flag: str, what: str):
        return lambda v: numbers(v, flag, what)

    return [
        ("--routes", "routes", "routes.count", None),
        ("--tune-routes", "tune_routes", "routes.tuning_count", None),
        ("--captures", "captures", "routes.length", None),
        ("--seed", "seed", "routes.seed", None),
        ("--test-routes", "test_routes", "routes.published", None),
        ("--folds", "folds", "routes.folds", None),
        ("--tune", "tune", "routes.tune", None),
        ("--tune-city", "tune_city", "routes.tune_city", None),
        ("--q", "q", "world.q", None),
        ("--motion", "motion", "world.motion", None),
        ("--capture", "capture", "world.captures", None),
        ("--estimates", "estimates", "world.estimates", names),
        ("--methods", "methods", "methods", names),
        ("--models", "models", "assumptions.models", names),
        ("--temperatures", "temperatures", "assumptions.temperatures",
         nums("--temperatures", "numbers (e.g. 1,1.5,2,3)")),
        ("--n-temp", "n_temp", "assumptions.n_temp", None),
        ("--calibration", "calibration", "assumptions.calibration", None),
        ("--radius", "radius", "assumptions.localise_radius_m", None),
        ("--odometry-sigmas", "odometry_sigmas", "assumptions.odometry_sigmas",
         nums("--odometry-sigmas", "metres (e.g. 0.7,1,1.4,2)")),
        ("--heading-sigmas", "heading_sigmas", "assumptions.heading_sigmas",
         nums("--heading-sigmas", "degrees (e.g. 6,8,10,14)")),
        ("--odometry-floors", "odometry_floors", "assumptions.odometry_floors",
         nums("--odometry-floors", "numbers in [0, 1) (e.g. 0,0.01,0.03,0.1)")),
        ("--advances", "advances", "assumptions.advances", names),
        ("--max-false", "max_false", "threshold.max_false_pct", None),
        ("--false-z", "false_z", "threshold.z", None),
        ("--at", "at", "threshold.at", None),
        ("--run", "run", "run", None),
    ]


def _run(args) -> dict[str, Any]:
    """``bsdpipe robust`` is ``bsdpipe evaluate --preset robust`` with these flags."""
    from bsdpipe.cli._experiment import flags_in_errors, resolve
    from bsdpipe.evaluate import experiment
    from bsdpipe.store.warehouse import Warehouse

    extra = {"world.observations": "estimated"} if args.estimates else {}
    exp = resolve(args, flags(), extra)
    v = Warehouse(args.warehouse).current(args.city)
    with flags_in_errors(flags()):
        return experiment.run(v, exp)


def render(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate.robust_report import render_text

    runs = r["runs"] if "runs" in r else [r]
    return "\n\n".join(render_text(x) for x in runs)


def register(sub) -> None:
    from bsdpipe.cli._experiment import add_experiment_args

    p = command(sub, "robust", _run,
                "calibrated forward filters (confusion / Markov errors / temperature) beside the "
                "paper's bsd+turns, motion simulated apart from the filter's assumptions, "
                "thresholds chosen on tuning routes, 95 %% intervals (bsdpipe evaluate --preset "
                "robust; every flag overrides one experiment key, defaults from the preset)",
                render)
    p.add_argument("--city", required=True, help="city in the warehouse")
    p.add_argument("--estimates", help="estimates table(s) in the version's estimates/ "
                   "(comma-separated: one evaluation each); a capture graph needs "
                   "--test-routes; on a map's graph without them, routes are drawn and "
                   "captured as for simulated estimates, and each capture gets the table's "
                   "estimate of its node")
    p.add_argument("--test-routes", help="published test routes (route_id, step, node_id), split "
                   "into --folds for cross-fitting")
    p.add_argument("--routes", type=int, help="drawn test routes (simulated "
                   "estimates; default 150)")
    p.add_argument("--tune-routes", type=int,
                   help="drawn tuning routes, seed + 1000 (default 300)")
    p.add_argument("--q", type=float,
                   help="simulated per-bit accuracy, and the 'assumed' model's (default 0.75)")
    p.add_argument("--seed", type=int, help="seed (routes, flips, motion noise)")
    p.add_argument("--motion", choices=("standard", "exact"),
                   help="standard: simulator and filter motion deliberately different; exact: "
                        "one node per capture, known to the filter")
    p.add_argument("--methods",
                   help="forward filters: hmm+heading, hmm+odometry, hmm+odometry+compass "
                        "(a compass bearing per capture), hmm+edge, hmm+field (positions "
                        "along the edges; hmm+field scores them against the map's BSD field)")
    p.add_argument("--models",
                   help="observation models: assumed (symmetric --q), confusion, markov, chain")
    p.add_argument("--max-false", type=float,
                   help="threshold rule: largest %% false on the tuning routes (default 1)")
    p.add_argument("--false-z", type=float,
                   help="threshold rule: the tuning false rate must meet --max-false with "
                        "one-sided confidence, Wilson upper bound at this z (default 1 = 84 %%; "
                        "0: the rate itself)")
    p.add_argument("--at", type=int,
                   help="threshold rule: most correct within this many captures (default 20)")
    p.add_argument("--temperatures",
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
    p.add_argument("--n-temp", type=int,
                   help="tuning routes the temperature is chosen on (the first N; default 300)")
    p.add_argument("--calibration", choices=("tuning-routes", "off-routes"),
                   help="what the observation model is fitted on: the tuning routes' captures "
                        "(default) or the locations off the reported routes")
    p.add_argument("--radius", type=float, default=None,
                   help="correctness (= confidence) radius in metres (default: 0, the location "
                        "itself, on the map's locations; 15 off them)")
    p.add_argument("--capture", choices=("on", "off"),
                   help="captures on the map's locations (default) or between them "
                        "(spacing 6-14 m, position noise 1.5 m; methods hmm+edge, hmm+field)")
    p.add_argument("--tune", choices=("drawn", "folds", "area"),
                   help="with --test-routes: tune on routes drawn on the same graph (default), "
                        "cross-fit over --folds of the published routes, or fit everything on "
                        "routes drawn on another area's graph (--tune-city; leave one area out)")
    p.add_argument("--tune-city", help="--tune area: the other area (a capture graph with "
                                       "estimates tables of the same names)")
    p.add_argument("--captures", type=int, help="captures per route (default 40)")
    p.add_argument("--folds", type=int, help="cross-fitting folds of --test-routes")
    p.add_argument("--run", help="run name (default: derived from the settings)")
    add_experiment_args(p, "robust")
