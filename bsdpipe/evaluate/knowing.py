"""Knowing when it knows: the in-map model (``bsdpipe.localise.beyond.inmap``) on sequences of
this city, of other cities located in this city's map (every declared localisation is false:
the traveller is not in this map), and of this city with a teleport half way (a jump).

Protocol (driver ``inmap`` of ``bsdpipe.evaluate.experiment``):

- test and tuning routes are drawn as for the city-scale evaluation (``longroutes``), and
  simulated there (``cityscale.simulate``: bits flipped at q, heading changes, odometry, compass);
- **thresholds** (:func:`choose_rule`): a localisation is declared where the mass near the
  best location reaches ``t`` and P(in this map) reaches ``p_in`` (two thresholds: the mass
  says where, P(in map) whether the map holds the traveller at all). Both are fitted on
  tuning sequences with the in-map model on: among the pairs of the grids
  (``cityscale.THRESHOLDS`` x ``P_IN_GRID``) whose false count meets the bound on EACH kind of
  tuning sequence apart (exact counts) - this city's tuning routes (the first fix wrong), each
  other city's tuning routes (drawn with the tuning seed) located in this map, where every
  declared localisation is false, and with a jump this city's tuning routes jumped the same
  way, where any fix at a wrong location (before or after the jump) is false - the pair that
  localises most of this city's tuning routes correctly within 40 captures (then within 20;
  ties to the higher pair). With a ``prior_nats`` grid the prior log-odds of being in the
  map is fitted too: the tuning sequences are filtered once per prior, each gets its pair,
  and the prior whose pair qualifies and localises most tuning routes within 40 (then 20;
  ties to the more sceptical prior) is used. The in-map model's ``evidence_nats`` (the
  hazard) is fixed beforehand (``InMapConfig``; not tuned on any reported sequence);
- **in map**: this city's test routes, with the in-map model and without it (the filter as the
  city-scale evaluation runs it) at that threshold: % within L, false;
- **wrong map**: each other city's test routes (drawn there with the same seed, simulated at the
  same q) located in this city's map: % declared localised (all of them false) with the 95 %
  Wilson interval, and % declared "not in this map" at the last capture;
- **jump**: this city's routes whose captures after ``jump_at`` come from another route (a
  teleport): % re-localised correctly within 40 captures of the jump, % false (a fix, the
  first capture at or above the threshold after one below it, at a wrong location), % still
  holding the old fix at the jump and the median captures until it is dropped;
- **leaving the map** (with a jump and other cities): this city's test routes whose captures
  after ``jump_at`` are each other city's test routes': % "not in this map" and % declared
  localised (false) at the last capture, % with a new fix after leaving (false), % still
  declared 40 captures after it, and the median captures until "not in this map". Reported
  only: no threshold is fitted on this kind.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError
from bsdpipe.evaluate import cityscale as cs
from bsdpipe.evaluate.longroutes import draw_long_routes
from bsdpipe.localise.beyond.inmap import (
    NOT_IN_MAP,
    Background,
    InMapConfig,
    InMapFilter,
    declared,
)
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.stages.layers import load_layers
from bsdpipe.store.graph_io import load_graph_arrays

#: the P(in map) thresholds tried beside the mass thresholds (``choose_rule``; 0: none)
P_IN_GRID = (0.0, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999)


def _run(im: InMapFilter | None, ff: Any, rs: cs.RouteSet, use: list, motion: list[str],
         truth_loc: np.ndarray | None) -> dict[str, np.ndarray]:
    """(R, W) mass near the best location, P(in map), best location, correct over a route set
    (``im`` None: the plain filter, P(in map) = 1), and with the model's
    ``redeclare_on_evidence`` whether the track's recent captures fit and which track holds
    the belief (``inmap.declared``)."""
    R, W = rs.nodes.shape
    mass, p_in = np.zeros((R, W)), np.ones((R, W))
    loc = np.full((R, W), -1, np.int64)
    state = np.zeros((R, W), np.int8)
    fits, track = np.zeros((R, W), bool), np.zeros((R, W), np.int64)
    for r in range(R):
        obs = cs.observations(rs, r, use, motion)
        if im is None:
            b = ff.initial(obs[0])
            for i in range(W):
                if i:
                    nb_, lz = ff.step(b, obs[i])
                    b = nb_ if np.isfinite(lz) else ff.initial(obs[i])
                _, loc[r, i], mass[r, i] = ff.best(b)
        else:
            run = im.run(obs)
            mass[r], p_in[r], loc[r] = run.mass, run.p_in, run.location
            lost = run.state == NOT_IN_MAP
            state[r] = np.where(lost, NOT_IN_MAP, 0)
            fits[r], track[r] = run.fits, run.track
    correct = (loc == truth_loc) if truth_loc is not None else np.zeros((R, W), bool)
    out = {"mass": mass, "p_in": p_in, "loc": loc, "correct": correct, "state": state}
    if im is not None and im.cfg.redeclare_on_evidence:
        out |= {"fits": fits, "track": track}
    return out


def rule_confidence(d: dict[str, np.ndarray], p_in_min: float,
                    threshold: float | None = None) -> np.ndarray:
    """(R, W) the mass where P(in map) reaches ``p_in_min``, else 0: the two-threshold rule
    (mass >= t and P(in map) >= p_in_min) as one confidence thresholded at t. With the
    threshold ``t`` and the tracker's ``fits`` / ``track`` in ``d``: 0 also where a track's
    lost fix would be declared again while its recent captures do not fit
    (``inmap.declared``)."""
    conf = np.where(d["p_in"] >= p_in_min, d["mass"], 0.0)
    if threshold is None or "fits" not in d:
        return conf
    return np.where(declared(conf >= threshold, d["fits"], d["track"]), conf, 0.0)


def _with_conf(d: dict[str, np.ndarray], p_in_min: float,
               threshold: float | None = None) -> dict[str, np.ndarray]:
    return {**d, "conf": rule_confidence(d, p_in_min, threshold)}


def _held(hit: np.ndarray, hold: int) -> np.ndarray:
    out = hit.copy()
    for h in range(1, max(1, int(hold))):
        out[:, h:] &= hit[:, :-h]
        out[:, :h] = False
    return out


def _false_and_within(kind: str, d: dict[str, np.ndarray], conf: np.ndarray, t: float,
                      hold: int) -> tuple[int, int, int]:
    """(false count, correct within 40, correct within 20) of one kind of tuning sequence at
    threshold ``t`` on ``conf``: this city's routes (the first fix wrong), another city's
    (any fix), or this city's with a jump (any fix at a wrong location)."""
    hit = _held(conf >= t, hold)
    if kind == "foreign":
        return int(hit.any(1).sum()), 0, 0
    if kind == "jump":
        return int(_wrong_fixes({**d, "conf": conf}, t, hold).sum()), 0, 0
    first = np.where(hit.any(1), hit.argmax(1), -1)
    ok = (first >= 0) & d["correct"][np.arange(first.size), np.clip(first, 0, None)]
    return (int(((first >= 0) & ~ok).sum()), int((ok & (first < 40)).sum()),
            int((ok & (first < 20)).sum()))


