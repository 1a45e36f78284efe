"""The renderer's pixel core: one ray per pixel, cast per image column.

``shade_rays`` draws any image whose columns each look along one azimuth (an
equirectangular panorama, or a strip of shifted-pinhole views whose image planes stay
vertical): per column one horizontal ray against every front-facing wall segment within
range, the nearest ``layers`` hits kept and painted far to near; per pixel the elevation
decides wall (between the hit's bottom and top elevation), ground (looked up in the tiled
ground raster, darkened in the buildings' shadows) or sky. Facades get a per-building
colour, window grid and a sun-dependent shade; the image gets exposure / colour cast, haze,
noise and blur from the capture's ``Look`` (``bsdpipe.vision.look``). ``shade_rays`` is the
numpy version (a (columns x segments) intersection; the reference in tests); ``shade_fast``
runs the same in the compiled kernel (``bsdpipe.vision.kernels``), which the renderer uses.

``render_panorama`` (an equirectangular image) and ``render_views`` (the four F/B/L/R crops
of ``CropConfig`` rendered directly, at full resolution whatever their field of view) are
the two callers.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import shapely

from bsdpipe.core.vision_config import VIEW_OFFSETS_DEG, CropConfig, RenderConfig
from bsdpipe.vision.ground import TILE
from bsdpipe.vision.look import Look, draw_look, finish, tilt_maps
from bsdpipe.vision.props import KIND_BUILDING, KIND_CAR, KIND_CROWN
from bsdpipe.vision.scene import Scene, ground_lut, hash_noise

DITHER: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def dither(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """A fixed sub-cell jitter of the ground lookup per pixel (edges of markings and kerbs
    come out dithered rather than stair-stepped)."""
    key = (h, w)
    if key not in DITHER:
        if len(DITHER) > 8:
            DITHER.clear()
        a, b = np.meshgrid(np.arange(w), np.arange(h))
        DITHER[key] = ((hash_noise(a, b, 5) - 0.5).astype(np.float32),
                       (hash_noise(a, b, 6) - 0.5).astype(np.float32))
    return DITHER[key]


def cast_columns(scene: Scene, cx: float, cy: float, az_rad: np.ndarray, max_d: float,
                 layers: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest ``layers`` wall hits per column ray: (t (C, K) metres, inf if none;
    segment index (C, K), -1 if none; s (C, K) position along the segment in [0, 1])."""
    C = len(az_rad)
    sel = scene.segments_near(cx, cy, max_d)
    t_out = np.full((C, layers), np.inf, np.float32)
    i_out = np.full((C, layers), -1, np.int64)
    s_out = np.zeros((C, layers), np.float32)
    if len(sel) == 0:
        return t_out, i_out, s_out
    wx_all = scene.seg_a[sel, 0] - cx
    wy_all = scene.seg_a[sel, 1] - cy
    e = scene.seg_b[sel] - scene.seg_a[sel]
    mid = scene.seg_mid[sel]
    near = np.hypot(mid[:, 0] - cx, mid[:, 1] - cy) - 0.5 * scene.seg_len[sel] < max_d
    front = (wx_all * e[:, 1] - wy_all * e[:, 0]) < 0  # camera on the outward side of a CCW edge
    keep = near & front
    sel, e, wx_all, wy_all = sel[keep], e[keep], wx_all[keep], wy_all[keep]
    if len(sel) == 0:
        return t_out, i_out, s_out
    ex = e[:, 0].astype(np.float32)[None, :]
    ey = e[:, 1].astype(np.float32)[None, :]
    wx = wx_all.astype(np.float32)[None, :]
    wy = wy_all.astype(np.float32)[None, :]
    dx = np.sin(az_rad).astype(np.float32)[:, None]
    dy = np.cos(az_rad).astype(np.float32)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        den = dx * ey - dy * ex
        inv = 1.0 / den
        t = (wx * ey - wy * ex) * inv
        s = (wx * dy - wy * dx) * inv
    ok = (t > 0.2) & (t < max_d) & (s >= 0) & (s <= 1)
    t = np.where(ok, t, np.inf)
    k = min(layers, t.shape[1])
    if t.shape[1] > k:
        part = np.argpartition(t, k - 1, axis=1)[:, :k]
    else:
        part = np.broadcast_to(np.arange(t.shape[1]), (C, t.shape[1]))
    tk = np.take_along_axis(t, part, 1)
    order = np.argsort(tk, axis=1)
    part = np.take_along_axis(part, order, 1)
    tk = np.take_along_axis(tk, order, 1)
    sk = np.take_along_axis(s, part, 1)
    hit = np.isfinite(tk)
    t_out[:, :k] = tk
    i_out[:, :k] = np.where(hit, sel[part], -1)
    s_out[:, :k] = np.where(hit, sk, 0)
    return t_out, i_out, s_out


