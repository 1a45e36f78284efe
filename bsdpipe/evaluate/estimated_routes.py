"""Estimated observations at city scale: the route-estimates artifact read into route sets.

The artifact (written by ``bsdpipe.vision.route_estimates.estimate_routes``; one row per
route set, route and step: node, estimated BSD, probabilities, layer estimates) holds the
classified captures of the city-scale evaluation's test and tuning routes. Here it becomes the
driver's route sets: the BSD and layer bits are the images' estimates; the motion sensors
(heading changes, compass, odometry) stay simulated as in the simulated world (no image gives
them). The routes must be the ones the driver draws (same count, length and seed: checked
node for node).

The filters' observation model is calibrated on the tuning routes' captures alone (per bit
type, ``calibrate``), and each layer's table is its confusion on the same captures (additive
smoothing 1); the test routes never inform either. ``measured_accuracies`` gives the
per-bit-type and per-layer accuracies on the tuning routes, for the simulated world run beside
it (independent flips at those accuracies: the cost of correlated errors). With the
error models ``chain-bsd`` / ``chain`` (``fit_route_chains``) the errors' chains along a route
(the BSD's; the BSD's and each layer's) are counted over the same tuning routes' consecutive
captures, and no test capture informs them either; with ``soft`` / ``soft-chain``
(``soft_world``) the BSD is scored by the captures' probabilities, recalibrated on the same
tuning captures alone; with ``graded`` / ``graded-chain`` (``graded_world``) the same
probabilities are scored against the map's graded BSDs (a junction 35 m ahead apart from
none; a gap only by a passage apart from a wide opening), the logit's distribution per grade
counted on the same tuning captures alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import polars as pl

from bsdpipe.core.errors import InputError
from bsdpipe.store import layout

ROUTE_SETS = ("test", "tune")


def read(version: Any, name: str) -> tuple[pl.DataFrame, dict[str, Any]]:
    """(rows, artifact meta) of the city's route-estimates artifact ``name``."""
    from bsdpipe.store.artifacts import Artifacts

    arts = Artifacts.of(version)
    if not arts.exists(layout.ROUTE_ESTIMATES, name):
        have = [m["name"] for m in arts.list(layout.ROUTE_ESTIMATES)]
        raise InputError(f"no route estimates {name!r} for this city (have {have or 'none'}); "
                         "make them with `bsdpipe estimate-routes`.")
    f = arts.path(layout.ROUTE_ESTIMATES, name) / layout.ROUTE_ESTIMATES_FILE
    meta = arts.meta(layout.ROUTE_ESTIMATES, name) or {}
    want = (meta.get("info") or {}).get("checksum")
    from bsdpipe.store.integrity import checksum_file

    if not f.is_file() or (want and checksum_file(f) != want):
        raise InputError(f"{f}: the route estimates are damaged (missing, or not the file "
                         "recorded in artifact.json); make them again with "
                         "`bsdpipe estimate-routes`.")
    try:
        return pl.read_parquet(f), meta
    except Exception as e:  # noqa: BLE001 - polars raises ComputeError, OSError, ...
        raise InputError(f"{f}: not a readable route-estimates table ({str(e)[:160]}); make "
                         "them again with `bsdpipe estimate-routes`.") from None


