"""``bsdpipe bench cityfilter``: per-step cost of the fast (sparse, numba) forward filter on
whole cities, the dense filter beside it where it fits in the time.

Per city: ``routes`` long routes of ``steps`` captures (``bsdpipe.evaluate.longroutes``, seed
``seed``), simulated at q; per filter, ``repeats`` passes over all of them. One pass's cost
per step = its total filter time (step + best estimate, every capture including the dense
first ones) / (routes x steps); the figure reported is the median over the passes
(``mean_ms_per_step``), with the median single-step time and the median stored states. The
dense filters (``bsdpipe.localise.beyond.hmm`` / ``edge``) run the same captures in the same process (first
``dense_steps`` captures of each route, the expensive ones), so ratios compare like with like.
Targets: fast ``hmm+heading`` <= 5 ms per step on the city scale (Vancouver), ``hmm+edge``
<= 2 ms per step on London.
"""

from __future__ import annotations

import os
import statistics
import time
from typing import Any

import numpy as np

from bsdpipe.cli import command
from bsdpipe.core.defaults import Q

TARGETS_MS = {"city": 5.0, "edge_london": 2.0}
FILTERS = ("hmm", "hmm+heading", "hmm+odometry", "hmm+edge", "bsd+road+heading+compass")
#: every map layer with heading and compass (any ``bsd+...`` configuration without a prior of
#: ``bsdpipe.evaluate.cityscale`` may be named as a filter)
ALL_LAYERS_FILTER = ("bsd+road+oneway+lanes+signals+crossing+tree+shop+height+heading+"
                     "compass")


def _time_pass(ff, obs_list, steps: int) -> tuple[float, list[float], list[int]]:
    per, states = [], []
    for obs in obs_list:
        t0 = time.perf_counter()
        b = ff.initial(obs[0])
        ff.best(b)
        per.append(time.perf_counter() - t0)
        states.append(b.n_states if hasattr(b, "n_states") else int(np.count_nonzero(b)))
        for o in obs[1:steps]:
            t0 = time.perf_counter()
            nb_, lz = ff.step(b, o)
            b = nb_ if np.isfinite(lz) else ff.initial(o)
            ff.best(b)
            per.append(time.perf_counter() - t0)
            states.append(b.n_states if hasattr(b, "n_states") else int(np.count_nonzero(b)))
    return float(sum(per)), per, states


