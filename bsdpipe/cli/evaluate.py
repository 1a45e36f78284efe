"""``bsdpipe evaluate`` (batch evaluation on test routes) and ``bsdpipe localise`` (one
observed sequence, step by step)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from bsdpipe.cli import command

METHODS_HELP = ("comma-separated methods, side by side on the same routes and estimates: the "
                "paper's turns, bsd, bsd+turns (default: these three) and the extended "
                "ll+signed, ll+turns, hmm, hmm+heading, hmm+viterbi, hmm+odometry, hmm+edge")
CRITERION_HELP = ("consistency criterion: paper (the paper's rule, ties by the fixed order), "
                  "untied (a best route tied with one ending elsewhere does not count) or "
                  "margin:N (the best must beat every route ending elsewhere by N bits), "
                  "confident:N (untied, and N bits at the step that declares localisation)")


def _file_cfg(args):
    """The ``--config`` file's sections over the paper preset."""
    from bsdpipe.cli._common import load_config

    return load_config(getattr(args, "config", None))


def _localise_cfg(args, **extra: Any):
    from bsdpipe.core.config import Config

    d: dict[str, Any] = dict(_file_cfg(args).to_dict()["localise"])
    for key, attr in (("q", "q"), ("q_junction", "q_junction"), ("q_gap", "q_gap"),
                      ("criterion", "criterion"), ("seed", "seed"), ("engine", "engine"),
                      ("k", "k"), ("route_len", "route_len"), ("n_routes", "routes"),
                      ("method", "method"), ("consistency_steps", "consistency_steps"),
                      ("consistency_share", "consistency_share")):
        v = getattr(args, attr, None)
        if v is not None:
            d[key] = v
    if getattr(args, "methods", None) is not None:
        from bsdpipe.core.methods import check_methods

        d["methods"] = check_methods([m.strip() for m in args.methods.split(",") if m.strip()],
                                     "--methods")
    if getattr(args, "no_tracking", False):
        d["tracking"] = False
    d.update(extra)
    return Config.from_dict({"localise": d}).localise


def _version(args):
    from bsdpipe.store.warehouse import Warehouse

    return Warehouse(args.warehouse).current(args.city)


# -- evaluate ----------------------------------------------------------------------------------
def flags() -> list:
    from bsdpipe.cli._experiment import names

    return [
        ("--routes", "routes", "routes.count", None),
        ("--route-len", "route_len", "routes.length", None),
        ("--seed", "seed", "routes.seed", None),
        ("--test-routes", "test_routes", "routes.published", str),
        ("--q", "q", "world.q", None),
        ("--q-junction", "q_junction", "world.q_junction", None),
        ("--q-gap", "q_gap", "world.q_gap", None),
        ("--q-sweep", "q_sweep", "world.sweep", lambda v: True if v else None),
        ("--estimates", "estimates", "world.estimates", names),
        ("--methods", "methods", "methods", names),
        ("--criterion", "criterion", "criterion", None),
        ("--engine", "engine", "engine", None),
        ("--run", "run", "run", None),
    ]


#: [localise] keys of a --config file that are experiment keys of the paper driver
_LOCALISE_KEYS = {"n_routes": "routes.count", "route_len": "routes.length", "seed": "routes.seed",
                  "q": "world.q", "q_junction": "world.q_junction", "q_gap": "world.q_gap",
                  "methods": "methods", "criterion": "criterion", "engine": "engine"}
#: [extended] keys of a --config file that the paper driver takes from experiment keys
_EXTENDED_KEYS = {"heading_noise_deg": "world.heading_noise_deg",
                  "odometry_noise_m": "world.odometry_noise_m",
                  "heading_sigma_deg": "assumptions.heading_sigma_deg",
                  "distance_sigma_m": "assumptions.distance_sigma_m"}