def route_arrays(df: pl.DataFrame, route_set: str, nodes: np.ndarray, layers: list[str],
                 name: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(est (R, W) uint8, {layer: (R, W)}) of one route set, checked against the driver's
    routes ``nodes`` (R, W)."""
    R, W = nodes.shape
    part = df.filter(pl.col("route_set") == route_set).sort("route", "step")
    if part.height != R * W:
        raise InputError(f"route estimates {name!r}: {part.height} {route_set} captures, the "
                         f"experiment's {route_set} routes have {R} x {W}; make the estimates "
                         "with the same routes.count / tuning_count / length / seeds.")
    got = part["node_id"].to_numpy().reshape(R, W)
    if not np.array_equal(got, nodes):
        raise InputError(f"route estimates {name!r}: made for other {route_set} routes than "
                         "the experiment draws (a different seed, length or graph); make them "
                         "again for this experiment.")
    missing = [n for n in layers if n not in part.columns]
    if missing:
        raise InputError(f"route estimates {name!r}: no estimates of layer(s) {missing} (the "
                         "model's heads learn "
                         f"{[c for c in part.columns if c + '_p' in part.columns or c == 'open']}); "
                         "train a model with those layers or drop them from the methods.")
    est = part["bsd"].to_numpy().astype(np.uint8).reshape(R, W)
    return est, {n: part[n].to_numpy().astype(np.int64).reshape(R, W) for n in layers}


PROBS = ("p_front", "p_back", "p_left", "p_right")


def soft_world(df: pl.DataFrame, ga: Any, test_nodes: np.ndarray, tune_nodes: np.ndarray,
               name: str) -> dict[str, Any]:
    """The BSD's soft likelihoods of both route sets, (R, W, 16) over true BSDs: each
    capture's FBLR probabilities recalibrated per bit type by a logistic fit on the tuning
    routes' captures alone (``calibration.fit_platt``), each bit's tuning base rate divided
    out (``calibration.soft_logliks``), scaled so a capture's largest value is 1."""
    from bsdpipe.localise.beyond.calibration import fit_platt, soft_logliks

    probs = _route_probs(df, test_nodes, tune_nodes, name)
    platt = fit_platt(probs["tune"].reshape(-1, 4), ga.bsd[tune_nodes].ravel())
    out: dict[str, Any] = {"platt": {"junction": list(platt.junction), "gap": list(platt.gap),
                                     "base_rate": list(platt.base_rate),
                                     "fitted_on": f"{tune_nodes.size} tuning-route captures"}}
    for rset, p in probs.items():
        ll = soft_logliks(platt, p)
        out[rset] = np.exp(ll - ll.max(-1, keepdims=True))
    return out


def graded_world(df: pl.DataFrame, version: Any, ga: Any, test_nodes: np.ndarray,
                 tune_nodes: np.ndarray, name: str) -> dict[str, Any]:
    """The BSD's likelihoods over graded BSDs of both route sets, (R, W, 256): each
    capture's FBLR probabilities scored by the distribution of the classifier's logit per
    grade (``graded.fit_graded``) fitted on the tuning routes' captures alone against their
    graded ground truth (``layers.graded_bsd``), scaled so a capture's largest value is 1;
    key ``codes``: every node's graded BSD (N,)."""
    from bsdpipe.localise.beyond.graded import fit_graded
    from bsdpipe.stages.layers import graded_bsd

    probs = _route_probs(df, test_nodes, tune_nodes, name)
    codes = graded_bsd(version, ga)
    gm = fit_graded(probs["tune"].reshape(-1, 4), codes[tune_nodes].ravel(),
                    source=f"{tune_nodes.size} tuning-route captures")
    out: dict[str, Any] = {"graded": gm.to_dict(), "codes": codes}
    for rset, p in probs.items():
        ll = gm.logliks(p)
        out[rset] = np.exp(ll - ll.max(-1, keepdims=True))
    return out


def _route_probs(df: pl.DataFrame, test_nodes: np.ndarray, tune_nodes: np.ndarray,
                 name: str) -> dict[str, np.ndarray]:
    """{route set: (R, W, 4) FBLR probabilities} of the test and tuning routes."""
    missing = [c for c in PROBS if c not in df.columns]
    if missing:
        raise InputError(f"route estimates {name!r}: no per-bit probabilities ({missing}); "
                         "make them again with `bsdpipe estimate-routes`.")
    return {rset: df.filter(pl.col("route_set") == rset).sort("route", "step")
            .select(PROBS).to_numpy().astype(np.float64).reshape(*n.shape, 4)
            for rset, n in (("test", test_nodes), ("tune", tune_nodes))}


def layer_confusion(true: np.ndarray, est: np.ndarray, bits: int, smoothing: float = 1.0
                    ) -> np.ndarray:
    """(K, K) P(estimate | true) of a layer from (true, estimated) pairs, smoothed."""
    k = 1 << bits
    c = np.full((k, k), float(smoothing))
    np.add.at(c, (np.asarray(true, np.int64).ravel(), np.asarray(est, np.int64).ravel()), 1.0)
    return c / c.sum(1, keepdims=True)


def confidence_bins(df: pl.DataFrame, layers: list[tuple[str, np.ndarray, int]],
                    shapes: dict[str, tuple[int, int]], bins: int
                    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, list[float]]]:
    """({route set: {layer: (R, W) bin}}, {layer: edges}): each capture's confidence in its
    layer estimate (the classifier's probability of the value it chose, column
    ``<layer>_p``) cut into ``bins`` bins of equal count over the tuning routes' captures
    alone. A layer without that column has none."""
    out: dict[str, dict[str, np.ndarray]] = {rset: {} for rset in shapes}
    edges: dict[str, list[float]] = {}
    parts = {rset: df.filter(pl.col("route_set") == rset).sort("route", "step")
             for rset in shapes}
    for n, _, _ in layers:
        if n + "_p" not in df.columns:
            continue
        conf = {rset: parts[rset][n + "_p"].to_numpy().astype(np.float64) for rset in shapes}
        e = np.quantile(conf["tune"], np.linspace(0, 1, bins + 1)[1:-1])
        edges[n] = [round(float(x), 5) for x in e]
        for rset, c in conf.items():
            out[rset][n] = np.searchsorted(e, c, side="right").reshape(shapes[rset])
    return out, edges


