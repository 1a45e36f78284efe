"""``bsdpipe cityscale``: localisation over long routes on a whole city with the fast filter.

- ``bsdpipe cityscale run --city C [--routes 150 --length 200 --configs ...]``: test and
  tuning routes, every configuration and the paper's method; writes the evaluation artifact
  ``<city>/artifacts/eval/cityscale-<name>/`` (results.json, report.md,
  localised_vs_length.png).
- ``bsdpipe cityscale report --cities a,b,c --name RUN --out DIR``: one report and one figure
  over the runs of several cities, with the per-feature information table.
- ``bsdpipe cityscale prune --city C --config NAME``: the pruning rule's tuning table.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bsdpipe.cli import command


def _q_layers(text: str) -> dict[str, float]:
    """``--q-layers name=q,...``: per-layer simulated accuracy."""
    from bsdpipe.core.defaults import Q_RANGE
    from bsdpipe.core.errors import ConfigError
    from bsdpipe.stages.layers import LAYERS

    out: dict[str, float] = {}
    for item in [x.strip() for x in text.split(",") if x.strip()]:
        name, _, val = item.partition("=")
        try:
            q = float(val)
        except ValueError:
            q = float("nan")
        if name not in LAYERS or not Q_RANGE[0] <= q <= Q_RANGE[1]:
            raise ConfigError(f"--q-layers: {item!r} must be LAYER=Q with a layer of "
                              f"{list(LAYERS)} and Q in [0.5, 1].")
        out[name] = q
    return out


def _rule(name: str) -> tuple[int, str]:
    from bsdpipe.evaluate.cityscale import RULES

    hold, bound = RULES[name]
    return hold, "wilson" if bound == "wilson95" else "point"


def flags() -> list:
    from bsdpipe.cli._experiment import names

    return [
        ("--routes", "routes", "routes.count", None),
        ("--length", "length", "routes.length", None),
        ("--seed", "seed", "routes.seed", None),
        ("--tune-seed", "tune_seed", "routes.tuning_seed", None),
        ("--tune-routes", "tune_routes", "routes.tuning_count", None),
        ("--q", "q", "world.q", None),
        ("--q-junction", "q_junction", "world.q_junction", None),
        ("--q-gap", "q_gap", "world.q_gap", None),
        ("--q-layer", "q_layer", "world.q_layer", None),
        ("--q-layers", "q_layers", "world.q_layers", _q_layers),
        ("--configs", "configs", "methods", names),
        ("--prune-mass", "prune_mass", "assumptions.prune_mass", None),
        ("--radius", "radius", "assumptions.localise_radius_m", None),
        ("--max-false", "max_false", "threshold.max_false_pct", None),
        ("--name", "name", "run", lambda n: f"cityscale-{n}"),
    ]


def _run(args) -> dict[str, Any]:
    """``bsdpipe cityscale run`` is ``bsdpipe evaluate --preset cityscale`` with these flags."""
    from bsdpipe.cli._experiment import flags_in_errors, resolve
    from bsdpipe.evaluate import experiment
    from bsdpipe.store.warehouse import Warehouse

    extra: dict[str, Any] = {}
    if args.rule is not None:
        extra["threshold.hold"], extra["threshold.bound"] = _rule(args.rule)
    if args.no_paper:
        extra["paper_baseline"] = False
    exp = resolve(args, flags(), extra)
    version = Warehouse(args.warehouse).current(args.city)
    with flags_in_errors(flags()):
        return experiment.run(version, exp)


def render(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate import cityscale_report as report

    city = r.get("city") or "city"
    lines = [f"{city} {r['version']}: {r['routes']} routes x {r['length']} captures, "
             f"{r['seconds']} s", *report.city_table(r)]
    if "path" in r:
        lines.append(f"written: {r['path']}")
    lines.append(report.OSM_CREDIT)
    return "\n".join(lines)


SWEEP_Q = (0.65, 0.75, 0.85, 0.95)
ALL_LAYERS = ("road", "oneway", "lanes", "signals", "crossing", "tree", "shop", "height")
#: layers reported beside "all layers" (left / right of travel)
SIDE_LAYERS = ("open",)


def feature_rows(version: Any, q: float, n_walks: int = 200_000) -> list[dict[str, Any]]:
    """The per-feature information rows of a city: the BSD, every map layer, the BSD with
    road class and one-way, the BSD with the eight layers of ``ALL_LAYERS`` and with those and
    the open-ground layer, the BSD x turn class; each with the
    channel information at the sweep's accuracies (``SWEEP_Q``, the BSD at q throughout)."""
    from bsdpipe.evaluate import information as inf
    from bsdpipe.localise.beyond.observation import ObservationModel
    from bsdpipe.stages.layers import bit_table, layer_codes, load_layers
    from bsdpipe.store.graph_io import load_graph_arrays

    ga = load_graph_arrays(version)
    bsd_t = ObservationModel.symmetric(q).likelihood_table()
    layers = load_layers(version, ga, list(ALL_LAYERS) + list(SIDE_LAYERS))
    feats: dict[str, Any] = {"bsd": (ga.bsd, 16, bsd_t)}
    for name, vals, bits in layers:
        feats[name] = (vals, 1 << bits, bit_table(bits, q))
    combos = {"bsd+road+oneway": ["road", "oneway"], "bsd+all layers": list(ALL_LAYERS),
              "bsd+all layers+open": list(ALL_LAYERS) + list(SIDE_LAYERS)}
    for cname, names in combos.items():
        use = [x for x in layers if x[0] in names]
        feats[cname] = (layer_codes(ga.bsd, use), 1 << (4 + sum(b for _, _, b in use)),
                        [bsd_t] + [bit_table(b, q) for _, _, b in use])
    rows = inf.feature_table(ga, feats, n_walks=n_walks)
    for r in rows:
        vals, _, _ = feats[r["feature"]]
        sweep = {}
        for qq in SWEEP_Q:
            if r["feature"] == "bsd":
                sweep[str(qq)] = r["channel_bits_per_capture"]
                continue
            use = ([x for x in layers if x[0] in combos[r["feature"]]]
                   if r["feature"] in combos else [x for x in layers if x[0] == r["feature"]])
            tabs = [bit_table(b, qq) for _, _, b in use]
            if r["feature"] in combos:
                tabs = [bsd_t] + tabs
            sweep[str(qq)] = round(inf.channel_bits_factored(vals, tabs), 4)
        r["channel_bits_by_q"] = sweep
    er = inf.entropy_rate(ga, ga.bsd, 16, 4, n_walks, with_turns=True)
    rows.append({"feature": "bsd x signed turn", "values": 48, "entropy_bits": er["h_bits"][0],
                 "top_share": float("nan"), "channel_bits_per_capture": float("nan"),
                 "h_k_bits": er["h_bits"], "new_bits_per_step_est": float("nan"),
                 "walks": er["samples"]})
    return rows


