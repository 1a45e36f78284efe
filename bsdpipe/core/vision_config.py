"""Configuration of the vision side: panorama crops, snapping, rendering, training.

Frozen dataclasses, checked in ``__post_init__`` (one sentence per problem), built from dicts
with unknown keys rejected (``from_dict``). Render difficulty presets live in
``RENDER_PRESETS``; they are fixed here and never tuned to a classifier accuracy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any

from bsdpipe.core.errors import ConfigError

VIEWS = ("F", "B", "L", "R")  # crop order everywhere: front, back, left, right
VIEW_OFFSETS_DEG = (0.0, 180.0, -90.0, 90.0)  # relative to the node's travel heading
VIEW_BIT = {"F": 3, "B": 2, "L": 1, "R": 0}  # BSD bit of each view (FBLR, bit 3 = F)
#: appearance families of the renderer (palettes and light: bsdpipe.vision.look.FAMILIES)
APPEARANCES = ("standard", "heldout")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


def from_dict(cls: type, data: dict[str, Any] | None, where: str = "vision") -> Any:
    """Build dataclass ``cls`` from a dict; unknown keys are an error."""
    data = data or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table of keys, got {type(data).__name__}.")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(known)}.")
    return cls(**data)


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


@dataclass(frozen=True)
class CropConfig:
    """Four perspective crops per panorama (the paper: 90 deg HFOV, 227 x 227)."""

    size: int = 227
    hfov_deg: float = 90.0
    # vertical field of view of the square crop (0: the same as hfov_deg, square pixels).
    # Narrower than hfov_deg magnifies the band about the horizon where the 30 m label line
    # meets the ground (the pixels are then taller than wide).
    vfov_deg: float = 0.0
    # the elevation the crop's centre row looks at (deg, + above the horizon): the image plane
    # stays vertical (a shifted lens), so vertical edges stay vertical and every column keeps
    # one azimuth
    centre_el_deg: float = 0.0
    encoding: str = "jpeg"  # crop bytes in the store: "jpeg" or "png"
    jpeg_quality: int = 92
    # Decode JPEGs at 1/2, 1/4 or 1/8 scale (libjpeg DCT scaling) when the reduced panorama
    # still has at least the crop's pixel density (size px per hfov): same crop, less work.
    reduced_decode: bool = True
    workers: int = 2  # decode/crop threads (OpenCV releases the GIL)

    def __post_init__(self) -> None:
        _check(16 <= self.size <= 1024, f"crops.size must be in 16..1024 px, got {self.size}.")
        _check(10.0 <= self.hfov_deg <= 150.0,
               f"crops.hfov_deg must be in [10, 150] (a pinhole view), got {self.hfov_deg}.")
        _check(self.encoding in ("jpeg", "png"),
               f"crops.encoding must be 'jpeg' or 'png', got {self.encoding!r}.")
        _check(1 <= self.jpeg_quality <= 100,
               f"crops.jpeg_quality must be in 1..100, got {self.jpeg_quality}.")
        _check(self.workers >= 1, f"crops.workers must be >= 1, got {self.workers}.")
        _check(self.vfov_deg == 0 or 10.0 <= self.vfov_deg <= 150.0,
               f"crops.vfov_deg must be 0 (= hfov_deg) or in [10, 150], got {self.vfov_deg}.")
        _check(-45.0 <= self.centre_el_deg <= 45.0,
               f"crops.centre_el_deg must be in [-45, 45], got {self.centre_el_deg}.")

    @property
    def focal_px(self) -> float:
        import math
        return (self.size / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def vfov(self) -> float:
        """The vertical field of view in force (``vfov_deg``, else ``hfov_deg``)."""
        return self.vfov_deg or self.hfov_deg

    @property
    def focal_y_px(self) -> float:
        import math
        return (self.size / 2.0) / math.tan(math.radians(self.vfov) / 2.0)


#: crop geometries by name: ``square`` (the paper's 90 x 90 deg pinhole) and ``horizon``
#: (90 deg wide, 40 deg tall, centred 2 deg below the horizon: 2.6 x the rows per degree
#: where the ground 20-60 m ahead and the building openings meet the horizon)
CROP_GEOMETRIES: dict[str, dict[str, float]] = {
    "square": {"hfov_deg": 90.0, "vfov_deg": 0.0, "centre_el_deg": 0.0},
    "horizon": {"hfov_deg": 90.0, "vfov_deg": 40.0, "centre_el_deg": -2.0},
}


@dataclass(frozen=True)
class SnapConfig:
    """Snapping a panorama's position (and travel heading) to the nearest graph node."""

    max_distance_m: float = 8.0
    max_heading_diff_deg: float = 45.0
    aspect_tolerance: float = 0.01  # |w / h - 2| / 2 allowed

    def __post_init__(self) -> None:
        _check(self.max_distance_m > 0,
               f"snap.max_distance_m must be > 0, got {self.max_distance_m}.")
        _check(0 < self.max_heading_diff_deg <= 180,
               f"snap.max_heading_diff_deg must be in (0, 180], got {self.max_heading_diff_deg}.")
        _check(0 <= self.aspect_tolerance < 0.5,
               f"snap.aspect_tolerance must be in [0, 0.5), got {self.aspect_tolerance}.")