def choose_rule(kinds: list[tuple[str, str, dict[str, np.ndarray]]], max_false_pct: float,
                hold: int = 1, bound: str = "point", z: float = 0.0) -> dict[str, Any]:
    """The two thresholds (mass ``t`` of ``cs.THRESHOLDS``, P(in map) ``p_in`` of
    ``P_IN_GRID``) fitted on tuning sequences: among the pairs whose false count meets
    ``max_false_pct`` on EACH kind apart (exact counts, ``core.thresholds.qualifies``: on
    other cities' sequences with ``bound`` and ``z`` (the point rate or its one-sided Wilson
    upper bound: a wrong map's answer is judged by its upper bound), on this city's own and
    jumped sequences the point rate; a rare
    kind is not diluted by the others), the one that localises most of this city's tuning
    routes correctly within 40 captures (then within 20; ties go to the higher, safer pair).
    ``kinds``: (name, "in_map" | "foreign" | "jump", run arrays); the first "in_map" kind is
    the objective's. When no pair qualifies, the highest pair with ``qualified`` False."""
    from bsdpipe.core import thresholds

    best: tuple | None = None
    n_ok = 0
    for p in P_IN_GRID:
        for t in cs.THRESHOLDS:
            rows = [_false_and_within(k, d, rule_confidence(d, p, t), t, hold)
                    for _, k, d in kinds]
            if not all(thresholds.qualifies(f, d["mass"].shape[0], max_false_pct,
                                            *((bound, z) if k == "foreign" else ("point", 0.0)))
                       for (f, _, _), (_, k, d) in zip(rows, kinds)):
                continue
            n_ok += 1
            obj = next(((w40, w20) for (_, w40, w20), (_, k, _) in zip(rows, kinds)
                        if k == "in_map"), (0, 0))
            key = (obj, p, t)
            if best is None or key >= best[0]:
                best = (key, p, t, rows)
    if best is None:
        p, t = P_IN_GRID[-1], cs.THRESHOLDS[-1]
        rows = [_false_and_within(k, d, rule_confidence(d, p, t), t, hold) for _, k, d in kinds]
        qualified = False
    else:
        _, p, t, rows = best
        qualified = True
    return {"threshold": t, "p_in_min": p, "qualified": qualified, "qualifying_pairs": n_ok,
            "per_kind": [{"kind": name, "false_k": f, "n": int(d["mass"].shape[0]),
                          **({"within40_k": w40, "within20_k": w20} if k == "in_map" else {})}
                         for (name, k, d), (f, w40, w20) in zip(kinds, rows)]}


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
             show_progress: bool = True, bound: str = "point", z: float = 0.0,
             prior_nats: tuple[float, ...] = ()) -> dict[str, Any]:
    """See the module docstring; ``others``: published versions of the other cities;
    ``prior_nats``: the prior log-odds grid fitted beside the thresholds (() : the model's)."""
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
    bg = Background(ff)
    test, tinfo = draw_long_routes(ga, n_routes, length, seed)
    tune, uinfo = draw_long_routes(ga, n_tune, length, tune_seed)
    rs_test = cs.simulate(ga, test.nodes, sim, seed, layers, tinfo)
    rs_tune = cs.simulate(ga, tune.nodes, sim, tune_seed, layers, uinfo)
    loc_of = ga.node_location
    other = [(ov, og, [x for x in load_layers(ov, og, spec["layers"]) if x[0] in spec["layers"]])
             for ov, og in ((ov, load_graph_arrays(ov)) for ov in others)]  # loaded once
    foreign_tune = []
    for ov, og, ol in other:
        oroutes, oinfo = draw_long_routes(og, n_tune, length, tune_seed)
        foreign_tune.append((_name(ov), ol, cs.simulate(og, oroutes.nodes, sim, tune_seed, ol,
                                                        oinfo)))
    jr = _jumped(rs_tune, jump_at, tune_seed) if jump_at else None
    fits = []
    for prior in prior_nats or (inmap.prior_nats,):
        cfg = dataclasses.replace(inmap, prior_nats=prior)
        im = InMapFilter(ff, cfg, bg)
        kinds: list[tuple[str, str, dict[str, np.ndarray]]] = [
            ("this city", "in_map", _run(im, ff, rs_tune, use, spec["motion"],
                                         loc_of[rs_tune.nodes]))]
        # other cities' tuning sequences in this map: every declared localisation is false
        for name, ol, ors in foreign_tune:
            kinds.append((name, "foreign", _run(im, ff, ors, ol, spec["motion"], None)))
        if jr is not None:  # this city's tuning routes with the jump: any wrong fix counts
            kinds.append(("this city, jumped", "jump",
                          _run(im, ff, jr, use, spec["motion"], loc_of[jr.nodes])))
        fits.append((im, {**choose_rule(kinds, max_false_tune_pct, hold, bound, z),
                          "prior_nats": cfg.prior_nats, "bound": bound, "z": z}))
    im, ch = max(fits, key=lambda f: _fit_key(f[1]))
    if len(fits) > 1:
        ch = {**ch, "per_prior": [{k: f[k] for k in ("prior_nats", "threshold", "p_in_min",
                                                      "qualified")} | _objective(f)
                                  for _, f in fits]}
    thr, pmin = ch["threshold"], ch["p_in_min"]
    out: dict[str, Any] = {"city": version.manifest().get("city"), "version": version.name,
                           "config": config, "routes": n_routes, "length": length,
                           "seed": seed, "tune_seed": tune_seed, "tuning": ch,
                           "evidence_nats": inmap.evidence_nats, "q": list(sim.bsd_q)}
    with_m = _with_conf(_run(im, ff, rs_test, use, spec["motion"], loc_of[rs_test.nodes]), pmin,
                        thr)
    plain = _with_conf(_run(None, ff, rs_test, use, spec["motion"], loc_of[rs_test.nodes]), 0.0)
    tp = cs.choose_threshold(_arrays(config, _with_conf(_run(
        None, ff, rs_tune, use, spec["motion"], loc_of[rs_tune.nodes]), 0.0)),
        max_false_tune_pct, hold, "point")
    out["in_map"] = {"with_model": cs.summarise(_arrays(config, with_m), thr, hold=hold),
                     "without_model": cs.summarise(_arrays(config, plain), tp["threshold"],
                                                   hold=hold),
                     "without_model_threshold": tp["threshold"]}
    for k in ("curve_localised_pct", "curve_false_pct"):
        out["in_map"]["with_model"].pop(k, None)
        out["in_map"]["without_model"].pop(k, None)
    wrong: dict[str, Any] = {}
    leave: dict[str, Any] = {}
    for ov, og, ol in other:  # the test routes of the other cities
        oroutes, oinfo = draw_long_routes(og, n_routes, length, seed)
        ors = cs.simulate(og, oroutes.nodes, sim, seed, ol, oinfo)
        if jump_at:  # this city's test routes leaving into the other city's
            leave[_name(ov)] = _leave(im, ga, rs_test, ors, use, spec["motion"], thr, pmin,
                                      jump_at, seed, hold)
        d = _with_conf(_run(im, ff, ors, ol, spec["motion"], None), pmin, thr)
        dp = _with_conf(_run(None, ff, ors, ol, spec["motion"], None), 0.0)
        wrong[_name(ov)] = {
            "declared": cs.pct_ci(_held(d["conf"] >= thr, hold).any(1)),
            "declared_without_model": cs.pct_ci(_held(dp["conf"] >= tp["threshold"], hold)
                                                .any(1)),
            "not_in_map_at_end": cs.pct_ci(d["state"][:, -1] == NOT_IN_MAP)}
    if wrong:
        pooled = np.concatenate([np.repeat([True, False], [w["declared"]["k"],
                                                           w["declared"]["n"] - w["declared"]["k"]])
                                 for w in wrong.values()])
        out["wrong_map"] = {"cities": wrong, "pooled_declared": cs.pct_ci(pooled)}
    if leave:
        out["leave"] = leave
    if jump_at:
        out["jump"] = _jump(im, ga, rs_test, use, spec["motion"], thr, pmin, jump_at, seed, hold)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["threshold"] = thr
    out["p_in_min"] = pmin
    return out


