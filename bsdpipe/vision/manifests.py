"""Readers for the capture conventions users have -> one ordered sequence of captures.

A *capture* is one image (an equirectangular panorama, or a perspective image with a known
horizontal field of view) with an optional compass bearing of its centre column (``yaw``),
optional pitch / roll, an optional odometry distance since the previous capture, and
optionally a position. Positions are kept only to report the error of an estimate; nothing
here hands them to a localiser.

Conventions (the first whose key columns are present wins; ``convention=`` forces one):

=============  ===================================================================================
convention     columns (aliases) -> meaning
=============  ===================================================================================
bsdpipe        pano_id, file, yaw_deg [, heading_deg (travel heading), lat, lon]: the ingest /
               render format; ``heading_deg`` is the travel direction when given
streetlearn    pano_id, lat, lng|lon, yaw [, pitch, roll] (also pano_yaw_degree, pano_pitch_degree,
               pano_roll_degree): yaw = compass bearing of the panorama's centre column
gsv            panoid, lat, lng, heading: Google Street View; heading = image yaw (the
               centre column's compass bearing), NOT a travel heading
mapillary      id, compass_angle, computed_geometry (GeoJSON point) | lat, lon, camera_type:
               camera_type spherical / equirectangular -> panorama, else perspective
exif           a folder of JPEGs without a manifest: GPano XMP (ProjectionType, PoseHeadingDegrees,
               PosePitchDegrees, PoseRollDegrees) else EXIF GPSImgDirection; EXIF GPS position
               (error report only), DateTimeOriginal (order), FocalLengthIn35mmFilm (perspective
               field of view)
=============  ===================================================================================

Common optional columns: ``file`` (path, filename; else ``<id>.jpg|.jpeg|.png`` in the
folder), ``seq`` (order, sequence_index, frame: the order), ``captured_at`` (timestamp,
time: the order when there is no ``seq``; else file name), ``distance_m`` (odometry_m: metres
travelled since the previous capture), ``hfov_deg`` (fov: perspective field of view),
``projection`` (panorama | perspective). Unknown columns are ignored with a note.

Bad rows never abort the sequence: a missing file, an unreadable or non-image file, a bad
number, a duplicate id, or a missing heading while other captures have one become *rejects*
with their reason; the run goes on with the rest. When no capture has a heading the sequence
is used without headings (the centre column is taken as the travel direction and the
localiser gets no turns).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from bsdpipe.core.errors import InputError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
MANIFEST_NAMES = ("manifest.csv", "manifest.parquet", "metadata.csv")

#: convention -> (columns that identify it, alias -> canonical column)
CONVENTIONS: dict[str, tuple[tuple[str, ...], dict[str, str]]] = {
    "bsdpipe": (("pano_id", "yaw_deg"), {
        "pano_id": "id", "file": "file", "lat": "lat", "lon": "lon", "yaw_deg": "yaw",
        "heading_deg": "travel", "pitch_deg": "pitch", "roll_deg": "roll"}),
    "streetlearn": (("pano_id", "yaw"), {
        "pano_id": "id", "lat": "lat", "lng": "lon", "lon": "lon", "yaw": "yaw",
        "pitch": "pitch", "roll": "roll"}),
    "streetlearn-raw": (("pano_id", "pano_yaw_degree"), {
        "pano_id": "id", "lat": "lat", "lng": "lon", "pano_yaw_degree": "yaw",
        "pano_pitch_degree": "pitch", "pano_roll_degree": "roll"}),
    "gsv": (("panoid", "heading"), {
        "panoid": "id", "lat": "lat", "lng": "lon", "lon": "lon", "heading": "yaw",
        "pitch": "pitch", "roll": "roll"}),
    "mapillary": (("id", "compass_angle"), {
        "id": "id", "compass_angle": "yaw", "computed_compass_angle": "yaw2",
        "computed_geometry": "geometry", "geometry": "geometry", "lat": "lat", "lon": "lon",
        "lng": "lon", "camera_type": "camera_type", "captured_at": "time"}),
}
COMMON = {"file": "file", "path": "file", "filename": "file", "seq": "seq", "order": "seq",
          "sequence_index": "seq", "frame": "seq", "captured_at": "time", "timestamp": "time",
          "time": "time", "distance_m": "distance", "odometry_m": "distance",
          "hfov_deg": "hfov", "fov": "hfov", "projection": "projection"}
PANORAMA_CAMERAS = {"spherical", "equirectangular", "panorama"}


@dataclass
class Capture:
    """One image of the sequence (``yaw_deg``: compass bearing of the image centre, deg
    clockwise from true north; ``travel_deg``: direction of travel, default ``yaw_deg``)."""

    capture_id: str
    file: Path
    projection: str = "panorama"  # "panorama" | "perspective"
    yaw_deg: float | None = None
    travel_deg: float | None = None
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    hfov_deg: float | None = None
    distance_m: float | None = None
    time: str | None = None
    lat: float | None = None  # error report only
    lon: float | None = None

    @property
    def heading_deg(self) -> float | None:
        return self.travel_deg if self.travel_deg is not None else self.yaw_deg

    def to_dict(self) -> dict[str, Any]:
        return {"capture_id": self.capture_id, "file": str(self.file),
                "projection": self.projection, "yaw_deg": self.yaw_deg,
                "heading_deg": self.heading_deg, "pitch_deg": self.pitch_deg,
                "roll_deg": self.roll_deg, "hfov_deg": self.hfov_deg,
                "distance_m": self.distance_m, "time": self.time}


@dataclass
class CaptureSequence:
    convention: str
    source: str
    captures: list[Capture]
    rejects: list[dict[str, str]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    rows: int = 0

    @property
    def has_headings(self) -> bool:
        return bool(self.captures) and all(c.heading_deg is not None for c in self.captures)


# ---------------------------------------------------------------------------------------
# small parsers
# ---------------------------------------------------------------------------------------

def _num(x: Any) -> float | None:
    """A finite float, or None for empty; ValueError for text that is not a number."""
    if x is None:
        return None
    if isinstance(x, (int, float)):
        v = float(x)
    else:
        s = str(x).strip()
        if s == "" or s.lower() in ("nan", "null", "none", "na"):
            return None
        v = float(s)
    if not math.isfinite(v):
        return None
    return v


def _geojson_point(x: Any) -> tuple[float | None, float | None]:
    """(lon, lat) from a GeoJSON point (dict or JSON text)."""
    if x is None or x == "":
        return None, None
    g = json.loads(x) if isinstance(x, str) else x
    c = g.get("coordinates") if isinstance(g, dict) else None
    if not c or len(c) < 2:
        raise ValueError("computed_geometry is not a GeoJSON point")
    return float(c[0]), float(c[1])


def hfov_from_35mm(f35: float) -> float:
    """Horizontal field of view (deg) of a 35 mm-equivalent focal length (36 mm wide frame)."""
    return math.degrees(2 * math.atan(36.0 / (2.0 * f35)))


def _natural_key(s: str) -> list[Any]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


def check_image_file(path: Path) -> str | None:
    """None if ``path`` is a readable JPEG/PNG with a complete header, else the reason."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
    except FileNotFoundError:
        return "file not found"
    except IsADirectoryError:
        return "file is a folder"
    except OSError as e:
        return f"file unreadable ({e.strerror or e})"
    if not head:
        return "empty file"
    if not (head[:3] == b"\xff\xd8\xff" or head[:8] == b"\x89PNG\r\n\x1a\n"):
        return "not a JPEG or PNG file (bad signature)"
    return None