@dataclass(frozen=True)
class RenderConfig:
    """Street-view panoramas rendered from the map, with seeded difficulties."""

    width: int = 1024
    height: int = 512
    camera_height_m: float = 2.5  # street-view cameras sit ~2.5 m above the road
    max_distance_m: float = 90.0  # segments farther than this are not cast against
    layers: int = 3  # nearest hits painted per column (a tall building behind a car, ...)
    seed: int = 0
    jpeg_quality: int = 90
    # building heights: tags first (height, else levels * level_height_m + 1), else
    # lognormal(median_levels) levels, seeded by building id
    level_height_m: float = 3.2
    median_levels: float = 4.0
    levels_sigma: float = 0.35
    # appearance
    facade_variation: float = 0.5  # 0: all facades one colour .. 1: wide palette
    texture: float = 0.5  # window contrast / grain
    lighting_variation: float = 0.3  # sun direction, exposure, colour cast per panorama
    image_noise: float = 0.01  # std of per-pixel noise (fraction of 255)
    blur_px: float = 0.0
    # occluders along the roads (per 100 m of road side)
    cars_per_100m: float = 6.0
    trees_per_100m: float = 2.0
    # camera pose noise (the image is taken there; the manifest reports the node's pose)
    position_noise_m: float = 0.5
    heading_noise_deg: float = 2.0
    # map errors: share of map buildings not drawn, extra (unmapped) buildings per map building
    missing_building_share: float = 0.02
    extra_building_share: float = 0.02
    raster_res_m: float = 0.25  # ground raster cell size (tiles of 256 cells)
    ground_range_m: float = 150.0  # ground farther than this shows as plain ground in the haze
    # the ground from the map: road width by lanes tag, markings (centre / lane lines, give-way
    # and stop lines, zebra crossings), open ground (parks, grass) from the OSM features
    lanes_from_tags: bool = True
    markings: bool = True
    open_ground: bool = True
    centre_line: str = "auto"  # "white", "yellow" or "auto" (yellow in the Americas)
    # appearance family (bsdpipe.vision.look.FAMILIES: "standard"; "heldout", kept out of
    # training) and per-capture randomisation (0: off)
    appearance: str = "standard"
    haze_m: float = 220.0  # distance at which the ground fades fully into the horizon haze
    haze_jitter: float = 0.0  # lognormal sigma of the haze distance
    sky_jitter: float = 0.0  # relative jitter of the sky and ground colours
    camera_height_jitter_m: float = 0.0  # uniform +- around camera_height_m
    pitch_jitter_deg: float = 0.0  # camera pitch, uniform +- (a panorama's sphere turned)
    roll_jitter_deg: float = 0.0  # camera roll, uniform +-
    fov_jitter: float = 0.0  # direct views: relative field-of-view jitter, uniform +-
    noise_jitter: float = 0.0  # extra noise std, uniform 0..this (fraction of 255)
    blur_jitter_px: float = 0.0  # extra blur, uniform 0..this
    jpeg_quality_min: int = 0  # 0: jpeg_quality; else a quality drawn in [min, jpeg_quality]
    window_variation: float = 0.0  # 0: one window pattern; 1: sizes, ribbons, glass fronts
    roof_variation: float = 0.0  # share of buildings with a pitched roof (gables on short walls)
    material_variation: float = 0.0  # share of facades with brick / panel / stone joints
    shadows: float = 0.0  # darkness of the buildings' cast shadows on the ground (0: none)
    vans_share: float = 0.0  # share of parked vehicles that are vans
    pedestrians_per_100m: float = 0.0  # on the pavements, per 100 m of road side
    map_trees: bool = True  # trees at the map's natural=tree nodes
    signals: bool = True  # signal poles at the map's traffic signals
    shop_fronts: bool = True  # glazed ground floors at the map's shops

    def __post_init__(self) -> None:
        _check(self.width >= 64 and self.width == 2 * self.height,
               f"render.width must be >= 64 and exactly 2 x height (equirectangular), "
               f"got {self.width} x {self.height}.")
        _check(0.5 <= self.camera_height_m <= 10,
               f"render.camera_height_m must be in [0.5, 10], got {self.camera_height_m}.")
        _check(self.max_distance_m > 10,
               f"render.max_distance_m must be > 10, got {self.max_distance_m}.")
        _check(1 <= self.layers <= 8, f"render.layers must be in 1..8, got {self.layers}.")
        _check(1 <= self.jpeg_quality <= 100,
               f"render.jpeg_quality must be in 1..100, got {self.jpeg_quality}.")
        for name in ("facade_variation", "texture", "lighting_variation",
                     "missing_building_share", "extra_building_share"):
            v = getattr(self, name)
            _check(0.0 <= v <= 1.0, f"render.{name} must be in [0, 1], got {v}.")
        for name in ("image_noise", "blur_px", "cars_per_100m", "trees_per_100m",
                     "position_noise_m", "heading_noise_deg", "levels_sigma"):
            v = getattr(self, name)
            _check(v >= 0, f"render.{name} must be >= 0, got {v}.")
        _check(self.median_levels >= 1, f"render.median_levels must be >= 1, got {self.median_levels}.")
        _check(0.1 <= self.raster_res_m <= 2,
               f"render.raster_res_m must be in [0.1, 2], got {self.raster_res_m}.")
        _check(20 <= self.ground_range_m <= 400,
               f"render.ground_range_m must be in [20, 400], got {self.ground_range_m}.")
        _check(self.appearance in APPEARANCES,
               f"render.appearance must be one of {APPEARANCES}, got {self.appearance!r}.")
        for name in ("haze_jitter", "sky_jitter", "camera_height_jitter_m", "pitch_jitter_deg",
                     "roll_jitter_deg", "fov_jitter", "noise_jitter", "blur_jitter_px",
                     "vans_share", "pedestrians_per_100m", "window_variation", "roof_variation",
                     "material_variation", "shadows"):
            v = getattr(self, name)
            _check(v >= 0, f"render.{name} must be >= 0, got {v}.")
        _check(self.haze_m >= 20, f"render.haze_m must be >= 20, got {self.haze_m}.")
        _check(self.fov_jitter < 0.5 and self.vans_share <= 1 and self.window_variation <= 1
               and self.roof_variation <= 1 and self.material_variation <= 1,
               "render.fov_jitter must be < 0.5, vans_share, window_variation, "
               "roof_variation and material_variation <= 1.")
        _check(self.jpeg_quality_min == 0 or 1 <= self.jpeg_quality_min <= self.jpeg_quality,
               f"render.jpeg_quality_min must be 0 or in 1..jpeg_quality, got "
               f"{self.jpeg_quality_min}.")
        _check(self.centre_line in ("auto", "white", "yellow"),
               f"render.centre_line must be 'auto', 'white' or 'yellow', got {self.centre_line!r}.")


