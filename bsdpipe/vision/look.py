"""A capture's appearance (``Look``): light, sky, haze, camera pose jitter, image degradations.

Drawn per capture from ``RenderConfig`` with its own seeded stream ``(render.seed, capture
seed, 31)``: the same config and seed give the same look (and the same bytes). The
``appearance`` family picks the palettes (``FAMILIES``): ``standard`` for training and
``heldout``, a distinct palette / lighting / texture family kept out of training to test
transfer to an unseen look.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from bsdpipe.core.vision_config import APPEARANCES, RenderConfig


@dataclass(frozen=True)
class Family:
    zenith_clear: tuple[float, float, float]
    horizon_clear: tuple[float, float, float]
    zenith_overcast: tuple[float, float, float]
    horizon_overcast: tuple[float, float, float]
    ground_tint: tuple[float, float, float]
    glass: tuple[float, float, float]


FAMILIES: dict[str, Family] = {
    "standard": Family((0.35, 0.55, 0.85), (0.78, 0.85, 0.93), (0.70, 0.72, 0.75),
                       (0.85, 0.86, 0.87), (1.0, 1.0, 1.0), (0.16, 0.19, 0.24)),
    # low warm sun: orange-pink horizon, violet zenith, reddish asphalt, bronze glass
    "heldout": Family((0.42, 0.40, 0.70), (0.98, 0.72, 0.52), (0.62, 0.56, 0.60),
                      (0.90, 0.80, 0.72), (1.12, 0.96, 0.86), (0.30, 0.22, 0.14)),
}


assert set(FAMILIES) == set(APPEARANCES)


@dataclass
class Look:
    sun_az: float
    sun_el: float
    exposure: float
    cast: np.ndarray  # (3,) colour cast
    overcast: float
    ambient: float
    diffuse: float
    zenith: np.ndarray
    horizon: np.ndarray
    clouds: np.ndarray  # (rows over 0..90 deg elevation, columns over 360 deg azimuth)
    cloud_amp: float
    glass: np.ndarray
    window_alpha: float
    ground_tint: np.ndarray
    haze_m: float
    camera_height_m: float
    pitch_deg: float
    roll_deg: float
    fov_scale: float
    noise: float  # std, fraction of 255
    noise_off: int
    blur_px: float
    jpeg_quality: int


def draw_look(cfg: RenderConfig, seed: int) -> Look:
    rng = np.random.default_rng([cfg.seed, seed, 31])
    fam = FAMILIES[cfg.appearance]
    lv = cfg.lighting_variation
    sun_az = float(rng.uniform(0, 360))
    sun_el = float(rng.uniform(20, 60))  # casts the ground shadows (RenderConfig.shadows)
    exposure = float(np.exp(rng.normal(0, 0.18 * lv)))
    cast = (1.0 + rng.normal(0, 0.06 * lv, 3)).astype(np.float32)
    overcast = float(np.clip(rng.beta(2, 3) * (0.4 + lv), 0, 1))
    # periodic in azimuth: the 6 x 24 field tiled three times, resized, the middle kept
    cl = cv2.resize(np.tile(rng.random((6, 24)).astype(np.float32), (1, 3)), (1536, 64),
                    interpolation=cv2.INTER_CUBIC)
    clouds = np.ascontiguousarray(cl[:, 512:1024])
    noise_off = int(rng.integers(0, 1 << 20))
    # the jitters: a second stream, so configs without them keep the looks above
    j = np.random.default_rng([cfg.seed, seed, 37])
    u = j.uniform(-1, 1, 6)
    hz = cfg.haze_m * float(np.exp(cfg.haze_jitter * j.standard_normal()))
    q_lo = cfg.jpeg_quality_min or cfg.jpeg_quality
    zen = (1 - overcast) * np.array(fam.zenith_clear, np.float32) + overcast * np.array(
        fam.zenith_overcast, np.float32)
    hor = (1 - overcast) * np.array(fam.horizon_clear, np.float32) + overcast * np.array(
        fam.horizon_overcast, np.float32)
    sky_j = (1.0 + cfg.sky_jitter * j.uniform(-1, 1, 3)).astype(np.float32)
    ambient = 0.55 + 0.25 * overcast
    return Look(
        sun_az=sun_az, sun_el=sun_el, exposure=exposure, cast=cast, overcast=overcast,
        ambient=ambient, diffuse=1.0 - ambient, zenith=np.clip(zen * sky_j, 0, 1),
        horizon=np.clip(hor * sky_j, 0, 1), clouds=clouds, cloud_amp=0.25 * overcast + 0.08,
        glass=np.array(fam.glass, np.float32) + 0.25 * overcast,
        window_alpha=0.35 + 0.55 * cfg.texture,
        ground_tint=np.array(fam.ground_tint, np.float32)
        * (1.0 + cfg.sky_jitter * 0.5 * j.uniform(-1, 1, 3)).astype(np.float32),
        haze_m=float(np.clip(hz, 40.0, 2000.0)),
        camera_height_m=float(np.clip(cfg.camera_height_m + cfg.camera_height_jitter_m * u[0],
                                      0.5, 10.0)),
        pitch_deg=cfg.pitch_jitter_deg * float(u[1]), roll_deg=cfg.roll_jitter_deg * float(u[2]),
        fov_scale=float(1.0 + cfg.fov_jitter * u[3]),
        noise=cfg.image_noise + cfg.noise_jitter * 0.5 * float(u[4] + 1),
        noise_off=noise_off, blur_px=cfg.blur_px + cfg.blur_jitter_px * 0.5 * float(u[5] + 1),
        jpeg_quality=int(round(j.uniform(q_lo, cfg.jpeg_quality))) if q_lo < cfg.jpeg_quality
        else cfg.jpeg_quality)


NOISE: dict[tuple[int, int], np.ndarray] = {}


def noise_field(h: int, w: int) -> np.ndarray:
    """A fixed (h, 2w, 3) unit-normal texture; an image takes a w-wide window of it
    (drawing millions of normals per image costs more than rendering it)."""
    key = (h, w)
    if key not in NOISE:
        if len(NOISE) > 4:
            NOISE.clear()
        NOISE[key] = np.random.default_rng(12345).standard_normal((h, 2 * w, 3)).astype(np.float32)
    return NOISE[key]


def finish(img: np.ndarray, look: Look, parts: list[tuple[int, int]]) -> np.ndarray:
    """Exposure, colour cast, noise, clipping, blur and roll of a shaded image (linear
    float32) -> uint8. ``parts``: column ranges blurred and rolled separately (the views of
    a strip)."""
    from bsdpipe.vision.kernels import tone_kernel

    h, w = img.shape[:2]
    out = np.empty((h, w, 3), np.uint8)
    gain = ((look.exposure * 255.0) * look.cast).astype(np.float32)
    tone_kernel(img, gain, noise_field(h, w), look.noise_off % w,
                np.float32(look.noise * 255.0 if look.noise > 0 else 0.0), out)
    for a, b in parts:
        part = out[:, a:b]
        if look.roll_deg and len(parts) > 1:
            m = cv2.getRotationMatrix2D(((b - a) / 2.0, h / 2.0), -look.roll_deg, 1.0)
            part = cv2.warpAffine(part, m, (b - a, h), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REFLECT)
        if look.blur_px > 0:
            part = cv2.GaussianBlur(part, (0, 0), look.blur_px)
        out[:, a:b] = part
    return out


def jpeg_quality(cfg: RenderConfig, seed: int) -> int:
    """The JPEG quality of a capture (drawn per capture between ``jpeg_quality_min`` and
    ``jpeg_quality`` when the first is set)."""
    return draw_look(cfg, seed).jpeg_quality



def tilt_maps(w: int, h: int, pitch_deg: float, roll_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Remap maps taking a level equirectangular image to one from a camera pitched up by
    ``pitch_deg`` and rolled clockwise by ``roll_deg``."""
    from bsdpipe.vision.kernels import tilt_kernel

    mx = np.empty((h, w), np.float32)
    my = np.empty((h, w), np.float32)
    tilt_kernel(float(pitch_deg), float(roll_deg), mx, my)
    return mx, my
