"""Panorama ingest: equirectangular images + manifest -> snapped to graph nodes -> 4 crops.

Conventions (also used by the renderer):

- An equirectangular panorama of W x H (W = 2 H) covers azimuth 360 deg and elevation 180 deg.
  Pixel column u (centre at u + 0.5) looks at the true bearing
  ``yaw + (u + 0.5) / W * 360 - 180`` where ``yaw`` is the bearing of the image centre;
  row v looks at the elevation ``90 - (v + 0.5) / H * 180`` (deg, up positive).
- A crop is a pinhole view of S x S pixels with horizontal field of view ``hfov``:
  focal ``f = (S / 2) / tan(hfov / 2)``; crop pixel (i, j) (column, row) is the ray
  ``(x, y, z) = (i + 0.5 - S/2, j + 0.5 - S/2, f)`` (x right, y down, z forward), i.e.
  azimuth offset ``atan2(x, z)`` and elevation ``atan2(-y, hypot(x, z))``.
- Views: F, B, L, R at the node's travel heading + 0, 180, -90, +90 deg.

Manifest (CSV or Parquet): ``pano_id, file, lat, lon, yaw_deg`` and optionally
``heading_deg`` (the camera's travel heading; when absent, the image centre ``yaw_deg`` is
taken as the travel direction, as street-view captures are stored). Each panorama is snapped
to the graph node nearest to its position whose heading is within tolerance of the travel
heading; the crops are cut relative to that node's heading. A bad item (missing or corrupt or
truncated file, wrong aspect ratio, bad manifest values, no node within tolerance) goes to
``rejects.parquet`` with its reason; the rest go on.

A panorama set is a city artifact ``artifacts/panoramas/<set>/`` (``default`` for the unnamed
set; it survives rebuilds and records the version whose graph it was snapped to; sets of older
builds inside a version, ``panoramas[-<set>]/``, are still read): ``index.parquet``,
``crops.parquet`` (pano_id, node_id, view, image: encoded JPEG/PNG bytes), ``rejects.parquet``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
from collections import OrderedDict
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import shapely

from bsdpipe.core.errors import InputError, SchemaError, WarehouseError
from bsdpipe.core.progress import Progress
from bsdpipe.core.vision_config import VIEW_OFFSETS_DEG, VIEWS, CropConfig, SnapConfig
from bsdpipe.store import parquet_meta
from bsdpipe.store.artifacts import Artifacts, available, resolve, warn_stale

log = logging.getLogger(__name__)

EARTH_R = 6371008.8
STAGE = "panoramas"
REQUIRED = ("pano_id", "file", "lat", "lon", "yaw_deg")
ALIASES = {"yaw": "yaw_deg", "travel_heading_deg": "heading_deg", "heading": "heading_deg",
           "path": "file", "id": "pano_id"}

INDEX_SCHEMA = pa.schema([
    ("pano_id", pa.string()), ("path", pa.string()), ("lon", pa.float64()), ("lat", pa.float64()),
    ("yaw_deg", pa.float64()), ("heading_deg", pa.float64()), ("node_id", pa.int32()),
    ("location_id", pa.int32()), ("snap_m", pa.float64()), ("heading_diff_deg", pa.float64()),
    ("width", pa.int32()), ("height", pa.int32()),
])
CROPS_SCHEMA = pa.schema([
    ("pano_id", pa.string()), ("node_id", pa.int32()), ("view", pa.int8()), ("image", pa.binary()),
])
REJECTS_SCHEMA = pa.schema([
    ("pano_id", pa.string()), ("file", pa.string()), ("reason", pa.string()),
])


def stage_name(set_name: str | None = None) -> str:
    """``panoramas`` for the default set, ``panoramas-<set>`` for a named one."""
    if not set_name:
        return STAGE
    if not all(c.isalnum() or c in "-_" for c in set_name):
        raise InputError(f"panorama set name {set_name!r}: use letters, digits, '-' or '_'.")
    return f"{STAGE}-{set_name}"


# ---------------------------------------------------------------------------------------
# geometry: equirectangular <-> pinhole
# ---------------------------------------------------------------------------------------

def pinhole_rays(size: int, hfov_deg: float, vfov_deg: float = 0.0,
                 centre_el_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth offset, elevation) in degrees of every crop pixel, shape (size, size).

    ``vfov_deg`` 0: square pixels (vertical field of view = ``hfov_deg``). ``centre_el_deg``:
    the elevation of the centre row on the centre column, by shifting the image plane up or
    down (it stays vertical: a column keeps one azimuth, verticals stay vertical)."""
    fx = (size / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fy = (size / 2.0) / math.tan(math.radians(vfov_deg or hfov_deg) / 2.0)
    c = np.arange(size, dtype=np.float64) + 0.5 - size / 2.0
    x, y = np.meshgrid(c / fx, c / fy)  # x: column (right), y: row (down); z = 1 forward
    up = math.tan(math.radians(centre_el_deg)) - y
    return np.degrees(np.arctan2(x, 1.0)), np.degrees(np.arctan2(up, np.hypot(x, 1.0)))


_BASE_CACHE: dict[tuple[int, float, float, float], tuple[np.ndarray, np.ndarray]] = {}
_MAP_CACHE: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_MAP_CACHE_MAX = 256


def crop_maps(width: int, height: int, size: int, hfov_deg: float,
              offset_deg: float, vfov_deg: float = 0.0,
              centre_el_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV remap maps (map_x, map_y float32, (size, size)) for a view whose centre is
    ``offset_deg`` clockwise from the panorama's centre column. Cached per geometry
    (pano size, crop size, hfov, vfov, centre elevation, offset rounded to 0.001 deg)."""
    off = float(np.mod(offset_deg, 360.0))
    key = (int(width), int(height), int(size), float(hfov_deg), float(vfov_deg),
           float(centre_el_deg), round(off, 3))
    hit = _MAP_CACHE.get(key)
    if hit is not None:
        _MAP_CACHE.move_to_end(key)
        return hit
    bkey = (int(size), float(hfov_deg), float(vfov_deg), float(centre_el_deg))
    if bkey not in _BASE_CACHE:
        _BASE_CACHE[bkey] = pinhole_rays(size, hfov_deg, vfov_deg, centre_el_deg)
    az, el = _BASE_CACHE[bkey]
    rel = np.mod(az + off + 180.0, 360.0)  # azimuth from the panorama's left edge
    map_x = (rel / 360.0 * width - 0.5).astype(np.float32)
    map_x = np.where(map_x < 0, map_x + width, map_x).astype(np.float32)
    map_y = ((90.0 - el) / 180.0 * height - 0.5).astype(np.float32)
    _MAP_CACHE[key] = (map_x, map_y)
    if len(_MAP_CACHE) > _MAP_CACHE_MAX:
        _MAP_CACHE.popitem(last=False)
    return map_x, map_y


def extract_crops(pano: np.ndarray, yaw_deg: float, heading_deg: float,
                  cfg: CropConfig | None = None) -> np.ndarray:
    """Four views (F, B, L, R) of an equirectangular image as (4, S, S, C) uint8.

    ``yaw_deg``: true bearing of the panorama's centre column; ``heading_deg``: travel heading
    the views are relative to."""
    cfg = cfg or CropConfig()
    if pano.ndim not in (2, 3):
        raise InputError(f"extract_crops: expected an image array (H, W[, C]), got shape {pano.shape}.")
    h, w = pano.shape[:2]
    out = []
    for off in VIEW_OFFSETS_DEG:
        mx, my = crop_maps(w, h, cfg.size, cfg.hfov_deg, heading_deg + off - yaw_deg,
                           cfg.vfov_deg, cfg.centre_el_deg)
        out.append(cv2.remap(pano, mx, my, interpolation=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_WRAP))
    return np.stack(out)


# ---------------------------------------------------------------------------------------
# image decoding with checks
# ---------------------------------------------------------------------------------------

class BadImage(Exception):
    """An item-level problem: recorded as a reject, never raised to the caller."""


def sniff(buf: bytes) -> str:
    if buf[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if buf[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    raise BadImage("not a JPEG or PNG file (bad signature)")


def header_size(buf: bytes, kind: str) -> tuple[int, int]:
    """(width, height) from the file header, without decoding the pixels."""
    if kind == "png":
        if len(buf) < 24 or buf[12:16] != b"IHDR":
            raise BadImage("corrupt PNG header")
        return int.from_bytes(buf[16:20], "big"), int.from_bytes(buf[20:24], "big")
    from PIL import Image  # header parse only (lazy)

    try:
        with Image.open(io.BytesIO(buf)) as im:
            return im.size
    except Exception as e:  # noqa: BLE001 - any parse failure is a corrupt file
        raise BadImage(f"corrupt JPEG header ({type(e).__name__})") from None


def check_complete(buf: bytes, kind: str) -> None:
    if kind == "jpeg":
        if not buf.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise BadImage("truncated JPEG (no end-of-image marker)")
    elif b"IEND" not in buf[-16:]:
        raise BadImage("truncated PNG (no IEND chunk)")


#: most pixels a panorama may decode to (after JPEG reduced decoding): 8192 x 4096 fits; a
#: larger image is a reject, read from its header before any pixel is decoded
MAX_DECODE_PIXELS = 40_000_000

REDUCED_DECODE = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_panorama(buf: bytes, crop: CropConfig, snap: SnapConfig) -> tuple[np.ndarray, int, int]:
    """Decode a panorama (BGR uint8), checking signature, completeness and the 2:1 aspect.

    Returns (image, original width, original height); JPEGs are decoded at a reduced scale
    when that keeps at least the crops' pixel density."""
    if len(buf) == 0:
        raise BadImage("empty file")
    kind = sniff(buf)
    w, h = header_size(buf, kind)
    if w <= 0 or h <= 0:
        raise BadImage(f"bad image size {w} x {h}")
    if abs(w / h - 2.0) / 2.0 > snap.aspect_tolerance:
        raise BadImage(f"aspect ratio {w}x{h} is not 2:1 (not an equirectangular panorama)")
    check_complete(buf, kind)
    need = 360.0 / min(crop.hfov_deg, crop.vfov) * crop.size  # width giving crop pixel density
    r = 1
    if kind == "jpeg" and crop.reduced_decode:
        while r < 8 and w / (2 * r) >= need:
            r *= 2
    if (w // r) * (h // r) > MAX_DECODE_PIXELS:
        raise BadImage(f"{w} x {h} pixels is over the limit of {MAX_DECODE_PIXELS:,} decoded "
                       "pixels; downscale the panorama (e.g. to 8192 x 4096)")
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), REDUCED_DECODE[r])
    if img is None:
        raise BadImage(f"{kind.upper()} data could not be decoded (corrupt)")
    return img, w, h


def encode_image(img: np.ndarray, cfg: CropConfig) -> bytes:
    if cfg.encoding == "jpeg":
        ok, b = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
    else:
        ok, b = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # pragma: no cover - OpenCV failure on a valid array
        raise RuntimeError("OpenCV failed to encode a crop")
    return b.tobytes()


def decode_crops(blobs: Sequence[bytes], size: int | None = None) -> np.ndarray:
    """Encoded crops -> (N, S, S, 3) uint8 RGB, resized to ``size`` (INTER_AREA) if given."""
    out = None
    for i, b in enumerate(blobs):
        im = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
        if im is None:
            raise InputError(f"crop {i}: stored image bytes do not decode; re-run ingest-panoramas.")
        if size is not None and im.shape[0] != size:
            im = cv2.resize(im, (size, size), interpolation=cv2.INTER_AREA)
        if out is None:
            out = np.empty((len(blobs),) + im.shape, np.uint8)
        out[i] = im[..., ::-1]
    if out is None:
        s = size or 0
        return np.empty((0, s, s, 3), np.uint8)
    return out


# ---------------------------------------------------------------------------------------
# manifest
# ---------------------------------------------------------------------------------------

def read_manifest(path: str | Path) -> pl.DataFrame:
    """Manifest table (CSV or Parquet) with columns pano_id, file, lat, lon, yaw_deg
    [, heading_deg]; aliases yaw / heading / travel_heading_deg are accepted."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"panorama manifest {path} not found; pass `manifest` FILE or put "
                         "manifest.csv in the panorama folder.")
    try:
        if path.suffix.lower() == ".parquet":
            df = pl.read_parquet(path)
        else:
            df = pl.read_csv(path, infer_schema_length=0)  # all strings: parse below
    except Exception as e:  # noqa: BLE001
        raise InputError(f"panorama manifest {path}: cannot be read ({e}).") from None
    df = df.rename({c: ALIASES[c] for c in df.columns if c in ALIASES and ALIASES[c] not in df.columns})
    missing = [c for c in REQUIRED if c not in df.columns]
    if missing:
        raise SchemaError(f"panorama manifest {path}: missing column(s) {missing}; need "
                          f"{list(REQUIRED)} (+ optional heading_deg). Found {df.columns}.")
    if "heading_deg" not in df.columns:
        df = df.with_columns(pl.lit(None, pl.Float64).alias("heading_deg"))
    return df.select(
        pl.col("pano_id").cast(pl.Utf8), pl.col("file").cast(pl.Utf8),
        *[pl.col(c).cast(pl.Float64, strict=False) for c in ("lat", "lon", "yaw_deg", "heading_deg")],
    )


# ---------------------------------------------------------------------------------------
# snapping
# ---------------------------------------------------------------------------------------

def _enu(lon: np.ndarray, lat: np.ndarray, lon0: float, lat0: float) -> tuple[np.ndarray, np.ndarray]:
    """Local east/north metres around (lon0, lat0) (true north up; < 0.1% error over km)."""
    k = math.pi / 180.0 * EARTH_R
    return (np.asarray(lon) - lon0) * k * math.cos(math.radians(lat0)), (np.asarray(lat) - lat0) * k


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(np.mod(a - b, 360.0))
    return np.minimum(d, 360.0 - d)


@dataclass
class SnapResult:
    node_id: np.ndarray  # int32, -1 where none
    location_id: np.ndarray  # int32, -1 where none
    distance_m: np.ndarray  # float64, nan where none
    heading_diff_deg: np.ndarray  # float64
    node_heading_deg: np.ndarray  # float64 (true)
    reason: list[str | None]


def snap_to_nodes(lon: np.ndarray, lat: np.ndarray, travel_heading_deg: np.ndarray,
                  locations: pl.DataFrame, nodes: pl.DataFrame,
                  cfg: SnapConfig | None = None) -> SnapResult:
    """Snap positions to the nearest node within ``max_distance_m`` whose heading is within
    ``max_heading_diff_deg`` of the travel heading (ties: smaller heading difference, then
    smaller node id). Vectorised: one STRtree query for all positions."""
    cfg = cfg or SnapConfig()
    lon = np.asarray(lon, np.float64)
    lat = np.asarray(lat, np.float64)
    th = np.asarray(travel_heading_deg, np.float64)
    n = len(lon)
    for col in ("location_id", "lon", "lat"):
        if col not in locations.columns:
            raise SchemaError(f"graph locations: missing column {col!r}.")
    for col in ("node_id", "location_id", "heading_deg"):
        if col not in nodes.columns:
            raise SchemaError(f"graph nodes: missing column {col!r}.")
    loc_id = locations["location_id"].to_numpy().astype(np.int64)
    llon = locations["lon"].to_numpy().astype(np.float64)
    llat = locations["lat"].to_numpy().astype(np.float64)
    lon0, lat0 = float(np.mean(llon)), float(np.mean(llat))
    lx, ly = _enu(llon, llat, lon0, lat0)
    px, py = _enu(lon, lat, lon0, lat0)

    node_id = np.full(n, -1, np.int32)
    out_loc = np.full(n, -1, np.int32)
    dist = np.full(n, np.nan)
    hdiff = np.full(n, np.nan)
    nhead = np.full(n, np.nan)
    reason: list[str | None] = [None] * n
    if n == 0 or len(loc_id) == 0:
        return SnapResult(node_id, out_loc, dist, hdiff, nhead,
                          ["graph has no locations" for _ in range(n)])

    tree = shapely.STRtree(shapely.points(lx, ly))
    ok = np.isfinite(px) & np.isfinite(py)
    pidx = np.flatnonzero(ok)
    pairs = tree.query(shapely.points(px[pidx], py[pidx]), predicate="dwithin",
                       distance=cfg.max_distance_m)
    pi = pidx[pairs[0]]  # pano index
    li = pairs[1]  # row in locations
    d = np.hypot(px[pi] - lx[li], py[pi] - ly[li])

    # nodes grouped by location row
    n_loc = nodes["location_id"].to_numpy().astype(np.int64)
    row_of_loc = np.full(int(loc_id.max()) + 1, -1, np.int64)
    row_of_loc[loc_id] = np.arange(len(loc_id))
    n_row = row_of_loc[np.clip(n_loc, 0, len(row_of_loc) - 1)]
    order = np.argsort(n_row, kind="stable")
    n_row_sorted = n_row[order]
    start = np.searchsorted(n_row_sorted, np.arange(len(loc_id)), "left")
    count = np.searchsorted(n_row_sorted, np.arange(len(loc_id)), "right") - start
    c = count[li]
    rep = np.repeat(np.arange(len(li)), c)
    within = np.arange(len(rep)) - np.repeat(np.cumsum(c) - c, c)
    nrow = order[start[li][rep] + within]  # row in nodes
    cand_p = pi[rep]
    cand_d = d[rep]
    n_head = nodes["heading_deg"].to_numpy().astype(np.float64)
    n_id = nodes["node_id"].to_numpy().astype(np.int64)
    cand_h = _angle_diff(n_head[nrow], th[cand_p])
    good = cand_h <= cfg.max_heading_diff_deg
    near_any = np.zeros(n, bool)
    near_any[pi] = True
    cp, cd, ch, cr = cand_p[good], cand_d[good], cand_h[good], nrow[good]
    srt = np.lexsort((n_id[cr], ch, cd, cp))
    cp, cd, ch, cr = cp[srt], cd[srt], ch[srt], cr[srt]
    first = np.ones(len(cp), bool)
    first[1:] = cp[1:] != cp[:-1]
    sel_p, sel_r = cp[first], cr[first]
    node_id[sel_p] = n_id[sel_r]
    out_loc[sel_p] = n_loc[sel_r]
    dist[sel_p] = cd[first]
    hdiff[sel_p] = ch[first]
    nhead[sel_p] = n_head[sel_r]
    for i in np.flatnonzero(node_id < 0):
        if not ok[i]:
            reason[i] = "position is not a finite lon/lat"
        elif not near_any[i]:
            reason[i] = f"no graph node within {cfg.max_distance_m:g} m"
        else:
            reason[i] = (f"no graph node within {cfg.max_distance_m:g} m heading within "
                         f"{cfg.max_heading_diff_deg:g} deg of the travel heading")
    return SnapResult(node_id, out_loc, dist, hdiff, nhead, reason)


# ---------------------------------------------------------------------------------------
# ingest
# ---------------------------------------------------------------------------------------

def _load_graph(version: Any) -> Any:
    try:
        from bsdpipe.stages.graph import load_graph
    except ImportError as e:  # pragma: no cover - graph module missing
        raise WarehouseError(f"bsdpipe.stages.graph is not available ({e}); cannot snap panoramas.") from None
    version.require("graph")
    return load_graph(version.stage_path("graph"))


@contextlib.contextmanager
def cv_threads(n: int) -> Iterator[None]:
    """One OpenCV thread per worker while ingesting: OpenCV's own pool on top of our worker
    threads oversubscribes a small shared machine (measured 44 -> 64 panoramas/s, 1 worker)."""
    old = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(old)


def _process_one(path: Path, yaw: float, heading: float, crop: CropConfig,
                 snap: SnapConfig) -> tuple[list[bytes] | None, int, int, str | None]:
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        return None, 0, 0, "file not found"
    except OSError as e:
        return None, 0, 0, f"file unreadable ({e.strerror or e})"
    try:
        img, w, h = decode_panorama(buf, crop, snap)
    except BadImage as e:
        return None, 0, 0, str(e)
    crops = extract_crops(img, yaw, heading, crop)
    return [encode_image(c, crop) for c in crops], w, h, None


def ingest_panoramas(version: Any, folder: str | Path, manifest: str | Path | None = None,
                     crop: CropConfig | None = None, snap: SnapConfig | None = None,
                     set_name: str | None = None, graph: Any = None,
                     batch: int = 256) -> dict[str, Any]:
    """Ingest a folder of panoramas into stage ``panoramas[-<set>]`` of ``version``.

    ``graph`` (with ``locations`` and ``nodes``) defaults to the version's graph stage.
    Returns counts: manifest rows, ingested, rejected (by reason), crops, seconds."""
    crop = crop or CropConfig()
    snap = snap or SnapConfig()
    import time

    t0 = time.perf_counter()
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"panorama folder {folder} does not exist.")
    man = read_manifest(Path(manifest) if manifest else folder / "manifest.csv")
    if graph is None:
        graph = _load_graph(version)
    n = man.height
    rej_id: list[str] = []
    rej_file: list[str] = []
    rej_reason: list[str] = []

    def reject(i: int, reason: str) -> None:
        rej_id.append(str(ids[i]))
        rej_file.append(str(files[i]))
        rej_reason.append(reason)

    ids = man["pano_id"].to_list()
    files = man["file"].to_list()
    lat = man["lat"].to_numpy().astype(np.float64)
    lon = man["lon"].to_numpy().astype(np.float64)
    yaw = man["yaw_deg"].to_numpy().astype(np.float64)
    head = man["heading_deg"].fill_null(float("nan")).to_numpy().astype(np.float64)
    travel = np.where(np.isfinite(head), head, yaw)

    # manifest-level checks, vectorised; the first failing check names the reason
    no_id = man.select((pl.col("pano_id").is_null() | (pl.col("pano_id") == "")
                        | pl.col("file").is_null() | (pl.col("file") == "")).fill_null(True)
                       ).to_series().to_numpy()
    with np.errstate(invalid="ignore"):
        bad_pos = ~(np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180))
    bad_yaw = ~np.isfinite(yaw)
    dup = ~man.select(pl.col("pano_id").is_first_distinct()).to_series().to_numpy()
    checks = [(no_id, "manifest row lacks pano_id or file"), (bad_pos, None),
              (bad_yaw, "yaw_deg missing or not a number"), (dup, "duplicate pano_id (first row kept)")]
    valid = np.ones(n, bool)
    for mask, why in checks:
        for i in np.flatnonzero(mask & valid):  # only the failing rows
            reject(int(i), why or f"bad lat/lon ({man['lat'][int(i)]}, {man['lon'][int(i)]})")
        valid &= ~mask
    vi = np.flatnonzero(valid)
    sr = snap_to_nodes(lon[vi], lat[vi], travel[vi], graph.locations, graph.nodes, snap)
    for k, i in enumerate(vi):
        if sr.reason[k] is not None:
            reject(int(i), sr.reason[k])
    keep = sr.node_id >= 0
    work = vi[keep]
    w_node = sr.node_id[keep]
    w_loc = sr.location_id[keep]
    w_d = sr.distance_m[keep]
    w_hd = sr.heading_diff_deg[keep]
    w_head = sr.node_heading_deg[keep]

    idx_rows: dict[str, list] = {f.name: [] for f in INDEX_SCHEMA}
    stage = stage_name(set_name)
    info: dict[str, Any] = {}
    n_crops = 0
    prog = Progress(len(work), "ingest panoramas")
    area = Artifacts.of(version)
    made = {"folder": str(folder.resolve()),
            "manifest": str(Path(manifest).resolve()) if manifest else None}
    with cv_threads(1), area.write("panoramas", set_key(set_name), version, made, info) as tmp:
        images = {"source": "images", "name": str(folder)}
        m = version.manifest()
        writer = pq.ParquetWriter(tmp / "crops.parquet", parquet_meta.with_file_metadata(
            CROPS_SCHEMA, tmp, "panoramas/crops", source=images, manifest=m), compression="none")
        try:
            with ThreadPoolExecutor(max_workers=crop.workers) as ex:
                for b0 in range(0, len(work), batch):
                    sl = slice(b0, b0 + batch)
                    paths = [(folder / files[i]) for i in work[sl]]
                    res = list(ex.map(_process_one, paths, yaw[work[sl]], w_head[sl],
                                      [crop] * len(paths), [snap] * len(paths)))
                    c_id, c_node, c_view, c_img = [], [], [], []
                    for k, (blobs, w, h, why) in enumerate(res):
                        j = b0 + k
                        i = int(work[j])
                        if why is not None:
                            reject(i, why)
                            continue
                        for key, val in (("pano_id", ids[i]), ("path", str(paths[k].resolve())),
                                         ("lon", lon[i]), ("lat", lat[i]), ("yaw_deg", yaw[i]),
                                         ("heading_deg", w_head[j]), ("node_id", int(w_node[j])),
                                         ("location_id", int(w_loc[j])), ("snap_m", w_d[j]),
                                         ("heading_diff_deg", w_hd[j]), ("width", w),
                                         ("height", h)):
                            idx_rows[key].append(val)
                        for v, blob in enumerate(blobs):
                            c_id.append(ids[i])
                            c_node.append(int(w_node[j]))
                            c_view.append(v)
                            c_img.append(blob)
                    if c_id:
                        writer.write_table(pa.table(
                            [pa.array(c_id, pa.string()), pa.array(c_node, pa.int32()),
                             pa.array(c_view, pa.int8()), pa.array(c_img, pa.binary())],
                            schema=CROPS_SCHEMA))
                        n_crops += len(c_id)
                    prog.update(len(res))
        finally:
            writer.close()
            prog.close()
        parquet_meta.write_table(pa.table({k: pa.array(v, INDEX_SCHEMA.field(k).type)
                                           for k, v in idx_rows.items()}, schema=INDEX_SCHEMA),
                                 tmp / "index.parquet", "panoramas/index", source=images,
                                 manifest=m, compression="snappy")
        parquet_meta.write_table(pa.table([pa.array(rej_id, pa.string()),
                                           pa.array(rej_file, pa.string()),
                                           pa.array(rej_reason, pa.string())],
                                          schema=REJECTS_SCHEMA),
                                 tmp / "rejects.parquet", "panoramas/rejects", source=images,
                                 manifest=m, compression="snappy")
        reasons: dict[str, int] = {}
        for r in rej_reason:
            key = r.split(" (")[0]
            reasons[key] = reasons.get(key, 0) + 1
        info.update({
            "folder": str(folder.resolve()), "manifest_rows": n,
            "ingested": len(idx_rows["pano_id"]), "rejected": len(rej_id),
            "reject_reasons": reasons, "crops": n_crops, "views": list(VIEWS),
            "crop": {"size": crop.size, "hfov_deg": crop.hfov_deg, "vfov_deg": crop.vfov,
                     "centre_el_deg": crop.centre_el_deg, "encoding": crop.encoding},
            "snap": {"max_distance_m": snap.max_distance_m,
                     "max_heading_diff_deg": snap.max_heading_diff_deg},
            "seconds": round(time.perf_counter() - t0, 3),
        })
    info["stage"] = stage
    info["path"] = str(area.path("panoramas", set_key(set_name)))
    log.info("ingested %d of %d panoramas (%d rejected) into %s",
             info["ingested"], n, info["rejected"], stage)
    return dict(info)


# ---------------------------------------------------------------------------------------
# readers
# ---------------------------------------------------------------------------------------

def set_key(set_name: str | None) -> str:
    """The artifact name of a panorama set (``default`` for the unnamed one)."""
    stage_name(set_name)  # checks the name
    return set_name or "default"


def panorama_dir(version: Any, set_name: str | None = None) -> Path:
    """The folder of a city's panorama set (its artifact area first, then the version)."""
    p, _ = resolve(version, "panoramas", set_key(set_name))
    if p is None:
        have = available(version, "panoramas")
        raise WarehouseError(f"city {version.path.parent.name!r}: no panorama set "
                             f"{set_key(set_name)!r} (have {have or 'none'}); run "
                             "`bsdpipe ingest-panoramas` for this city first.")
    return p


def panorama_staleness(version: Any, set_name: str | None = None) -> dict[str, Any] | None:
    """A warning record (logged) when the set was snapped to another version's graph."""
    _, meta = resolve(version, "panoramas", set_key(set_name))
    return warn_stale(version, "panoramas", set_key(set_name), meta)


def read_index(version: Any, set_name: str | None = None) -> pl.DataFrame:
    return pl.read_parquet(panorama_dir(version, set_name) / "index.parquet")


def read_rejects(version: Any, set_name: str | None = None) -> pl.DataFrame:
    return pl.read_parquet(panorama_dir(version, set_name) / "rejects.parquet")


def read_crops(version: Any, set_name: str | None = None,
               views: Iterable[int] | None = None) -> pa.Table:
    """Crops table (pano_id, node_id, view, image bytes), optionally only some views."""
    p = panorama_dir(version, set_name) / "crops.parquet"
    import pyarrow.dataset as ds

    filt = None
    if views is not None:
        filt = ds.field("view").isin([int(v) for v in views])

    return ds.dataset(p, format="parquet").to_table(filter=filt)