# Difficulty presets. "default": a clean-ish street with moderate variation; "hard": stronger
# appearance changes, more occluders, more pose noise and more map errors. Fixed by eye from
# what real street views show, not tuned to any classifier accuracy.
_RANDOMISED: dict[str, Any] = {
    "facade_variation": 1.0, "texture": 0.7, "lighting_variation": 0.7, "image_noise": 0.01,
    "noise_jitter": 0.03, "blur_px": 0.0, "blur_jitter_px": 1.2, "haze_m": 220.0,
    "haze_jitter": 0.5, "sky_jitter": 0.15, "camera_height_jitter_m": 0.6,
    "pitch_jitter_deg": 3.0, "roll_jitter_deg": 2.0, "fov_jitter": 0.05, "jpeg_quality": 92,
    "jpeg_quality_min": 55, "window_variation": 1.0, "roof_variation": 0.5,
    "material_variation": 0.7, "shadows": 0.45, "vans_share": 0.2,
    "pedestrians_per_100m": 4.0, "cars_per_100m": 8.0, "trees_per_100m": 3.0,
    "position_noise_m": 1.0, "heading_noise_deg": 4.0, "missing_building_share": 0.04,
    "extra_building_share": 0.04,
}
RENDER_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "hard": {
        "facade_variation": 1.0, "texture": 0.9, "lighting_variation": 0.8,
        "image_noise": 0.04, "blur_px": 0.8,
        "cars_per_100m": 14.0, "trees_per_100m": 8.0,
        "position_noise_m": 2.0, "heading_noise_deg": 8.0,
        "missing_building_share": 0.08, "extra_building_share": 0.08,
        "jpeg_quality": 75,
    },
    # domain randomisation for training: per-capture light, sky, haze, camera height, pitch,
    # roll and field of view (direct views), blur, noise and JPEG quality; varied facades and
    # window patterns, vans and pedestrians among the occluders; the standard family
    "train": {**_RANDOMISED, "appearance": "standard"},
    # the same randomisation in the held-out family (palettes, light, ground): never train
    # on it; it tests transfer to an unseen look
    "heldout": {**_RANDOMISED, "appearance": "heldout"},
}


