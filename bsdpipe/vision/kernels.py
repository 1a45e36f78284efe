"""Compiled (numba) pixel kernel of the renderer: one column at a time, the wall cast and
every pixel's colour (wall, sky or ground) in one pass, the nearest ``layers`` hits kept.

It computes what ``shade.shade_rays`` describes (and what the numpy version computed,
measured 45 ms a capture of four 227 px views on this machine) without the (columns x
segments) and (rows x columns) temporaries. ``cache=True`` keeps the compiled code on disk
between processes.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

KIND_BUILDING, KIND_CAR, KIND_CROWN = 0, 1, 2


@nb.njit(cache=True, nogil=True)
def _cast(c_sin, c_cos, cx, cy, ax, ay, bx, by, cand, max_d, K, t_k, i_k, s_k):
    """K nearest front-facing wall hits of the ray (c_sin, c_cos) from (cx, cy)."""
    n = 0
    for q in range(cand.shape[0]):
        e = cand[q]
        wx = ax[e] - cx
        wy = ay[e] - cy
        ex = bx[e] - ax[e]
        ey = by[e] - ay[e]
        if wx * ey - wy * ex >= 0.0:  # the camera is not on the outward side of a CCW edge
            continue
        den = c_sin * ey - c_cos * ex
        if den == 0.0:
            continue
        t = (wx * ey - wy * ex) / den
        if t <= 0.2 or t >= max_d:
            continue
        s = (wx * c_cos - wy * c_sin) / den
        if s < 0.0 or s > 1.0:
            continue
        if n == K and t >= t_k[K - 1]:
            continue
        j = n if n < K else K - 1
        while j > 0 and t_k[j - 1] > t:
            t_k[j] = t_k[j - 1]
            i_k[j] = i_k[j - 1]
            s_k[j] = s_k[j - 1]
            j -= 1
        t_k[j] = t
        i_k[j] = e
        s_k[j] = s
        if n < K:
            n += 1
    return n


@nb.njit(cache=True, nogil=True)
def shade_kernel(az, col_f, row_t, cx, cy, hc,
                 ax, ay, bx, by, seg_obj, seg_s0, seg_len, seg_nb, cand, max_d, K,
                 obj_kind, obj_z0, obj_z1, obj_col, obj_floor, obj_bay, obj_win, obj_shop,
                 obj_roof, obj_roof_col, obj_mat, obj_block,
                 sun_az, ambient, diffuse, glass, a_win, haze, horizon, zenith, clouds,
                 cloud_amp, tint, slot, pool, tile, gx0, gy1, res, gnx, gny, grange, lut,
                 jx, jy, leaf, shadow, sx0, sy0, shadow_shift, shadow_dark, out):
    """Fill ``out`` (R, C, 3) float32: column c looks along grid bearing az[c] (radians);
    pixel (r, c) has elevation tangent row_t[r] * col_f[c]."""
    R = row_t.shape[0]
    C = az.shape[0]
    t_k = np.empty(K)
    i_k = np.empty(K, np.int64)
    s_k = np.empty(K)
    lo = np.empty(K)
    hi = np.empty(K)
    wall = np.empty((K, 3))
    half_pi = math.pi / 2
    two_pi = 2 * math.pi
    ch, cw = clouds.shape
    # one elevation per row when every column has the same (a panorama): the sky's
    # gradient and cloud row once per row instead of per pixel
    uniform = True
    for c in range(C):
        if col_f[c] != 1.0:
            uniform = False
            break
    row_sk = np.empty(R)
    row_ci = np.empty(R, np.int64)
    if uniform:
        for r in range(R):
            el = math.atan(max(row_t[r], 0.0))
            row_sk[r] = math.sqrt(el / half_pi)
            row_ci[r] = min(int(el / half_pi * ch), ch - 1)
    for c in range(C):
        sa = math.sin(az[c])
        ca = math.cos(az[c])
        nk = _cast(sa, ca, cx, cy, ax, ay, bx, by, cand, max_d, K, t_k, i_k, s_k)
        for k in range(nk):
            ob = seg_obj[i_k[k]]
            lo[k] = (obj_z0[ob] - hc) / t_k[k]
            hi[k] = (obj_z1[ob] + obj_roof[ob] - hc) / t_k[k]
            sh = ambient + diffuse * max(0.0, math.cos(math.radians(seg_nb[i_k[k]] - sun_az)))
            if obj_kind[ob] != KIND_BUILDING:
                sh = 0.75 + 0.25 * sh
            for ch3 in range(3):
                wall[k, ch3] = obj_col[ob, ch3] * sh
        cj = int((az[c] % two_pi) / two_pi * cw)
        if cj >= cw:
            cj = cw - 1
        px0 = (cx - gx0) / res
        py0 = (gy1 - cy) / res
        for r in range(R):
            te = row_t[r] * col_f[c]
            done = False
            for k in range(nk):
                if te < lo[k] or te > hi[k]:
                    continue
                seg = i_k[k]
                ob = seg_obj[seg]
                kind = obj_kind[ob]
                tk = t_k[k]
                z = hc + tk * te
                z1 = obj_z1[ob]
                mat = 0
                tex = 1.0  # facade material: a brightness factor from its block pattern
                if kind == KIND_BUILDING and z > z1:  # the pitched roof above the eaves
                    rise = obj_roof[ob]
                    if seg_len[seg] < 12.0:  # a short wall: a gable end
                        rise *= 1.0 - abs(2.0 * s_k[k] - 1.0)
                    if z > z1 + rise:
                        continue  # above this roof: the ray goes on
                    mat = 8
                elif kind == KIND_BUILDING:
                    flo = obj_floor[ob]
                    s_m = seg_s0[seg] + s_k[k] * seg_len[seg]
                    fs = (s_m / obj_bay[ob]) % 1.0
                    fz = (z / flo) % 1.0
                    if (obj_win[ob, 0] < fs < obj_win[ob, 1] and obj_win[ob, 2] < fz < obj_win[ob, 3]
                            and flo < z < z1 - 0.6):
                        mat = 1
                    if z < flo * 0.95:
                        mat = 2
                        if obj_shop[ob]:
                            if 0.25 < z < flo * 0.78 and 0.06 < fs < 0.94:
                                mat = 1
                            elif z >= flo * 0.78:
                                mat = 3
                    if z > z1 - 0.35:
                        mat = 3
                    if obj_mat[ob] > 0 and (mat == 0 or mat == 2) and tk < 30.0:
                        # joints of blocks (brick courses, stone, panels) every bw x bh m,
                        # alternate rows offset by half a block; fading out by 30 m (beyond,
                        # a pixel is wider than a joint)
                        bw, bh = obj_block[ob, 0], obj_block[ob, 1]
                        row = math.floor(z / bh)
                        u = (s_m + 0.5 * bw * (row % 2)) / bw
                        jz = (z / bh) % 1.0
                        ju = u % 1.0
                        fade = 1.0 - tk / 30.0
                        if jz < 0.08 or ju < 0.04:
                            tex = 1.0 - 0.22 * fade
                        elif obj_mat[ob] == 2:  # rough stone: a per-block shade
                            hsh = ((int(u) * 73856093) ^ (int(row) * 19349663)) & 1023
                            tex = 1.0 + 0.12 * fade * (hsh / 1023.0 - 0.5)
                elif kind == KIND_CAR:
                    if z > z1 - 0.55:
                        mat = 4
                elif kind == KIND_CROWN:
                    lf = leaf[r // 3, c // 3]
                    if abs(te - 0.5 * (lo[k] + hi[k])) > 0.38 * (hi[k] - lo[k]) and lf < 0.5:
                        continue  # a ragged crown rim: the ray goes on
                    mat = 5 + int(lf * 3)
                fogw = min(tk / (1.3 * haze), 0.5)
                for ch3 in range(3):
                    w = wall[k, ch3]
                    if mat == 8:
                        v = obj_roof_col[ob, ch3] * (0.6 + 0.4 * (w / max(obj_col[ob, ch3], 1e-3)))
                    elif mat == 1:
                        v = w * (1 - a_win) + glass[ch3] * a_win
                    elif mat == 2:
                        v = w * 0.72
                    elif mat == 3:
                        v = w * 0.6
                    elif mat == 4:
                        v = (0.12, 0.14, 0.17)[ch3]
                    elif mat == 5:
                        v = w * 0.65
                    elif mat == 6:
                        v = w * 0.95
                    elif mat == 7:
                        v = w * 1.25
                    else:
                        v = w
                    out[r, c, ch3] = v * tex * (1 - fogw) + horizon[ch3] * fogw
                done = True
                break
            if done:
                continue
            if te >= 0.0:
                if uniform:
                    sk = row_sk[r]
                    ci = row_ci[r]
                else:
                    el = math.atan(te)
                    sk = math.sqrt(el / half_pi)
                    ci = min(int(el / half_pi * ch), ch - 1)
                cl = clouds[ci, cj] - 0.5
                cl = min(max(cl, 0.0), 1.0) * cloud_amp
                for ch3 in range(3):
                    out[r, c, ch3] = horizon[ch3] + (zenith[ch3] - horizon[ch3]) * sk + cl
                continue
            g = hc / max(-te, 1e-4)
            gc = min(g, grange)
            ix = int(math.floor(px0 + gc * sa / res + jx[r, c]))
            iy = int(math.floor(py0 - gc * ca / res + jy[r, c]))
            cls = 0
            if g <= grange and 0 <= ix < gnx and 0 <= iy < gny:
                cls = pool[slot[iy // tile, ix // tile], iy % tile, ix % tile]
            li = (cls << 16) | ((iy & 255) << 8) | (ix & 255)
            fog = min(g / haze, 1.0)
            lit = 1.0
            if shadow_dark > 0.0:  # the buildings' shadows (cells of 2^shift ground cells)
                sxi = (ix >> shadow_shift) - sx0
                syi = (iy >> shadow_shift) - sy0
                if 0 <= sxi < shadow.shape[1] and 0 <= syi < shadow.shape[0] and shadow[syi, sxi]:
                    lit = 1.0 - shadow_dark
            for ch3 in range(3):
                out[r, c, ch3] = (lut[li, ch3] * tint[ch3] * lit) * (1 - fog) + horizon[ch3] * 0.9 * fog


@nb.njit(cache=True, nogil=True)
def tone_kernel(img, gain, noise, off, scale, out):
    """uint8 ``out`` = clip(img x gain + noise[:, off:off + C] x scale, 0, 255), truncated."""
    R, C = img.shape[0], img.shape[1]
    for r in range(R):
        for c in range(C):
            for ch in range(3):
                v = img[r, c, ch] * gain[ch]
                if scale != 0.0:
                    v += noise[r, off + c, ch] * scale
                if v < 0.0:
                    v = 0.0
                elif v > 255.0:
                    v = 255.0
                out[r, c, ch] = np.uint8(int(v))


@nb.njit(cache=True, nogil=True)
def fill_shapes(out, cx0, cy0, shapes, cls, shape_ptr, ring_ptr, px, py):
    """Paint ``shapes`` (in order) into ``out`` whose top-left cell is (cx0, cy0) of the global
    grid: a cell takes a shape's class when its centre lies inside the shape (even-odd over
    the shape's rings). Ring points (px, py) are in global cell units; every crossing is
    computed from them alone, so a cell gets the same class whichever tile paints it."""
    h, w = out.shape
    ex1 = np.empty(64)
    ey1 = np.empty(64)
    ex2 = np.empty(64)
    ey2 = np.empty(64)
    xs = np.empty(64)
    ylo, yhi = cy0 + 0.5, cy0 + h - 0.5  # the tile's row centres
    for q in range(shapes.shape[0]):
        i = shapes[q]
        r0, r1 = shape_ptr[i], shape_ptr[i + 1]
        if r1 <= r0:
            continue
        npts = ring_ptr[r1] - ring_ptr[r0]
        if npts > ex1.shape[0]:
            ex1 = np.empty(npts)
            ey1 = np.empty(npts)
            ex2 = np.empty(npts)
            ey2 = np.empty(npts)
            xs = np.empty(npts)
        # the shape's edges that reach the tile's rows
        ne = 0
        emin, emax = 1e300, -1e300
        for rr in range(r0, r1):
            a, b = ring_ptr[rr], ring_ptr[rr + 1]
            m = b - a
            for k in range(m):
                j = a + (k + 1) % m
                y1, y2 = py[a + k], py[j]
                lo_y, hi_y = min(y1, y2), max(y1, y2)
                if hi_y < ylo or lo_y > yhi or y1 == y2:
                    continue
                ex1[ne] = px[a + k]
                ey1[ne] = y1
                ex2[ne] = px[j]
                ey2[ne] = y2
                ne += 1
                emin = min(emin, lo_y)
                emax = max(emax, hi_y)
        if ne < 2:
            continue
        ra = max(int(math.floor(emin - 0.5)), cy0)
        rb = min(int(math.ceil(emax - 0.5)) + 1, cy0 + h)
        v = cls[i]
        for row in range(ra, rb):
            yc = row + 0.5
            n = 0
            for e in range(ne):
                y1, y2 = ey1[e], ey2[e]
                if (y1 <= yc < y2) or (y2 <= yc < y1):
                    x = ex1[e] + (yc - y1) * (ex2[e] - ex1[e]) / (y2 - y1)
                    j = n  # insertion sort: a row crosses a shape a few times
                    while j > 0 and xs[j - 1] > x:
                        xs[j] = xs[j - 1]
                        j -= 1
                    xs[j] = x
                    n += 1
            for k in range(0, n - 1, 2):
                c0 = max(int(math.ceil(xs[k] - 0.5)), cx0)
                c1 = min(int(math.ceil(xs[k + 1] - 0.5)), cx0 + w)
                for col in range(c0, c1):
                    out[row - cy0, col - cx0] = v


@nb.njit(cache=True, nogil=True)
def tilt_kernel(pitch_deg, roll_deg, mx, my):
    """Remap maps (h, w) from a level equirectangular image to a camera pitched up by
    ``pitch_deg`` and rolled clockwise by ``roll_deg``: exact on a grid of every 4th pixel,
    bilinear between (the maps are smooth; the azimuth is unwrapped before interpolating)."""
    h, w = mx.shape
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    cp, sp, cr, sr = math.cos(p), math.sin(p), math.cos(r), math.sin(r)
    step = 4
    gh, gw = (h - 1) // step + 2, (w - 1) // step + 2
    ga = np.empty((gh, gw))
    ge = np.empty((gh, gw))
    for gi in range(gh):
        i = min(gi * step, h - 1)
        e = math.radians(90.0 - (i + 0.5) / h * 180.0)
        ce, se = math.cos(e), math.sin(e)
        for gj in range(gw):
            j = gj * step  # may run past the last column: the azimuth just continues
            a_deg = (j + 0.5) / w * 360.0 - 180.0
            a = math.radians(a_deg)
            x, y, z = math.sin(a) * ce, se, math.cos(a) * ce
            # the camera ray in the level frame: Rx(p)^T Rz(r)^T d (the inverse of the
            # world -> camera rotation of bsdpipe.vision.locate)
            x1 = cr * x + sr * y
            y1 = -sr * x + cr * y
            y2 = cp * y1 + sp * z
            z2 = -sp * y1 + cp * z
            wa = math.degrees(math.atan2(x1, z2))
            ga[gi, gj] = a_deg + ((wa - a_deg + 180.0) % 360.0 - 180.0)  # unwrapped
            ge[gi, gj] = math.degrees(math.asin(min(max(y2, -1.0), 1.0)))
    for i in range(h):
        gi = min(i // step, gh - 2)
        i0 = min(gi * step, h - 1)
        i1 = min((gi + 1) * step, h - 1)
        fi = (i - i0) / (i1 - i0) if i1 > i0 else 0.0
        for j in range(w):
            gj = j // step
            fj = (j - gj * step) / step
            wa = ((ga[gi, gj] * (1 - fj) + ga[gi, gj + 1] * fj) * (1 - fi)
                  + (ga[gi + 1, gj] * (1 - fj) + ga[gi + 1, gj + 1] * fj) * fi)
            we = ((ge[gi, gj] * (1 - fj) + ge[gi, gj + 1] * fj) * (1 - fi)
                  + (ge[gi + 1, gj] * (1 - fj) + ge[gi + 1, gj + 1] * fj) * fi)
            u = wa + 180.0  # within (-360, 720): fold without a float modulo
            if u >= 360.0:
                u -= 360.0
            elif u < 0.0:
                u += 360.0
            mx[i, j] = u / 360.0 * w - 0.5
            my[i, j] = (90.0 - we) / 180.0 * h - 0.5
