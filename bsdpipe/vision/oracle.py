"""How much of each BSD label a rendered view can show: an oracle reading the render's own
geometry.

For a node and its four crops (``CropConfig``: field of view, vertical field of view, pitch)
the oracle asks what a perfect observer of the crop's pixels could see of the label:

- **Junction front / back** (the label: a junction point in the 90 deg sector, 1-30 m, line of
  sight clear of the map's buildings). For each junction in the view's sector up to
  ``NEAR_MISS_M`` (45 m) ahead: its ground point's crop pixel (inside the crop or not), whether
  the render's own objects (buildings, parked cars, trees) hide it, how many crop pixels show
  the *opening* (the other arms' carriageway and pavements within ``ARM_M`` of the junction,
  less the camera's own road: the road mouth that makes a junction visible) unhidden, and how
  many rows separate the junction's ground point from the 30 m label line at its azimuth. A
  positive label is *visible* when its nearest labelled junction shows at least one opening
  pixel at the model's input size. Junctions 30-45 m ahead of a negative view are the near
  misses: a view that shows them looks like a positive one but for those rows.
- **Gap left / right** (the label: the ray test of ``bsdpipe.stages.descriptors``). Fine rays
  (``GAP_STEP_DEG``) across the crop's width against the render's building walls: a
  *see-through* run is a run of rays whose first wall lies ``GAP_DEPTH_M`` beyond the nearer
  of its two flanking walls (or that meet no wall within ``GAP_FAR_M``), flanked by a wall
  within the label's 30 m on at least one side. Its width in pixels at the model's input size
  (centre-of-crop density ``size / hfov``) decides visibility: >= 1 px. A negative view with
  a see-through run is a confuser.
- **The 30 m line**: the row where the ground 30 m ahead meets the crop's centre column, and
  the rows per metre of distance there (``dv/dd``), at the crop size and the model sizes.
- **An observer of the pixels**: per bit the balanced accuracy of deciding from what the crop
  shows at the model size alone — F/B: "junction" when some unhidden opening's ground point
  lies at least half a row below the 30 m line; L/R: "gap" when a see-through run is >= 1 px
  wide. What the views let a perfect reader reach (map errors, occluders and the label rules
  bound it, not the network).
- **A reader of wall feet** (L/R, ``depth_reader``): the camera height is fixed, so the row
  where a wall meets the ground gives its distance. Along the label's own 19 rays it reads
  each first wall as within 30 m or beyond (half a row from the 30 m line at the model size;
  a foot hidden by a car or a tree counts as near) and applies the label's rule to what it
  read, a step in wall distance standing for "two buildings" (or, for the upper bound, the
  map's building identity).

Counts are per labelled bit over a seeded sample of nodes; ``visibility_report`` runs it on a
city version.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
import shapely

from bsdpipe.core.config import DescriptorConfig
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.vision_config import VIEW_OFFSETS_DEG, VIEWS, CropConfig, RenderConfig
from bsdpipe.stages.descriptors import first_hits, gap_from_hits, ray_offsets_deg, touching_pairs
from bsdpipe.vision.panorama import pinhole_rays
from bsdpipe.vision.props import KIND_BUILDING
from bsdpipe.vision.roads import G_KERB, G_STOP, G_WHITE, G_YELLOW
from bsdpipe.vision.scene import Scene

NEAR_MISS_M = 45.0
ARM_M = 15.0
GAP_STEP_DEG = 0.25
GAP_DEPTH_M = 3.0
GAP_FAR_M = 60.0
CUE_CLASSES = (G_KERB, G_WHITE, G_YELLOW, G_STOP)


def crop_pixel(az_off_deg: np.ndarray, el_deg: np.ndarray, crop: CropConfig
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crop pixel coordinates (u column, v row; pixel centres at k + 0.5) of directions at
    azimuth offset / elevation from the crop's centre direction, and whether in front."""
    a, e = np.radians(az_off_deg), np.radians(el_deg)
    x, y, z = np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)
    front = z > 1e-6
    zs = np.where(front, z, 1.0)
    s = crop.size / 2.0
    u = s + crop.focal_px * x / zs
    v = s - crop.focal_y_px * (y / zs - math.tan(math.radians(crop.centre_el_deg)))
    return u, v, front