# ---------------------------------------------------------------------------------------
# EXIF / XMP
# ---------------------------------------------------------------------------------------

_XMP_START, _XMP_END = b"<x:xmpmeta", b"</x:xmpmeta>"


def read_xmp_gpano(buf: bytes) -> dict[str, str]:
    """GPano properties (attribute or element form) from a JPEG's XMP packet."""
    i = buf.find(_XMP_START)
    if i < 0:
        return {}
    j = buf.find(_XMP_END, i)
    pkt = buf[i:j if j > 0 else len(buf)].decode("utf-8", "replace")
    out = {}
    for m in re.finditer(r'GPano:(\w+)\s*=\s*"([^"]*)"', pkt):
        out[m.group(1)] = m.group(2)
    for m in re.finditer(r"<GPano:(\w+)>([^<]*)</GPano:\1>", pkt):
        out[m.group(1)] = m.group(2)
    return out


def _rational(v: Any) -> float | None:
    if v is None:
        return None
    if isinstance(v, tuple) and len(v) == 2 and not isinstance(v[0], tuple):
        return v[0] / v[1] if v[1] else None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def _dms(v: Any, ref: Any) -> float | None:
    try:
        d = [(_rational(x) or 0.0) for x in v]
    except TypeError:
        return None
    val = d[0] + d[1] / 60 + d[2] / 3600
    r = ref.decode() if isinstance(ref, bytes) else str(ref or "")
    return -val if r.upper() in ("S", "W") else val


