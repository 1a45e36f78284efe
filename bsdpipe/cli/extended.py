"""``bsdpipe extended``: the paper's bsd+turns side by side with the extended methods
(log-likelihood + signed-turn database search, forward filter) on the same test routes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bsdpipe.cli import command


def flags() -> list:
    from bsdpipe.cli._experiment import names

    return [
        ("--routes", "routes", "routes.count", None),
        ("--tune-routes", "tune_routes", "routes.tuning_count", None),
        ("--seed", "seed", "routes.seed", None),
        ("--tune-seed", "tune_seed", "routes.tuning_seed", None),
        ("--q", "q", "world.q", None),
        ("--spacing", "spacing", "world.spacing_m", list),
        ("--position-noise", "position_noise", "world.position_noise_m", None),
        ("--heading-noise", "heading_noise", "world.heading_noise_deg", None),
        ("--heading-sigma", "heading_sigma", "assumptions.heading_sigma_deg", None),
        ("--max-false", "max_false", "threshold.max_false_pct", None),
        ("--methods", "methods", "methods", names),
    ]


def _run(args) -> dict[str, Any]:
    """``bsdpipe extended`` is ``bsdpipe evaluate --preset extended`` with these flags; the
    ``--config`` file's [extended] and [offmap] sections are the filters' other settings."""
    from bsdpipe.cli._common import load_config
    from bsdpipe.cli._experiment import flags_in_errors, resolve
    from bsdpipe.evaluate import experiment
    from bsdpipe.store.warehouse import Warehouse

    file_cfg = load_config(args.config)
    extra: dict[str, Any] = {}
    if args.off_location:
        extra["world.captures"] = "off"
    if args.config is not None:  # the file's noise settings unless a flag sets them
        extra["world.heading_noise_deg"] = file_cfg.extended.heading_noise_deg
        extra["assumptions.heading_sigma_deg"] = file_cfg.extended.heading_sigma_deg
        extra["world.position_noise_m"] = file_cfg.offmap.position_noise_m
        extra["world.spacing_m"] = [file_cfg.offmap.spacing_min_m, file_cfg.offmap.spacing_max_m]
    exp = resolve(args, flags(), extra)
    v = Warehouse(args.warehouse).current(args.city)
    with flags_in_errors(flags()):
        return experiment.run(v, exp, base=file_cfg)


def render_build(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate.extended import render_compare

    return render_compare(r)


def register(sub) -> None:
    from bsdpipe.cli._experiment import add_experiment_args

    p = command(sub, "extended", _run,
                "compare the paper's bsd+turns with the extended methods (bsdpipe evaluate "
                "--preset extended; every flag overrides one experiment key)", render_build)
    p.add_argument("--city", required=True, help="city in the warehouse")
    p.add_argument("--routes", type=int, help="test routes (preset: 150)")
    p.add_argument("--q", type=float, help="simulated classifier accuracy (preset: 0.75)")
    p.add_argument("--seed", type=int, help="seed of the test routes (preset: 0)")
    p.add_argument("--tune-seed", type=int, default=None,
                   help="seed of the routes the thresholds are chosen on (default seed + 1000)")
    p.add_argument("--tune-routes", type=int, help="tuning routes (preset: 300)")
    p.add_argument("--max-false", type=float,
                   help="largest %% false localisations allowed on the tuning routes")
    p.add_argument("--methods",
                   help="extended methods (bsd+turns is always run; preset: ll+signed,hmm,hmm+heading,"
                        "hmm+odometry,hmm+viterbi)")
    p.add_argument("--off-location", action="store_true",
                   help="captures off the map's locations (bsdpipe.localise.beyond.offmap)")
    p.add_argument("--spacing", type=float, nargs=2, default=None, metavar=("MIN", "MAX"),
                   help="capture spacing range in metres (off-location)")
    p.add_argument("--position-noise", type=float, default=None,
                   help="metres per axis (default [offmap] position_noise_m, 1.5)")
    p.add_argument("--config", type=Path, help="TOML file with [extended] and [offmap] sections "
                   "(flags override it)")
    p.add_argument("--heading-noise", type=float, default=None,
                   help="noise of observed heading changes, degrees")
    p.add_argument("--heading-sigma", type=float, default=None,
                   help="the motion model's heading-change sigma, degrees")
    add_experiment_args(p, "extended")