def _evaluate(args) -> dict[str, Any]:
    from bsdpipe.cli._experiment import flags_in_errors, resolve
    from bsdpipe.core.config import ExtendedConfig, LocaliseConfig
    from bsdpipe.evaluate import experiment

    file_cfg = _file_cfg(args)
    extra: dict[str, Any] = {}
    if args.estimates:
        extra["world.observations"] = "estimated"
    if args.q_sweep:
        extra["world.sweep"] = True
    if args.config is not None and (args.preset or "paper") == "paper":
        # the file's [localise] settings over the preset's, below the flags
        for sec, dflt, keys in ((file_cfg.localise, LocaliseConfig(), _LOCALISE_KEYS),
                                (file_cfg.extended, ExtendedConfig(), _EXTENDED_KEYS)):
            for k, key in keys.items():
                if getattr(sec, k) != getattr(dflt, k):
                    v = getattr(sec, k)
                    extra[key] = list(v) if isinstance(v, tuple) else v
    if args.experiment is None and args.config is not None:
        from bsdpipe.evaluate.experiment import file_table

        try:
            file_table(args.config)
            args.experiment = args.config  # the --config file's [experiment] table
        except Exception:  # noqa: BLE001 - a config file without [experiment]
            pass
    exp = resolve(args, flags(), extra)
    base = _localise_base(args, file_cfg)
    with flags_in_errors(flags()):
        summary = experiment.run(_version(args), exp, base=base, figures=not args.no_figures)
    if exp.driver != "paper":
        return {"driver": exp.driver, **summary}
    # the JSON answer: per method (and q) the headline numbers, plus the rest of the summary
    out = {"driver": "paper", **{k: v for k, v in summary.items() if k != "results"}}
    out["results"] = [
        {"method": m["method"], "setting": m["setting"], "q": m["q"],
         "q_junction": m["q_junction"], "q_gap": m["q_gap"],
         "localised_within": m["criteria"][summary["criterion"]]["within"],
         "false_localisation": m["criteria"][summary["criterion"]]["false"],
         "never_localised": m["criteria"][summary["criterion"]]["never"],
         "ci95": m["criteria"][summary["criterion"]].get("ci95"),
         "top1_last5": m["top1_last5"], "top1_end": m["top1_end"],
         "tracking_correct": m["tracking_correct"],
         "criteria": m["criteria"], "seconds": m["seconds"],
         "kind": m.get("kind", "paper"), **({"rule": m["rule"]} if "rule" in m else {})}
        for m in summary["results"]]
    return out


def _localise_base(args, file_cfg):
    """The --config file's sections with the localiser-only flags (k, consistency, tracking)."""
    d: dict[str, Any] = dict(file_cfg.to_dict()["localise"])
    for key, attr in (("k", "k"), ("consistency_steps", "consistency_steps"),
                      ("consistency_share", "consistency_share")):
        v = getattr(args, attr, None)
        if v is not None:
            d[key] = v
    if getattr(args, "no_tracking", False):
        d["tracking"] = False
    return file_cfg.replace(localise=d)


def _render_driver(r: dict[str, Any]) -> str:
    if r["driver"] == "robust":
        from bsdpipe.cli.robust import render

        return render(r)
    if r["driver"] == "cityscale":
        from bsdpipe.cli.cityscale import render

        return render(r)
    if r["driver"] == "inmap":
        from bsdpipe.evaluate.knowing import markdown

        return markdown(r) + f"written: {r['path']}"
    from bsdpipe.cli.extended import render_build

    return render_build(r)


def _render_evaluate(r: dict[str, Any]) -> str:
    if r.get("driver", "paper") != "paper":
        return _render_driver(r)
    from bsdpipe.evaluate import OSM_CREDIT
    from bsdpipe.evaluate.metrics import BOUNDS

    lines = [f"eval {r['run']} ({r['city']} {r['version']}): {r['routes']} routes x "
             f"{r['route_len']} nodes, criterion {r['criterion']}, engine {r['engine']}, "
             f"{r['seconds']} s", f"  written to {r['path']}",
             *[f"  warning: {w['warning']}" for w in r.get("artifact_warnings") or []], ""]
    sw = max([12] + [len(str(m["setting"])) for m in r["results"]])
    head = f"{'setting':<{sw}} {'method':<13} " + " ".join(f"{'0-' + str(L):>5}" for L in BOUNDS)
    head += f" {'false':>6} {'top1@20':>8} {'top1@40':>8}"
    lines.append("% correctly localised within 0-L nodes")
    lines.append(head)
    for m in r["results"]:
        w = m["localised_within"]
        t20 = m["top1_last5"].get("20")
        t40 = m["top1_last5"].get(str(r["route_len"]))
        lines.append(f"{m['setting']:<{sw}} {m['method']:<13} "
                     + " ".join(f"{w[str(L)]:5.1f}" for L in BOUNDS)
                     + f" {m['false_localisation']:6.1f} {_f(t20):>8} {_f(t40):>8}")
    lines += ["", "95 % Wilson intervals: within 20 / within 40 / false"]
    for m in r["results"]:
        ci = m.get("ci95") or {}
        lines.append(f"{m['setting']:<{sw}} {m['method']:<13} " + "  ".join(
            f"[{ci[k][0]:.1f}, {ci[k][1]:.1f}]" if ci.get(k) and ci[k][0] is not None else "-"
            for k in ("within_20", "within_40", "false")))
    rules = [m for m in r["results"] if m.get("rule")]
    if rules:
        lines += ["", "extended methods use their own localisation rule:"]
        lines += [f"  {m}: {rule}" for m, rule in {x["method"]: x["rule"]
                                                   for x in rules}.items()]
    lines += ["", f"report: {r['path']}/report.md", OSM_CREDIT]
    return "\n".join(lines)


