"""Figures of an evaluation run (matplotlib, Agg; PNG): the paper's Figures 5, 6, 8 and 9.

- ``localisation_vs_length.png`` (Fig. 5): % correctly localised within 0-L nodes per method.
- ``localisation_vs_q.png`` (Fig. 6, q sweep only): the same against the classifier accuracy q.
- ``hamming_histograms.png`` (Fig. 8): distances from one test route's query to every route
  of lengths 15 and 30 in the warehouse, without (top) and with (bottom) the turn filter.
- ``map_steps.png`` (Fig. 9): the map with each location coloured by the smallest distance of
  a route (same turn pattern) ending there, at two steps of one test route.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bsdpipe.evaluate.inputs import route_turns
from bsdpipe.evaluate.metrics import BOUNDS
from bsdpipe.store import integrity, layout

if TYPE_CHECKING:  # pragma: no cover
    from bsdpipe.evaluate.results import EvalInputs, EvalResult

log = logging.getLogger(__name__)

from bsdpipe.core.credit import OSM_CREDIT  # noqa: E402,F401

COLOURS = {"turns": "0.6", "bsd": "#e0b000", "bsd+turns": "#1f5fbf",
           "ll+signed": "#2ca02c", "ll+turns": "#98df8a", "hmm": "#d62728",
           "hmm+heading": "#9467bd", "hmm+odometry": "#8c564b", "hmm+viterbi": "#e377c2"}


def _figure(w: float, h: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def plot_within(items: list[dict], criterion: str, path: Path, title: str) -> Path:

    fig = _figure(7.5, 4.2)
    ax = fig.add_subplot(111)
    x = np.arange(len(BOUNDS))
    width = 0.8 / max(len(items), 1)
    for i, m in enumerate(items):
        vals = [m["criteria"][criterion]["within"][str(L)] for L in BOUNDS]
        ax.bar(x + (i - (len(items) - 1) / 2) * width, vals, width,
               color=COLOURS.get(m["method"], None), label=m["method"])
    ax.set_xticks(x, [f"0-{L}" for L in BOUNDS])
    ax.set_xlabel("route length (nodes)")
    ax.set_ylabel("% correctly localised")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper left")
    ax.set_title(title, fontsize=10)
    fig.savefig(path)
    return path


def plot_vs_q(results: list[dict], criterion: str, methods: list[str], path: Path,
              title: str) -> Path:

    methods = [m for m in methods if m != "turns"] or methods
    fig = _figure(5.5 * len(methods), 4.2)
    cmap = _cmap("viridis")
    for j, method in enumerate(methods):
        ax = fig.add_subplot(1, len(methods), j + 1)
        rows = sorted((m for m in results if m["method"] == method and m["q"] is not None),
                      key=lambda m: m["q"])
        qs = [m["q"] for m in rows]
        for i, L in enumerate(BOUNDS):
            ax.plot(qs, [m["criteria"][criterion]["within"][str(L)] for m in rows], "o-",
                    ms=3, color=cmap(i / max(len(BOUNDS) - 1, 1)), label=f"0-{L}")
        ax.set_xlabel("classifier accuracy q")
        ax.set_ylabel("% correctly localised")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.set_title(f"{method}", fontsize=10)
        if j == 0:
            ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path)
    return path


def _cmap(name: str):
    import matplotlib

    return matplotlib.colormaps[name]


def all_distances(version: Any, bsd: np.ndarray, turns: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(hamming, row) of every route of length len(bsd) (with the turn pattern if given),
    computed over the arrays ``bsdpipe.search`` loads; rows index ``load_length``'s arrays."""
    from bsdpipe.search import load_length, pack_descriptors, pack_turns, routes_stage

    n = len(bsd)
    arr = load_length(routes_stage(version), n)
    qw = pack_descriptors(np.asarray(bsd, np.uint8)[None, :])[0]
    if turns is None or n == 1:
        rows = np.arange(arr.rows)
    else:
        tp = pack_turns(np.asarray(turns, bool)[None, :])[0]
        lo, hi = np.searchsorted(arr.tp_sorted, [tp, tp], side="left")[0], \
            np.searchsorted(arr.tp_sorted, tp, side="right")
        rows = np.sort(arr.tp_perm[lo:hi])
    h = np.zeros(rows.size, np.int32)
    for j, w in enumerate(arr.words):
        h += np.bitwise_count(w[rows] ^ qw[j]).astype(np.int32)
    return h, rows


