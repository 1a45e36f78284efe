"""``bsdpipe bench hmm``: forward-filter time per step on a city and on tiled copies of it.

The graph is tiled T times (disjoint copies of its nodes and edges, locations shifted so the
copies do not overlap: T x the states and moves). Per size, one filter runs over the same
observed sequence (a random route's estimated BSDs at q and its signed turns / heading
changes); the time of every ``step`` call is recorded and the median over all steps of
``repeats`` passes is reported, with the time per move (should stay flat: linear growth).
Also reported: per step the fastest of the passes (``step_ms_best``), which is robust to
other load on a shared machine. Target: <= 1 ms per step on London.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

from bsdpipe.cli import command
from bsdpipe.core.defaults import Q

TARGET_MS = 1.0


def tile(ga, times: int):
    """``times`` disjoint copies of a GraphArrays (locations shifted east by the extent)."""
    from bsdpipe.store.graph_io import GraphArrays

    if times < 1:
        from bsdpipe.core.errors import InputError

        raise InputError(f"tile: times must be >= 1, got {times}.")
    N, E, L = ga.n_nodes, ga.n_edges, ga.loc_xy.shape[0]
    k = np.arange(times)
    width = float(np.nanmax(ga.loc_xy[:, 0]) - np.nanmin(ga.loc_xy[:, 0]) + 100.0) \
        if np.isfinite(ga.loc_xy).any() else 0.0
    indptr = np.concatenate([[0], (ga.indptr[1:][None, :] + (k * E)[:, None]).ravel()])
    dst = (ga.dst[None, :] + (k * N)[:, None]).ravel().astype(np.int32)
    xy = np.concatenate([ga.loc_xy + np.array([i * width, 0.0]) for i in range(times)])
    return GraphArrays(
        node_location=(ga.node_location[None, :] + (k * L)[:, None]).ravel().astype(np.int32),
        bsd=np.tile(ga.bsd, times), indptr=indptr.astype(np.int64), dst=dst,
        turn=np.tile(ga.turn, times), heading=np.tile(ga.heading, times), loc_xy=xy,
        turn_threshold_deg=ga.turn_threshold_deg, turn_strict=ga.turn_strict)


def run_benchmark(version, tiles=(1, 10, 50), steps: int = 40, repeats: int = 3,
                  q: float = Q, seed: int = 0, motions=("signed", "heading")) -> dict[str, Any]:
    from bsdpipe.core.config import ExtendedConfig
    from bsdpipe.localise.beyond.hmm import ForwardFilter
    from bsdpipe.localise.beyond.observation import (
        ObservationModel,
        route_heading_changes,
        route_signs,
    )
    from bsdpipe.localise.beyond.runner import filter_config, make_observations
    from bsdpipe.store.graph_io import load_graph_arrays

    ga0 = load_graph_arrays(version)
    model = ObservationModel.symmetric(q)
    rng = np.random.default_rng(seed)
    # one route of `steps` nodes: a random walk without revisiting locations
    route = None
    for _ in range(1000):
        v = [int(rng.integers(ga0.n_nodes))]
        seen = {int(ga0.node_location[v[0]])}
        while len(v) < steps:
            nb = [int(w) for w in ga0.dst[ga0.indptr[v[-1]]:ga0.indptr[v[-1] + 1]]
                  if int(ga0.node_location[w]) not in seen]
            if not nb:
                break
            v.append(nb[int(rng.integers(len(nb)))])
            seen.add(int(ga0.node_location[v[-1]]))
        if len(v) == steps:
            route = np.array(v)
            break
    if route is None:
        from bsdpipe.core.errors import InputError

        raise InputError(f"bench hmm: no route of {steps} nodes found in this graph.")
    est = model.sample(ga0.bsd[route], rng)
    obs = make_observations(est, route_signs(ga0, route),
                            route_heading_changes(ga0, route) + rng.normal(0, 5, steps - 1))
    cfg = ExtendedConfig()
    rows = []
    for t in tiles:
        ga = tile(ga0, int(t))
        for motion in motions:
            t0 = time.perf_counter()
            ff = ForwardFilter(ga, model, filter_config(cfg, motion))
            build_s = time.perf_counter() - t0
            per_step, best_s = [], []
            for _ in range(repeats):
                alpha = ff.initial(obs[0])
                for o in obs[1:]:
                    a = time.perf_counter()
                    alpha, _ = ff.step(alpha, o)
                    b = time.perf_counter()
                    ff.best(alpha)
                    per_step.append(b - a)
                    best_s.append(time.perf_counter() - b)
            med = statistics.median(per_step)
            # best of the passes, per step, summed: robust to other load on a shared machine
            passes = np.array(per_step).reshape(repeats, -1)
            low = float(passes.min(axis=0).mean())
            rows.append({"tiles": int(t), "motion": motion, "nodes": ga.n_nodes,
                         "edges": ga.n_edges, "states": ff.S, "moves": int(ff.moves.frm.size),
                         "build_s": round(build_s, 3), "step_ms": round(1e3 * med, 4),
                         "step_ms_best": round(1e3 * low, 4),
                         "ns_per_move_best": round(1e9 * low / max(ff.moves.frm.size, 1), 2),
                         "best_ms": round(1e3 * statistics.median(best_s), 4),
                         "ns_per_move": round(1e9 * med / max(ff.moves.frm.size, 1), 2)})
    base = {r["motion"]: r["step_ms"] for r in rows if r["tiles"] == min(tiles)}
    for r in rows:
        r["x_vs_smallest"] = round(r["step_ms"] / base[r["motion"]], 2)
    london_ms = max(r["step_ms"] + r["best_ms"] for r in rows if r["tiles"] == 1) \
        if 1 in tiles else None
    return {"city": version.manifest().get("city"), "version": version.name, "steps": steps,
            "repeats": repeats, "rows": rows, "target_ms": TARGET_MS,
            "meets_target": None if london_ms is None else london_ms <= TARGET_MS}


def _run(args) -> dict[str, Any]:
    from bsdpipe.core.errors import InputError
    from bsdpipe.store.warehouse import Warehouse

    try:
        tiles = tuple(int(x) for x in args.tiles.split(",") if x.strip())
    except ValueError:
        raise InputError(f"`tiles` {args.tiles!r}: expected comma separated integers, "
                         "e.g. 1,10,50.") from None
    if not tiles or min(tiles) < 1:
        raise InputError(f"`tiles` {args.tiles!r}: tile counts must be integers >= 1.")
    for flag, val, lo in (("--steps", args.steps, 2), ("--repeats", args.repeats, 1)):
        if val < lo:
            raise InputError(f"{flag} must be an integer >= {lo}, got {val}.")
    return run_benchmark(Warehouse(args.warehouse).current(args.city), tiles=tiles,
                         steps=args.steps, repeats=args.repeats, q=args.q, seed=args.seed)


def render(r: dict[str, Any]) -> str:
    lines = [(f"bench hmm: {r['city']} {r['version']}, median over {r['steps'] - 1} steps x "
              f"{r['repeats']} passes"),
             (f"{'tiles':>5} {'motion':<8} {'nodes':>8} {'edges':>8} {'moves':>9} "
              f"{'step ms':>8} {'min ms':>8} {'best ms':>8} {'ns/move':>8} {'min ns':>7} "
              f"{'x':>6}")]
    for x in r["rows"]:
        lines.append(f"{x['tiles']:>5} {x['motion']:<8} {x['nodes']:>8} {x['edges']:>8} "
                     f"{x['moves']:>9} {x['step_ms']:>8.3f} {x['step_ms_best']:>8.3f} "
                     f"{x['best_ms']:>8.3f} {x['ns_per_move']:>8.2f} "
                     f"{x['ns_per_move_best']:>7.2f} {x['x_vs_smallest']:>6.2f}")
    if r["meets_target"] is not None:
        lines.append(f"target <= {r['target_ms']} ms per step (step + best) on the city: "
                     f"{'met' if r['meets_target'] else 'NOT met'}")
    lines.append("map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "hmm", _run, "forward-filter time per step on a city and tiled copies",
                render)
    p.add_argument("--city", default="london", help="city in the warehouse (default london)")
    p.add_argument("--tiles", default="1,10,50", help="comma-separated tile counts (default 1,10,50)")
    p.add_argument("--steps", type=int, default=40, help="observations per pass (default 40)")
    p.add_argument("--repeats", type=int, default=3, help="passes per size (default 3)")
    p.add_argument("--q", type=float, default=Q, help=f"simulated classifier accuracy (default {Q})")
    p.add_argument("--seed", type=int, default=0)