def _f(x) -> str:
    return "-" if x is None else f"{x:.1f}"


# -- localise ----------------------------------------------------------------------------------
def _localise(args) -> dict[str, Any]:
    from bsdpipe.core.config import LOCALISE_METHODS
    from bsdpipe.core.errors import InputError
    from bsdpipe.localise import Localiser, localise_extended

    cfg = _localise_cfg(args)
    if cfg.method not in LOCALISE_METHODS:
        r = localise_extended(_version(args), cfg.method, args.bsd, args.turns, args.headings,
                              args.distances, config=cfg)
        return {"city": args.city, "kind": "extended", "q": cfg.q, **r}
    if args.headings is not None or args.distances is not None:
        raise InputError(f"--headings / --distances feed the extended methods only; method "
                         f"{cfg.method} uses --turns (0/1 per move).")
    if cfg.method in ("turns", "bsd+turns") and args.turns is None and "," in args.bsd.strip(","):
        raise InputError(f"method {cfg.method} needs the turn pattern (--turns, one 0/1 per step "
                         "between BSDs, e.g. --turns 010); pass it, or use --method bsd.")
    loc = Localiser(_version(args), method=cfg.method, engine=cfg.engine, config=cfg)
    steps = loc.run(args.bsd, args.turns)
    return {"city": args.city, "method": cfg.method, "criterion": cfg.criterion,
            "q": cfg.q, "localised_at": steps[-1].localised_at if steps else None,
            "steps": [s.to_dict() for s in steps]}