def binned_confusion(true: np.ndarray, est: np.ndarray, conf_bin: np.ndarray, bits: int,
                     bins: int, smoothing: float = 1.0) -> np.ndarray:
    """(bins, K, K) ``P(estimate | true, confidence bin)``, indexed ``[bin, true,
    estimate]``, from (true, estimated, bin) triples, smoothed: the bin sets how often the
    estimate errs and is itself no evidence."""
    k = 1 << bits
    c = np.full((bins, k, k), float(smoothing))
    np.add.at(c, (np.asarray(conf_bin, np.int64).ravel(), np.asarray(true, np.int64).ravel(),
                  np.asarray(est, np.int64).ravel()), 1.0)
    return c / c.sum(2, keepdims=True)


def measured_accuracies(ga: Any, tune_nodes: np.ndarray, est: np.ndarray,
                        layer_est: dict[str, np.ndarray],
                        layers: list[tuple[str, np.ndarray, int]]) -> dict[str, Any]:
    """Bit accuracies on the tuning routes: junction (F, B), gap (L, R), and each layer's
    per-bit accuracy (the share of its bits right)."""
    t = ga.bsd[tune_nodes].astype(np.int64)
    e = est.astype(np.int64)
    right = [((t >> b) & 1) == ((e >> b) & 1) for b in (3, 2, 1, 0)]
    out: dict[str, Any] = {"q_junction": round(float(np.mean(right[0]) * 0.5
                                                     + np.mean(right[1]) * 0.5), 4),
                           "q_gap": round(float(np.mean(right[2]) * 0.5 + np.mean(right[3]) * 0.5), 4),
                           "per_bit": {v: round(float(np.mean(r)), 4)
                                       for v, r in zip("FBLR", right, strict=True)},
                           "q_layers": {}}
    for n, vals, bits in layers:
        if n not in layer_est:
            continue
        tv = np.asarray(vals, np.int64)[tune_nodes]
        ev = layer_est[n]
        ok = [((tv >> b) & 1) == ((ev >> b) & 1) for b in range(bits)]
        out["q_layers"][n] = round(float(np.mean(ok)), 4)
    return out


def scored_world(df: pl.DataFrame, version: Any, ga: Any, test_nodes: np.ndarray,
                 tune_nodes: np.ndarray, name: str, soft: str | None) -> dict[str, Any] | None:
    """The BSD's likelihoods of both route sets for ``soft``: ``"graded"`` (``graded_world``),
    ``"soft"`` (``soft_world``), None: none."""
    if soft == "graded":
        return graded_world(df, version, ga, test_nodes, tune_nodes, name)
    return soft_world(df, ga, test_nodes, tune_nodes, name) if soft else None