def read_exif(path: Path) -> dict[str, Any]:
    """Heading / pose / position / time / field of view of one JPEG from EXIF + GPano XMP.

    Keys (absent when the file lacks them): yaw, pitch, roll, projection, lat, lon, time,
    hfov, heading_ref ('T' true or 'M' magnetic north)."""
    from PIL import Image

    buf = path.read_bytes()
    out: dict[str, Any] = {}
    gp = read_xmp_gpano(buf)
    if gp:
        if gp.get("ProjectionType", "").lower() == "equirectangular":
            out["projection"] = "panorama"
        for k, key in (("PoseHeadingDegrees", "yaw"), ("PosePitchDegrees", "pitch"),
                       ("PoseRollDegrees", "roll")):
            if k in gp:
                v = _num(gp[k])
                if v is not None:
                    out[key] = v
    import io

    with Image.open(io.BytesIO(buf)) as im:
        ex = im.getexif()
        w, h = im.size
    gps = ex.get_ifd(0x8825) if ex else {}
    sub = ex.get_ifd(0x8769) if ex else {}
    if "yaw" not in out and 17 in gps:  # GPSImgDirection
        v = _rational(gps[17])
        if v is not None and math.isfinite(v):
            out["yaw"] = v
            ref = gps.get(16)
            out["heading_ref"] = (ref.decode() if isinstance(ref, bytes) else str(ref or "T"))
    if 2 in gps and 4 in gps:
        out["lat"] = _dms(gps[2], gps.get(1))
        out["lon"] = _dms(gps[4], gps.get(3))
    t = sub.get(36867) or ex.get(306)  # DateTimeOriginal, else DateTime
    if t:
        out["time"] = str(t)
    f35 = sub.get(41989)  # FocalLengthIn35mmFilm
    if f35:
        out["hfov"] = hfov_from_35mm(float(f35))
    if "projection" not in out:
        out["projection"] = "panorama" if abs(w / max(h, 1) - 2.0) < 0.02 else "perspective"
    return out


# ---------------------------------------------------------------------------------------
# the readers
# ---------------------------------------------------------------------------------------

def _read_table(path: Path) -> pl.DataFrame:
    try:
        if path.suffix.lower() == ".parquet":
            df = pl.read_parquet(path)
            return df.with_columns([pl.col(c).cast(pl.Utf8) for c in df.columns
                                    if df[c].dtype != pl.Utf8])
        if path.suffix.lower() in (".json", ".geojson"):
            data = json.loads(path.read_text())
            rows = data.get("data", data) if isinstance(data, dict) else data
            rows = [{k: (json.dumps(v) if isinstance(v, (dict, list)) else
                         (None if v is None else str(v))) for k, v in r.items()} for r in rows]
            return pl.DataFrame(rows)
        return pl.read_csv(path, infer_schema_length=0)
    except Exception as e:  # noqa: BLE001 - any parse failure is one input error
        raise InputError(f"capture manifest {path}: cannot be read ({type(e).__name__}: {e}); "
                         "pass a CSV, Parquet or JSON table.") from None


def detect_convention(columns: list[str]) -> str:
    cols = set(columns)
    for name, (key, _) in CONVENTIONS.items():
        if all(k in cols for k in key):
            return name
    raise InputError(
        f"capture manifest: columns {sorted(cols)} match no known convention; need one of "
        + "; ".join(f"{n}: {', '.join(k)}" for n, (k, _) in CONVENTIONS.items())
        + " (see `bsdpipe locate --help`).")


def _find_file(folder: Path, cid: str) -> Path:
    for suf in IMAGE_SUFFIXES:
        p = folder / f"{cid}{suf}"
        if p.exists():
            return p
    return folder / f"{cid}.jpg"


#: columns naming the sequence a row belongs to (a dataset of sequences in one manifest)
SEQUENCE_COLUMNS = ("sequence", "sequence_id", "sequence_key", "route", "route_id")


