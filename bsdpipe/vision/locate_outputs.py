"""Outputs of one located sequence (``bsdpipe locate --out DIR``), written to a temp folder
and renamed into place:

- ``locate.json``: the whole result (every step);
- ``locate.gpkg``: GeoPackage, EPSG:4326, layers ``steps`` (one point per step: step,
  capture_id, node_id, location_id, candidates as integers; confidence, heading_deg,
  radius_m, error_m as reals; localised as a boolean; state as text), ``track`` (the
  estimated track as one line from the first localised step on; empty while never
  localised) and, when the truth is known, ``true_track``;
- ``steps.geojson`` (the points) and ``track.geojson`` (the lines: estimated track, true
  track), one geometry type per file;
- ``map.png``: the track's surroundings (roads and buildings of the map), the true track, the
  estimates coloured by confidence, the estimated track from the first fix, the final
  estimate with its radius, and the OpenStreetMap credit below the plot.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

CREDIT = "map data (c) OpenStreetMap contributors, ODbL 1.0"
OUTPUT_FILES = ("locate.json", "locate.gpkg", "steps.geojson", "track.geojson", "map.png")
STEP_INT = ("step", "node_id", "location_id", "candidates")
STEP_REAL = ("confidence", "heading_deg", "radius_m", "error_m")


def fixed_steps(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The steps from the first localised one on (the track a user can trust)."""
    first = result.get("first_localised")
    return [] if first is None else [s for s in result["steps"] if s["step"] >= first]


def _lines(result: dict[str, Any]) -> list[tuple[str, list[list[float]]]]:
    out = []
    fx = fixed_steps(result)
    if len(fx) >= 2:
        out.append(("estimated track", [[s["lon"], s["lat"]] for s in fx]))
    tr = [[s["truth_lon"], s["truth_lat"]] for s in result["steps"] if "truth_lon" in s]
    if len(tr) >= 2:
        out.append(("true track", tr))
    return out


def steps_geojson(result: dict[str, Any]) -> dict[str, Any]:
    feats = []
    for s in result["steps"]:
        props = {k: s.get(k) for k in (*STEP_INT, "capture_id", *STEP_REAL, "localised",
                                       "state", "bsd")}
        feats.append({"type": "Feature", "geometry": {"type": "Point",
                                                      "coordinates": [s["lon"], s["lat"]]},
                      "properties": props})
    return {"type": "FeatureCollection", "features": feats, "properties": {"credit": CREDIT}}


def track_geojson(result: dict[str, Any]) -> dict[str, Any]:
    feats = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": c},
              "properties": {"kind": kind, "method": result["method"], "model": result["model"],
                             "from_step": result.get("first_localised") if kind.startswith("est")
                             else 1, "credit": CREDIT}}
             for kind, c in _lines(result)]
    return {"type": "FeatureCollection", "features": feats, "properties": {"credit": CREDIT}}


def write_gpkg(result: dict[str, Any], path: Path) -> None:
    """The GeoPackage, written without SQLite's per-commit syncs (it goes to a temp folder
    that is renamed into place once complete, so a crash leaves no half file behind)."""
    import pyogrio

    key = "OGR_SQLITE_SYNCHRONOUS"
    before = pyogrio.get_gdal_config_option(key)
    pyogrio.set_gdal_config_options({key: "OFF"})
    try:
        _write_gpkg(result, path)
    finally:
        pyogrio.set_gdal_config_options({key: before})


def _write_gpkg(result: dict[str, Any], path: Path) -> None:
    import geopandas as gpd
    import pandas as pd
    from shapely.geometry import LineString, Point

    st = result["steps"]
    cols: dict[str, Any] = {k: pd.array([s[k] for s in st], dtype="int64") for k in STEP_INT}
    cols["capture_id"] = [s["capture_id"] for s in st]
    for k in STEP_REAL:
        cols[k] = np.array([np.nan if s.get(k) is None else float(s[k]) for s in st])
    cols["localised"] = np.array([bool(s["localised"]) for s in st])
    cols["state"] = [s["state"] for s in st]
    cols["bsd"] = [s["bsd"] for s in st]
    pts = gpd.GeoDataFrame(cols, geometry=[Point(s["lon"], s["lat"]) for s in st],
                           crs="EPSG:4326")
    pts.to_file(path, layer="steps", driver="GPKG", engine="pyogrio")
    lines = dict(_lines(result))
    fx = fixed_steps(result)
    est = lines.get("estimated track")
    track = gpd.GeoDataFrame(
        {"from_step": pd.array([fx[0]["step"]] if est else [], dtype="int64"),
         "to_step": pd.array([fx[-1]["step"]] if est else [], dtype="int64"),
         "method": [result["method"]] if est else [], "credit": [CREDIT] if est else []},
        geometry=[LineString(est)] if est else [], crs="EPSG:4326")
    track.to_file(path, layer="track", driver="GPKG", engine="pyogrio",
                  geometry_type="LineString")
    if "true track" in lines:
        gpd.GeoDataFrame({"credit": [CREDIT]}, geometry=[LineString(lines["true track"])],
                         crs="EPSG:4326").to_file(path, layer="true_track", driver="GPKG",
                                                  engine="pyogrio")