def _report(args) -> dict[str, Any]:
    from bsdpipe.core.errors import InputError
    from bsdpipe.evaluate import cityscale_report as report
    from bsdpipe.store.artifacts import resolve
    from bsdpipe.store.warehouse import Warehouse

    wh = Warehouse(args.warehouse)
    results, features = {}, {}
    for c in [x.strip() for x in args.cities.split(",") if x.strip()]:
        v = wh.current(c)
        folder, _ = resolve(v, "eval", f"cityscale-{args.name}")
        f = (folder or v.path / "missing") / "results.json"
        if not f.is_file():
            raise InputError(f"{f}: no such run; run `bsdpipe cityscale run --city {c} "
                             f"--name {args.name}` first.")
        results[c] = json.loads(f.read_text())
        if not args.no_features:
            features[c] = feature_rows(v, float(results[c]["simulation"]["q"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp_md, tmp_png = out / ".report.md.tmp", out / ".localised_vs_length.png.tmp.png"
    tmp_md.write_text(report.markdown(results, features or None))
    report.plot_localised(results, tmp_png)
    tmp_md.replace(out / "report.md")
    tmp_png.replace(out / "localised_vs_length.png")
    (out / "features.json").write_text(json.dumps(features, indent=1, default=str))
    return {"report": str(out / "report.md"), "figure": str(out / "localised_vs_length.png"),
            "cities": list(results), "features": features}


def _prune(args) -> dict[str, Any]:
    from bsdpipe.evaluate.cityscale import config_spec
    from bsdpipe.evaluate.pruning import tune_pruning
    from bsdpipe.store.warehouse import Warehouse

    config_spec(args.config)
    v = Warehouse(args.warehouse).current(args.city)
    return tune_pruning(v, args.config, n_routes=args.routes, length=args.length,
                        seed=args.seed, threshold=args.threshold)


def register(sub) -> None:
    from bsdpipe.cli._experiment import add_experiment_args
    from bsdpipe.evaluate.cityscale import CONFIGS, RULES

    p = sub.add_parser("cityscale", help="long-route localisation on a whole city (fast filter)",
                       description="Long-route localisation on a whole city with the fast "
                                   "forward filter, the paper's method beside.")
    s = p.add_subparsers(dest="cityscale", metavar="ACTION")
    r = command(s, "run", _run, "test + tuning routes, every configuration, paper beside "
                "(bsdpipe evaluate --preset cityscale; every flag overrides one experiment key)",
                render)
    r.add_argument("--city", required=True, help="city in the warehouse")
    r.add_argument("--routes", type=int, help="test routes (preset: 150)")
    r.add_argument("--length", type=int, help="captures per route (preset: 200)")
    r.add_argument("--seed", type=int, help="seed of the test routes (preset: 3)")
    r.add_argument("--tune-seed", type=int, default=None,
                   help="seed of the tuning routes (default seed + 1000)")
    r.add_argument("--tune-routes", type=int, help="tuning routes (preset: 600)")
    r.add_argument("--q", type=float, help="simulated accuracy of every bit (preset: 0.75)")
    r.add_argument("--q-junction", type=float, default=None,
                   help="simulated accuracy of the BSD's junction bits F, B (default: --q)")
    r.add_argument("--q-gap", type=float, default=None,
                   help="simulated accuracy of the BSD's gap bits L, R (default: --q)")
    r.add_argument("--q-layer", type=float, default=None,
                   help="simulated accuracy of every map-layer bit (default: --q)")
    r.add_argument("--q-layers", default=None,
                   help="per-layer accuracy overrides, e.g. signals=0.9,shop=0.8")
    r.add_argument("--configs", help=f"comma-separated, from {list(CONFIGS)} (preset: the "
                   "eight layers with and without the open ground and the last-fix prior)")
    r.add_argument("--prune-mass", type=float,
                   help="posterior mass pruning may drop per step (preset: 1e-7)")
    r.add_argument("--max-false", type=float,
                   help="threshold rule: %% false allowed on the tuning routes, exact counts "
                        "(preset: 0.33)")
    r.add_argument("--rule", choices=list(RULES),
                   help="threshold rule: hold1 = localised at the first capture at or above the "
                        "threshold; hold2 = at the second of two consecutive ones; -wilson95: the "
                        "threshold's 95 %% Wilson upper bound of tuning false <= 1 %% instead of "
                        "--max-false (preset: hold2; every variant is reported beside)")
    r.add_argument("--radius", type=float,
                   help="localisation radius: the confidence is the posterior mass within this "
                        "many metres of the best location (preset: 0, that location only)")
    r.add_argument("--no-paper", action="store_true", help="skip the paper's bsd+turns")
    r.add_argument("--name", default=None, help="run name (default from seed/routes/length/q)")
    add_experiment_args(r, "cityscale")
    rp = command(s, "report", _report, "one report + figure over several cities' runs")
    rp.add_argument("--cities", required=True, help="comma-separated cities")
    rp.add_argument("--name", required=True, help="run name (as given to `run --name`)")
    rp.add_argument("--out", required=True, help="output folder")
    rp.add_argument("--no-features", action="store_true", help="skip the per-feature table")
    pr = command(s, "prune", _prune, "pruning rule: agreement with the smallest eps per eps")
    pr.add_argument("--city", required=True)
    pr.add_argument("--config", default="bsd+road+heading+compass")
    pr.add_argument("--routes", type=int, default=40)
    pr.add_argument("--length", type=int, default=100)
    pr.add_argument("--seed", type=int, default=2, help="tuning seed (default 2)")
    pr.add_argument("--threshold", type=float, default=0.99)