def plot_hamming(inputs: "EvalInputs", route: int, lengths: tuple[int, ...], path: Path) -> Path:

    setting = inputs.main_setting
    nodes = inputs.routes.nodes[route]
    est = setting.est[route]
    turns = route_turns(inputs.index, inputs.routes)[route]
    true_bsd = inputs.index.bsd[nodes[nodes >= 0]]
    lengths = tuple(n for n in lengths if n <= int(inputs.routes.length[route]))
    fig = _figure(4.5 * len(lengths), 6.5)
    for j, n in enumerate(lengths):
        h_true = int(np.bitwise_count(true_bsd[:n] ^ est[:n]).sum())
        for i, (use_turns, label) in enumerate(((False, "without turns"), (True, "with turns"))):
            h, _ = all_distances(inputs.version, est[:n], turns[:n - 1] if use_turns else None)
            ax = fig.add_subplot(2, len(lengths), i * len(lengths) + j + 1)
            bins = np.arange(-0.5, 4 * n + 1.5, 1.0)
            ax.hist(h, bins=bins, color="#1f5fbf" if use_turns else "0.5")
            ax.axvline(h_true, color="r", lw=1.2)
            closer = int((h < h_true).sum())
            equal = int((h == h_true).sum()) - 1
            ax.set_title(f"n = {n}, {label}: {h.size:,} routes\ncorrect route at {h_true}: "
                         f"{closer} closer, {equal} equal", fontsize=8)
            ax.set_xlabel("Hamming distance")
            ax.set_ylabel("routes")
            ax.set_xlim(-0.5, min(4 * n, max(int(h.max()) + 2, h_true + 5)) + 0.5)
    fig.suptitle(f"Route {int(inputs.routes.route_id[route])}, {setting.label}: distances to "
                 "every route in the warehouse", fontsize=9)
    fig.savefig(path)
    return path


def _map_layers(version: Any):
    """Road linestrings and building polygons (metric CRS) as shapely arrays, or None."""
    import pyarrow.parquet as pq
    import shapely

    out = []
    for name in ("roads", "buildings"):
        p = version.stage_path("map") / f"{name}.parquet"
        integrity.check_read(p)
        if not p.is_file():
            out.append(None)
            continue
        wkb = pq.read_table(p, columns=["geometry"]).column("geometry").to_pylist()
        out.append(shapely.from_wkb(np.array(wkb, dtype=object)))
    return out


def _draw_layers(ax, roads, buildings) -> None:
    import shapely
    from matplotlib.collections import LineCollection, PolyCollection

    if buildings is not None and len(buildings):
        polys = []
        for g in shapely.get_parts(buildings):
            if g.geom_type == "Polygon":
                polys.append(np.asarray(g.exterior.coords)[:, :2])
        ax.add_collection(PolyCollection(polys, facecolor="0.85", edgecolor="0.7", lw=0.3))
    if roads is not None and len(roads):
        segs = [np.asarray(g.coords)[:, :2] for g in shapely.get_parts(roads)
                if g.geom_type == "LineString"]
        ax.add_collection(LineCollection(segs, colors="0.55", linewidths=0.6))