def run_benchmark(versions: dict[str, Any], routes: int = 10, steps: int = 200, repeats: int = 3,
                  q: float = Q, seed: int = 3, dense_steps: int = 20,
                  filters=FILTERS, prune_mass: float = 1e-6) -> dict[str, Any]:
    from bsdpipe.core.config import ExtendedConfig
    from bsdpipe.evaluate import cityscale as cs
    from bsdpipe.evaluate.longroutes import draw_long_routes
    from bsdpipe.localise.beyond.edge import EdgeFilter, EdgeFilterConfig
    from bsdpipe.localise.beyond.fastedge import FastEdgeFilter
    from bsdpipe.localise.beyond.fastfilter import fast_filter_for
    from bsdpipe.localise.beyond.hmm import ForwardFilter
    from bsdpipe.localise.beyond.observation import ObservationModel
    from bsdpipe.localise.beyond.runner import filter_config
    from bsdpipe.stages.layers import load_layers
    from bsdpipe.store.graph_io import load_graph_arrays

    cfg = ExtendedConfig()
    model = ObservationModel.symmetric(q)
    rows = []
    for city, version in versions.items():
        ga = load_graph_arrays(version)
        rt, _ = draw_long_routes(ga, routes, steps, seed)
        names = sorted({x for f in filters if f.startswith("bsd")
                        for x in cs.config_spec(f)["layers"]})
        layers = load_layers(version, ga, names)
        rs = cs.simulate(ga, rt.nodes, cs.Simulation(q=q, q_layer=q), seed, layers, {})
        for name in filters:
            if name == "hmm+edge" and ga.n_nodes > 50_000:
                continue  # its move table (every walk <= 31 m per 2.5 m position) is GBs here
            spec = {"hmm": (["signed"], "signed", False), "hmm+heading": (["heading"], "heading",
                    False), "hmm+odometry": (["heading", "odometry"], "heading", True),
                    "hmm+edge": (["heading", "odometry"], None, None)}.get(name)
            t0 = time.perf_counter()
            if name.startswith("bsd"):
                fast = cs.make_filter(ga, model, name, cs.Assumptions(prune_mass=prune_mass),
                                      layers, q)
                sp = cs.config_spec(name)
                motion, dense = sp["motion"], None
                lay = [x for x in layers if x[0] in sp["layers"]]
            elif name == "hmm+edge":
                ecfg = EdgeFilterConfig(distance_sigma_m=cfg.edge_sigma_m)
                fast = FastEdgeFilter(ga, model, ecfg, prune_mass)
                dense = (EdgeFilter, ga, model, ecfg)
                motion, lay = spec[0], []
            else:
                fc = filter_config(cfg, spec[1], spec[2])
                fast = fast_filter_for(ga, model, fc, prune_mass)
                dense = (ForwardFilter, ga, model, fc)
                motion, lay = spec[0], []
            build_s = time.perf_counter() - t0
            obs = [cs.observations(rs, r, lay, motion) for r in range(routes)]
            _time_pass(fast, obs[:1], 3)  # compile / warm
            totals, per_all, st_all = [], [], []
            for _ in range(repeats):
                tot, per, st = _time_pass(fast, obs, steps)
                totals.append(tot)
                per_all += per
                st_all += st
            mean_ms = 1e3 * statistics.median(totals) / (routes * steps)
            row = {"city": city, "filter": name, "nodes": ga.n_nodes, "states": fast.S,
                   "moves": fast.n_moves, "build_s": round(build_s, 2),
                   "fast_mean_ms_per_step": round(mean_ms, 3),
                   "fast_median_step_ms": round(1e3 * statistics.median(per_all), 4),
                   "median_states": int(statistics.median(st_all)),
                   "fast_first_steps_ms": round(1e3 * float(np.mean(
                       np.array(per_all).reshape(repeats * routes, steps)[:, :dense_steps])), 3)}
            if dense is not None:
                df = dense[0](*dense[1:])
                dt = []
                for _ in range(repeats):
                    tot, _, _ = _time_pass(df, obs[:max(1, routes // 5)], dense_steps)
                    dt.append(tot)
                n = max(1, routes // 5) * dense_steps
                row["dense_first_steps_ms"] = round(1e3 * statistics.median(dt) / n, 3)
                row["dense_over_fast_first_steps"] = round(
                    row["dense_first_steps_ms"] / max(row["fast_first_steps_ms"], 1e-9), 1)
            rows.append(row)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"routes": routes, "steps": steps, "repeats": repeats, "q": q, "seed": seed,
            "prune_mass": prune_mass, "rows": rows, "targets_ms": TARGETS_MS,
            "load_average_1min": None if load is None else round(load, 2),
            "cpus": os.cpu_count()}


def _run(args) -> dict[str, Any]:
    from bsdpipe.core.errors import InputError
    from bsdpipe.store.warehouse import Warehouse

    cities = [c.strip() for c in args.cities.split(",") if c.strip()]
    if not cities:
        raise InputError("`cities`: give at least one city, e.g. london,vancouver.")
    for flag, val, lo in (("--routes", args.routes, 1), ("--steps", args.steps, 2),
                          ("--repeats", args.repeats, 1)):
        if val < lo:
            raise InputError(f"{flag} must be an integer >= {lo}, got {val}.")
    wh = Warehouse(args.warehouse)
    versions = {c: wh.current(c) for c in cities}
    filters = tuple(f.strip() for f in args.filters.split(",") if f.strip())
    from bsdpipe.core.errors import ConfigError
    from bsdpipe.evaluate.cityscale import config_spec

    bad = []
    for f in filters:
        if f in FILTERS:
            continue
        try:
            if not f.startswith("bsd") or "prior" in config_spec(f):
                bad.append(f)
        except ConfigError:
            bad.append(f)
    if bad:
        raise InputError(f"`filters`: unknown {bad}; choose from {list(FILTERS)} or a "
                         "`bsd+...` configuration without a prior (bsdpipe cityscale).")
    return run_benchmark(versions, routes=args.routes, steps=args.steps, repeats=args.repeats,
                         q=args.q, seed=args.seed, filters=filters, prune_mass=args.prune_mass)


def render(r: dict[str, Any]) -> str:
    lines = [(f"bench cityfilter: {r['routes']} routes x {r['steps']} captures, median of "
              f"{r['repeats']} passes, q={r['q']}, prune_mass={r['prune_mass']} "
              f"(load average {r['load_average_1min']} on {r['cpus']} CPUs)"),
             (f"{'city':<10} {'filter':<26} {'states':>8} {'ms/step':>8} {'median':>8} "
              f"{'states~':>8} {'first20':>8} {'dense20':>8} {'x':>6}")]
    for x in r["rows"]:
        lines.append(f"{x['city']:<10} {x['filter']:<26} {x['states']:>8} "
                     f"{x['fast_mean_ms_per_step']:>8.3f} {x['fast_median_step_ms']:>8.4f} "
                     f"{x['median_states']:>8} {x['fast_first_steps_ms']:>8.3f} "
                     f"{x.get('dense_first_steps_ms', float('nan')):>8.3f} "
                     f"{x.get('dense_over_fast_first_steps', float('nan')):>6.1f}")
    lines.append("ms/step: whole passes (every capture) / (routes x captures); first20 / dense20: "
                 "the first 20 captures of each route, fast / dense, same process")
    lines.append(f"targets: {r['targets_ms']['city']} ms per step city scale, "
                 f"{r['targets_ms']['edge_london']} ms per step hmm+edge London")
    lines.append("map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "cityfilter", _run,
                "fast forward filter: per-step cost on whole cities (dense beside)", render)
    p.add_argument("--cities", default="london,vancouver",
                   help="comma-separated cities in the warehouse (default london,vancouver)")
    p.add_argument("--routes", type=int, default=10, help="routes per city (default 10)")
    p.add_argument("--steps", type=int, default=200, help="captures per route (default 200)")
    p.add_argument("--repeats", type=int, default=3, help="passes (default 3)")
    p.add_argument("--q", type=float, default=Q, help=f"simulated classifier accuracy (default {Q})")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--prune-mass", type=float, default=1e-6,
                   help="mass the pruning may drop per step (default 1e-6)")
    p.add_argument("--filters", default=",".join(FILTERS),
                   help=f"comma-separated filters (default {','.join(FILTERS)})")