def shade_rays(scene: Scene, cx: float, cy: float, az: np.ndarray, tan_el: np.ndarray,
               look: Look, cfg: RenderConfig, seed: int,
               full_ground: np.ndarray | None = None) -> np.ndarray:
    """Linear RGB (R, C, 3) float32 in [0, 1]-ish of rays: column azimuths ``az`` (C,)
    (grid bearings, radians) and elevation tangents ``tan_el`` (R, 1) (one per row) or
    (R, C) (per pixel), each decreasing down a column."""
    R = tan_el.shape[0]
    C = len(az)
    hc = look.camera_height_m
    full = np.broadcast_to(tan_el, (R, C))
    row_hi = tan_el.max(axis=1)
    row_lo = tan_el.min(axis=1)
    img = np.empty((R, C, 3), np.float32)

    # --- sky rows: gradient + low-frequency clouds (by absolute azimuth and elevation)
    rs = int(np.searchsorted(-row_hi, 0.0, "right"))  # rows [0, rs) hold some sky (el >= 0)
    if rs > 0:
        te = full[:rs]
        el = np.arctan(np.maximum(te, 0.0))
        sk = np.sqrt(el / (math.pi / 2)).astype(np.float32)[..., None]
        sky = look.horizon + (look.zenith - look.horizon) * sk
        ci = np.minimum((el / (math.pi / 2) * look.clouds.shape[0]).astype(np.int32),
                        look.clouds.shape[0] - 1)
        cj = (np.mod(az, 2 * math.pi) / (2 * math.pi) * look.clouds.shape[1]).astype(np.int32)
        cl = look.clouds[ci, np.minimum(cj, look.clouds.shape[1] - 1)[None, :]]
        img[:rs] = sky + look.cloud_amp * np.clip(cl - 0.5, 0, 1)[..., None]

    # --- ground rows: class lookup in the tiled raster; colour + grain from a lookup table
    rg = int(np.searchsorted(-row_lo, 0.0, "right"))  # rows [rg, R) hold some ground
    if rg < R:
        te = full[rg:]
        tg = -te
        g = (hc / np.maximum(tg, 1e-4)).astype(np.float32)
        gr = cfg.ground_range_m
        gc = np.minimum(g, np.float32(gr))
        gd = scene.ground
        res = gd.res
        jx, jy = dither(R - rg, C)
        sx = (np.sin(az) / res).astype(np.float32)[None, :]
        sy = (np.cos(az) / res).astype(np.float32)[None, :]
        ix = np.floor(np.float32((cx - gd.x0) / res) + gc * sx + jx).astype(np.int32)
        iy = np.floor(np.float32((gd.y1 - cy) / res) - gc * sy + jy).astype(np.int32)
        if full_ground is None:
            gd.ensure(cx, cy, gr + 2 * res)
            cls = gd.lookup(ix, iy).astype(np.int32)
        else:
            cls = gd.lookup_full(full_ground, ix, iy).astype(np.int32)
        cls[(g > gr) | (tg <= 0)] = 0
        lut = ground_lut(cfg.texture)
        gcol = lut[(cls << 16) | ((iy & 255) << 8) | (ix & 255)] * look.ground_tint
        fog = np.clip(g / look.haze_m, 0, 1)[..., None]
        gimg = gcol * (1 - fog) + (look.horizon * 0.9) * fog
        if rs > rg:  # rows with both: keep the sky where the ray looks up
            up = te[: rs - rg] >= 0
            gimg[: rs - rg][up] = img[rg:rs][up]
        img[rg:] = gimg

    # --- walls, far to near, painted as ids into a per-image colour table
    t, si, sp = cast_columns(scene, cx, cy, az, cfg.max_distance_m, cfg.layers)
    id_buf = np.full((R, C), -1, np.int32)
    tables = []
    n_tab = 0
    glass = look.glass
    a_win = look.window_alpha
    for k in range(cfg.layers - 1, -1, -1):
        seg = si[:, k]
        cols = np.flatnonzero(seg >= 0)
        if len(cols) == 0:
            continue
        sg = seg[cols]
        ob = scene.seg_obj[sg]
        tk = t[cols, k]
        z0 = scene.obj_z0[ob]
        z1 = scene.obj_z1[ob]
        lo = (z0 - hc) / tk
        hi = (z1 - hc) / tk
        r0 = max(int(np.searchsorted(-row_lo, -hi.max(), "left")) - 1, 0)
        r1 = min(int(np.searchsorted(-row_hi, -lo.min(), "right")) + 1, R)
        if r1 <= r0:
            continue
        sub = tan_el[r0:r1] if tan_el.shape[1] == 1 else tan_el[r0:r1][:, cols]
        mask = (sub >= lo[None, :]) & (sub <= hi[None, :])
        kind = scene.obj_kind[ob]
        isb = kind == KIND_BUILDING
        z = hc + tk[None, :] * sub  # height of each pixel on the wall
        mat = np.zeros(mask.shape, np.int32)
        if isb.any():
            s_m = scene.seg_s0[sg] + sp[cols, k] * scene.seg_len[sg]
            flo = scene.obj_floor_m[ob]
            fs = np.mod(s_m / scene.obj_bay_m[ob], 1.0)
            fz = np.mod(z / flo[None, :], 1.0)
            wn = scene.obj_win[ob]
            win = ((fs > wn[:, 0]) & (fs < wn[:, 1]) & isb)[None, :] & (fz > wn[None, :, 2]) \
                & (fz < wn[None, :, 3]) & (z > flo[None, :]) & (z < z1[None, :] - 0.6)
            mat[win] = 1
            ground_floor = (z < flo[None, :] * 0.95) & isb[None, :]
            mat[ground_floor] = 2
            shop = scene.obj_shop[ob]
            if shop.any():  # shop fronts: glazed ground floor under a dark fascia
                sh = shop[None, :] & ground_floor
                mat[sh & (z > 0.25) & (z < flo[None, :] * 0.78) & (fs > 0.06)[None, :]
                    & (fs < 0.94)[None, :]] = 1
                mat[sh & (z >= flo[None, :] * 0.78)] = 3
            mat[(z > z1[None, :] - 0.35) & isb[None, :]] = 3
        ca = np.flatnonzero(kind == KIND_CAR)
        if len(ca):
            sub_m = mat[:, ca]
            sub_m[z[:, ca] > (z1[ca] - 0.55)[None, :]] = 4
            mat[:, ca] = sub_m
        cr = np.flatnonzero(kind == KIND_CROWN)
        if len(cr):
            leaf = hash_noise(np.arange(r0, r1)[:, None] // 3, cols[cr][None, :] // 3, seed + 1)
            mat[:, cr] = 5 + (leaf * 3).astype(np.int32)
            # ragged crown edge: drop some crown pixels at the rim
            lc, hcr = lo[cr], hi[cr]
            sc = sub[:, cr] if sub.shape[1] > 1 else sub
            rim = (np.abs(sc - 0.5 * (lc + hcr)[None, :]) > 0.38 * (hcr - lc)[None, :]) & (leaf < 0.5)
            mask[:, cr] &= ~rim
        base = scene.obj_colour[ob]  # (c, 3)
        nb = scene.seg_normal_bearing[sg]
        shade = look.ambient + look.diffuse * np.maximum(0.0, np.cos(np.radians(nb - look.sun_az)))
        shade = np.where(isb, shade, 0.75 + 0.25 * shade).astype(np.float32)
        wall = base * shade[:, None]
        tab = np.empty((len(cols), 8, 3), np.float32)
        tab[:, 0] = wall
        tab[:, 1] = wall * (1 - a_win) + glass * a_win
        tab[:, 2] = wall * 0.72
        tab[:, 3] = wall * 0.6
        tab[:, 4] = np.array([0.12, 0.14, 0.17], np.float32)
        for j, f in enumerate((0.65, 0.95, 1.25)):
            tab[:, 5 + j] = wall * f
        fogw = np.clip(tk / (1.3 * look.haze_m), 0, 0.5)[:, None, None]
        tab = tab * (1 - fogw) + look.horizon * fogw
        ids = n_tab + np.arange(len(cols), dtype=np.int32)[None, :] * 8 + mat
        region = id_buf[r0:r1, cols]
        id_buf[r0:r1, cols] = np.where(mask, ids, region)
        tables.append(tab.reshape(-1, 3))
        n_tab += len(cols) * 8
    if tables:
        table = np.concatenate(tables)
        painted = id_buf >= 0
        img = np.where(painted[..., None], table[id_buf], img)
    return img


def shade_fast(scene: Scene, cx: float, cy: float, az: np.ndarray, row_t: np.ndarray,
               col_f: np.ndarray, look: Look, cfg: RenderConfig, seed: int,
               full_ground: np.ndarray | None = None) -> np.ndarray:
    """``shade_rays`` by the compiled kernel (``bsdpipe.vision.kernels``): pixel (r, c) has
    elevation tangent ``row_t[r] * col_f[c]``."""
    from bsdpipe.vision.kernels import shade_kernel

    R, C = len(row_t), len(az)
    gd = scene.ground
    if full_ground is None:
        gd.ensure(cx, cy, cfg.ground_range_m + 2 * gd.res)
        slot, pool = gd.resident()
    else:
        slot, pool = gd.as_pool(full_ground)
    jx, jy = dither(R, C)
    shadow, sx0, sy0 = shadow_raster(scene, cx, cy, look, cfg)
    a, b = np.meshgrid(np.arange(C // 3 + 1), np.arange(R // 3 + 1))
    leaf = hash_noise(b, a, seed + 1)
    out = np.empty((R, C, 3), np.float32)
    sc = scene
    cand = sc.segments_near(cx, cy, cfg.max_distance_m)
    # the per-camera tests of every column's cast, once: front-facing and within range
    wx, wy = sc.ax[cand] - cx, sc.ay[cand] - cy
    ex, ey = sc.bx[cand] - sc.ax[cand], sc.by[cand] - sc.ay[cand]
    mid = sc.seg_mid[cand]
    keep = ((wx * ey - wy * ex) < 0) & (
        np.hypot(mid[:, 0] - cx, mid[:, 1] - cy) - 0.5 * sc.seg_len[cand] < cfg.max_distance_m)
    cand = cand[keep]
    shade_kernel(np.ascontiguousarray(az, np.float64), np.ascontiguousarray(col_f, np.float64),
                 np.ascontiguousarray(row_t, np.float64), float(cx), float(cy),
                 float(look.camera_height_m), sc.ax, sc.ay, sc.bx, sc.by, sc.seg_obj, sc.seg_s0, sc.seg_len,
                 sc.seg_normal_bearing, cand,
                 float(cfg.max_distance_m), int(cfg.layers), sc.obj_kind, sc.obj_z0, sc.obj_z1,
                 sc.obj_colour, sc.obj_floor_m, sc.obj_bay_m, sc.obj_win, sc.obj_shop,
                 sc.obj_roof, sc.obj_roof_col, sc.obj_mat, sc.obj_block,
                 float(look.sun_az), float(look.ambient), float(look.diffuse),
                 look.glass.astype(np.float64), float(look.window_alpha), float(look.haze_m),
                 look.horizon.astype(np.float64), look.zenith.astype(np.float64), look.clouds,
                 float(look.cloud_amp), look.ground_tint.astype(np.float64), slot, pool, TILE,
                 float(gd.x0), float(gd.y1), float(gd.res), int(gd.nx), int(gd.ny),
                 float(cfg.ground_range_m), ground_lut(cfg.texture), jx, jy, leaf, shadow,
                 int(sx0), int(sy0), SHADOW_SHIFT, float(cfg.shadows if len(shadow) > 1 else 0.0),
                 out)
    return out


SHADOW_MAX_M = 60.0  # the longest shadow drawn (a tower at a low sun)
SHADOW_RANGE_M = 60.0  # shadows drawn this far from the camera (beyond: few, hazy pixels)
SHADOW_SHIFT = 2  # a shadow cell is 2^2 x 2^2 = 4 x 4 ground cells (1 m at 0.25 m)
SHADOW_CELLS = 1 << SHADOW_SHIFT


def shadow_raster(scene: Scene, cx: float, cy: float, look: Look, cfg: RenderConfig
                  ) -> tuple[np.ndarray, int, int]:
    """The ground the buildings shade within SHADOW_RANGE_M of (cx, cy): (uint8 raster on
    cells of SHADOW_CELLS x SHADOW_CELLS ground cells, its top-left cell). A building's
    shadow on flat ground is the convex hull of its footprint and the footprint moved away
    from the sun by height / tan(elevation) (at most SHADOW_MAX_M). No shadows: a (1, 1)
    raster."""
    from bsdpipe.vision.kernels import fill_shapes

    none = (np.zeros((1, 1), np.uint8), 0, 0)
    if cfg.shadows <= 0 or scene.footprint_tree is None:
        return none
    gd = scene.ground
    reach = min(SHADOW_RANGE_M, cfg.ground_range_m)
    box = shapely.box(cx - reach - SHADOW_MAX_M, cy - reach - SHADOW_MAX_M,
                      cx + reach + SHADOW_MAX_M, cy + reach + SHADOW_MAX_M)
    near = scene.footprint_tree.query(box)
    if len(near) == 0:
        return none
    length = np.minimum(scene.footprint_h[near] / math.tan(math.radians(look.sun_el)),
                        SHADOW_MAX_M)
    sa = math.radians(look.sun_az)
    away = -np.array([math.sin(sa), math.cos(sa)])
    xy, idx = shapely.get_coordinates(scene.footprints[near], return_index=True)
    moved = xy + away[None, :] * length[idx, None]
    both_idx = np.concatenate([idx, idx])
    order = np.argsort(both_idx, kind="stable")
    hull = shapely.convex_hull(shapely.multipoints(np.concatenate([xy, moved])[order],
                                                   indices=both_idx[order]))
    hull = hull[shapely.get_type_id(hull) == 3]  # polygons (not degenerate hulls)
    if len(hull) == 0:
        return none
    hxy, hidx = shapely.get_coordinates(shapely.get_exterior_ring(hull), return_index=True)
    cell = SHADOW_CELLS * gd.res
    px = np.ascontiguousarray((hxy[:, 0] - gd.x0) / cell)
    py = np.ascontiguousarray((gd.y1 - hxy[:, 1]) / cell)
    n = int(math.ceil(2 * reach / cell)) + 2
    sx0 = int(math.floor((cx - reach - gd.x0) / cell))
    sy0 = int(math.floor((gd.y1 - cy - reach) / cell))
    ring_ptr = np.r_[0, np.cumsum(np.bincount(hidx, minlength=len(hull)))].astype(np.int64)
    out = np.zeros((n, n), np.uint8)
    fill_shapes(out, sx0, sy0, np.arange(len(hull), dtype=np.int64), np.ones(len(hull), np.uint8),
                np.arange(len(hull) + 1, dtype=np.int64), ring_ptr, px, py)
    return out, sx0, sy0


def render_panorama(scene: Scene, cx: float, cy: float, grid_yaw_deg: float,
                    cfg: RenderConfig | None = None, seed: int = 0,
                    full_ground: np.ndarray | None = None) -> np.ndarray:
    """An equirectangular RGB panorama (H, W, 3) uint8 from camera position (cx, cy) whose
    centre column looks along grid bearing ``grid_yaw_deg``. The ground comes from the
    scene's tiles, or from ``full_ground`` (``scene.ground.full_raster()``) when given: the
    same pixels."""
    cfg = cfg or RenderConfig()
    look = draw_look(cfg, seed)
    W, H = cfg.width, cfg.height
    az = np.radians(grid_yaw_deg + (np.arange(W) + 0.5) / W * 360.0 - 180.0)
    el = np.radians(90.0 - (np.arange(H) + 0.5) / H * 180.0)
    img = shade_fast(scene, cx, cy, az, np.tan(el), np.ones(W), look, cfg, seed, full_ground)
    out = finish(img, look, [(0, W)])
    if look.pitch_deg or look.roll_deg:  # a camera not quite level: the sphere turned
        mx, my = tilt_maps(W, H, look.pitch_deg, look.roll_deg)
        out = cv2.remap(out, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out


def view_rays(crop: CropConfig, fov_scale: float = 1.0, centre_el_deg: float | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column azimuth offsets (S,) (deg) of a view of ``crop``'s geometry (a shifted
    pinhole: the image plane stays vertical) and its elevation tangents as a row factor (S,)
    times a column factor (S,)."""
    s = crop.size
    fx = crop.focal_px / fov_scale
    fy = crop.focal_y_px / fov_scale
    c = np.arange(s, dtype=np.float64) + 0.5 - s / 2.0
    ce = crop.centre_el_deg if centre_el_deg is None else centre_el_deg
    xn = c / fx
    yn = math.tan(math.radians(ce)) - c / fy
    return np.degrees(np.arctan(xn)), yn, 1.0 / np.hypot(xn, 1.0)


def render_views(scene: Scene, cx: float, cy: float, grid_heading_deg: float,
                 cfg: RenderConfig, crop: CropConfig, seed: int = 0,
                 full_ground: np.ndarray | None = None) -> np.ndarray:
    """The four views (F, B, L, R) of ``crop``'s geometry at (cx, cy), travel heading
    ``grid_heading_deg``, rendered directly: (4, S, S, 3) uint8 RGB."""
    look = draw_look(cfg, seed)
    s = crop.size
    off, row_t, col_f = view_rays(crop, look.fov_scale, crop.centre_el_deg + look.pitch_deg)
    az = np.concatenate([np.radians(grid_heading_deg + v + off) for v in VIEW_OFFSETS_DEG])
    img = shade_fast(scene, cx, cy, az, row_t, np.tile(col_f, 4), look, cfg, seed, full_ground)
    out = finish(img, look, [(k * s, (k + 1) * s) for k in range(4)])
    return np.stack([out[:, k * s:(k + 1) * s] for k in range(4)])