def plot_map(inputs: "EvalInputs", res: "EvalResult", route: int, steps: tuple[int, ...],
             path: Path) -> Path:
    import pyarrow.parquet as pq

    from bsdpipe.search import load_length, routes_stage
    from bsdpipe.stages.routes import decode_batch

    v, idx = inputs.version, inputs.index
    t = pq.read_table(layout.graph_file(v.stage_path("graph"), "locations"),
                      columns=["location_id", "x_m", "y_m"])
    n_loc = idx.loc_lon.shape[0]
    xy = np.full((n_loc, 2), np.nan)
    lid = t.column("location_id").to_numpy()
    xy[lid, 0] = t.column("x_m").to_numpy(zero_copy_only=False)
    xy[lid, 1] = t.column("y_m").to_numpy(zero_copy_only=False)
    roads, buildings = _map_layers(v)
    setting = inputs.main_setting
    nodes = inputs.routes.nodes[route]
    est = setting.est[route]
    turns = route_turns(idx, inputs.routes)[route]
    run = next((r for r in res.runs if r.setting is setting and r.method == "bsd+turns"),
               next(r for r in res.runs if r.setting is setting))
    first = int(run.first[res.primary.name][route])
    steps = tuple(s for s in steps if s <= int(inputs.routes.length[route]))
    fig = _figure(5.6 * len(steps) + 1.0, 5.6)
    stage = routes_stage(v)
    cmap = _cmap("jet_r")
    sc = None
    for j, n in enumerate(steps):
        use_turns = run.method != "bsd"
        h, rows = all_distances(v, est[:n], turns[:n - 1] if use_turns else None)
        arr = load_length(stage, n)
        ends = decode_batch(arr.start[rows], arr.path[rows], n, idx.csr)[:, -1]
        loc = idx.node_location[ends]
        best = np.full(n_loc, np.iinfo(np.int32).max, np.int64)
        np.minimum.at(best, loc, h)
        shown = best < np.iinfo(np.int32).max
        ax = fig.add_subplot(1, len(steps), j + 1)
        _draw_layers(ax, roads, buildings)
        sc = ax.scatter(xy[shown, 0], xy[shown, 1], c=best[shown] / (4.0 * n), cmap=cmap, s=9,
                        marker="s", vmin=0.0, vmax=0.5, zorder=3, linewidths=0)
        tr = xy[idx.node_location[nodes[:n]]]
        ax.plot(tr[:, 0], tr[:, 1], "-", color="k", lw=1.2, zorder=4)
        localised = 0 < first <= n
        ax.scatter(tr[-1:, 0], tr[-1:, 1], s=140, facecolors="none",
                   edgecolors="red" if localised else "orange", linewidths=2.5, zorder=5)
        bl = int(run.steps["end_loc"][route, n - 1])
        if bl >= 0:
            ax.scatter(xy[bl, 0], xy[bl, 1], marker="x", s=70, color="k", zorder=6)
        ax.set_aspect("equal")
        ok = finite = np.isfinite(xy[:, 0])
        ax.set_xlim(np.nanmin(xy[finite, 0]) - 20, np.nanmax(xy[ok, 0]) + 20)
        ax.set_ylim(np.nanmin(xy[finite, 1]) - 20, np.nanmax(xy[ok, 1]) + 20)
        ax.set_xticks([])
        ax.set_yticks([])
        state = "localised" if localised else "not yet localised"
        ax.set_title(f"step {n} ({run.method}, {setting.label}): {int(shown.sum())} candidate "
                     f"locations; {state}\ncircle = true location, x = best route's end",
                     fontsize=8)
        ax.text(0.01, 0.01, OSM_CREDIT, transform=ax.transAxes, fontsize=6, color="0.3")
    if sc is not None:
        cb = fig.colorbar(sc, ax=fig.axes, shrink=0.8, pad=0.01)
        cb.set_label("smallest Hamming distance of a route ending here / 4n bits")
    fig.savefig(path)
    return path


def example_route(inputs: "EvalInputs", res: "EvalResult") -> int:
    """The route the paper's Figures 8 and 9 would show: with bsd+turns (main setting) the
    best route is wrong at length 15 and right at 30, and it is correctly localised by step
    24; else the first route correctly localised by 24; else route 0."""
    setting = inputs.main_setting
    run = next((r for r in res.runs if r.setting is setting and r.method == "bsd+turns"), None)
    if run is None:
        return 0
    w = inputs.routes.length
    f = run.first[res.primary.name]
    ok = run.correct[res.primary.name] & (f <= 24) & (w >= 30)
    if w.min() >= 30:
        top = run.steps["top1_end"]
        pick = np.flatnonzero(ok & ~top[:, 14] & top[:, 29])
        if pick.size:
            return int(pick[0])
    pick = np.flatnonzero(ok)
    return int(pick[0]) if pick.size else 0


def write_figures(inputs: "EvalInputs", res: "EvalResult", summary: dict, folder: Path
                  ) -> list[Path]:
    folder = Path(folder)
    crit = summary["criterion"]
    main = inputs.main_setting.label
    items = [m for m in summary["results"] if m["setting"] == main]
    out = [plot_within(items, crit, folder / "localisation_vs_length.png",
                       f"{summary['city']}: {inputs.routes.n} routes, {main}, criterion {crit}"
                       f"\n{OSM_CREDIT}")]
    if inputs.sweep:
        out.append(plot_vs_q(summary["results"], crit, list(inputs.cfg.methods),
                             folder / "localisation_vs_q.png",
                             f"{summary['city']}: {inputs.routes.n} routes, criterion {crit}"))
    try:
        r = example_route(inputs, res)
        out.append(plot_hamming(inputs, r, (15, 30), folder / "hamming_histograms.png"))
        w = int(inputs.routes.length[r])
        out.append(plot_map(inputs, res, r, (2, min(24, w)), folder / "map_steps.png"))
    except Exception as e:  # noqa: BLE001 - a figure must not lose the evaluation's results
        log.warning("route figures skipped: %s", e)
    return out