def outside_folder(folder: Path, fname: str) -> bool:
    """True if manifest path ``fname`` is absolute or climbs out of ``folder`` with ``..``;
    decided from the text alone, before anything is opened (links the user placed inside
    the folder are followed as usual)."""
    if Path(fname).is_absolute() or (len(fname) > 1 and fname[1] == ":"):
        return True
    norm = os.path.normpath(fname.replace("\\", "/"))
    return norm == ".." or norm.startswith("../")


def read_manifest_table(path: str | Path) -> pl.DataFrame:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"capture manifest {path} not found; pass a CSV / Parquet / JSON "
                         "table or a folder of images.")
    df = _read_table(path)
    return df.rename({c: c.strip() for c in df.columns if c != c.strip()})


def sequence_column(columns: list[str]) -> str | None:
    return next((c for c in SEQUENCE_COLUMNS if c in columns), None)


def read_manifest_sequences(path: str | Path, folder: str | Path | None = None,
                            convention: str | None = None,
                            default_hfov_deg: float | None = None,
                            allow_outside: bool = False) -> dict[str, CaptureSequence]:
    """A manifest with a sequence column (``SEQUENCE_COLUMNS``) -> one ordered capture
    sequence per value, in order of first appearance."""
    path = Path(path)
    df = read_manifest_table(path)
    col = sequence_column(df.columns)
    if col is None:
        raise InputError(f"capture manifest {path}: no sequence column (one of "
                         f"{list(SEQUENCE_COLUMNS)}) to split it into sequences.")
    df = df.with_columns(pl.col(col).fill_null("").str.strip_chars())
    names = list(dict.fromkeys(df[col].to_list()))
    out = {}
    for name in names:
        if not name or not all(c.isalnum() or c in "-_." for c in name) or name in (".", ".."):
            raise InputError(f"capture manifest {path}: sequence name {name!r} in column "
                             f"{col!r}: use letters, digits, '-', '_' or '.' (it names an "
                             "output folder).")
        out[name] = read_manifest_sequence(path, folder, convention, default_hfov_deg,
                                           allow_outside=allow_outside,
                                           table=df.filter(pl.col(col) == name).drop(col),
                                           source=f"{path}#{name}")
    return out


def read_manifest_sequence(path: str | Path, folder: str | Path | None = None,
                           convention: str | None = None,
                           default_hfov_deg: float | None = None,
                           check_files: bool = True, allow_outside: bool = False,
                           table: pl.DataFrame | None = None,
                           source: str | None = None) -> CaptureSequence:
    """Read a manifest table of one of ``CONVENTIONS`` into an ordered capture sequence.
    Image paths must stay inside ``folder`` (default: the manifest's) unless
    ``allow_outside``; a path outside is a reject, decided before the file is opened."""
    path = Path(path)
    folder = Path(folder) if folder is not None else path.parent
    df = read_manifest_table(path) if table is None else table
    conv = convention or detect_convention(df.columns)
    if conv not in CONVENTIONS:
        raise InputError(f"convention {conv!r}: choose from {list(CONVENTIONS)} or exif.")
    aliases = {**COMMON, **CONVENTIONS[conv][1]}
    notes: list[str] = []
    unknown = [c for c in df.columns if c not in aliases]
    if unknown:
        notes.append(f"ignored column(s) {unknown} (not part of the {conv} convention)")
    lat_lon_given = any(aliases.get(c) in ("lat", "lon", "geometry") for c in df.columns)
    if lat_lon_given:
        notes.append("positions in the manifest are used only to report the error, never by "
                     "the localiser")
    seq = CaptureSequence(conv, source or str(path), [], rows=df.height, notes=notes)
    rows: list[tuple[Any, Capture]] = []
    seen: set[str] = set()
    for r_i, row in enumerate(df.iter_rows(named=True)):
        f: dict[str, Any] = {}
        for c, v in row.items():
            k = aliases.get(c)
            if k is not None and (k not in f or f[k] in (None, "")):
                f[k] = v
        cid = str(f.get("id") or "").strip()
        fname = str(f.get("file") or "").strip()

        def reject(why: str, cid=cid, fname=fname, r_i=r_i) -> None:
            seq.rejects.append({"capture_id": cid or f"row {r_i + 1}", "file": fname,
                                "reason": why})

        if not cid and not fname:
            reject("row has neither an id nor a file")
            continue
        cid = cid or Path(fname).stem
        if cid in seen:
            reject("duplicate id (first row kept)")
            continue
        seen.add(cid)
        if not allow_outside and outside_folder(folder, fname or cid):
            reject(f"path {fname or cid!r} leads outside the images folder {folder} (not opened; "
                   "pass --allow-outside-paths to allow it)")
            continue
        file = (folder / fname) if fname else _find_file(folder, cid)
        try:
            yaw = _num(f.get("yaw"))
            if yaw is None and f.get("yaw2") is not None:
                yaw = _num(f.get("yaw2"))
            travel = _num(f.get("travel"))
            pitch = _num(f.get("pitch")) or 0.0
            roll = _num(f.get("roll")) or 0.0
            hfov = _num(f.get("hfov"))
            dist = _num(f.get("distance"))
            lat, lon = _num(f.get("lat")), _num(f.get("lon"))
            if f.get("geometry") not in (None, ""):
                lon, lat = _geojson_point(f["geometry"])
            order = _num(f.get("seq"))
        except (ValueError, TypeError, json.JSONDecodeError) as e:
            reject(f"bad value ({e})")
            continue
        if dist is not None and dist < 0:
            reject(f"negative distance_m {dist}")
            continue
        proj = str(f.get("projection") or "").strip().lower()
        cam = str(f.get("camera_type") or "").strip().lower()
        if proj not in ("panorama", "perspective"):
            proj = "panorama" if (not cam or cam in PANORAMA_CAMERAS) else "perspective"
        if proj == "perspective":
            hfov = hfov or default_hfov_deg
            if hfov is None:
                reject("perspective image without a horizontal field of view (hfov_deg column "
                       "or --hfov)")
                continue
        if check_files:
            why = check_image_file(file)
            if why is not None:
                reject(why)
                continue
        cap = Capture(cid, file, proj, yaw, travel, pitch, roll, hfov if proj == "perspective"
                      else None, dist, None if f.get("time") is None else str(f["time"]),
                      lat, lon)
        key = (0, order) if order is not None else (
            (1, str(cap.time)) if cap.time else (2, _natural_key(file.name)))
        rows.append((key, cap))
    _finish(seq, rows)
    return seq