def line_30m(crop: CropConfig, camera_height_m: float, model_sizes: tuple[int, ...],
             radius_m: float = 30.0) -> dict[str, Any]:
    """Row of the 30 m ground line on the crop's centre column and rows per metre there."""
    el = -math.degrees(math.atan2(camera_height_m, radius_m))
    el2 = -math.degrees(math.atan2(camera_height_m, radius_m + 1.0))
    _, v, _ = crop_pixel(np.zeros(1), np.array([el]), crop)
    _, v2, _ = crop_pixel(np.zeros(1), np.array([el2]), crop)
    dvdd = float(v[0] - v2[0])
    out = {"row": round(float(v[0]), 2), "rows_below_centre": round(float(v[0]) - crop.size / 2, 2),
           "rows_per_m": {str(crop.size): round(dvdd, 3)}}
    for s in model_sizes:
        out["rows_per_m"][str(s)] = round(dvdd * s / crop.size, 3)
    return out


def _hits(scene: Scene, cx: float, cy: float, az: np.ndarray, max_d: float,
          kinds: tuple[int, ...] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All wall hits per ray (dense): t (R, E') metres (inf: none), z0, z1 of the object."""
    t, ob = _segment_hits(scene, cx, cy, az, max_d, kinds)
    if ob is None:
        return t, t, t
    return t, scene.obj_z0[ob][None, :], scene.obj_z1[ob][None, :]


def _segment_hits(scene: Scene, cx: float, cy: float, az: np.ndarray, max_d: float,
                  kinds: tuple[int, ...] | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Hit distances per ray and wall segment, t (R, E') metres (inf: none), and each
    segment's object (None when no segment is near)."""
    cand = scene.segments_near(cx, cy, max_d)
    near = (np.hypot(scene.seg_mid[cand, 0] - cx, scene.seg_mid[cand, 1] - cy)
            - 0.5 * scene.seg_len[cand] < max_d)
    if kinds is not None:
        near &= np.isin(scene.obj_kind[scene.seg_obj[cand]], kinds)
    sel = cand[near]
    if len(sel) == 0:
        return np.zeros((len(az), 0)), None
    e = scene.seg_b[sel] - scene.seg_a[sel]
    w = scene.seg_a[sel] - np.array([cx, cy])
    dx, dy = np.sin(az)[:, None], np.cos(az)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        den = dx * e[None, :, 1] - dy * e[None, :, 0]
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / den
        s = (w[None, :, 0] * dy - w[None, :, 1] * dx) / den
    t = np.where((t > 0.05) & (t < max_d) & (s >= 0) & (s <= 1), t, np.inf)
    return t, scene.seg_obj[sel]


@dataclass
class OracleInputs:
    """What the oracle reads of a city: the scene, the map's roads and junctions, the
    map's buildings (the label's line of sight), the descriptor config."""

    scene: Scene
    road_geom: np.ndarray  # (S,) shapely LineStrings (metric)
    road_u: np.ndarray  # (S,) int64 OSM node at the start
    road_v: np.ndarray
    road_half: np.ndarray  # (S,) carriageway half-width (m)
    road_pave: np.ndarray  # (S,) pavement width (m)
    junction_xy: np.ndarray  # (J, 2)
    junction_id: np.ndarray  # (J,) OSM node ids
    buildings: np.ndarray  # (B,) shapely polygons (the map's, for the label's sight line)
    dcfg: DescriptorConfig

    def __post_init__(self) -> None:
        self.btree = shapely.STRtree(self.buildings) if len(self.buildings) else None
        self.jtree = shapely.STRtree(shapely.points(self.junction_xy))
        self.rtree = shapely.STRtree(self.road_geom)
        self.touch = touching_pairs(self.buildings, self.dcfg.touch_tolerance_m, self.btree)


def _sight_clear(inp: OracleInputs, p: np.ndarray, jxy: np.ndarray) -> np.ndarray:
    if inp.btree is None or len(jxy) == 0:
        return np.ones(len(jxy), bool)
    seg = shapely.linestrings(np.stack([np.broadcast_to(p, jxy.shape), jxy], axis=1))
    si, bi = inp.btree.query(seg, predicate="intersects")
    blocked = np.zeros(len(seg), bool)
    if len(si):
        inner = shapely.relate_pattern(seg[si], inp.buildings[bi], "T********")
        blocked[si[inner]] = True
    return ~blocked


def _opening(inp: OracleInputs, j: int, cam: np.ndarray, own_seg: int) -> Any:
    """The road mouth of junction ``j`` seen from ``cam``: the arms other than the camera's
    road and its straight continuation, carriageway + pavements within ARM_M, less the
    camera's own carriageway."""
    jx, jy = inp.junction_xy[j]
    jid = inp.junction_id[j]
    arms = np.flatnonzero((inp.road_u == jid) | (inp.road_v == jid))
    ahead = math.atan2(jx - cam[0], jy - cam[1])
    disc = shapely.Point(jx, jy).buffer(ARM_M, quad_segs=4)
    parts, own = [], []
    for s in arms:
        g = inp.road_geom[s]
        c = shapely.get_coordinates(g)
        tail = c[1] if inp.road_u[s] == jid else c[-2]
        leave = math.atan2(tail[0] - jx, tail[1] - jy)
        straight = abs(wrap_signed_deg(math.degrees(leave - ahead))) < 35.0
        poly = shapely.buffer(g, inp.road_half[s] + inp.road_pave[s], quad_segs=2)
        if s == own_seg or straight:
            own.append(shapely.buffer(g, inp.road_half[s], quad_segs=2))
        else:
            parts.append(poly)
    if not parts:
        return None
    region = shapely.intersection(shapely.union_all(parts), disc)
    if own:
        region = shapely.difference(region, shapely.union_all(own))
    return None if region.is_empty else region


def _view_pixels(size: int, crop: CropConfig) -> tuple[np.ndarray, np.ndarray]:
    return pinhole_rays(size, crop.hfov_deg, crop.vfov_deg, crop.centre_el_deg)


def node_views(inp: OracleInputs, rcfg: RenderConfig, crop: CropConfig, x: float, y: float,
               grid_heading: float, bsd: int, own_seg: int, model_sizes: tuple[int, ...]
               ) -> list[dict[str, Any]]:
    """One record per view (F, B, L, R) of a node: its label and what the crop shows of it."""
    hc = rcfg.camera_height_m
    p = np.array([x, y])
    out = []
    ji = inp.jtree.query(shapely.Point(x, y), predicate="dwithin", distance=NEAR_MISS_M)
    jxy = inp.junction_xy[ji]
    d = np.hypot(jxy[:, 0] - x, jxy[:, 1] - y)
    keep = d >= inp.dcfg.min_junction_m
    ji, jxy, d = ji[keep], jxy[keep], d[keep]
    clear = _sight_clear(inp, p, jxy)
    ji, jxy, d = ji[clear], jxy[clear], d[clear]
    bearing = np.degrees(np.arctan2(jxy[:, 0] - x, jxy[:, 1] - y))
    half = inp.dcfg.junction_sector_deg / 2.0 + 1e-9
    pix = {s: _view_pixels(s, crop) for s in model_sizes}
    for k, view in enumerate(VIEWS):
        bit = 3 - k
        label = bool((bsd >> bit) & 1)
        centre = grid_heading + VIEW_OFFSETS_DEG[k]
        rec: dict[str, Any] = {"view": view, "label": label}
        if view in ("F", "B"):
            a = wrap_signed_deg(bearing - centre)
            insec = np.abs(a) <= half
            rec["junctions"] = []
            for jj in np.flatnonzero(insec)[np.argsort(d[insec])]:
                el = -math.degrees(math.atan2(hc, d[jj]))
                el30 = -math.degrees(math.atan2(hc, inp.dcfg.radius_m))
                u, v, _ = crop_pixel(np.array([a[jj]]), np.array([el]), crop)
                _, v30, _ = crop_pixel(np.array([a[jj]]), np.array([el30]), crop)
                az = np.radians(np.array([bearing[jj]]))
                t, z0, z1 = _hits(inp.scene, x, y, az, float(d[jj]), None)
                zline = hc * (1.0 - t / d[jj])
                hidden = bool(np.any(np.isfinite(t) & (zline >= z0) & (zline <= z1)))
                inside = bool(0 <= u[0] < crop.size and 0 <= v[0] < crop.size)
                region = _opening(inp, int(ji[jj]), p, own_seg)
                cnt = {s: _opening_pixels(inp.scene, hc, x, y, centre, pix[s], region,
                                          inp.junction_xy[ji[jj]]) for s in model_sizes}
                px = {s: c[0] for s, c in cnt.items()}
                cue = {s: c[1] for s, c in cnt.items()}
                stp = {s: c[2] for s, c in cnt.items()}
                rec["junctions"].append({
                    "distance_m": round(float(d[jj]), 2), "labelled": bool(d[jj] <= inp.dcfg.radius_m),
                    "inside": inside, "hidden": hidden,
                    "rows_from_30m": round(float(v[0] - v30[0]), 2),
                    "opening_px": px, "cue_px": cue, "stop_px": stp})
        else:
            rec["see_through_deg"] = _see_through(inp.scene, x, y, centre, crop, inp.dcfg.radius_m)
            rec["rays"] = label_rays(inp, hc, x, y, centre, crop)
        out.append(rec)
    return out


def _opening_pixels(scene: Scene, hc: float, x: float, y: float, centre_deg: float,
                    rays: tuple[np.ndarray, np.ndarray], region: Any, jxy: np.ndarray
                    ) -> tuple[int, int, int]:
    """Crop pixels (at the rays' size) showing, unhidden, the opening region's ground, the
    kerb or marking pixels within ARM_M of the junction point, and of those the give-way /
    stop line pixels."""
    az_off, el = rays
    below = el < -0.05
    if not below.any():
        return 0, 0, 0
    a = np.radians(centre_deg + az_off[below])
    g = hc / np.tan(np.radians(-el[below]))
    gx, gy = x + g * np.sin(a), y + g * np.cos(a)
    inr = (shapely.contains_xy(region, gx, gy) if region is not None
           else np.zeros(len(gx), bool))
    near = np.hypot(gx - jxy[0], gy - jxy[1]) <= ARM_M
    stop = np.zeros(len(gx), bool)
    if near.any():
        gd = scene.ground
        gd.ensure(x, y, NEAR_MISS_M + ARM_M)
        cls = gd.lookup(np.floor((gx - gd.x0) / gd.res).astype(np.int32),
                        np.floor((gd.y1 - gy) / gd.res).astype(np.int32))
        stop = near & (cls == G_STOP)
        near &= np.isin(cls, CUE_CLASSES)
    want = inr | near
    if not want.any():
        return 0, 0, 0
    a, g, e = a[want], g[want], np.radians(el[below][want])
    t, z0, z1 = _hits(scene, x, y, a, float(g.max()) + 1.0, None)
    zray = hc + t * np.tan(e)[:, None]
    seen = ~np.any(np.isfinite(t) & (t < g[:, None]) & (zray >= z0) & (zray <= z1), axis=1)
    return (int((seen & inr[want]).sum()), int((seen & near[want]).sum()),
            int((seen & stop[want]).sum()))


def _see_through(scene: Scene, x: float, y: float, centre_deg: float, crop: CropConfig,
                 radius_m: float) -> float:
    """Widest see-through run (deg) across the crop's width against building walls.

    The fine rays' first-wall depths split into runs at jumps of more than GAP_DEPTH_M (a
    ray meeting no wall within GAP_FAR_M has depth GAP_FAR_M); a run deeper than each
    neighbouring run by GAP_DEPTH_M, with a neighbour within ``radius_m``, is see-through."""
    n = int(round(crop.hfov_deg / GAP_STEP_DEG)) + 1
    off = np.linspace(-crop.hfov_deg / 2, crop.hfov_deg / 2, n)
    t, _, _ = _hits(scene, x, y, np.radians(centre_deg + off), GAP_FAR_M, (KIND_BUILDING,))
    first = np.minimum(t.min(axis=1) if t.shape[1] else np.full(n, np.inf), GAP_FAR_M)
    cut = np.flatnonzero(np.abs(np.diff(first)) > GAP_DEPTH_M) + 1
    bounds = np.r_[0, cut, n]
    depth = [float(first[a:b].min()) for a, b in zip(bounds[:-1], bounds[1:])]
    best = 0.0
    for r in range(len(depth)):
        nb = [depth[q] for q in (r - 1, r + 1) if 0 <= q < len(depth)]
        if nb and all(depth[r] > d + GAP_DEPTH_M for d in nb) and min(nb) <= radius_m:
            best = max(best, (bounds[r + 1] - bounds[r]) * GAP_STEP_DEG)
    return round(best, 2)


def label_rays(inp: OracleInputs, hc: float, x: float, y: float, centre_deg: float,
               crop: CropConfig) -> dict[str, list]:
    """The gap label's rays (``ray_offsets_deg``: 19 every 5 deg across the side sector) as
    the crop shows them: per ray the first rendered wall's distance (None: none within
    GAP_FAR_M), the map building the label's own ray meets first within 30 m (-1: none),
    whether something nearer (a parked car, a tree, a pole, a person) hides the wall's foot
    from the camera, and the rows (at the crop size; positive: nearer) between the wall's
    foot and the 30 m line at the ray's azimuth."""
    scene, dcfg = inp.scene, inp.dcfg
    off = ray_offsets_deg(dcfg)
    az = np.radians(centre_deg + off)
    t, ob = _segment_hits(scene, x, y, az, GAP_FAR_M, (KIND_BUILDING,))
    n = len(off)
    depth = np.full(n, np.inf)
    if ob is not None and t.shape[1]:
        depth = t.min(axis=1)
    building = np.full(n, -1, np.int64)
    if len(inp.buildings):
        building, _ = first_hits(np.repeat([[x, y]], n, axis=0), centre_deg + off,
                                 inp.buildings, dcfg.radius_m, inp.btree)
    hidden = np.zeros(n, bool)
    fin = np.isfinite(depth)
    if fin.any():
        ta, z0, z1 = _hits(scene, x, y, az, float(depth[fin].max()), None)
        zline = hc * (1.0 - ta / np.where(fin, depth, 1.0)[:, None])
        hidden = fin & np.any(np.isfinite(ta) & (ta < depth[:, None] - 0.05)
                              & (zline >= z0) & (zline <= z1), axis=1)
    el = -np.degrees(np.arctan2(hc, np.where(fin, depth, dcfg.radius_m)))
    el30 = np.full(n, -math.degrees(math.atan2(hc, dcfg.radius_m)))
    _, v, _ = crop_pixel(off, el, crop)
    _, v30, _ = crop_pixel(off, el30, crop)
    return {"depth_m": [round(float(d), 2) if np.isfinite(d) else None for d in depth],
            "building": building.tolist(), "foot_hidden": hidden.tolist(),
            "rows_from_30m": [round(float(r), 2) for r in v - v30]}


def depth_reader(rays: dict[str, list], scale: float, dcfg: DescriptorConfig,
                 touch: np.ndarray | None = None, n_buildings: int = 0) -> bool:
    """The gap bit an observer reads from the wall feet along the label's rays.

    A ray's wall is *within 30 m* when its foot lies at least half a row (at the model size:
    ``scale`` = model size / crop size) below the 30 m line, or lies within half a row of it,
    or is hidden (an unplaceable wall counts as near); a ray with no wall is open. Then the
    label's rule on what was read: some wall within 30 m, and ``gap_min_open_rays``
    consecutive open rays or two adjacent near walls that are not one facade: with ``touch``
    (the map's touching building pairs) the walls of two map buildings that do not touch
    (the map's identity: an upper bound), else a step of more than GAP_DEPTH_M in their
    distance (what the pixels show)."""
    d = np.array([np.inf if v is None else v for v in rays["depth_m"]])
    rows = np.asarray(rays["rows_from_30m"]) * scale
    near = np.isfinite(d) & ((rows > -0.5) | np.asarray(rays["foot_hidden"], bool))
    if not near.any():
        return False
    if touch is not None:
        ids = np.asarray(rays["building"])
    else:  # a facade per run of near walls without a distance step: none touches another
        step = near[:-1] & near[1:] & (np.abs(np.diff(np.where(near, d, 0.0))) > GAP_DEPTH_M)
        ids = np.r_[0, np.cumsum(step)]
        touch, n_buildings = np.zeros(0, np.int64), len(ids)
    hits = np.where(near, ids, -1)[None, :]
    return bool(gap_from_hits(hits, touch, n_buildings, dcfg.gap_min_open_rays)[0])


def oracle_inputs(mapdata: Any, scene: Scene, rcfg: RenderConfig, dcfg: DescriptorConfig,
                  lanes: dict[int, int] | None = None) -> OracleInputs:
    from bsdpipe.vision import roads as rd

    roads = mapdata.roads
    hw = roads["highway"].to_list()
    wid = roads["way_id"].to_numpy() if "way_id" in roads.columns else None
    g = shapely.from_wkb(np.asarray(roads["geometry"].to_list(), dtype=object))
    j = mapdata.junctions
    b = (shapely.from_wkb(np.asarray(mapdata.buildings["geometry"].to_list(), dtype=object))
         if mapdata.buildings.height else np.zeros(0, object))
    return OracleInputs(
        scene=scene, road_geom=g, road_u=roads["u"].to_numpy().astype(np.int64),
        road_v=roads["v"].to_numpy().astype(np.int64),
        road_half=rd.half_widths(hw, wid, lanes), road_pave=rd.pavement_widths(hw),
        junction_xy=np.column_stack([j["x_m"].to_numpy(), j["y_m"].to_numpy()]),
        junction_id=j["osm_node_id"].to_numpy().astype(np.int64), buildings=b, dcfg=dcfg)


def summarise(records: list[list[dict[str, Any]]], model_sizes: tuple[int, ...],
              crop: CropConfig, inp: OracleInputs | None = None) -> dict[str, Any]:
    """Per-bit shares of visible labels (and near misses / confusers) over node records
    (``inp``: the city's oracle inputs, for the gap readers' rule and touching buildings)."""
    dcfg = inp.dcfg if inp is not None else DescriptorConfig()
    touch = inp.touch if inp is not None else np.zeros(0, np.int64)
    n_buildings = len(inp.buildings) if inp is not None else 0
    out: dict[str, Any] = {}
    for k, view in enumerate(VIEWS):
        recs = [r[k] for r in records]
        pos = [r for r in recs if r["label"]]
        neg = [r for r in recs if not r["label"]]
        row: dict[str, Any] = {"labels": len(recs), "positive": len(pos)}
        if view in ("F", "B"):
            for s in model_sizes:
                vis = [any(j["labelled"] and not j["hidden"] and j["opening_px"][s] >= 1
                           for j in r["junctions"]) for r in pos]
                pt = [any(j["labelled"] and j["inside"] and not j["hidden"] for j in r["junctions"])
                      for r in pos]
                near = [any((not j["labelled"]) and j["opening_px"][s] >= 1 for j in r["junctions"])
                        for r in neg]
                opx = [max([j["opening_px"][s] for j in r["junctions"] if j["labelled"]] or [0])
                       for r in pos]
                k = s / crop.size
                # visible and on its side of the 30 m line by >= 1 row at the model's size
                res = [any(j["labelled"] and not j["hidden"] and j["opening_px"][s] >= 1
                           and abs(j["rows_from_30m"]) * k >= 1 for j in r["junctions"])
                       for r in pos]
                amb = [any((not j["labelled"]) and j["opening_px"][s] >= 1
                           and abs(j["rows_from_30m"]) * k < 1 for j in r["junctions"])
                       for r in neg]
                cue = [any(j["labelled"] and j["cue_px"][s] >= 1 for j in r["junctions"])
                       for r in pos]
                stp = [any(j["labelled"] and j["stop_px"][s] >= 1 for j in r["junctions"])
                       for r in pos]
                # an observer of the crop's pixels at this size: "junction within 30 m" when
                # some opening shows with its ground point at least half a row below the line
                pred = [any(j["opening_px"][s] >= 1 and not j["hidden"]
                            and j["rows_from_30m"] * k >= 0.5 for j in r["junctions"])
                        for r in recs]
                row[str(s)] = {
                    "observer_balanced_accuracy": _bacc(pred, [r["label"] for r in recs]),
                    "visible_pct": _pct(vis), "resolved_pct": _pct(res),
                    "kerb_or_marking_cue_pct": _pct(cue), "stop_line_cue_pct": _pct(stp),
                    "negatives_within_1_row_of_the_line_pct": _pct(amb),
                    "junction_point_seen_pct": _pct(pt),
                    "median_opening_px": float(np.median(opx)) if opx else None,
                    "negatives_with_visible_junction_30_45m_pct": _pct(near)}
            sep = [abs(j["rows_from_30m"]) for r in recs for j in r["junctions"]]
            row["median_rows_from_30m_line_at_crop_size"] = (float(np.median(sep)) if sep else None)
        else:
            for s in model_sizes:
                ppd = s / crop.hfov_deg
                vis = [r["see_through_deg"] * ppd >= 1 for r in pos]
                conf = [r["see_through_deg"] * ppd >= 1 for r in neg]
                pred = [r["see_through_deg"] * ppd >= 1 for r in recs]
                lab = [r["label"] for r in recs]
                k = s / crop.size
                depth = [depth_reader(r["rays"], k, dcfg) for r in recs]
                exact = [depth_reader(r["rays"], k, dcfg, touch, n_buildings) for r in recs]
                row[str(s)] = {
                    "observer_balanced_accuracy": _bacc(pred, lab),
                    "depth_reader_balanced_accuracy": _bacc(depth, lab),
                    "depth_reader_with_building_identity_balanced_accuracy": _bacc(exact, lab),
                    "visible_pct": _pct(vis), "negatives_with_see_through_pct": _pct(conf)}
            hid = [any(h and d is not None and d <= dcfg.radius_m
                       for h, d in zip(r["rays"]["foot_hidden"], r["rays"]["depth_m"]))
                   for r in pos]
            row["positives_with_a_hidden_wall_foot_within_30m_pct"] = _pct(hid)
            st = [r["see_through_deg"] for r in pos]
            row["median_see_through_deg"] = float(np.median(st)) if st else None
        out[view] = row
    return out


def _bacc(pred: list[bool], label: list[bool]) -> float | None:
    """Balanced accuracy of ``pred`` against ``label`` (None without both classes)."""
    p, y = np.asarray(pred, bool), np.asarray(label, bool)
    if not y.any() or y.all():
        return None
    return round(0.5 * (float(p[y].mean()) + float((~p[~y]).mean())), 3)


def _pct(flags: list[bool]) -> float | None:
    return round(100.0 * float(np.mean(flags)), 1) if flags else None


def visibility_report(version: Any, rcfg: RenderConfig, crop: CropConfig, n: int = 300,
                      seed: int = 0, model_sizes: tuple[int, ...] = (48, 224),
                      scene: Scene | None = None) -> dict[str, Any]:
    """The oracle over a seeded sample of ``n`` nodes of a city version."""
    from bsdpipe.core.config import Config
    from bsdpipe.ingest.mapdata import load_map
    from bsdpipe.stages.graph import load_graph
    from bsdpipe.vision.render import choose_nodes
    from bsdpipe.vision.scene import map_features, metric_features, prepare_scene

    version.require("map", "graph")
    mapdata = load_map(version.stage_path("map"))
    graph = load_graph(version.stage_path("graph"))
    feats = map_features(mapdata)
    scene = scene if scene is not None else prepare_scene(mapdata, rcfg, feats)
    try:
        dcfg = Config.from_dict(version.manifest().get("config") or {}).descriptors
    except Exception:  # noqa: BLE001 - an older manifest: the default descriptor rule
        dcfg = DescriptorConfig()
    inp = oracle_inputs(mapdata, scene, rcfg, dcfg, getattr(scene, "lanes", None))
    nid = choose_nodes(graph, n, seed)
    nd = (graph.nodes.filter(pl.col("node_id").is_in(nid.tolist()))
          .join(graph.locations.select("location_id", "x_m", "y_m", "segment_id"),
                on="location_id").sort("node_id"))
    seg_ids = mapdata.roads["segment_id"].to_numpy()
    seg_row = {int(s): i for i, s in enumerate(seg_ids)}
    recs = []
    for r in nd.iter_rows(named=True):
        recs.append(node_views(inp, rcfg, crop, r["x_m"], r["y_m"], r["grid_heading_deg"],
                               int(r["bsd"]), seg_row.get(int(r["segment_id"] or -1), -1),
                               model_sizes))
    layers = layer_visibility(inp, rcfg, crop, metric_features(feats, mapdata),
                              nd["x_m"].to_numpy(), nd["y_m"].to_numpy(),
                              nd["grid_heading_deg"].to_numpy())
    return {"nodes": len(recs), "layers": layers,
            "crop": {"size": crop.size, "hfov_deg": crop.hfov_deg,
                                          "vfov_deg": crop.vfov,
                                          "centre_el_deg": crop.centre_el_deg},
            "camera_height_m": rcfg.camera_height_m,
            "line_30m": line_30m(crop, rcfg.camera_height_m, model_sizes, dcfg.radius_m),
            "bits": summarise(recs, model_sizes, crop, inp)}


# ---------------------------------------------------------------------------------------
# map layers: is the feature that sets a location's layer bit in some view?
# ---------------------------------------------------------------------------------------

#: feature kind -> (bottom m, top m) of what the renderer draws for it (a signal pole with its
#: head, a zebra on the ground, a street tree's trunk and crown, a shop front's glazed ground
#: floor)
LAYER_FEATURES = {"signals": (0.0, 3.4), "crossing": (0.0, 0.0), "tree": (0.0, 7.0),
                  "shop": (0.0, 3.0)}


def layer_visibility(inp: OracleInputs, rcfg: RenderConfig, crop: CropConfig,
                     feats: dict[str, Any], xs: np.ndarray, ys: np.ndarray,
                     headings: np.ndarray) -> dict[str, Any]:
    """Per point layer (signals, crossing, tree, shop; radii of bsdpipe.stages.maplayers):
    of the locations whose layer bit is set (a feature within the radius), the share where
    some such feature shows in one of the four views: inside the crop (its base or top) and
    not behind a nearer wall at its mid height (a shop: the first wall on its bearing is a
    drawn shop front)."""
    from bsdpipe.stages import maplayers as ml
    from bsdpipe.vision.shade import cast_columns

    radius = {"signals": ml.SIGNALS_M, "crossing": ml.CROSSING_M, "tree": ml.TREE_M,
              "shop": ml.SHOP_M}
    hc = rcfg.camera_height_m
    out: dict[str, Any] = {}
    for kind, (z0, z1) in LAYER_FEATURES.items():
        pts = feats.get(kind, np.zeros((0, 2)))
        if len(pts) == 0:
            out[kind] = {"set": 0, "shown_pct": None}
            continue
        tree = shapely.STRtree(shapely.points(pts))
        n_set = n_shown = 0
        for x, y, h in zip(xs, ys, headings):
            near = tree.query(shapely.Point(x, y), predicate="dwithin", distance=radius[kind])
            if len(near) == 0:
                continue
            n_set += 1
            p = pts[near]
            d = np.maximum(np.hypot(p[:, 0] - x, p[:, 1] - y), 0.3)
            bearing = np.degrees(np.arctan2(p[:, 0] - x, p[:, 1] - y))
            t, w0, w1 = _hits(inp.scene, x, y, np.radians(bearing), float(d.max()), None)
            zm = 0.5 * (z0 + z1)
            zray = hc + (zm - hc) * (t / d[:, None])
            hidden = np.any(np.isfinite(t) & (t < d[:, None] - 0.3) & (zray >= w0) & (zray <= w1),
                            axis=1)
            if kind == "shop":  # shop nodes lie inside their building: its front is what shows
                _, seg, _ = cast_columns(inp.scene, x, y, np.radians(bearing), float(d.max()) + 5, 1)
                first = seg[:, 0]
                hidden = ~((first >= 0) & inp.scene.obj_shop[inp.scene.seg_obj[np.maximum(first, 0)]])
            shown = False
            for k in range(4):
                a = wrap_signed_deg(bearing - (h + VIEW_OFFSETS_DEG[k]))
                ok = np.abs(a) < crop.hfov_deg / 2
                if not ok.any():
                    continue
                for z in (z0, z1):
                    el = np.degrees(np.arctan2(z - hc, d))
                    _, v, front = crop_pixel(a, el, crop)
                    shown |= bool(np.any(ok & front & (v >= 0) & (v < crop.size) & ~hidden))
            n_shown += shown
        out[kind] = {"set": n_set, "shown_pct": round(100.0 * n_shown / n_set, 1) if n_set else None}
    return out