def render_preset(name: str, **overrides: Any) -> RenderConfig:
    if name not in RENDER_PRESETS:
        raise ConfigError(f"unknown render preset {name!r}; choose from {sorted(RENDER_PRESETS)}.")
    return from_dict(RenderConfig, {**RENDER_PRESETS[name], **overrides}, "render")


ARCHS = ("small", "alexnet", "effnet-lite0")
EPOCH_RULES = ("last", "best-val")


@dataclass(frozen=True)
class TrainConfig:
    """CNN training for DETECT_JUNC (front/back crops) and DETECT_BGAP (left/right crops)."""

    # "small" (fast), "alexnet" (AlexNet-style, as in the paper), or "effnet-lite0" (the
    # pretrained backbone with multi-task heads: bsdpipe.vision.multitask)
    arch: str = "small"
    input_size: int = 0  # 0: the arch's default (small 48, alexnet 67, effnet-lite0 128)
    width: float = 1.0  # channel multiplier
    epochs: int = 5
    batch_size: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    max_per_class: int = 1500  # balanced: at most this many positives (and as many negatives)
    val_fraction: float = 0.1
    augment: bool = True  # small / alexnet: horizontal flips + brightness jitter
    seed: int = 0
    # torch.set_num_threads. 1 by default: on this shared 2-core machine a 2-thread step was
    # 7x slower than a 1-thread one under load (threads wait for each other at every op)
    threads: int = 1
    # effnet-lite0 only: the backbone's last blocks trained with the heads (0: frozen
    # backbone, heads only; at most 16), the map layers the heads learn beside the BSD
    # bits, and the width of the crop embedding
    finetune_blocks: int = 2
    layers: tuple[str, ...] = ()
    hidden: int = 256
    # effnet-lite0 only: dropout on the crop embedding
    dropout: float = 0.3
    # effnet-lite0 only: band edges (m) of the auxiliary junction-distance head trained
    # beside the F / B bits (the nearest junction by the F / B rule within each edge,
    # around the label's 30 m line); () trains none
    junction_bands: tuple[float, ...] = (10.0, 15.0, 20.0, 25.0, 35.0, 40.0, 45.0, 60.0)
    # effnet-lite0 only: an auxiliary head trained beside the L / R bits on the gap label's
    # own rays: per side crop and ray "a wall within 30 m", and per pair of neighbouring
    # rays "two buildings that do not touch" (what the label's rule reads)
    gap_rays: bool = True
    # effnet-lite0 only: rows x columns of the grid each crop's feature map is pooled to,
    # beside its mean
    pool_grid: tuple[int, int] = (2, 2)
    # effnet-lite0 only: each training crop mirrored left to right with probability 1/2
    # (from the trunk's cached activations of the mirrored crops)
    flip_train: bool = False
    # effnet-lite0 only: classify each crop and its mirror image and average their logits
    # (twice the classification cost; kept in the model file and used by every classify)
    flip_test: bool = False
    # effnet-lite0 only: "last" keeps the weights after the last epoch; "best-val" those of
    # the epoch with the highest validation-city junction + gap balanced accuracy
    epoch_rule: str = "last"
    # effnet-lite0 only: the junction and gap logits of a crop read the capture's other
    # crops too (its own embedding, the opposite crop's, the mean of the two across)
    context: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "layers", tuple(self.layers))
        object.__setattr__(self, "junction_bands", tuple(float(b) for b in self.junction_bands))
        object.__setattr__(self, "pool_grid", tuple(int(k) for k in self.pool_grid))
        _check(0 <= self.finetune_blocks <= 16,
               f"train.finetune_blocks must be in 0..16, got {self.finetune_blocks}.")
        _check(8 <= self.hidden <= 4096, f"train.hidden must be in 8..4096, got {self.hidden}.")
        _check(0 <= self.dropout < 1, f"train.dropout must be in [0, 1), got {self.dropout}.")
        _check(self.arch in ARCHS, f"train.arch must be one of {ARCHS}, got {self.arch!r}.")
        _check(self.input_size == 0 or 32 <= self.input_size <= 512,
               f"train.input_size must be 0 (arch default) or in 32..512, got {self.input_size}.")
        _check(0.1 <= self.width <= 4, f"train.width must be in [0.1, 4], got {self.width}.")
        _check(self.epochs >= 1, f"train.epochs must be >= 1, got {self.epochs}.")
        _check(self.batch_size >= 2, f"train.batch_size must be >= 2, got {self.batch_size}.")
        _check(self.lr > 0, f"train.lr must be > 0, got {self.lr}.")
        _check(self.max_per_class >= 1, f"train.max_per_class must be >= 1, got {self.max_per_class}.")
        _check(0 <= self.val_fraction < 0.5,
               f"train.val_fraction must be in [0, 0.5), got {self.val_fraction}.")
        _check(1 <= self.threads <= 64, f"train.threads must be in 1..64, got {self.threads}.")
        _check(self.epoch_rule in EPOCH_RULES,
               f"train.epoch_rule must be one of {EPOCH_RULES}, got {self.epoch_rule!r}.")

    @property
    def size(self) -> int:
        if self.input_size:
            return self.input_size
        return {"small": 48, "alexnet": 67}.get(self.arch, 128)


@dataclass(frozen=True)
class VisionConfig:
    """The vision side as one config section: crops, snapping, rendering, training."""

    crop: CropConfig = dataclasses.field(default_factory=CropConfig)
    snap: SnapConfig = dataclasses.field(default_factory=SnapConfig)
    render: RenderConfig = dataclasses.field(default_factory=RenderConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
