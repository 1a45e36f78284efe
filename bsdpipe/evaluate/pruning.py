"""The pruning rule of the fast filter at city scale: the largest eps of pruned posterior
mass per step that changes no tuning route's first fix (``bsdpipe cityscale tune-pruning``)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from bsdpipe.evaluate.cityscale import (
    Assumptions,
    Simulation,
    config_spec,
    make_filter,
    run_config,
    simulate,
)
from bsdpipe.evaluate.inputs import simulate_estimates
from bsdpipe.evaluate.longroutes import draw_long_routes
from bsdpipe.localise.beyond.observation import calibrate
from bsdpipe.stages.layers import load_layers
from bsdpipe.store.graph_io import load_graph_arrays

PRUNE_GRID = (1e-9, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3)


def tune_pruning(version: Any, config: str, n_routes: int = 40, length: int = 100,
                 seed: int = 2, threshold: float = 0.99, grid=PRUNE_GRID,
                 sim: Simulation | None = None, ass: Assumptions | None = None
                 ) -> dict[str, Any]:
    """Pruning rule: run ``config`` on tuning routes (seed ``seed``) with every eps of
    ``grid``; the chosen eps is the largest whose first-localised step and correctness (at
    ``threshold``) equal those of the smallest eps on every route. Returns the table."""
    sim = sim or Simulation()
    ass = ass or Assumptions()
    ga = load_graph_arrays(version)
    layers = load_layers(version, ga, sorted(config_spec(config)["layers"]))
    routes, info = draw_long_routes(ga, n_routes, length, seed)
    u = np.random.default_rng([seed, 0xCA1]).random((ga.n_nodes, 1, 4))
    model = calibrate(ga.bsd, simulate_estimates(ga.bsd[:, None], *sim.bsd_q, u)[:, 0])
    rs = simulate(ga, routes.nodes, sim, seed, layers, info)
    rows, ref = [], None
    for eps in sorted(grid):
        ff = make_filter(ga, model, config, replace(ass, prune_mass=eps), layers, sim)
        run = run_config(ff, rs, config, layers)
        f, ok = run.first(threshold)
        if ref is None:
            ref = (f, ok)
        same = int(np.sum((f == ref[0]) & (ok == ref[1])))
        rows.append({"prune_mass": eps, "same_routes": same, "routes": n_routes,
                     "mean_ms_per_step": round(1e3 * float(run.seconds.mean()), 3),
                     "median_states_10": int(np.median(run.states[:, min(9, length - 1)])),
                     "localised_pct": round(100 * float(np.mean(f > 0)), 1),
                     "false_pct": round(100 * float(np.mean((f > 0) & ~ok)), 1)})
    agree = [r["prune_mass"] for r in rows if r["same_routes"] == n_routes]
    return {"config": config, "threshold": threshold, "seed": seed, "rows": rows,
            "chosen": max(agree), "rule": "largest eps with every tuning route's first "
            "localised step and correctness equal to the smallest eps's"}
