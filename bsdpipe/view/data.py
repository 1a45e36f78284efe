"""What the localisation viewer shows, gathered from a warehouse version and one evaluation run.

``view_data(version, run, route=None, ...)`` returns a JSON-able dict:

- ``roads`` / ``buildings``: the map's road lines and building outlines in lon/lat (WGS84,
  rounded to 1e-6 degrees, ~0.1 m);
- ``locations``: lon/lat of every graph location (candidates refer to them by index);
- ``true_route``: the test route's locations in order;
- ``steps``: for each step n = 1..W of the run (query = the first n observations), from
  ``results.parquet``: the estimated and true BSD, the best route of length n (decoded from its
  key into location indices), its end location, whether that is the true one, the Hamming
  distance and number of tied best routes among the run's top k, whether the run's criterion has declared the
  position by then, and the tracking estimate; plus ``candidates``: every location where a
  route within ``delta`` of the best Hamming distance ends, as [location, extra distance
  (0 = as good as the best), routes ending there] (at most ``max_candidates`` routes in
  (hamming, start, path) order are decoded per step). Candidates are recomputed here from the
  route files with the same query as the run's method: the estimated BSDs of the first n
  steps and the route's true turn pattern (``bsd`` drops the turn filter, ``turns`` the
  descriptor; extended methods are shown with the bsd+turns query);
- ``localised_at`` (1-based step, or None), ``correct`` (the declared position was right).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import shapely

from bsdpipe.core.errors import InputError, WarehouseError
from bsdpipe.store.warehouse import Version

log = logging.getLogger(__name__)

PAPER_METHODS = ("turns", "bsd", "bsd+turns")


def rounded(a: np.ndarray) -> list:
    return np.round(np.asarray(a, dtype=np.float64), 6).tolist()


def map_lines(version: Version) -> tuple[list, list]:
    """(roads, buildings) as nested [lon, lat] lists in WGS84 (empty without a map stage)."""
    from bsdpipe.export.layers import buildings_layer, roads_layer

    if not version.has_stage("map"):
        return [], []
    roads = shapely.from_wkb(roads_layer(version).column("geometry").to_numpy(zero_copy_only=False))
    lines = []
    for g in roads:
        for part in getattr(g, "geoms", [g]):
            lines.append(rounded(shapely.get_coordinates(part)))
    bl = shapely.from_wkb(buildings_layer(version).column("geometry").to_numpy(zero_copy_only=False))
    polys = []
    for g in bl:
        for part in getattr(g, "geoms", [g]):
            polys.append(rounded(shapely.get_coordinates(part.exterior)))
    return lines, polys


def run_folder(version: Version, run: str) -> tuple[Path, Version]:
    """The run's folder (the city's ``artifacts/eval/<run>``, or inside an older version) and
    the version it was made on (its node ids refer to that version's graph)."""
    from bsdpipe.store import artifacts

    d, meta = artifacts.resolve(version, "eval", run)
    if d is None or not (d / "results.parquet").is_file():
        have = artifacts.available(version, "eval")
        raise InputError(f"`run` {run!r}: no evaluation run of that name for this city "
                         f"(runs: {', '.join(have) or 'none'}; make one with `bsdpipe evaluate`).")
    made_on = ((meta or {}).get("origin") or {}).get("version")
    if made_on and made_on != version.name:
        city = artifacts.city_of(version)
        other = next((v for v in city.versions() if v.name == made_on), None)
        if other is not None:
            log.info("run %s was made on %s: showing it on that version", run, made_on)
            return d, other
        log.warning("run %s was made on %s, which is gone; showing it on %s (node ids may "
                    "not match if the graph changed)", run, made_on, version.name)
    return d, version


def _pick(values: list[str], want: str | None, what: str, prefer: str | None = None) -> str:
    if want is not None:
        if want not in values:
            raise InputError(f"`{what}` {want!r}: not in this run (it has {', '.join(values)}).")
        return want
    return prefer if prefer in values else values[0]


def _edge_turns(indptr: np.ndarray, dst: np.ndarray, turn: np.ndarray, nodes: np.ndarray
                ) -> np.ndarray:
    out = np.zeros(max(len(nodes) - 1, 0), dtype=bool)
    for i in range(len(nodes) - 1):
        a, b = int(indptr[nodes[i]]), int(indptr[nodes[i] + 1])
        j = np.flatnonzero(dst[a:b] == nodes[i + 1])
        if j.size == 0:
            raise WarehouseError(f"test route step {i}: nodes {nodes[i]} -> {nodes[i + 1]} are "
                                 "not joined by an edge of this version's graph.")
        out[i] = turn[a + j[0]]
    return out


def candidates(version: Version, ga: Any, n: int, bsd: np.ndarray | None,
               turns: np.ndarray | None, delta: int, max_candidates: int
               ) -> tuple[list[list[int]], int, int | None, int]:
    """([location, extra distance, routes], routes within delta, best hamming, routes at the
    best hamming) at length n."""
    from bsdpipe.stages.routes.pack import bucket_of, pack, turn_pattern
    from bsdpipe.stages.routes.read import routes_info, routes_table
    from bsdpipe.store.graph_io import decode_batch

    info = routes_info(version)["lengths"].get(str(n))
    if not info:
        return [], 0, None, 0
    bucket = None
    qtp = None
    if turns is not None and n > 1:
        qtp = int(turn_pattern(np.asarray(turns, dtype=bool))[0])
        bucket = int(bucket_of(qtp, int(info["n_buckets"]))) if int(info["n_buckets"]) > 1 else None
    t = routes_table(version, n, bucket)
    tp = t.column("tp").to_numpy()
    keep = np.flatnonzero(tp == np.uint64(qtp)) if qtp is not None else np.arange(t.num_rows)
    if keep.size == 0:
        return [], 0, None, 0
    start = t.column("start").to_numpy()[keep]
    path = t.column("path").to_numpy()[keep]
    if bsd is not None:
        q = [int(w[0]) for w in pack(np.asarray(bsd, dtype=np.int64))]
        ham = np.zeros(keep.size, dtype=np.int32)
        for w, c in zip(q, ("d0", "d1", "d2")):
            ham += np.bitwise_count(t.column(c).to_numpy()[keep] ^ np.uint64(w)).astype(np.int32)
    else:
        ham = np.zeros(keep.size, dtype=np.int32)
    best = int(ham.min())
    sel = np.flatnonzero(ham <= best + delta)
    within = int(sel.size)
    order = sel[np.lexsort((path[sel], start[sel], ham[sel]))][:max_candidates]
    nodes = decode_batch(start[order], path[order], n, ga.csr)
    end_loc = ga.node_location[nodes[:, -1]]
    extra = ham[order] - best
    out: dict[int, list[int]] = {}
    for loc, e in zip(end_loc.tolist(), extra.tolist()):
        if loc in out:
            out[loc][1] = min(out[loc][1], e)
            out[loc][2] += 1
        else:
            out[loc] = [loc, e, 1]
    return (sorted(out.values(), key=lambda r: (r[1], r[0])), within, best,
            int((ham == best).sum()))


def view_data(version: Version, run: str, route: int | None = None, method: str | None = None,
              setting: str | None = None, criterion: str | None = None, delta: int = 2,
              max_candidates: int = 2000) -> dict[str, Any]:
    """The viewer's data for one test route of an evaluation run (see the module docstring)."""
    from bsdpipe.store.graph_io import decode_batch, load_graph_arrays

    if delta < 0 or max_candidates < 1:
        raise InputError(f"`delta` {delta} / `max_candidates` {max_candidates}: need delta >= 0 "
                         "and max-candidates >= 1.")
    d, version = run_folder(version, run)
    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
    res = pl.read_parquet(d / "results.parquet")
    loc_tab = pl.read_parquet(d / "localisation.parquet")
    tests = pl.read_parquet(d / "test_routes.parquet")
    method = _pick(sorted(res["method"].unique().to_list()), method, "method", "bsd+turns")
    setting = _pick(res["setting"].unique(maintain_order=True).to_list(), setting, "setting")
    crits = loc_tab["criterion"].unique(maintain_order=True).to_list()
    criterion = _pick(crits, criterion, "criterion", summary.get("criterion"))
    rid = sorted(tests["route_id"].unique().to_list())
    if route is None:
        # the first route the method localised correctly (else the first route)
        ok = loc_tab.filter((pl.col("method") == method) & (pl.col("setting") == setting) &
                            (pl.col("criterion") == criterion) & pl.col("correct"))
        route = int(ok["route_id"].min()) if ok.height else int(rid[0])
    if route not in rid:
        raise InputError(f"`route` {route}: run {run!r} has test routes {rid[0]}..{rid[-1]}.")
    r = res.filter((pl.col("route_id") == route) & (pl.col("method") == method) &
                   (pl.col("setting") == setting)).sort("step")
    lrow = loc_tab.filter((pl.col("route_id") == route) & (pl.col("method") == method) &
                          (pl.col("setting") == setting) & (pl.col("criterion") == criterion))
    at = lrow["localised_at"][0] if lrow.height else None
    ga = load_graph_arrays(version)
    indptr, dst, turn = ga.csr
    true_nodes = tests.filter(pl.col("route_id") == route).sort("step")["node_id"].to_numpy()
    true_turns = _edge_turns(indptr, dst, turn, true_nodes)
    locs = pq.read_table(version.stage_path("graph") / "locations.parquet",
                         columns=["location_id", "lon", "lat"]).sort_by("location_id")
    lonlat = np.column_stack([locs.column("lon").to_numpy(), locs.column("lat").to_numpy()])
    est = r["est_bsd"].to_numpy().astype(np.int64)
    query = method if method in PAPER_METHODS else "bsd+turns"
    steps = []
    for row in r.iter_rows(named=True):
        n = int(row["step"])
        best = None
        # the extended methods (forward filters) keep no route key (best_start -1): their
        # best location is shown without a route line
        if row["best_start"] is not None and row["best_start"] >= 0 \
                and row["best_path"] is not None:
            nodes = decode_batch(np.array([row["best_start"]]),
                                 np.array([row["best_path"]], dtype=np.uint64), n, ga.csr)[0]
            best = ga.node_location[nodes].tolist()
        cands, within, hbest, at_best = candidates(
            version, ga, n, None if query == "turns" else est[:n],
            None if query == "bsd" else true_turns[: n - 1], delta, max_candidates)
        steps.append({
            "step": n, "est_bsd": format(int(row["est_bsd"]), "04b"),
            "true_bsd": format(int(row["true_bsd"]), "04b"),
            "true_location": int(row["true_location"]),
            "found": bool(row["found"]), "hamming": row["hamming"], "n_best": row["n_best"],
            "best": best, "best_location": row["best_location"],
            "correct": bool(row["correct_location"]) if row["correct_location"] is not None
            else None,
            "localised": bool(row["localised"]) if row["localised"] is not None else False,
            "phase": row["phase"], "track_location": row["track_location"],
            "candidates": cands, "candidate_routes": within, "candidate_best": hbest,
            "best_routes": at_best,
        })
    lines, polys = map_lines(version)
    m = version.manifest()
    from bsdpipe.store.parquet_meta import attribution_of

    credit, _ = attribution_of(m)
    true_locs = ga.node_location[true_nodes].tolist()
    used = lonlat[true_locs]
    return {
        "city": m.get("city"), "version": version.name, "run": run, "route": route,
        "method": method, "setting": setting, "criterion": criterion, "query": query,
        "delta": delta, "max_candidates": max_candidates,
        "localised_at": int(at) if at is not None else None,
        "correct": bool(lrow["correct"][0]) if lrow.height and at is not None else None,
        "routes_in_run": len(rid), "steps": steps, "true_route": true_locs,
        "true_turns": "".join("1" if x else "0" for x in true_turns),
        "locations": rounded(lonlat), "roads": lines, "buildings": polys,
        "center": rounded(used.mean(axis=0)), "attribution": credit,
    }