def _objective(fit: dict[str, Any]) -> dict[str, int]:
    k = next(x for x in fit["per_kind"] if "within40_k" in x)
    return {"within40_k": k["within40_k"], "within20_k": k["within20_k"]}


def _fit_key(fit: dict[str, Any]) -> tuple:
    """A qualified fit first, then most of this city's tuning routes correct within 40 (then
    20), then the larger prior_nats (the more sceptical prior)."""
    o = _objective(fit)
    prior = fit["prior_nats"] if fit["prior_nats"] is not None else math.inf
    return (fit["qualified"], o["within40_k"], o["within20_k"], prior)


def _name(version: Any) -> str:
    return version.manifest().get("city") or version.path.parent.name


def _wrong_fixes(d: dict[str, np.ndarray], thr: float, hold: int = 1) -> np.ndarray:
    """(R,) whether a fix (a capture at or above ``thr`` after one below it, or the first) was
    at a wrong location anywhere in the sequence."""
    hit = _held(d["conf"] >= thr, hold)
    new = hit & ~np.concatenate([np.zeros((hit.shape[0], 1), bool), hit[:, :-1]], axis=1)
    return (new & ~d["correct"]).any(1)


def _jumped(rs: cs.RouteSet, at: int, seed: int) -> cs.RouteSet:
    """The routes with their captures from ``at`` on taken from another route's first ones
    (a teleport; the jump's own heading change and distance are random)."""
    R = rs.nodes.shape[0]
    perm = np.random.default_rng([int(seed), 0x7E1E]).permutation(R)
    perm = np.where(perm == np.arange(R), (perm + 1) % R, perm)
    donor = cs.RouteSet(rs.nodes[perm], rs.est[perm],
                        {k: v[perm] for k, v in rs.layer_est.items()}, rs.signs[perm],
                        rs.heads[perm], rs.compass[perm], rs.dists[perm], rs.seed, rs.info)
    return _spliced(rs, donor, at, seed)