def estimated_world(version: Any, name: str, ga: Any, test_nodes: np.ndarray,
                    tune_nodes: np.ndarray, layers: list[tuple[str, np.ndarray, int]],
                    soft: str | None = None, bins: int = 1,
                    rows: tuple[pl.DataFrame, dict[str, Any]] | None = None) -> dict[str, Any]:
    """Everything the driver needs of an estimated world: the two route sets' BSD and layer
    estimates, the observation model and the layer tables calibrated on the tuning routes,
    and the measured accuracies; with ``soft`` the BSD's soft likelihoods (key ``soft``,
    else None): ``"soft"`` recalibrated per bit (``soft_world``), ``"graded"`` over the
    graded BSDs (``graded_world``). With ``bins`` > 1 each layer with a confidence column
    is scored with its estimate's confidence bin (``confidence_bins``; key ``bins``): its
    table ``P(estimate | true, bin)`` (``binned_confusion``). ``rows``: the artifact's
    (rows, meta) when already read."""
    df, meta = rows or read(version, name)
    names = [n for n, _, _ in layers]
    est_t, lay_t = route_arrays(df, "test", test_nodes, names, name)
    est_u, lay_u = route_arrays(df, "tune", tune_nodes, names, name)
    model = calibrate_capped(ga.bsd[tune_nodes].ravel(), est_u.ravel(),
                             f"route estimates {name!r}: {tune_nodes.size} tuning-route captures")
    tables = {n: layer_confusion(np.asarray(v, np.int64)[tune_nodes], lay_u[n], bits)
              for n, v, bits in layers}
    binned, edges = ({"test": {}, "tune": {}}, {}) if bins < 2 else confidence_bins(
        df, layers, {"test": test_nodes.shape, "tune": tune_nodes.shape}, bins)
    for n, v, bits in layers:
        if n in binned["tune"]:
            tables[n] = binned_confusion(np.asarray(v, np.int64)[tune_nodes], lay_u[n],
                                         binned["tune"][n], bits, bins)
    return {"test": (est_t, lay_t), "tune": (est_u, lay_u), "model": model, "tables": tables,
            "soft": scored_world(df, version, ga, test_nodes, tune_nodes, name, soft),
            "bins": binned if edges else {"test": None, "tune": None},
            "bin_edges": None if not edges else {
                "bins": bins, "edges": edges,
                "rule": "equal-count bins of the tuning captures' confidence"},
            "measured": measured_accuracies(ga, tune_nodes, est_u, lay_u, layers),
            "artifact": {"name": name, "created": meta.get("created"),
                         "info": {k: v for k, v in (meta.get("info") or {}).items()
                                  if k in ("model", "layers", "captures", "bit_accuracy",
                                           "captures_per_s", "observations")}}}


def world_setups(version: Any, estimates: str | None, ga: Any, rs_test: Any, rs_tune: Any,
                 layers: list[tuple[str, np.ndarray, int]], error_models: list[str], bins: int,
                 model: Any, bsd_q: tuple[float, float]) -> list[dict[str, Any]]:
    """What the city-scale filters of each error model of ``error_models`` need: copies of
    the route sets (``cityscale.RouteSet``) carrying the images' estimates (``estimates``:
    the route-estimates artifact, read once; None: the simulated ones kept), the BSD's
    observation model, the layers' tables, the bits' measured accuracies, the graded codes
    and the error chains (``fit_route_chains``), all from the tuning routes alone. ``model``
    / ``bsd_q``: the simulated world's, kept without estimates. The estimates and each
    likelihood kind (soft, graded) are computed once, whatever the models sharing them."""
    from dataclasses import replace

    from bsdpipe.core.errors import ConfigError

    base, rows, scored, out = None, None, {}, []
    for error_model in error_models:
        soft = error_model.split("-")[0] if error_model.startswith(("soft", "graded")) else None
        if soft and estimates is None:
            raise ConfigError(f"error model {error_model!r} scores the images' probabilities: "
                              "it needs world.observations = 'estimated'.")
        test, tune = replace(rs_test), replace(rs_tune)
        su: dict[str, Any] = {"kind": error_model, "world": None, "model": model,
                              "tables": None, "bsd_q": bsd_q, "graded": None, "test": test,
                              "tune": tune}
        if estimates is not None:
            if base is None:
                rows = read(version, estimates)
                base = estimated_world(version, estimates, ga, test.nodes, tune.nodes, layers,
                                       bins=bins, rows=rows)
            if soft not in scored:
                scored[soft] = scored_world(rows[0], version, ga, test.nodes, tune.nodes,
                                            estimates, soft)
            world = {**base, "soft": scored[soft]}
            test.layer_bins, tune.layer_bins = world["bins"]["test"], world["bins"]["tune"]
            test.est, test.layer_est = world["test"]
            tune.est, tune.layer_est = world["tune"]
            su.update(world=world, model=world["model"], tables=world["tables"],
                      bsd_q=(world["measured"]["q_junction"], world["measured"]["q_gap"]))
            if soft:
                test.bsd_lik, tune.bsd_lik = world["soft"]["test"], world["soft"]["tune"]
                su["graded"] = world["soft"].get("codes")
        su["chain"] = fit_route_chains(ga.bsd[tune.nodes], tune, layers, error_model, bins)
        out.append(su)
    return out


