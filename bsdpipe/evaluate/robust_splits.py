"""The captures the calibrated evaluation (``bsdpipe.evaluate.robust``) reports on and tunes
on, with their estimates and the calibration data: simulated estimates on drawn routes, a
per-node estimates table on drawn routes, a table on a capture graph's published routes
(tuning routes drawn on the same graph, or cross-fitting folds), or on another area's graph
(leave one area out: ``area_split``)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.localise.beyond import calibration as cal
from bsdpipe.localise.beyond import motion as mot
from bsdpipe.store.graph_io import GraphArrays


# ---------------------------------------------------------------------------------------
# one split: reported captures, tuning captures, calibration data
# ---------------------------------------------------------------------------------------
@dataclass
class Split:
    """Captures to report on and to tune on, with their estimates, and the calibration data."""

    name: str
    test: mot.Captures
    test_est: np.ndarray
    tune: mot.Captures
    tune_est: np.ndarray
    off_true: np.ndarray  # locations off the reported routes: true / estimated BSDs
    off_est: np.ndarray
    off_pairs: cal.Pairs  # consecutive pairs between such locations
    info: dict[str, Any] = field(default_factory=dict)
    tune_true: np.ndarray | None = None  # true BSDs of the tuning captures
    tune_ga: GraphArrays | None = None  # the tuning routes' graph (None: the reported one's)

    def calibration_data(self, how: str, truth: str = "node"
                         ) -> tuple[np.ndarray, np.ndarray, cal.Pairs, str]:
        """(true, est, pairs, description) the observation model is fitted on. ``truth``:
        what a capture's estimate is compared with: its (nearest) node's BSD, or (off the
        map's locations) the BSD at the capture itself."""
        if how == "off-routes":
            return (self.off_true, self.off_est, self.off_pairs,
                    f"{self.off_true.size} locations off the reported routes; "
                    f"{self.off_pairs.source}")
        valid = self.tune.nodes >= 0
        true = self.tune_true
        what = "nearest node's BSD" if self.tune.xy is not None else "node's BSD"
        if truth == "capture" and self.tune.true_bsd is not None:
            true, what = self.tune.true_bsd, "the capture's own BSD"
        pairs = cal.pairs_from_routes(true, self.tune_est, self.tune.length, "tuning captures")
        return (true[valid], self.tune_est[valid], pairs,
                f"{int(valid.sum())} tuning captures (estimate vs {what}); {pairs.source}")




def route_true(ga: GraphArrays, caps: mot.Captures) -> np.ndarray:
    return np.where(caps.nodes >= 0, ga.bsd[np.clip(caps.nodes, 0, None)], 0).astype(np.uint8)


def simulated_splits(version: Any, ga: GraphArrays, cfg: Any,
                     est_by_node: np.ndarray | None = None, name: str | None = None
                     ) -> list[Split]:
    """Drawn test routes (seed) and tuning routes (seed + 1000), captured by the simulator's
    motion; estimates flipped independently with probability 1 - q (the off-route calibration
    locations: their own flips), or, with ``est_by_node`` (a per-node estimates table, e.g.
    a classifier's on rendered views of every node), the table's estimate of each captured
    node (the off-route calibration locations: the table's estimates of the nodes no test
    route passes)."""
    from bsdpipe.evaluate.inputs import draw_test_routes, flip_uniforms, simulate_estimates

    sim, _ = mot.preset_pair(cfg.motion)
    index = ga
    draw = int(np.ceil(cfg.width * 1.6))  # long enough for 40 captures 6-14 m apart
    tseed = cfg.seed + 1000
    tr = draw_test_routes(index, cfg.n_routes, draw, cfg.seed)
    tu = draw_test_routes(index, cfg.n_tune, draw, tseed)
    if cfg.capture == "off":
        from bsdpipe.core.config import OffMapConfig
        from bsdpipe.localise.beyond.offmap import load_map_inputs, simulate_captures

        jxy, bld, gh, dcfg = load_map_inputs(version)
        ocfg = OffMapConfig(heading_noise_deg=sim.heading_noise_deg,
                            odometry_noise_m=sim.odometry_noise_m, captures=cfg.width)
        test = mot.from_offmap(simulate_captures(ga, gh, tr.nodes, tr.length, ocfg, cfg.seed,
                                                 jxy, bld, dcfg))
        tune = mot.from_offmap(simulate_captures(ga, gh, tu.nodes, tu.length, ocfg, tseed,
                                                 jxy, bld, dcfg))
    else:
        test = mot.simulate(ga, tr.nodes, tr.length, sim, cfg.width, cfg.seed)
        tune = mot.simulate(ga, tu.nodes, tu.length, sim, cfg.width, tseed)

    def est_of(caps, s):
        valid = caps.nodes >= 0
        if est_by_node is not None:
            e = np.where(valid, est_by_node[np.clip(caps.nodes, 0, None)], 0)
            if (e < 0).any():
                bad = np.unique(caps.nodes[e < 0])
                raise InputError(f"estimates {name!r}: no estimate for {bad.size} node(s) on "
                                 f"the drawn test or tuning routes (e.g. {bad[:5].tolist()}); "
                                 "estimate every node of the graph (e.g. `bsdpipe render` "
                                 "of every node, then `bsdpipe classify`).")
            return e.astype(np.uint8)
        true = caps.true_bsd if caps.true_bsd is not None else route_true(ga, caps)
        e = simulate_estimates(true, cfg.q, cfg.q, flip_uniforms(caps.nodes.shape, s))
        return np.where(valid, e, 0).astype(np.uint8)

    test_est, tune_est = est_of(test, cfg.seed), est_of(tune, tseed)
    on_test = np.zeros(ga.n_nodes, bool)
    on_test[tr.nodes[tr.nodes >= 0]] = True
    if est_by_node is not None:
        cal_nodes = np.flatnonzero(~on_test & (est_by_node >= 0))
        cal_est = est_by_node[cal_nodes].astype(np.uint8)
        per_node = est_by_node
    else:
        cal_nodes = np.flatnonzero(~on_test)
        u = np.random.default_rng([tseed, 0xCA1]).random((cal_nodes.size, 1, 4))
        cal_est = simulate_estimates(ga.bsd[cal_nodes][:, None], cfg.q, cfg.q, u)[:, 0]
        per_node = _per_node(ga.n_nodes, cal_nodes, cal_est)
    off_pairs = cal.pairs_from_edges(ga.src, ga.dst, ga.bsd, per_node,
                                     np.flatnonzero(on_test), "edges off the test routes")
    info = {"test_routes": f"{cfg.n_routes} drawn, seed {cfg.seed}",
            "tune_routes": f"{cfg.n_tune} drawn, seed {tseed}",
            "captures": ("on the map's locations (bsdpipe.motion)" if cfg.capture == "on" else
                         "off the map's locations (bsdpipe.offmap: spacing 6-14 m, position "
                         "noise 1.5 m)"),
            "calibration": _cal_desc(cfg.calibration),
            "estimates": (f"simulated, independent flips, q={cfg.q}" if est_by_node is None
                          else f"table {name!r}: its estimate of each captured node (tuning "
                               "routes share nodes, and so estimates, with the test routes)")}
    return [Split("all", test, test_est, tune, tune_est, ga.bsd[cal_nodes], cal_est, off_pairs,
                  info, route_true(ga, tune))]


def _per_node(n: int, nodes: np.ndarray, est: np.ndarray) -> np.ndarray:
    out = np.full(n, -1, np.int64)
    out[nodes] = est
    return out


def _cal_desc(how: str) -> str:
    if how == "off-routes":
        return ("locations off the reported routes (confusion) and the graph's edges between "
                "them (Markov chain)")
    return ("the tuning routes' captures: (true, estimated) BSDs (confusion) and consecutive "
            "captures (Markov chain)")


def table_splits(version: Any, ga: GraphArrays, cfg: Any, est_by_node: np.ndarray,
                 routes: Any, name: str) -> list[Split]:
    """Published routes (``routes``: TestRoutes) with a per-node estimates table: every
    route reported, tuning routes drawn on the graph (``cfg.tune = "drawn"``), or one split
    per fold (``"folds"``; see the module docstring)."""
    sim, _ = mot.preset_pair(cfg.motion)
    if cfg.tune == "drawn":
        return [_drawn_split(version, ga, cfg, est_by_node, routes, name, sim)]
    n = routes.n
    if n < cfg.folds:
        raise InputError(f"test routes: {n} route(s) cannot be split into {cfg.folds} folds.")
    fold = np.arange(n) % cfg.folds
    caps_all = mot.simulate(ga, routes.nodes, routes.length, sim, routes.width, cfg.seed,
                            follow_routes=True)
    est_all = np.where(caps_all.nodes >= 0, est_by_node[np.clip(caps_all.nodes, 0, None)], 0)
    if (est_all < 0).any():
        bad = np.unique(caps_all.nodes[est_all < 0])
        raise InputError(f"estimates {name!r}: no estimate for {bad.size} node(s) on the test "
                         f"routes (e.g. {bad[:5].tolist()}).")
    est_all = est_all.astype(np.uint8)
    out = []
    for k in range(cfg.folds):
        te, tu = np.flatnonzero(fold == k), np.flatnonzero(fold != k)
        test = subset(caps_all, te)
        tune = subset(caps_all, tu)
        rep_nodes = np.unique(routes.nodes[te][routes.nodes[te] >= 0])
        keep = np.ones(ga.n_nodes, bool)
        keep[rep_nodes] = False
        keep &= est_by_node >= 0
        cal_nodes = np.flatnonzero(keep)
        if cal_nodes.size < 100:
            raise InputError(f"estimates {name!r}: only {cal_nodes.size} estimated nodes lie off "
                             f"fold {k}'s routes; calibration needs at least 100 (use fewer "
                             "folds or a larger area).")
        pairs = cal.pairs_from_edges(ga.src, ga.dst, ga.bsd, est_by_node, rep_nodes,
                                     f"edges off fold {k}'s routes")
        info = {"test_routes": f"fold {k} of {cfg.folds}: {te.size} routes (route index mod "
                               f"{cfg.folds} = {k})",
                "tune_routes": f"the other fold(s): {tu.size} routes",
                "calibration": _cal_desc(cfg.calibration) + (
                    " (their nodes may also lie on reported routes)"
                    if cfg.calibration == "tuning-routes" else
                    f": {cal_nodes.size} nodes, {pairs.n} edges"),
                "estimates": f"table {name!r}"}
        out.append(Split(f"fold{k}", test, est_all[te], tune, est_all[tu], ga.bsd[cal_nodes],
                         est_by_node[cal_nodes].astype(np.uint8), pairs, info,
                         route_true(ga, tune)))
        out[-1].info["route_index"] = te
    return out


def _drawn_split(version: Any, ga: GraphArrays, cfg: Any, est_by_node: np.ndarray,
                 routes: Any, name: str, sim: mot.SimMotion) -> Split:
    """All published routes reported; ``cfg.n_tune`` tuning routes drawn on the same graph
    (seed + 1000, the published routes' length), captured like them."""
    from bsdpipe.evaluate.inputs import draw_test_routes

    tseed = cfg.seed + 1000
    drawn = draw_test_routes(ga, cfg.n_tune, routes.width, tseed)
    test = mot.simulate(ga, routes.nodes, routes.length, sim, routes.width, cfg.seed,
                        follow_routes=True)
    tune = mot.simulate(ga, drawn.nodes, drawn.length, sim, routes.width, tseed,
                        follow_routes=True)

    rep_nodes = np.unique(routes.nodes[routes.nodes >= 0])
    keep = est_by_node >= 0
    keep[rep_nodes] = False
    off = np.flatnonzero(keep)
    pairs = cal.pairs_from_edges(ga.src, ga.dst, ga.bsd, est_by_node, rep_nodes,
                                 "edges off the reported routes")
    info = {"test_routes": f"all {routes.n} published routes",
            "tune_routes": (f"{cfg.n_tune} routes of {routes.width} nodes drawn on the same "
                            f"graph (seed {tseed}; they share locations, and so per-location "
                            "estimates, with the published routes)"),
            "calibration": _cal_desc(cfg.calibration) + (
                f": {off.size} nodes, {pairs.n} edges" if cfg.calibration == "off-routes"
                else ""),
            "estimates": f"table {name!r}"}
    def est_of(caps):
        return estimates_on(caps, est_by_node, repr(name), "the test or tuning routes")

    return Split("drawn", test, est_of(test), tune, est_of(tune), ga.bsd[off],
                 est_by_node[off].astype(np.uint8), pairs, info, route_true(ga, tune))


def subset(c: mot.Captures, rows: np.ndarray) -> mot.Captures:
    return c.rows(rows)


def area_split(ga: GraphArrays, cfg: Any, est_by_node: np.ndarray, routes: Any, name: str,
               tune_ga: GraphArrays, tune_est_by_node: np.ndarray, tune_area: str) -> Split:
    """Leave one area out: every published route of this area reported; ``cfg.n_tune``
    tuning routes drawn on ANOTHER area's graph (``tune_ga``, seed + 1000, the published
    routes' length) with that area's estimates of the same name; the calibration data (the
    tuning captures, or with ``off-routes`` every estimated node of the other area and its
    edges) also from there. Nothing is fitted on this area."""
    from bsdpipe.evaluate.inputs import draw_test_routes

    sim, _ = mot.preset_pair(cfg.motion)
    sim = replace(sim, advance=(0.0, 1.0, 0.0), name=f"{sim.name}, the published routes")
    tseed = cfg.seed + 1000
    drawn = draw_test_routes(tune_ga, cfg.n_tune, routes.width, tseed)
    test = mot.simulate(ga, routes.nodes, routes.length, sim, routes.width, cfg.seed,
                        follow_routes=True)
    tune = mot.simulate(tune_ga, drawn.nodes, drawn.length, sim, routes.width, tseed,
                        follow_routes=True)

    def est_of(caps, per_node, area):
        return estimates_on(caps, per_node, f"{name!r} of {area}", "its routes")

    off = np.flatnonzero(tune_est_by_node >= 0)
    pairs = cal.pairs_from_edges(tune_ga.src, tune_ga.dst, tune_ga.bsd, tune_est_by_node, (),
                                 f"edges of {tune_area}")
    info = {"test_routes": f"all {routes.n} published routes",
            "tune_routes": (f"{cfg.n_tune} routes of {routes.width} nodes drawn on the graph "
                            f"of {tune_area} (seed {tseed}), its estimates {name!r}: "
                            "leave one area out, nothing fitted on this area"),
            "calibration": _cal_desc(cfg.calibration).replace("reported routes",
                                                              f"routes (of {tune_area})")
                           + (f": {off.size} nodes, {pairs.n} edges of {tune_area}"
                              if cfg.calibration == "off-routes" else f" (of {tune_area})"),
            "estimates": f"table {name!r}", "tune_area": tune_area}
    return Split("area", test, est_of(test, est_by_node, "this area"), tune,
                 est_of(tune, tune_est_by_node, tune_area), tune_ga.bsd[off],
                 tune_est_by_node[off].astype(np.uint8), pairs, info,
                 route_true(tune_ga, tune), tune_ga)


def estimates_on(caps: Any, per_node: np.ndarray, label: str, where: str) -> np.ndarray:
    """(R, W) uint8 estimated BSD of the captures' nodes from a per-node table (-1: none;
    an InputError naming the estimates if a captured node has none)."""
    e = np.where(caps.nodes >= 0, per_node[np.clip(caps.nodes, 0, None)], 0)
    if (e < 0).any():
        bad = np.unique(caps.nodes[e < 0])
        raise InputError(f"estimates {label}: no estimate for {bad.size} node(s) on {where} "
                         f"(e.g. {bad[:5].tolist()}); estimate every node of the graph.")
    return e.astype(np.uint8)
