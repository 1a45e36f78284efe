"""Road cross-sections for the renderer: carriageway width by highway class and ``lanes``.

A carriageway's half-width is ``lanes x lane width / 2`` when the way carries a ``lanes`` tag
(``bsdpipe.ingest.features.parse_lanes``), else the class default of ``ROAD_HALF_WIDTH``;
the lane width depends on the class (``LANE_M``). The pavement (footway) beyond the kerb is
``PAVEMENT_M`` wide, narrower on service roads and absent on motorways.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

# Road half-widths (m) by highway class (no lanes tag); pavement width beyond the kerb.
ROAD_HALF_WIDTH = {
    "motorway": 9.0, "trunk": 8.0, "primary": 7.0, "secondary": 6.0, "tertiary": 5.0,
    "motorway_link": 4.0, "trunk_link": 4.0, "primary_link": 4.0, "secondary_link": 4.0,
    "tertiary_link": 4.0, "residential": 4.0, "unclassified": 4.0, "living_street": 3.0,
    "service": 2.5, "pedestrian": 3.0,
}
DEFAULT_HALF_WIDTH = 4.0
LANE_M = {"motorway": 3.6, "trunk": 3.5, "primary": 3.4, "secondary": 3.3, "tertiary": 3.2}
DEFAULT_LANE_M = 3.0
PAVEMENT_M = 2.5
PAVEMENT_BY_CLASS = {"motorway": 0.0, "motorway_link": 0.0, "service": 1.2, "pedestrian": 0.0}
#: classes drawn with a centre line (two-way) and, with 3+ lanes, lane lines
MARKED = frozenset({"motorway", "trunk", "primary", "secondary", "tertiary", "motorway_link",
                    "trunk_link", "primary_link", "secondary_link", "tertiary_link",
                    "unclassified", "residential"})
#: classes whose approach to a junction with a bigger road gets a give-way / stop line
RANK = {"motorway": 9, "trunk": 8, "primary": 7, "secondary": 6, "tertiary": 5,
        "motorway_link": 4, "trunk_link": 4, "primary_link": 4, "secondary_link": 4,
        "tertiary_link": 4, "unclassified": 3, "residential": 3, "living_street": 2,
        "service": 1, "pedestrian": 0}


def lane_counts(highway: Sequence[str | None], oneway: Sequence[int] | np.ndarray | None,
                way_id: Sequence[int] | np.ndarray | None,
                lanes: Mapping[int, int] | None) -> np.ndarray:
    """Lanes per road segment: the way's ``lanes`` tag, else 1 (one-way service / link /
    living street), else 2. int16 (S,)."""
    n = len(highway)
    out = np.full(n, 2, np.int16)
    ow = np.zeros(n, bool) if oneway is None else np.asarray(oneway) != 0
    for i, h in enumerate(highway):
        if ow[i] and (h or "").endswith(("_link", "service", "living_street")):
            out[i] = 1
    if lanes and way_id is not None:
        wid = np.asarray(way_id, np.int64)
        for i in range(n):
            k = lanes.get(int(wid[i]))
            if k:
                out[i] = max(1, min(int(k), 8))
    return out


def half_widths(highway: Sequence[str | None], way_id: Sequence[int] | np.ndarray | None = None,
                lanes: Mapping[int, int] | None = None) -> np.ndarray:
    """Carriageway half-width (m) per road segment (float64 (S,))."""
    out = np.array([ROAD_HALF_WIDTH.get(h, DEFAULT_HALF_WIDTH) for h in highway], np.float64)
    if lanes and way_id is not None:
        wid = np.asarray(way_id, np.int64)
        for i, h in enumerate(highway):
            k = lanes.get(int(wid[i]))
            if k:
                out[i] = max(1, min(int(k), 8)) * LANE_M.get(h or "", DEFAULT_LANE_M) / 2.0
    return np.clip(out, 1.5, 14.0)


def pavement_widths(highway: Sequence[str | None]) -> np.ndarray:
    return np.array([PAVEMENT_BY_CLASS.get(h, PAVEMENT_M) for h in highway], np.float64)


# ---------------------------------------------------------------------------------------
# ground shapes: what the ground raster paints, in paint order
# ---------------------------------------------------------------------------------------

# ground classes (the raster's values; colours in bsdpipe.vision.ground)
G_OTHER, G_PAVE, G_ROAD, G_KERB, G_WHITE, G_YELLOW, G_GRASS, G_STOP = 0, 1, 2, 3, 4, 5, 6, 7
N_GROUND = 8  # G_STOP: give-way / stop lines (white; a class of their own for the oracle)
KERB_M = 0.3  # kerb stone band at the carriageway's edge
LINE_M = 0.15  # marking width (painted at least one raster cell wide)
STOP_M = 0.35  # stop line width
#: drive on the left inside these lon/lat boxes (the British Isles, Japan, Australia, New
#: Zealand, South Africa, India); everywhere else on the right
DRIVE_LEFT_BOXES = ((-11.0, 49.8, 2.0, 61.0), (129.0, 30.0, 146.0, 46.0),
                    (112.0, -44.0, 154.0, -10.0), (166.0, -47.5, 179.0, -34.0),
                    (16.0, -35.0, 33.0, -22.0), (68.0, 6.0, 90.0, 36.0))


def drives_left(lon: float, lat: float) -> bool:
    return any(w <= lon <= e and s <= lat <= n for w, s, e, n in DRIVE_LEFT_BOXES)


def rects(p: np.ndarray, q: np.ndarray, width: float | np.ndarray) -> np.ndarray:
    """(N, 4, 2) rectangles of the given width centred on segments p -> q (N, 2)."""
    t = q - p
    ln = np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    nrm = np.column_stack([-t[:, 1], t[:, 0]]) / ln * (np.asarray(width, np.float64).reshape(-1, 1) / 2)
    return np.stack([p - nrm, q - nrm, q + nrm, p + nrm], axis=1)


class Lines:
    """Polylines (metric LineStrings) indexed for vectorised interpolation: the point at
    distance ``d`` along line ``i`` for many (i, d) at once by one binary search over the
    lines' cumulative vertex distances (shapely's ``line_interpolate_point`` walks each line
    per query: 27 us a point on Vancouver's roads)."""

    def __init__(self, geoms: np.ndarray):
        import shapely

        xy, idx = shapely.get_coordinates(geoms, return_index=True)
        n = len(geoms)
        self.n = n
        self.xy = xy
        step = np.hypot(*np.diff(xy, axis=0).T) if len(xy) > 1 else np.zeros(0)
        same = idx[1:] == idx[:-1]
        step = np.where(same, step, 0.0)
        cum = np.r_[0.0, np.cumsum(step)]
        self.start = np.searchsorted(idx, np.arange(n + 1))  # first vertex of each line
        base = cum[np.minimum(self.start[:-1], max(len(cum) - 1, 0))] if len(cum) else np.zeros(n)
        self.cum = cum - np.repeat(base, np.diff(self.start))  # distance from the line's start
        self.length = shapely.length(geoms)
        self.span = float(self.length.max() + 1.0) if n else 1.0
        self.key = idx * self.span + self.cum

    def point(self, li: np.ndarray, d: np.ndarray) -> np.ndarray:
        li = np.asarray(li, np.int64)
        d = np.clip(np.asarray(d, np.float64), 0.0, self.length[li])
        k = np.searchsorted(self.key, li * self.span + d, "right") - 1
        k = np.clip(k, self.start[li], np.maximum(self.start[li + 1] - 2, self.start[li]))
        k1 = np.minimum(k + 1, self.start[li + 1] - 1)
        seg = self.cum[k1] - self.cum[k]
        f = np.where(seg > 0, (d - self.cum[k]) / np.where(seg > 0, seg, 1.0), 0.0)
        return self.xy[k] + f[:, None] * (self.xy[k1] - self.xy[k])

    def frame(self, li: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and unit tangents (from the points 0.5 m either side) at (li, d)."""
        ln = self.length[li]
        t = self.point(li, np.minimum(d + 0.5, ln)) - self.point(li, np.maximum(d - 0.5, 0))
        t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
        return self.point(li, d), t

    def offset(self, li: np.ndarray, d: np.ndarray, off: np.ndarray) -> np.ndarray:
        """Points at distance ``d`` along lines ``li`` shifted ``off`` m to the left."""
        p, t = self.frame(np.asarray(li, np.int64), np.asarray(d, np.float64))
        return p + np.asarray(off, np.float64)[:, None] * np.column_stack([-t[:, 1], t[:, 0]])


def dashes(lines: Lines, li: np.ndarray, s0: np.ndarray, s1: np.ndarray, off: np.ndarray,
           dash: np.ndarray, gap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dash end points (p, q) along lines ``li`` from s0 to s1 (m), ``off`` m left of the
    centre line (one entry per line of ``li``)."""
    period = dash + gap
    n = np.maximum(np.floor((s1 - s0 + gap) / np.maximum(period, 1e-6)), 0).astype(np.int64)
    row = np.repeat(np.arange(len(li)), n)
    if len(row) == 0:
        z = np.zeros((0, 2))
        return z, z
    k = np.arange(len(row)) - np.repeat(np.cumsum(n) - n, n)
    a = s0[row] + k * period[row]
    b = np.minimum(a + dash[row], s1[row])
    line = np.asarray(li, np.int64)[row]
    return lines.offset(line, a, off[row]), lines.offset(line, b, off[row])


def _incidence(u: np.ndarray, v: np.ndarray, jid: np.ndarray) -> dict[int, list[tuple[int, bool]]]:
    """Junction OSM id -> [(segment, at its end v?)] for the segments that meet there."""
    js = set(int(x) for x in jid)
    inc: dict[int, list[tuple[int, bool]]] = {}
    for s in range(len(u)):
        for node, at_v in ((int(u[s]), False), (int(v[s]), True)):
            if node in js:
                inc.setdefault(node, []).append((s, at_v))
    return inc


def _t_stem(lines: Lines, ends: list[tuple[int, bool]]) -> int:
    """The stem of a T: the end whose two others leave the junction within 30 deg of a
    straight line (the through road), else -1."""
    dirs = []
    for s, at_v in ends:
        d = lines.length[s]
        step = min(5.0, 0.5 * d)
        a = lines.point(np.array([s]), np.array([d if at_v else 0.0]))[0]
        b = lines.point(np.array([s]), np.array([d - step if at_v else step]))[0]
        dirs.append(math.atan2(b[0] - a[0], b[1] - a[1]))
    best, stem = 30.0, -1
    for k in range(3):
        i, j = [q for q in range(3) if q != k]
        turn = abs((math.degrees(dirs[i] - dirs[j]) + 180.0) % 360.0 - 180.0)  # 0..180
        dev = 180.0 - turn  # 0: the two leave in opposite directions (a straight road)
        if dev < best:
            best, stem = dev, k
    return stem


def ground_shapes(road_g: np.ndarray, highway: list, half: np.ndarray, pave: np.ndarray,
                  oneway: np.ndarray, lanes: np.ndarray, u: np.ndarray, v: np.ndarray,
                  junction_id: np.ndarray, junction_xy: np.ndarray, signals_xy: np.ndarray,
                  crossings_xy: np.ndarray, open_polys: np.ndarray, drive_left: bool,
                  centre_colour: int = G_WHITE, markings: bool = True, min_line_m: float = 0.0
                  ) -> list[tuple[int, list[list[np.ndarray]]]]:
    """The ground's shapes in paint order: (class, shapes), each shape a list of rings.

    Open ground (grass), pavements (carriageway + footway buffer), kerbs, carriageways
    (painted over the kerbs and pavements of the roads they cross, so a side road breaks the
    kerb and the footway), then markings: centre lines (two-way marked classes), lane lines
    (by ``lanes``), give-way lines (a minor road meeting a bigger one) or stop lines (a
    junction with traffic signals within 12 m) across the approach lanes, and zebra crossings
    at the crossing nodes."""
    import shapely

    n = len(road_g)
    line_w = max(LINE_M, min_line_m)  # one raster cell at least, so a line never drops out
    out: list[tuple[int, list[list[np.ndarray]]]] = []

    def polys(gs: np.ndarray) -> list[list[np.ndarray]]:
        res = []
        for poly in shapely.get_parts(gs):
            if poly.is_empty or poly.geom_type != "Polygon":
                continue
            res.append([np.asarray(poly.exterior.coords)]
                       + [np.asarray(r.coords) for r in poly.interiors])
        return res

    if len(open_polys):
        out.append((G_GRASS, polys(open_polys)))
    has_pave = pave > 0
    out.append((G_PAVE, polys(shapely.buffer(road_g[has_pave], (half + pave)[has_pave], quad_segs=4))))
    out.append((G_KERB, polys(shapely.buffer(road_g[has_pave], (half + KERB_M)[has_pave], quad_segs=4))))
    out.append((G_ROAD, polys(shapely.buffer(road_g, half, quad_segs=4))))
    if not markings or n == 0:
        return out

    lines = Lines(road_g)
    ln = lines.length
    rank = np.array([RANK.get(h, 3) for h in highway])
    inc = _incidence(u, v, junction_id)
    jrow = {int(j): i for i, j in enumerate(junction_id)}
    sig = np.zeros(len(junction_id), bool)
    if len(signals_xy) and len(junction_id):
        t = shapely.STRtree(shapely.points(signals_xy))
        hit = t.query(shapely.points(junction_xy), predicate="dwithin", distance=12.0)[0]
        sig[np.unique(hit)] = True
    trim = np.zeros((n, 2))  # setback from the start / end (junction ends only)
    stop_p, stop_q, stop_kind = [], [], []  # kind 0 give way, 1 stop
    for node, ends in inc.items():
        if len(ends) < 3:
            continue
        segs = [s for s, _ in ends]
        stem = _t_stem(lines, ends) if len(ends) == 3 else -1
        for e_i, (s, at_v) in enumerate(ends):
            others = [q for q in segs if q != s]
            back = max(half[q] for q in others) + 1.0
            trim[s, int(at_v)] = min(back, 0.45 * ln[s])
            # give way: a smaller road meeting a bigger one, or the stem of a T of equals
            minor = rank[s] < max(rank[q] for q in others) or (
                e_i == stem and rank[s] <= min(rank[q] for q in others))
            signals = sig[jrow[node]]
            if not (minor or signals) or ln[s] < back + 2:
                continue
            d = ln[s] - back if at_v else back
            # the approach lanes: right of the inbound direction (left where driving left)
            inbound_left = (not at_v) != drive_left  # inbound lanes on the geometry's left?
            if oneway[s]:
                lo, hi = -half[s], half[s]
            elif inbound_left:
                lo, hi = 0.0, half[s]
            else:
                lo, hi = -half[s], 0.0
            ab = lines.offset(np.array([s, s]), np.array([d, d]), np.array([lo + 0.2, hi - 0.2]))
            stop_p.append(ab[0])
            stop_q.append(ab[1])
            stop_kind.append(1 if signals else 0)
    white: list[list[np.ndarray]] = []
    centre: list[list[np.ndarray]] = []
    stop: list[list[np.ndarray]] = []
    marked = np.array([h in MARKED for h in highway])
    major = np.array([RANK.get(h, 0) >= 5 for h in highway])
    two = marked & (oneway == 0) & (lanes >= 2)
    s0, s1 = trim[:, 0], ln - trim[:, 1]
    if two.any():
        i = np.flatnonzero(two)
        p, q = dashes(lines, i, s0[i], s1[i], np.zeros(len(i)),
                      np.where(major[i], 4.0, 2.0), np.where(major[i], 5.0, 4.0))
        centre += [[r] for r in rects(p, q, line_w)]
    # lane lines: two-way roads with 3+ lanes (per direction), one-way roads with 2+
    l_i, l_off = [], []
    for s in np.flatnonzero(marked & (lanes >= 2)):
        if oneway[s]:
            lw = 2 * half[s] / lanes[s]
            offs = [-half[s] + k * lw for k in range(1, int(lanes[s]))]
        else:
            per = max(int(lanes[s]) // 2, 1)
            lw = half[s] / per
            offs = [sg * k * lw for k in range(1, per) for sg in (-1, 1)]
        l_i += [s] * len(offs)
        l_off += offs
    if l_i:
        li = np.asarray(l_i, np.int64)
        m = len(li)
        p, q = dashes(lines, li, s0[li], s1[li], np.asarray(l_off, np.float64), np.full(m, 3.0),
                      np.full(m, 6.0))
        white += [[r] for r in rects(p, q, line_w)]
    for a, b, kind in zip(stop_p, stop_q, stop_kind):
        if kind == 1:
            stop.append([rects(a[None], b[None], max(STOP_M, line_w))[0]])
            continue
        t = b - a
        w = np.hypot(*t)
        if w < 0.5:
            continue
        nrm = np.array([-t[1], t[0]]) / w
        k = np.arange(0.0, w, 0.9)
        for row in (0.0, 0.45):  # a double broken line
            p = a + nrm * row + np.outer(k, t / w)
            q = a + nrm * row + np.outer(np.minimum(k + 0.6, w), t / w)
            stop += [[r] for r in rects(p, q, line_w * 1.5)]
    if len(crossings_xy):
        rt = shapely.STRtree(road_g)
        pts = shapely.points(crossings_xy)
        ci, si = rt.query_nearest(pts, max_distance=3.0, all_matches=False)
        for c, s in zip(ci, si):
            d = float(shapely.line_locate_point(road_g[s], pts[c]))
            if d < 1.6 or d > ln[s] - 1.6:
                continue
            offs = np.arange(-half[s] + 0.5, half[s] - 0.2, 1.0)
            m = len(offs)
            p = lines.offset(np.full(m, s), np.full(m, d - 1.5), offs)
            q = lines.offset(np.full(m, s), np.full(m, d + 1.5), offs)
            white += [[r] for r in rects(p, q, 0.5)]
    if centre:
        out.append((centre_colour, centre))
    if white:
        out.append((G_WHITE, white))
    if stop:
        out.append((G_STOP, stop))
    return out