def choose_error_model(tried: dict[str, tuple], length: int, hold: int
                       ) -> tuple[str, dict[str, Any] | None]:
    """(kind, report) of the error model a method uses: ``tried`` maps each candidate to
    (setup, temperature fit or None, temperature, ``run_at``). One candidate: it (report
    None). Several: each ranked on the tuning routes at its own temperature like the
    temperatures (``tuning_score``: the rule met, then the mean share of each route correctly
    localised from its first fix); ties go to the one listed first."""
    kinds = list(tried)
    if len(kinds) == 1:
        return kinds[0], None
    rows = {}
    for k, (_, fit, temp, run_at) in tried.items():
        row = next((r for r in (fit or {}).get("tries", ()) if r["temperature"] == temp), None)
        rows[k] = {"temperature": temp,
                   **(row if row is not None else tuning_score(run_at, temp, length, hold)[1])}
    pick = max(kinds, key=lambda k: (rows[k]["qualified"], rows[k]["correct_area"]))
    return pick, {"chosen": pick, "tried": rows,
                  "rule": ("on the tuning routes, each at its own temperature: a qualifying "
                           "threshold first, then the mean share of each route correctly "
                           "localised from its first fix; ties to the first listed")}


def error_model_report(setups: list[dict[str, Any]]) -> dict[str, Any]:
    """The result's ``error_model``: the kind, its chains and fitted BSD model (``platt`` /
    ``graded``); several candidates: ``candidates``, one such report each."""
    def one(su: dict[str, Any]) -> dict[str, Any]:
        soft = (su["world"] or {}).get("soft") or {}
        return {"kind": su["kind"],
                "chains": {k: v.to_dict() for k, v in (su["chain"] or {}).items()},
                **{k: soft[k] for k in ("platt", "graded") if k in soft}}

    if len(setups) == 1:
        return one(setups[0])
    return {"kind": "chosen per method on the tuning routes",
            "candidates": [one(su) for su in setups]}


def calibrate_capped(true_bsd: np.ndarray, est_bsd: np.ndarray, source: str) -> Any:
    """The per-bit-type confusion of ``calibrate`` (additive smoothing 1), with a bit type
    whose errors reach chance (p_fp + p_fn >= 1: the bits say nothing, or the opposite, on
    the tuning routes) held just below it (p_fp + p_fn = 0.999, in proportion): such bits
    then carry almost no evidence instead of evidence read backwards."""
    from bsdpipe.localise.beyond.observation import BitConfusion, ObservationModel

    t = np.asarray(true_bsd).astype(np.uint8)
    e = np.asarray(est_bsd).astype(np.uint8)
    confs, counts = {}, {"pairs": int(t.size)}
    for bt, bits in (("junction", (3, 2)), ("gap", (1, 0))):
        tb = np.concatenate([(t >> b) & 1 for b in bits])
        eb = np.concatenate([(e >> b) & 1 for b in bits])
        n0, n1 = int(np.sum(tb == 0)), int(np.sum(tb == 1))
        fp, fn = int(np.sum((tb == 0) & (eb == 1))), int(np.sum((tb == 1) & (eb == 0)))
        p_fp, p_fn = (fp + 1.0) / (n0 + 2.0), (fn + 1.0) / (n1 + 2.0)
        capped = p_fp + p_fn >= 0.999
        if capped:
            k = 0.999 / (p_fp + p_fn)
            p_fp, p_fn = p_fp * k, p_fn * k
        confs[bt] = BitConfusion(p_fp, p_fn)
        counts[bt] = {"true0": n0, "true1": n1, "fp": fp, "fn": fn, "at_chance": capped}
    return ObservationModel(confs["junction"], confs["gap"], source=source, counts=counts)


#: confusion: errors independent; chain-bsd / chain: the BSD's / every factor's errors a chain
#: along the route; soft / soft-chain: the BSD from its probabilities, the layers as
#: confusion / chain; graded / graded-chain: the BSD's probabilities against the map's graded
#: BSDs, the layers as confusion / chain
ERROR_MODELS = ("confusion", "chain-bsd", "chain", "soft", "soft-chain", "graded",
                "graded-chain")