class BaseMap:
    """Roads and buildings of a version's map stage in its metric CRS, loaded once."""

    def __init__(self, version: Any):
        import polars as pl
        import shapely
        from pyproj import Transformer

        folder = Path(version.stage_path("map"))
        crs = json.loads((folder / "map.json").read_text())["crs"]
        self.to_xy = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
        self.roads = shapely.from_wkb(pl.read_parquet(folder / "roads.parquet",
                                                      columns=["geometry"])["geometry"].to_numpy())
        bp = folder / "buildings.parquet"
        self.buildings = shapely.from_wkb(pl.read_parquet(bp, columns=["geometry"])["geometry"]
                                          .to_numpy()) if bp.is_file() else np.array([])
        self.road_tree = shapely.STRtree(self.roads)
        self.building_tree = shapely.STRtree(self.buildings) if len(self.buildings) else None

    def xy(self, lon, lat) -> np.ndarray:
        x, y = self.to_xy.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.c_[x, y]


def map_figure(result: dict[str, Any], base: BaseMap, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import shapely
    from matplotlib.collections import LineCollection, PolyCollection

    st = result["steps"]
    ex = base.xy([s["lon"] for s in st], [s["lat"] for s in st])
    fx = fixed_steps(result)
    has_truth = "truth_lon" in st[-1]
    tr = base.xy([s.get("truth_lon", np.nan) for s in st],
                 [s.get("truth_lat", np.nan) for s in st]) if has_truth else None
    frame_pts = [ex[[s["step"] - 1 for s in fx]] if fx else ex[-10:]]
    if tr is not None:
        frame_pts.append(tr[np.isfinite(tr).all(1)])
    fp = np.concatenate(frame_pts)
    lo, hi = fp.min(0), fp.max(0)
    c, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2 + 80.0, 200.0)
    x0, x1, y0, y1 = c[0] - half, c[0] + half, c[1] - half, c[1] + half
    box = shapely.box(x0, y0, x1, y1)

    fig = plt.figure(figsize=(7.5, 8.4), dpi=100)
    ax = fig.add_axes((0.06, 0.2, 0.8, 0.72))
    if base.building_tree is not None:
        polys = []
        for g in base.buildings[base.building_tree.query(box)]:
            for p in getattr(g, "geoms", [g]):
                polys.append(np.asarray(p.exterior.coords))
        ax.add_collection(PolyCollection(polys, facecolors="0.85", edgecolors="0.7",
                                         linewidths=0.4, zorder=1))
    segs = [np.asarray(g.coords) for g in base.roads[base.road_tree.query(box)]]
    ax.add_collection(LineCollection(segs, colors="0.55", linewidths=1.0, zorder=2))
    if tr is not None:
        ax.plot(tr[:, 0], tr[:, 1], "-", color="tab:green", lw=3, alpha=0.8, label="true track",
                zorder=3)
    if len(fx) >= 2:
        e = ex[[s["step"] - 1 for s in fx]]
        ax.plot(e[:, 0], e[:, 1], "-", color="tab:blue", lw=1.5,
                label=f"estimated track (from step {fx[0]['step']})", zorder=4)
    conf = np.array([s["confidence"] for s in st])
    sc = ax.scatter(ex[:, 0], ex[:, 1], c=conf, cmap="viridis", vmin=0, vmax=1, s=16, zorder=5,
                    label="estimate per step")
    f = result["final"]
    fxy = ex[-1]
    ax.scatter([fxy[0]], [fxy[1]], marker="*", s=300, c="tab:red", edgecolors="k", zorder=6,
               label=f"final: {f['state']}, conf {f['confidence']:.2f}, "
                     f"radius {f['radius_m']:.0f} m")
    ax.add_patch(plt.Circle((fxy[0], fxy[1]), f["radius_m"], fill=False, color="tab:red",
                            lw=1, ls="--", zorder=6))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    bar = 100.0 if half < 600 else 500.0  # scale bar, bottom left
    bx, by = x0 + 0.04 * (x1 - x0), y0 + 0.04 * (y1 - y0)
    ax.plot([bx, bx + bar], [by, by], "-", color="k", lw=3, zorder=7)
    ax.text(bx + bar / 2, by + 0.015 * (y1 - y0), f"{bar:.0f} m", ha="center", va="bottom",
            fontsize=8, zorder=7)
    err = f.get("error_m")
    ax.set_title(f"bsdpipe locate: {result.get('city') or ''}, {result['captures']} captures, "
                 f"{result['method']}" + (f", final error {err:.0f} m" if err is not None else ""),
                 fontsize=10)
    cax = fig.add_axes((0.9, 0.35, 0.02, 0.45))
    fig.colorbar(sc, cax=cax, label="confidence")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.08), fontsize=8, ncol=2, frameon=False)
    fig.text(0.99, 0.01, CREDIT, ha="right", va="bottom", fontsize=8)
    fig.savefig(path)
    plt.close(fig)


def write_outputs(result: dict[str, Any], loc: Any, out: str | Path,
                  base: BaseMap | None = None) -> dict[str, str]:
    """``OUTPUT_FILES`` into ``out`` (a temp folder beside it, renamed into place)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".tmp-{out.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    files = {k: str(out / k) for k in OUTPUT_FILES}
    try:
        result = {**result, "outputs": files}
        (tmp / "steps.geojson").write_text(json.dumps(steps_geojson(result)))
        (tmp / "track.geojson").write_text(json.dumps(track_geojson(result)))
        write_gpkg(result, tmp / "locate.gpkg")
        if base is None:
            base = loc.base_map() if hasattr(loc, "base_map") else BaseMap(loc.version)
        map_figure(result, base, tmp / "map.png")
        (tmp / "locate.json").write_text(json.dumps(result, indent=1, default=str))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.rename(tmp, out)
    return files