def _spliced(rs: cs.RouteSet, donor: cs.RouteSet, at: int, seed: int) -> cs.RouteSet:
    """Route r's captures up to ``at``, then donor route r's first ones (a jump within the map,
    or, with another city's routes, the traveller leaving it); the move between them has a
    random heading change and distance."""
    R, W = rs.nodes.shape

    def cat(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # per capture
        return np.concatenate([a[:, :at], b[:, :W - at]], axis=1)

    def move(a: np.ndarray, b: np.ndarray, jump: np.ndarray) -> np.ndarray:  # per move
        return np.concatenate([a[:, :at - 1], jump[:, None], b[:, :W - at - 1]], axis=1)

    rng = np.random.default_rng([int(seed), 0x7E1F])
    jh = rng.uniform(-180.0, 180.0, R)
    jd = rng.uniform(0.0, 20.0, R)
    return cs.RouteSet(cat(rs.nodes, donor.nodes), cat(rs.est, donor.est),
                       {k: cat(v, donor.layer_est[k]) for k, v in rs.layer_est.items()},
                       move(rs.signs, donor.signs, np.zeros(R, rs.signs.dtype)),
                       move(rs.heads, donor.heads, jh), cat(rs.compass, donor.compass),
                       move(rs.dists, donor.dists, jd), rs.seed, rs.info)


def _leave(im: InMapFilter, ga: Any, rs: cs.RouteSet, donor: cs.RouteSet, use: list,
           motion: list[str], thr: float, p_in_min: float, at: int, seed: int,
           hold: int = 1) -> dict[str, Any]:
    """The test routes leaving the map at ``at``: their captures from there on are another
    city's test routes' (:func:`_spliced`). After it every declared localisation is false."""
    j = _spliced(rs, donor, at, seed)
    R, W = j.nodes.shape
    truth = np.full((R, W), -2, np.int64)  # no location of this map after the exit
    truth[:, :at] = ga.node_location[rs.nodes[:, :at]]
    d = _with_conf(_run(im, im.ff, j, use, motion, truth), p_in_min, thr)
    hit = _held(d["conf"] >= thr, hold)
    new = hit & ~np.concatenate([np.zeros((R, 1), bool), hit[:, :-1]], axis=1)
    lost = d["state"] == NOT_IN_MAP
    to_lost = np.array([np.argmax(lost[r, at:]) if lost[r, at:].any() else W - at
                        for r in range(R)])
    return {"at": at, "not_in_map_at_end": cs.pct_ci(lost[:, -1]),
            "declared_at_end": cs.pct_ci(hit[:, -1]),
            "new_fix_after_leaving": cs.pct_ci(new[:, at:].any(1)),
            "declared_40_after": cs.pct_ci(hit[:, at + 40:].any(1)),
            "median_captures_to_not_in_map": float(np.median(to_lost))}


def _jump(im: InMapFilter, ga: Any, rs: cs.RouteSet, use: list, motion: list[str],
          thr: float, p_in_min: float, at: int, seed: int, hold: int = 1) -> dict[str, Any]:
    """The test routes with a jump at ``at`` (:func:`_jumped`)."""
    j = _jumped(rs, at, seed)
    R, W = j.nodes.shape
    d = _with_conf(_run(im, im.ff, j, use, motion, ga.node_location[j.nodes]), p_in_min, thr)
    hit = _held(d["conf"] >= thr, hold)
    after = hit[:, at:at + 40] & d["correct"][:, at:at + 40]
    # a false localisation: a fix at a wrong location; the old fix held on after the jump is
    # counted apart
    bad = _wrong_fixes(d, thr, hold)
    detect = np.array([np.argmax(~hit[r, at:]) if (~hit[r, at:]).any() else W - at
                       for r in range(R)])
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
             f"in-map evidence {r['evidence_nats']} nats; declared where the mass near the best "
             f"location reaches {r['threshold']} and P(in this map) reaches {r['p_in_min']}, "
             f"both chosen on the tuning routes (seed {r['tune_seed']}) with the model on.", "",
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
    for city, x in r.get("leave", {}).items():
        lines += ["", f"Leaving the map for {city} at capture {x['at']}: 'not in this map' at the "
                  f"end {_cell(x['not_in_map_at_end'])}, declared at the end (false) "
                  f"{_cell(x['declared_at_end'])}, a new fix after leaving (false) "
                  f"{_cell(x['new_fix_after_leaving'])}, 'not in this map' after "
                  f"{x['median_captures_to_not_in_map']:g} captures (median)."]
    lines += ["", "Observations simulated (bits flipped at q)."]
    return "\n".join(lines) + "\n"