def read_exif_folder(folder: str | Path, default_hfov_deg: float | None = None
                     ) -> CaptureSequence:
    """A folder of JPEG/PNG images (no manifest): pose from GPano XMP / EXIF."""
    folder = Path(folder)
    files = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES),
                   key=lambda p: _natural_key(p.name))
    seq = CaptureSequence("exif", str(folder), [], rows=len(files))
    rows: list[tuple[Any, Capture]] = []
    for p in files:
        cid = p.stem
        why = check_image_file(p)
        if why is None:
            try:
                ex = read_exif(p)
            except Exception as e:  # noqa: BLE001 - any unreadable file is one reject
                why = f"unreadable image ({type(e).__name__})"
        if why is not None:
            seq.rejects.append({"capture_id": cid, "file": str(p), "reason": why})
            continue
        if ex.get("heading_ref", "T").upper().startswith("M"):
            seq.notes.append(f"{p.name}: GPSImgDirection is magnetic; used as true north")
        proj = ex["projection"]
        hfov = ex.get("hfov") or default_hfov_deg
        if proj == "perspective" and hfov is None:
            seq.rejects.append({"capture_id": cid, "file": str(p), "reason":
                                "perspective image without a field of view (no "
                                "FocalLengthIn35mmFilm; pass --hfov)"})
            continue
        cap = Capture(cid, p, proj, ex.get("yaw"), None, ex.get("pitch", 0.0),
                      ex.get("roll", 0.0), hfov if proj == "perspective" else None, None,
                      ex.get("time"), ex.get("lat"), ex.get("lon"))
        key = (1, cap.time) if cap.time else (2, _natural_key(p.name))
        rows.append((key, cap))
    _finish(seq, rows)
    return seq


def _finish(seq: CaptureSequence, rows: list[tuple[Any, Capture]]) -> None:
    """Order the captures; reject rows without a heading when others have one."""
    kinds = {k[0] for k, _ in rows}
    if len(kinds) > 1:  # mixed keys: fall back to the weakest common one (file name)
        rows = [((2, _natural_key(c.file.name)), c) for _, c in rows]
        seq.notes.append("order: not every row has the same order column; sorted by file name")
    rows.sort(key=lambda kc: kc[0])
    with_h = [c for _, c in rows if c.heading_deg is not None]
    caps = []
    carry = 0.0
    for _, c in rows:
        if with_h and c.heading_deg is None:
            seq.rejects.append({"capture_id": c.capture_id, "file": c.file.name,
                                "reason": "no heading (the other captures have one)"})
            carry += c.distance_m or 0.0
            continue
        if carry and c.distance_m is not None:
            c.distance_m += carry
        carry = 0.0
        caps.append(c)
    if not with_h and caps:
        seq.notes.append("no capture has a heading: the image centre is taken as the travel "
                         "direction and the localiser gets no turns")
    seq.captures = caps


