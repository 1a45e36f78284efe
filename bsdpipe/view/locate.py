"""The viewer's data for a ``bsdpipe locate`` run (its ``locate.json``), in the shape of
``bsdpipe.view.data.view_data`` so the same page shows it: the map, the estimate per step,
the estimated track from the first fix, the candidate locations left (coloured by posterior
relative to the best: >= 0.5, >= 0.1, less) and, when the truth was given, the true track
(each true position drawn at its nearest graph location)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError


def read_locate_run(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    f = p / "locate.json" if p.is_dir() else p
    if not f.is_file():
        raise InputError(f"`locate` {p}: no locate.json there (the folder `bsdpipe locate "
                         "--out` writes).")
    try:
        r = json.loads(f.read_text())
        r["steps"][0]["location_id"]
    except (ValueError, KeyError, IndexError, TypeError):
        raise InputError(f"`locate` {f}: not a locate.json of `bsdpipe locate --out` (re-run "
                         "locate with this version of bsdpipe).") from None
    return r


def _nearest(ga: Any, lonlat: np.ndarray) -> np.ndarray:
    lon, lat = ga.loc_lon, ga.loc_lat
    ok = np.isfinite(lon) & np.isfinite(lat)
    idx = np.flatnonzero(ok)
    # metres on a local tangent plane are plenty for picking the nearest location
    c = np.cos(np.radians(float(np.nanmean(lat))))
    dx = (lonlat[:, None, 0] - lon[idx][None]) * c
    dy = lonlat[:, None, 1] - lat[idx][None]
    return idx[np.argmin(dx * dx + dy * dy, axis=1)]


def locate_view_data(version: Any, r: dict[str, Any]) -> dict[str, Any]:
    from bsdpipe.store.graph_io import load_graph_arrays
    from bsdpipe.store.parquet_meta import attribution_of
    from bsdpipe.view.data import map_lines, rounded

    ga = load_graph_arrays(version)
    n_loc = int(ga.loc_lon.shape[0])
    st = r["steps"]
    if max(s["location_id"] for s in st) >= n_loc:
        raise InputError(f"locate run of {r.get('city')} {r.get('version')}: location ids "
                         f"beyond this version's {n_loc} locations (another graph?); view it "
                         "with the version it was located on (`version`).")
    truth = "truth_lon" in st[-1]
    if truth:
        tl = _nearest(ga, np.array([[s.get("truth_lon", np.nan), s.get("truth_lat", np.nan)]
                                    for s in st]))
        true_route = [int(x) for x in tl]
    else:
        true_route = [int(s["location_id"]) for s in st]
    first = r.get("first_localised")
    steps = []
    for i, s in enumerate(st):
        n = s["step"]
        track = [int(x["location_id"]) for x in st[:i + 1] if first is not None
                 and x["step"] >= first]
        cands = [[int(c), 0 if m >= 0.5 else 1 if m >= 0.1 else 2, 1]
                 for c, m in s.get("candidate_locations", [])]
        correct = None if not truth else bool(s.get("error_m", 1e9) <= 15.0)
        steps.append({
            "step": n, "est_bsd": s["bsd"], "true_bsd": "?" if not truth else "-",
            "true_location": true_route[i], "found": True, "hamming": None,
            "n_best": 1, "best": track if len(track) >= 2 else None,
            "best_location": int(s["location_id"]), "correct": correct,
            "localised": bool(s["localised"]), "phase": s["state"],
            "track_location": int(s["location_id"]), "candidates": cands,
            "candidate_routes": s["candidates"], "candidate_best": None,
            "best_routes": s["candidates"], "confidence": s["confidence"],
            "radius_m": s["radius_m"], "error_m": s.get("error_m"),
        })
    lines, polys = map_lines(version)
    credit, _ = attribution_of(version.manifest())
    used = np.c_[ga.loc_lon, ga.loc_lat][true_route]
    fixed = [s["location_id"] for s in st if first is not None and s["step"] >= first]
    frame_locs = sorted(set(true_route) | set(fixed or [s["location_id"] for s in st[-10:]]))
    at_first = next((s for s in st if s["step"] == first), None)
    return {
        "city": r.get("city"), "version": version.name, "run": "locate",
        "route": Path(str(r.get("source", "sequence"))).parent.name or "sequence",
        "method": r["method"], "setting": f"model {r['model']}",
        "criterion": f"confidence >= 0.95 ({r['method']})", "query": r["method"], "delta": 2,
        "max_candidates": 50, "localised_at": first,
        "correct": None if at_first is None or not truth
        else bool(at_first.get("error_m", 1e9) <= 15.0),
        "routes_in_run": 1, "steps": steps, "true_route": true_route,
        "true_turns": "", "locations": rounded(np.c_[ga.loc_lon, ga.loc_lat]), "roads": lines,
        "buildings": polys, "center": rounded(used.mean(axis=0)), "attribution": credit,
        "truth_given": truth, "frame": [int(x) for x in frame_locs],
    }