def _render_extended_localise(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate import OSM_CREDIT

    lines = [f"{r['city']}: extended method {r['method']}, q {r['q']}",
             f"  rule: {r['rule']}",
             (f"{'step':>4} {'node':>6} {'loc':>6} {'lon':>10} {'lat':>10} {'conf':>7} "
              f"{'holds':>5} localised")]
    for s in r["steps"]:
        conf = "-" if s["confidence"] is None else f"{s['confidence']:.3f}"
        lines.append(f"{s['step']:>4} {_n(s['node_id']):>6} {_n(s['location_id']):>6} "
                     f"{_c(s['lon']):>10} {_c(s['lat']):>10} {conf:>7} "
                     f"{'yes' if s['criterion_holds'] else '':>5} "
                     f"{'LOCALISED' if s['localised'] else 'no'}")
    la = r["localised_at"]
    lines.append(f"localised at step {la}" if la else "not localised")
    lines.append(OSM_CREDIT)
    return "\n".join(lines)


def _render_localise(r: dict[str, Any]) -> str:
    from bsdpipe.evaluate import OSM_CREDIT

    if r.get("kind") == "extended":
        return _render_extended_localise(r)

    lines = [f"{r['city']}: method {r['method']}, criterion {r['criterion']}, q {r['q']}",
             f"{'step':>4} {'phase':<9} {'len':>3} {'node':>6} {'lon':>10} {'lat':>10} "
             f"{'ham':>4} {'2nd':>4} {'tied':>4} {'margin':>6} {'conf':>9} {'share':>5} "
             f"{'streak':>6} localised"]
    for s in r["steps"]:
        conf = s["confidence"]
        conf_s = ("inf" if conf == "inf" else "-" if conf is None
                  else f"{conf:.3g}" if math.isfinite(conf) else "inf")
        lines.append(
            f"{s['step']:>4} {s['phase']:<9} {s['query_len']:>3} {_n(s['node_id']):>6} "
            f"{_c(s['lon']):>10} {_c(s['lat']):>10} {_n(s['hamming']):>4} "
            f"{_n(s['second_hamming']):>4} {'yes' if s['tied_elsewhere'] else '':>4} "
            f"{_n(s['margin']):>6} {conf_s:>9} "
            f"{'-' if s['share'] is None else format(s['share'], '.2f'):>5} {s['streak']:>6} "
            f"{'LOCALISED' if s['localised'] else 'no'}")
    la = r["localised_at"]
    lines.append(f"localised at step {la}" if la else "not localised")
    lines.append(OSM_CREDIT)
    return "\n".join(lines)


def _n(x) -> str:
    return "-" if x is None else str(x)


def _c(x) -> str:
    return "-" if x is None else f"{x:.6f}"


def register(sub) -> None:
    from bsdpipe.cli._experiment import add_experiment_args

    p = command(sub, "evaluate", _evaluate,
                "evaluate the localiser on test routes (paper Figures 5, 6, 8, 9): writes "
                "artifacts/eval/<run>/ of the city (kept across rebuilds) with results.parquet, report.md "
                "and figures", _render_evaluate)
    p.add_argument("--city", required=True, help="city name in the warehouse")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--routes", type=int, help="number of random test routes (default 150)")
    g.add_argument("--test-routes", type=Path,
                   help="Parquet/CSV table of test routes: route_id, step, node_id")
    q = p.add_mutually_exclusive_group()
    q.add_argument("--q", type=float, help="simulated per-bit classifier accuracy (default 0.75)")
    q.add_argument("--q-sweep", action="store_true", help="q = 0.50, 0.55, ..., 1.00")
    p.add_argument("--q-junction", type=float, help="accuracy of the F/B junction bits")
    p.add_argument("--q-gap", type=float, help="accuracy of the L/R gap bits")
    p.add_argument("--estimates", help="use estimates/<NAME>.parquet instead of simulating")
    p.add_argument("--methods", help=METHODS_HELP)
    p.add_argument("--criterion", help=CRITERION_HELP + " (default paper)")
    p.add_argument("--seed", type=int, help="seed of the test routes and the bit flips (default 0)")
    p.add_argument("--engine", choices=("numpy", "duckdb"), help="search engine (default numpy)")
    p.add_argument("--route-len", type=int, help="nodes per test route (default 40)")
    p.add_argument("--k", type=int, help="candidates per query (default 10)")
    p.add_argument("--consistency-steps", type=int,
                   help="successive consistent steps the criterion needs (default 5)")
    p.add_argument("--consistency-share", type=float,
                   help="overlap with the previous best route that counts (default 0.8)")
    p.add_argument("--config", type=Path, help="TOML file with [localise] and [extended] sections "
                   "(flags override it)")
    p.add_argument("--run", help="run name (default: derived from the settings)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument("--no-tracking", action="store_true", help="skip the tracking phase")
    add_experiment_args(p, "paper")

    p = command(sub, "localise", _localise,
                "run the localiser over one observed sequence of BSDs (and turns), step by step",
                _render_localise)
    p.add_argument("--city", required=True, help="city name in the warehouse")
    p.add_argument("--bsd", required=True, help="observed BSDs, e.g. 0000,0101,1000 (FBLR)")
    p.add_argument("--turns", help="turn flags between consecutive BSDs, e.g. 01 (n-1 of them)")
    p.add_argument("--method",
                   help="matching method: turns, bsd, bsd+turns (paper; default bsd+turns) or "
                        "an extended one: ll+turns (needs --turns or --headings), ll+signed, "
                        "hmm, hmm+viterbi, hmm+heading (need --headings), hmm+odometry "
                        "and hmm+edge (--headings and --distances)")
    p.add_argument("--headings",
                   help="observed heading changes between consecutive captures, degrees, "
                        "positive = clockwise (right), e.g. --headings=0,88,-3 (write '=' "
                        "when the list starts with a minus sign; n-1 of them; extended methods)")
    p.add_argument("--distances",
                   help="metres travelled between consecutive captures, e.g. 10.2,9.8 "
                        "(hmm+odometry, hmm+edge)")
    p.add_argument("--criterion", help=CRITERION_HELP + " (default paper)")
    p.add_argument("--q", type=float, help="classifier accuracy for the confidence (default 0.75)")
    p.add_argument("--engine", choices=("numpy", "duckdb"), help="search engine (default numpy)")
    p.add_argument("--k", type=int, help="candidates per query (default 10)")
