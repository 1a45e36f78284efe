"""``bsdpipe extended``: the paper's bsd+turns side by side with the extended methods
(log-likelihood + signed-turn database search, forward filter) on the same test routes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bsdpipe.cli import command


def _run(args) -> dict[str, Any]:
    from dataclasses import replace

    from bsdpipe.cli._common import load_config
    from bsdpipe.core.errors import ConfigError
    from bsdpipe.core.methods import EXTENDED_METHODS
    from bsdpipe.evaluate.extended import compare
    from bsdpipe.store.warehouse import Warehouse

    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in EXTENDED_METHODS]
    if bad:
        raise ConfigError(f"--methods: unknown {bad}; choose from {list(EXTENDED_METHODS)}.")
    for flag, val in (("--routes", args.routes), ("--tune-routes", args.tune_routes)):
        if val < 1:
            raise ConfigError(f"{flag} must be an integer >= 1, got {val}.")
    if not 0.0 <= args.max_false <= 100.0:
        raise ConfigError(f"--max-false is a percentage in [0, 100], got {args.max_false}.")
    file_cfg = load_config(args.config)
    cfg = replace(file_cfg.extended,
                  **{k: v for k, v in (("heading_noise_deg", args.heading_noise),
                                       ("heading_sigma_deg", args.heading_sigma)) if v is not None})
    ocfg = None
    if args.off_location:
        o = file_cfg.offmap
        spacing = args.spacing or (o.spacing_min_m, o.spacing_max_m)
        ocfg = replace(o, spacing_min_m=spacing[0], spacing_max_m=spacing[1],
                       position_noise_m=(o.position_noise_m if args.position_noise is None
                                         else args.position_noise),
                       heading_noise_deg=cfg.heading_noise_deg)
    v = Warehouse(args.warehouse).current(args.city)
    return compare(v, n_routes=args.routes, q=args.q, seed=args.seed, tune_seed=args.tune_seed,
                   n_tune=args.tune_routes, methods=methods, cfg=cfg,
                   off_location=args.off_location, offmap_cfg=ocfg,
                   max_false_pct=args.max_false)


def render_build(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate.extended import render_compare

    return render_compare(r)


def register(sub) -> None:
    p = command(sub, "extended", _run,
                "compare the paper's bsd+turns with the extended methods", render_build)
    p.add_argument("--city", required=True, help="city in the warehouse")
    p.add_argument("--routes", type=int, default=150, help="test routes (default 150)")
    p.add_argument("--q", type=float, default=0.75, help="simulated classifier accuracy")
    p.add_argument("--seed", type=int, default=0, help="seed of the test routes")
    p.add_argument("--tune-seed", type=int, default=None,
                   help="seed of the routes the thresholds are chosen on (default seed + 1000)")
    p.add_argument("--tune-routes", type=int, default=300, help="tuning routes (default 300)")
    p.add_argument("--max-false", type=float, default=1.0,
                   help="largest %% false localisations allowed on the tuning routes")
    p.add_argument("--methods", default="ll+signed,hmm,hmm+heading,hmm+odometry,hmm+viterbi",
                   help="extended methods (bsd+turns is always run)")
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
