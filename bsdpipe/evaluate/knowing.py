"""Knowing when it knows: the in-map model (``bsdpipe.localise.beyond.inmap``) on sequences of
this city, of other cities located in this city's map (every declared localisation is false:
the traveller is not in this map), and of this city with a teleport half way (a jump).

Protocol (driver ``inmap`` of ``bsdpipe.evaluate.experiment``):

- test and tuning routes are drawn as for the city-scale evaluation (``longroutes``), and
  simulated there (``cityscale.simulate``: bits flipped at q, heading changes, odometry, compass);
- **threshold**: chosen on tuning sequences with the in-map model on, by the city-scale rule
  (``cityscale.choose_threshold``: exact counts, the lowest threshold whose false count meets
  the bound) on each kind of tuning sequence apart, and the highest of those: this city's
  tuning routes, each other city's tuning routes (drawn with the tuning seed) located in this
  map, where every declared localisation is false, and with a jump the tuning routes jumped
  the same way, where any fix at a wrong location (before or after the jump) is false; the in-map model's ``evidence_nats`` is fixed beforehand
  (``InMapConfig``; not tuned on any reported sequence);
- **in map**: this city's test routes, with the in-map model and without it (the filter as the
  city-scale evaluation runs it) at that threshold: % within L, false;
- **wrong map**: each other city's test routes (drawn there with the same seed, simulated at the
  same q) located in this city's map: % declared localised (all of them false) with the 95 %
  Wilson interval, and % declared "not in this map" at the last capture;
- **jump**: this city's routes whose captures after ``jump_at`` come from another route (a
  teleport): % re-localised correctly within 40 captures of the jump, % false (a fix, the
  first capture at or above the threshold after one below it, at a wrong location), % still
  holding the old fix at the jump and the median captures until it is dropped.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError
from bsdpipe.evaluate import cityscale as cs
from bsdpipe.evaluate.longroutes import draw_long_routes
from bsdpipe.localise.beyond.inmap import NOT_IN_MAP, Background, InMapConfig, InMapFilter
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.stages.layers import load_layers
from bsdpipe.store.graph_io import load_graph_arrays


def _run(im: InMapFilter | None, ff: Any, rs: cs.RouteSet, use: list, motion: list[str],
         truth_loc: np.ndarray | None, thr: float = 1.0) -> dict[str, np.ndarray]:
    """(R, W) confidence, correct, state over a route set (``im`` None: the plain filter)."""
    R, W = rs.nodes.shape
    conf = np.zeros((R, W))
    loc = np.full((R, W), -1, np.int64)
    state = np.zeros((R, W), np.int8)
    for r in range(R):
        obs = cs.observations(rs, r, use, motion)
        if im is None:
            b = ff.initial(obs[0])
            for i in range(W):
                if i:
                    nb_, lz = ff.step(b, obs[i])
                    b = nb_ if np.isfinite(lz) else ff.initial(obs[i])
                _, loc[r, i], conf[r, i] = ff.best(b)
        else:
            run = im.run(obs, threshold=thr)
            conf[r], loc[r], state[r] = run.confidence, run.location, run.state
    correct = (loc == truth_loc) if truth_loc is not None else np.zeros((R, W), bool)
    return {"conf": conf, "loc": loc, "correct": correct, "state": state}


def _arrays(name: str, d: dict[str, np.ndarray]) -> cs.RunArrays:
    R, W = d["conf"].shape
    z = np.zeros((R, W))
    return cs.RunArrays(name, d["conf"], d["loc"], d["correct"], z.astype(np.int64), z, None,
                        None, 0)


def evaluate(version: Any, config: str, others: list[Any], n_routes: int = 150,
             length: int = 200, seed: int = 3, tune_seed: int | None = None,
             n_tune: int = 300, sim: cs.Simulation | None = None,
             ass: cs.Assumptions | None = None, inmap: InMapConfig | None = None,
             max_false_tune_pct: float = 1.0, hold: int = 1, jump_at: int = 0,
             show_progress: bool = True) -> dict[str, Any]:
    """See the module docstring; ``others``: published versions of the other cities."""
    if jump_at and not 1 <= jump_at < length:
        raise ConfigError(f"jump_at must be a capture index in 1..{length - 1}, got {jump_at}.")
    sim, ass, inmap = sim or cs.Simulation(), ass or cs.Assumptions(), inmap or InMapConfig()
    tune_seed = seed + 1000 if tune_seed is None else tune_seed
    spec = cs.config_spec(config)
    t0 = time.perf_counter()
    ga = load_graph_arrays(version)
    layers = load_layers(version, ga, spec["layers"])
    use = [x for x in layers if x[0] in spec["layers"]]
    model = ObservationModel.symmetric(sim.bsd_q[0], sim.bsd_q[1])
    ff = cs.make_filter(ga, model, config, ass, layers, sim)
    im = InMapFilter(ff, inmap, Background(ff))
    test, tinfo = draw_long_routes(ga, n_routes, length, seed)
    tune, uinfo = draw_long_routes(ga, n_tune, length, tune_seed)
    rs_test = cs.simulate(ga, test.nodes, sim, seed, layers, tinfo)
    rs_tune = cs.simulate(ga, tune.nodes, sim, tune_seed, layers, uinfo)
    loc_of = ga.node_location
    tr = _run(im, ff, rs_tune, use, spec["motion"], loc_of[rs_tune.nodes])
    # other cities' tuning sequences in this map: every declared localisation is false
    off_tune = []
    other = [(ov, og, [x for x in load_layers(ov, og, spec["layers"]) if x[0] in spec["layers"]])
             for ov, og in ((ov, load_graph_arrays(ov)) for ov in others)]  # loaded once
    for _ov, og, ol in other:
        oroutes, oinfo = draw_long_routes(og, n_tune, length, tune_seed)
        ors = cs.simulate(og, oroutes.nodes, sim, tune_seed, ol, oinfo)
        off_tune.append(_run(im, ff, ors, ol, spec["motion"], None))
    # the bound holds on each kind of tuning sequence apart (a rare kind is not diluted by
    # the others): the lowest threshold that every kind's rule accepts
    kinds = [tr, *off_tune]
    chs = [cs.choose_threshold(_arrays(config, d), max_false_tune_pct, hold, "point")
           for d in kinds]
    if jump_at:  # and this city's tuning routes with the jump: any wrong fix counts
        jr = _jumped(rs_tune, jump_at, tune_seed)
        chs.append(_lowest_without_wrong_fixes(
            _run(im, ff, jr, use, spec["motion"], loc_of[jr.nodes]), max_false_tune_pct))
    ch = max(chs, key=lambda c: c["threshold"])
    ch = {**ch, "per_kind": [{"threshold": c["threshold"], "qualified": c["qualified"]}
                             for c in chs]}
    thr = ch["threshold"]
    out: dict[str, Any] = {"city": version.manifest().get("city"), "version": version.name,
                           "config": config, "routes": n_routes, "length": length,
                           "seed": seed, "tune_seed": tune_seed, "tuning": ch,
                           "evidence_nats": inmap.evidence_nats, "q": list(sim.bsd_q)}
    with_m = _run(im, ff, rs_test, use, spec["motion"], loc_of[rs_test.nodes], thr)
    plain = _run(None, ff, rs_test, use, spec["motion"], loc_of[rs_test.nodes])
    tp = cs.choose_threshold(_arrays(config, _run(None, ff, rs_tune, use, spec["motion"],
                                                  loc_of[rs_tune.nodes])),
                             max_false_tune_pct, hold, "point")
    out["in_map"] = {"with_model": cs.summarise(_arrays(config, with_m), thr, hold=hold),
                     "without_model": cs.summarise(_arrays(config, plain), tp["threshold"],
                                                   hold=hold),
                     "without_model_threshold": tp["threshold"]}
    for k in ("curve_localised_pct", "curve_false_pct"):
        out["in_map"]["with_model"].pop(k, None)
        out["in_map"]["without_model"].pop(k, None)
    wrong: dict[str, Any] = {}
    for ov, og, ol in other:
        oroutes, oinfo = draw_long_routes(og, n_routes, length, seed)
        ors = cs.simulate(og, oroutes.nodes, sim, seed, ol, oinfo)
        d = _run(im, ff, ors, ol, spec["motion"], None, thr)
        dp = _run(None, ff, ors, ol, spec["motion"], None)
        name = ov.manifest().get("city") or ov.path.parent.name
        wrong[name] = {"declared": cs.pct_ci((d["conf"] >= thr).any(1)),
                       "declared_without_model": cs.pct_ci((dp["conf"] >= tp["threshold"])
                                                           .any(1)),
                       "not_in_map_at_end": cs.pct_ci(d["state"][:, -1] == NOT_IN_MAP)}
    if wrong:
        pooled = np.concatenate([np.repeat([True, False], [w["declared"]["k"],
                                                           w["declared"]["n"] - w["declared"]["k"]])
                                 for w in wrong.values()])
        out["wrong_map"] = {"cities": wrong, "pooled_declared": cs.pct_ci(pooled)}
    if jump_at:
        out["jump"] = _jump(im, ga, rs_test, use, spec["motion"], thr, jump_at, seed)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["threshold"] = thr
    return out


def _wrong_fixes(d: dict[str, np.ndarray], thr: float) -> np.ndarray:
    """(R,) whether a fix (a capture at or above ``thr`` after one below it, or the first) was
    at a wrong location anywhere in the sequence."""
    hit = d["conf"] >= thr
    new = hit & ~np.concatenate([np.zeros((hit.shape[0], 1), bool), hit[:, :-1]], axis=1)
    return (new & ~d["correct"]).any(1)


def _lowest_without_wrong_fixes(d: dict[str, np.ndarray], max_false_pct: float
                                ) -> dict[str, Any]:
    """The lowest threshold of the city-scale grid whose count of sequences with a wrong fix
    meets the bound (exact counts)."""
    from bsdpipe.core import thresholds

    n = d["conf"].shape[0]
    for t in cs.THRESHOLDS:
        if thresholds.qualifies(int(_wrong_fixes(d, t).sum()), n, max_false_pct):
            return {"threshold": t, "qualified": True}
    return {"threshold": cs.THRESHOLDS[-1], "qualified": False}


def _jumped(rs: cs.RouteSet, at: int, seed: int) -> cs.RouteSet:
    """The routes with their captures from ``at`` on taken from another route's first ones
    (a teleport; the jump's own heading change and distance are random)."""
    R, W = rs.nodes.shape
    perm = np.random.default_rng([int(seed), 0x7E1E]).permutation(R)
    perm = np.where(perm == np.arange(R), (perm + 1) % R, perm)

    def cat(a: np.ndarray) -> np.ndarray:  # per capture
        return np.concatenate([a[:, :at], a[perm, :W - at]], axis=1)

    def move(a: np.ndarray, jump: np.ndarray) -> np.ndarray:  # per move: the jump between
        return np.concatenate([a[:, :at - 1], jump[:, None], a[perm, :W - at - 1]], axis=1)

    rng = np.random.default_rng([int(seed), 0x7E1F])
    jh = rng.uniform(-180.0, 180.0, R)
    jd = rng.uniform(0.0, 20.0, R)
    return cs.RouteSet(cat(rs.nodes), cat(rs.est), {k: cat(v) for k, v in rs.layer_est.items()},
                       move(rs.signs, np.zeros(R, rs.signs.dtype)), move(rs.heads, jh),
                       cat(rs.compass), move(rs.dists, jd), rs.seed, rs.info)


def _jump(im: InMapFilter, ga: Any, rs: cs.RouteSet, use: list, motion: list[str],
          thr: float, at: int, seed: int) -> dict[str, Any]:
    """The test routes with a jump at ``at`` (:func:`_jumped`)."""
    j = _jumped(rs, at, seed)
    R, W = j.nodes.shape
    d = _run(im, im.ff, j, use, motion, ga.node_location[j.nodes], thr)
    hit = d["conf"] >= thr
    after = hit[:, at:at + 40] & d["correct"][:, at:at + 40]
    # a false localisation: a fix at a wrong location; the old fix held on after the jump is
    # counted apart
    bad = _wrong_fixes(d, thr)
    detect = np.array([np.argmax(d["state"][r, at:] != 1) if (d["state"][r, at:] != 1).any()
                       else W - at for r in range(R)])
    return {"at": at, "relocalised_within_40": cs.pct_ci(after.any(1)),
            "false": cs.pct_ci(bad),
            "held_old_fix": cs.pct_ci((hit[:, at] & ~d["correct"][:, at])),
            "median_captures_to_leave_the_old_fix": float(np.median(detect))}


def _cell(c: dict[str, Any]) -> str:
    lo, hi = c["ci95"]
    return f"{c['pct']:.1f} [{lo:.1f}, {hi:.1f}]"


def markdown(r: dict[str, Any]) -> str:
    """The run as a report."""
    w, wo = r["in_map"]["with_model"], r["in_map"]["without_model"]
    lines = [f"# Knowing when it knows: {r['city']} {r['version']}, `{r['config']}`", "",
             f"{r['routes']} routes x {r['length']} captures (seed {r['seed']}), q = {r['q']}, "
             f"in-map evidence {r['evidence_nats']} nats; threshold {r['threshold']} chosen on "
             f"the tuning routes (seed {r['tune_seed']}) with the model on.", "",
             "| in this city's map | within 40 | within 100 | false |", "|---|---|---|---|"]
    for name, m in (("with the in-map model", w), ("without it (today's filter)", wo)):
        lines.append(f"| {name} | {_cell(m['within']['40'])} | "
                     f"{_cell(m['within'].get('100', m['within']['40']))} | "
                     f"{_cell(m['false'])} |")
    if "wrong_map" in r:
        lines += ["", "| sequences of | declared localised here (all false) | without the model "
                  "| 'not in this map' at the end |", "|---|---|---|---|"]
        for city, x in r["wrong_map"]["cities"].items():
            lines.append(f"| {city} | {_cell(x['declared'])} | "
                         f"{_cell(x['declared_without_model'])} | "
                         f"{_cell(x['not_in_map_at_end'])} |")
        lines.append(f"| pooled | {_cell(r['wrong_map']['pooled_declared'])} | | |")
    if "jump" in r:
        j = r["jump"]
        lines += ["", f"Jump at capture {j['at']}: re-localised within 40 captures "
                  f"{_cell(j['relocalised_within_40'])}, false {_cell(j['false'])}, old fix "
                  f"dropped after {j['median_captures_to_leave_the_old_fix']:g} captures "
                  "(median)."]
    lines += ["", "Observations simulated (bits flipped at q)."]
    return "\n".join(lines) + "\n"