def read_sequence(images: str | Path, convention: str | None = None,
                  default_hfov_deg: float | None = None, allow_outside: bool = False,
                  manifest: str | None = None) -> CaptureSequence:
    """``images``: a manifest file, or a folder (with a manifest file in it, else EXIF);
    ``manifest``: the manifest's file name in the folder (default: ``MANIFEST_NAMES``)."""
    p = Path(images)
    if p.is_file():
        return read_manifest_sequence(p, convention=convention,
                                      default_hfov_deg=default_hfov_deg,
                                      allow_outside=allow_outside)
    if not p.is_dir():
        raise InputError(f"`images` {p}: no such folder or manifest file.")
    if convention == "exif":
        return read_exif_folder(p, default_hfov_deg)
    if manifest is not None:
        if not (p / manifest).is_file():
            raise InputError(f"`images` {p}: no manifest {manifest!r} in it.")
        return read_manifest_sequence(p / manifest, p, convention, default_hfov_deg,
                                      allow_outside=allow_outside)
    for name in MANIFEST_NAMES:
        if (p / name).is_file():
            return read_manifest_sequence(p / name, p, convention, default_hfov_deg,
                                          allow_outside=allow_outside)
    return read_exif_folder(p, default_hfov_deg)


def _has_images(p: Path) -> bool:
    return any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir() if q.is_file())


def find_dataset(images: str | Path, manifest: str | None = None) -> list[tuple[str, Path]] | None:
    """``images`` as a dataset: a folder (without a manifest or images of its own) of sequence
    folders, each with a manifest (``manifest`` or ``MANIFEST_NAMES``) or images ->
    [(name, folder)] in natural name order; None when ``images`` is one sequence."""
    p = Path(images)
    if not p.is_dir():
        return None
    names = (manifest,) if manifest else MANIFEST_NAMES
    if any((p / n).is_file() for n in MANIFEST_NAMES) or _has_images(p):
        return None
    subs = [q for q in p.iterdir() if q.is_dir() and not q.name.startswith(".")]
    seqs = [q for q in subs if any((q / n).is_file() for n in names) or _has_images(q)]
    if not seqs:
        return None
    return [(q.name, q) for q in sorted(seqs, key=lambda q: _natural_key(q.name))]


def read_truth(path: str | Path) -> list[dict]:
    """A truth table (CSV: capture_id, lon, lat, optionally node_id); one clear error for
    anything else."""
    import polars as pl

    p = Path(path)
    if not p.is_file():
        raise InputError(f"`truth` {p}: file not found (a CSV of capture_id, lon, lat).")
    try:
        df = pl.read_csv(p, infer_schema_length=0)
    except Exception as e:  # noqa: BLE001 - any parse failure is one input error
        raise InputError(f"`truth` {p}: not a CSV table ({type(e).__name__}); pass a CSV of "
                         "capture_id, lon, lat.") from None
    need = {"capture_id", "lon", "lat"}
    if not need <= set(df.columns):
        raise InputError(f"`truth` {p}: need columns {sorted(need)}, found {df.columns[:8]} "
                         "(a CSV of capture_id, lon, lat).")
    # a rendered sequence's truth also names its graph node (what a graded fit reads)
    rows = df.select(sorted(need) + [c for c in ("node_id",) if c in df.columns]).to_dicts()
    for i, r in enumerate(rows):
        try:
            lon, lat = float(r["lon"]), float(r["lat"])
        except (TypeError, ValueError):
            raise InputError(f"`truth` {p}: row {i + 1}: lon / lat {r['lon']!r}, {r['lat']!r} "
                             "are not numbers.") from None
        if not (-180 <= lon <= 180 and -90 <= lat <= 90):
            raise InputError(f"`truth` {p}: row {i + 1}: ({lon}, {lat}) is not a lon / lat "
                             "position.")
    return rows