def fit_route_chains(true_bsd: np.ndarray, tune: Any, layers: list[tuple[str, np.ndarray, int]],
                     kind: str = "chain", bins: int = 1) -> dict[str, Any] | None:
    """The errors' chains along a route (``factorchain.FactorChain``: per bit, P(error at t |
    true bit at t, true bit at t-1, error at t-1), additive smoothing 1), counted over the
    consecutive captures of the tuning routes ``tune`` (a ``cityscale.RouteSet``; their true
    BSDs ``true_bsd`` (R, W)): key ``bsd`` (not for ``soft-chain``) and, for ``kind``
    ``chain`` and ``soft-chain``, every layer of ``layers`` by name; None for ``confusion``
    and ``soft`` (errors independent). A layer with confidence bins (``tune.layer_bins``,
    ``bins`` > 1) has its chain counted per bin."""
    from bsdpipe.core.errors import ConfigError
    from bsdpipe.localise.beyond.factorchain import fit_factor_chain

    if kind not in ERROR_MODELS:
        raise ConfigError(f"error model {kind!r} unknown; choose from {list(ERROR_MODELS)}.")
    if kind in ("confusion", "soft", "graded"):
        return None
    src = f"{tune.nodes.shape[0]} tuning routes"
    out = {} if kind in ("soft-chain", "graded-chain") else {
        "bsd": fit_factor_chain(true_bsd, tune.est, 4, source=src)}
    if kind in ("chain", "soft-chain", "graded-chain"):
        for n, v, bits in layers:
            cb = (getattr(tune, "layer_bins", None) or {}).get(n) if bins > 1 else None
            out[n] = fit_factor_chain(np.asarray(v, np.int64)[tune.nodes], tune.layer_est[n],
                                      bits, source=src, conf_bin=cb,
                                      bins=bins if cb is not None else 1)
    return out


def tuning_score(run_at: Any, t: float, length: int, hold: int
                 ) -> tuple[tuple[bool, float], dict[str, Any]]:
    """(rank, row) of the filter tempered at ``t`` on the tuning routes (``run_at`` as in
    ``fit_temperature``): the rule met (a qualifying threshold), then the mean share of each
    route spent correctly localised from its first fix on."""
    tr, ch = run_at(t)
    first, ok = tr.first(ch["threshold"], hold)
    area = float(np.mean(np.where(ok, (length - first + 1) / length, 0.0)))
    wrong = int(((first > 0) & ~ok).sum())
    return (bool(ch["qualified"]), round(area, 6)), {
        "threshold": ch["threshold"], "qualified": bool(ch["qualified"]),
        "correct_area": round(area, 4), "false_k": wrong, "n": int(first.size)}


def fit_temperature(run_at: Any, length: int, hold: int, temperatures: tuple[float, ...],
                    widen: bool) -> dict[str, Any]:
    """The emission temperature of one method chosen on the tuning routes alone.

    Images of nearby captures err together (the same street seen 10 m on), so an emission
    that multiplies per-capture likelihoods as if independent overstates the evidence; its
    log-likelihood divided by T counts n correlated captures as n / T independent ones.
    ``run_at(T) -> (run, choice)`` runs the filter tempered at T on the tuning routes (routes
    of ``length`` captures) and picks its threshold by the driver's rule (``choice``:
    threshold, qualified; localised after ``hold`` captures at or above it). Each T of
    ``temperatures`` (widened by sqrt 2 while the best lies at an edge, with ``widen``) is
    ranked by: the rule met (a qualifying threshold), then the mean share of each route spent
    correctly localised from its first fix on (the area under the within-n curve), then the
    lower T (ties go to the value listed first). With ``widen``, while no T meets the rule the
    grid also widens upward (up to 8 values), wherever the best lies."""
    from bsdpipe.evaluate.robust_tuning import choose_temperature

    def score(t: float) -> tuple[Any, dict[str, Any]]:
        return tuning_score(run_at, t, length, hold)

    best, tries = choose_temperature(score, tuple(float(t) for t in temperatures), widen,
                                     needs=lambda rank: rank[0])
    return {"temperature": best, "tries": tries,
            "rule": ("on the tuning routes: a qualifying threshold first, then the mean share "
                     "of each route correctly localised from its first fix, then the lower "
                     "temperature")}
