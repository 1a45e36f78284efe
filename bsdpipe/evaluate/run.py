"""Batch evaluation of the localiser on test routes (paper section "Experiments").

Inputs
------
- Test routes: N routes of ``route_len`` (M = 40) nodes drawn by :func:`draw_test_routes`
  (seeded; start node uniform over all nodes; a random walk along graph edges that never
  visits a location twice; a walk that dead-ends before M nodes is redrawn from a new
  uniformly drawn start), or a user table (route_id, step, node_id) checked by
  :func:`validate_test_routes` (consecutive nodes must be graph edges, no location twice).
- Estimated BSDs: from ``estimates/<name>.parquet`` (node_id, bsd), or simulated: every bit
  of the true BSD flipped independently with probability 1 - q (``q_junction`` for the F/B
  bits, ``q_gap`` for L/R). One uniform draw per (route, step, bit) is shared by all values
  of q (common random numbers), so a q sweep differs only by q.
- Observed turns are the true edge turn flags.

Per step n = 1..M every route's query of length n goes into one ``search_batch`` call (the
same query the online :class:`~bsdpipe.localise.Localiser` makes in its bootstrap phase);
the consistency criteria are then evaluated on the sequences of best routes (all criteria
from the same searches), and tracking (fixed window of the localisation length) is searched
in one batch per window length.

Methods: the paper's (``turns``, ``bsd``, ``bsd+turns``, searched as above) and the extended
ones beyond the paper (``ll+signed``, ``ll+turns``, ``hmm``, ``hmm+heading``, ``hmm+viterbi``,
``hmm+odometry``; :class:`ExtendedRunner`), side by side on the same routes and estimates.
An extended method runs ``bsdpipe.extended_methods.run_routes`` with the setting's known q as
its observation model (or the estimates table's per-bit probabilities), signed turns from the
graph and simulated heading-change / odometry noise (seeded by the run's seed); its own
localisation rule stands in for every criterion, and its tracking numbers are its own
estimates at the steps after localisation.

Metrics per method and q (and criterion)
----------------------------------------
- ``within[L]``: % of routes correctly localised within L nodes: the criterion first holds at
  a step n <= L and at that step the best route's current location is the true one.
- ``false``: % of routes whose criterion held (at some n <= M) on a wrong current location.
- ``top1_last5[n]`` / ``top1_end[n]``: % of routes whose best route of length n ends with the
  true last 5 nodes / on the true node (growing query, whatever the criterion says).
- ``tracking``: % of tracking steps (after a localisation) with the true current location.

Output ``<city>/artifacts/eval/<run>/`` (written atomically by ``Artifacts.write``; it
survives rebuilds of the city)
---------------------------------------------------------------------
- ``test_routes.parquet``: route_id, step (0-based), node_id.
- ``results.parquet``: one row per route x method x setting (q) x step: route_id, method,
  setting, q, q_junction, q_gap, step (1-based), true_node, true_location, true_bsd, est_bsd;
  the bootstrap search at that step (query = first ``step`` observations): found, hamming,
  second_hamming, n_best, tied, tied_elsewhere, margin, log10_confidence, best_start,
  best_path, best_node, best_location, correct_location, top1_last5, top1_end, share;
  for the run's criterion: localised (criterion held at or before this step), phase, and
  the tracking search (window = localisation length): track_node, track_location,
  track_correct (null before localisation). Every criterion can be recomputed from
  share, found and margin.
- ``localisation.parquet``: one row per route x method x setting x criterion: localised_at
  (null: never), correct, false, tied_elsewhere_at, margin_at.
- ``summary.json`` (what ``--json`` prints), ``report.md`` (tables), PNG figures
  (``bsdpipe.evaluate.figures``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.config import Config, ExtendedConfig, LocaliseConfig
from bsdpipe.core.errors import ConfigError
from bsdpipe.core.methods import (
    check_methods,
    is_extended,
)
from bsdpipe.core.progress import Progress
from bsdpipe.evaluate import figures as figs
from bsdpipe.evaluate.extended import ExtendedRunner
from bsdpipe.evaluate.inputs import (
    Setting,
    TestRoutes,
    draw_test_routes,
    estimate_probs,
    estimates_for_routes,
    estimates_staleness,
    flip_uniforms,
    load_estimates,
    read_test_routes,
    route_turns,
    simulated_settings,
    validate_test_routes,
)
from bsdpipe.evaluate.metrics import localisation_frame, results_frame, summarise_result
from bsdpipe.evaluate.paper import run_method
from bsdpipe.evaluate.report import report_markdown
from bsdpipe.evaluate.results import EvalInputs, EvalResult, MethodRun
from bsdpipe.localise import Criterion, SearchFn, version_search
from bsdpipe.store import artifacts, parquet_meta
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays
from bsdpipe.store.warehouse import Version, now_iso

log = logging.getLogger(__name__)


#: criteria always measured side by side with the configured one
COMPARE_CRITERIA = ("paper", "untied", "margin:2", "margin:3", "confident:3")


def evaluate_routes(index: GraphArrays, search: SearchFn, routes: TestRoutes,
                    settings: Sequence[Setting], methods: Sequence[str],
                    criteria: Sequence[Criterion], k: int = 10, tracking: bool = True,
                    show_progress: bool = True, extended: ExtendedRunner | None = None
                    ) -> EvalResult:
    """Run every (setting, method) over all routes; criteria[0] drives tracking.

    Methods are the paper's (``LOCALISE_METHODS``, through ``search``) and the extended
    ones (``EXTENDED_METHODS``, through ``extended``, an :class:`ExtendedRunner` over the
    same warehouse version; required when one is named). Extended runs have no separate
    tracking search: their tracking numbers are their own estimates at the steps after
    localisation."""
    methods = check_methods(methods)
    ext = [m for m in methods if is_extended(m)]
    if ext and extended is None:
        raise ConfigError(f"methods {ext} are extended methods: they need the warehouse "
                          "version (pass extended=ExtendedRunner(version, seed), or use "
                          "bsdpipe.evaluate.run_inputs / evaluate_city).")
    if ext:
        for s in settings:  # every setting's observation model, before any work (clear error)
            extended.context(s)
        extended.check_inputs(ext)
    t0 = time.perf_counter()
    turns = route_turns(index, routes)
    # "turns" ignores the descriptors: one run serves every setting
    paper = [m for m in methods if not is_extended(m)]
    n_jobs = sum(1 for m in paper if m != "turns") * len(settings) + ("turns" in paper)
    prog = (Progress(n_jobs * routes.width, "evaluate (steps)") if show_progress and n_jobs
            else None)
    runs: list[MethodRun] = []
    turns_run: MethodRun | None = None
    for s in settings:
        for m in methods:
            if is_extended(m):
                runs.append(extended.run(m, routes, s, criteria, show_progress=show_progress))
                log.debug("%s %s: %.2fs", s.label, m, runs[-1].seconds)
                continue
            if m == "turns" and turns_run is not None:
                runs.append(MethodRun(s, m, turns_run.steps, turns_run.first, turns_run.correct,
                                      turns_run.track_node, turns_run.track_loc, 0.0, 0))
                continue
            run = run_method(index, search, routes, turns, s, m, list(criteria), k, tracking,
                              prog)
            if m == "turns":
                turns_run = run
            runs.append(run)
            log.debug("%s %s: %.2fs, %d queries", s.label, m, run.seconds, run.queries)
    if prog is not None:
        prog.close()
    return EvalResult(routes, list(criteria), runs, time.perf_counter() - t0)


def prepare(version: Version, cfg: LocaliseConfig, test_routes: str | Path | pl.DataFrame | None
            = None, estimates: str | None = None, sweep: bool = False,
            criteria: Sequence[str] = COMPARE_CRITERIA,
            extended: ExtendedConfig | None = None) -> EvalInputs:
    """Load the graph, draw or validate the test routes, build the estimate settings."""
    from bsdpipe.search import routes_stage

    version.require("graph", "routes")
    max_len = routes_stage(version).max_len
    index = load_graph_arrays(version)
    if test_routes is None:
        if cfg.route_len > max_len:
            raise ConfigError(f"localise.route_len = {cfg.route_len} exceeds the warehouse's "
                              f"longest routes (M = {max_len}); rebuild with [routes] max_len = "
                              f"{cfg.route_len} or evaluate shorter routes.")
        routes = draw_test_routes(index, cfg.n_routes, cfg.route_len, cfg.seed)
    elif isinstance(test_routes, pl.DataFrame):
        routes = validate_test_routes(test_routes, index, max_len)
    else:
        routes = read_test_routes(test_routes, index, max_len)
    true = np.where(routes.nodes >= 0, index.bsd[np.clip(routes.nodes, 0, None)], 0)
    if estimates is not None:
        if sweep:
            raise ConfigError("experiment.world.sweep simulates estimates; it cannot be combined "
                              "with experiment.world.estimates (a table has one accuracy).")
        est_by_node = load_estimates(version, estimates, index)
        est = estimates_for_routes(est_by_node, routes, name=f"estimates {estimates!r}")
        qj, qg = cfg.bit_accuracy()
        model = None
        if cfg.q_junction is None and cfg.q_gap is None:  # calibrate instead of assuming q
            from bsdpipe.localise.beyond.calibration import calibrate_off_routes

            model = calibrate_off_routes(index.bsd, est_by_node, routes.nodes, estimates)
            qj, qg = model.accuracy("junction"), model.accuracy("gap")
        probs = estimate_probs(version, estimates, index)
        if probs is not None:  # per route; 0.5 (no information) past a route's end
            probs = np.where((routes.nodes >= 0)[..., None],
                             probs[np.clip(routes.nodes, 0, None)], 0.5)
        settings = [Setting(f"estimates={estimates}", est, None, qj, qg, source="table",
                            probs=probs, model=model)]
    else:
        u = flip_uniforms(routes.nodes.shape, cfg.seed)
        settings = simulated_settings(true.astype(np.uint8), cfg, sweep, u)
    crits = [Criterion.parse(c, cfg.consistency_steps, cfg.consistency_share)
             for c in dict.fromkeys([cfg.criterion, *criteria])]
    return EvalInputs(version, index, routes, settings, cfg, crits, max_len, sweep, estimates,
                      extended or ExtendedConfig())


def run_inputs(inputs: EvalInputs, search: SearchFn | None = None,
               show_progress: bool = True) -> EvalResult:
    """Search and score every (setting, method) of ``inputs``."""
    if search is None:
        search = version_search(inputs.version, inputs.index, inputs.cfg.engine)
    ext = None
    if any(is_extended(m) for m in inputs.cfg.methods):
        ext = ExtendedRunner(inputs.version, seed=inputs.cfg.seed, cfg=inputs.extended)
    res = evaluate_routes(inputs.index, search, inputs.routes, inputs.settings,
                          inputs.cfg.methods, inputs.criteria, k=inputs.cfg.k,
                          tracking=inputs.cfg.tracking, show_progress=show_progress,
                          extended=ext)
    res.info.update(engine=inputs.cfg.engine)
    if ext is not None:
        res.info["extended"] = ext.describe()
        res.info["extended"]["soft_probabilities"] = any(s.probs is not None
                                                         for s in inputs.settings)
    return res


def default_run_name(inputs: EvalInputs) -> str:
    """Derived from everything that changes the result, so two settings never collide."""
    c = inputs.cfg
    blob = json.dumps({"cfg": {k: v for k, v in Config(localise=c).to_dict()["localise"].items()
                               if k != "engine"},
                       "routes": inputs.routes.digest(), "estimates": inputs.estimates,
                       "sweep": inputs.sweep,
                       # the extended methods' settings, when they run (one run name per setting)
                       **({"extended": Config(extended=inputs.extended).to_dict()["extended"]}
                          if any(is_extended(m) for m in c.methods)
                          and inputs.extended != ExtendedConfig() else {})},
                      sort_keys=True)
    digest = hashlib.sha256(blob.encode()).hexdigest()[:8]
    what = "sweep" if inputs.sweep else (f"est-{inputs.estimates}" if inputs.estimates
                                         else inputs.settings[0].label.replace("=", "")
                                         .replace(",", "-"))
    src = "user" if inputs.routes.source != f"drawn(seed={c.seed})" else f"n{inputs.routes.n}"
    return f"{what}-{src}-s{c.seed}-{digest}"


def write_run(inputs: EvalInputs, res: EvalResult, run: str | None = None,
              figures: bool = True, files: dict[str, str] | None = None) -> dict[str, Any]:
    """Write the run into the city's ``artifacts/eval/<run>/`` atomically; returns the summary
    (with ``path`` and ``artifact_warnings``: inputs made on an older version)."""

    run = run or default_run_name(inputs)
    summary = summarise_result(res, inputs.index)
    summary.update(run=run, city=inputs.version.path.parent.name, version=inputs.version.name,
                   engine=res.info.get("engine"), sweep=inputs.sweep,
                   estimates=inputs.estimates, seed=inputs.cfg.seed,
                   test_routes=inputs.routes.source, written=now_iso())
    info: dict[str, Any] = {"run": run, "routes": inputs.routes.n,
                            "methods": list(inputs.cfg.methods),
                            "settings": [s.label for s in inputs.settings],
                            "criterion": inputs.cfg.criterion, "seconds": summary["seconds"]}
    stale = [w for w in [estimates_staleness(inputs.version, inputs.estimates)
                         if inputs.estimates else None] if w is not None]
    summary["artifact_warnings"] = stale
    area = artifacts.Artifacts.of(inputs.version)
    made = {"estimates": inputs.estimates, "test_routes": inputs.routes.source,
            "routes_digest": inputs.routes.digest()}
    with area.write("eval", run, inputs.version, inputs=made, info=info) as tmp:
        m = inputs.version.manifest()  # the run lives outside the version: name its build
        parquet_meta.write_polars(inputs.routes.table(), tmp / "test_routes.parquet",
                                  "eval/test_routes", manifest=m)
        parquet_meta.write_polars(results_frame(res, inputs.index), tmp / "results.parquet",
                                  "eval/results", manifest=m)
        parquet_meta.write_polars(localisation_frame(res, inputs.index),
                                  tmp / "localisation.parquet", "eval/localisation", manifest=m)
        pngs = figs.write_figures(inputs, res, summary, tmp) if figures else []
        summary["figures"] = [p.name for p in pngs]
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        (tmp / "report.md").write_text(report_markdown(inputs, summary))
        for name, text in (files or {}).items():  # e.g. the experiment's experiment.toml
            (tmp / name).write_text(text)
    summary["path"] = str(area.path("eval", run))
    return summary


def evaluate_city(version: Version, cfg: LocaliseConfig, test_routes: Any = None,
                  estimates: str | None = None, sweep: bool = False, run: str | None = None,
                  figures: bool = True, show_progress: bool = True,
                  extended: ExtendedConfig | None = None,
                  files: dict[str, str] | None = None) -> dict[str, Any]:
    """prepare -> run_inputs -> write_run (what the CLI and the flow call)."""
    inputs = prepare(version, cfg, test_routes, estimates, sweep, extended=extended)
    res = run_inputs(inputs, show_progress=show_progress)
    return write_run(inputs, res, run, figures, files)
