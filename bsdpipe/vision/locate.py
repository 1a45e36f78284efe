"""Where am I? An ordered sequence of street-level images -> a position on the city's map.

No position is used: each capture's views are classified by a trained model (DETECT_JUNC on
F / B, DETECT_BGAP on L / R), the heading changes between consecutive captures come from
their compass headings (when they have them), and a forward filter over the city's graph
(``bsdpipe.localise.beyond``) is run capture by capture. Positions that came with the
captures (manifest columns, EXIF GPS, a truth table) are used only to report the error.

Views. A panorama gives all four views, cut relative to the travel direction (the image
yaw unless the manifest gives a travel heading), corrected for the camera's pitch and roll.
A perspective image with horizontal field of view ``hfov`` gives a view only when it covers
at least ``min_coverage`` of that view's centre row (a forward 90 deg phone image: the F view
only); the bits of unseen views are unknown to the observation model (p = 0.5, a factor that
is the same for every node).

Per step: best location (lon / lat), confidence (posterior mass within
``localise_radius_m`` of it), localised (confidence >= ``hmm_threshold``, the extended
methods' rule), candidates left (locations whose posterior is at least ``candidate_ratio``
of the best one's).
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.vision_config import VIEW_OFFSETS_DEG, VIEWS
from bsdpipe.vision.manifests import Capture, CaptureSequence

log = logging.getLogger(__name__)

CREDIT = "map data (c) OpenStreetMap contributors, ODbL 1.0"
FILTER_METHODS = ("hmm", "hmm+heading", "hmm+odometry")
DEFAULT_METHOD = "hmm+heading"
EARTH_R = 6371008.8


@dataclass(frozen=True)
class LocateConfig:
    crop_size: int = 227  # crops are cut as ingest cuts them, then resized to the model input
    min_coverage: float = 0.9  # share of a view's centre row a perspective image must cover
    candidate_ratio: float = 0.01  # a location is a candidate while its posterior >= this x best
    threads: int = 1


# ---------------------------------------------------------------------------------------
# views of one capture
# ---------------------------------------------------------------------------------------

def _rot(pitch_deg: float, roll_deg: float) -> np.ndarray:
    """World-level -> camera rotation for a camera pitched up by ``pitch`` and rolled
    clockwise by ``roll`` (x right, y up, z forward)."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return rz @ rx


def panorama_view_maps(width: int, height: int, size: int, hfov_deg: float, offset_deg: float,
                       pitch_deg: float = 0.0, roll_deg: float = 0.0
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Remap maps of a level view ``offset_deg`` clockwise of the panorama centre, for a
    panorama taken with the given pitch / roll (both 0: ``panorama.crop_maps``)."""
    from bsdpipe.vision.panorama import crop_maps, pinhole_rays

    if pitch_deg == 0 and roll_deg == 0:
        return crop_maps(width, height, size, hfov_deg, offset_deg)
    az, el = pinhole_rays(size, hfov_deg)
    a, e = np.radians(az + offset_deg), np.radians(el)
    d = np.stack([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)], -1)
    c = d @ _rot(pitch_deg, roll_deg).T
    caz = np.degrees(np.arctan2(c[..., 0], c[..., 2]))
    cel = np.degrees(np.arcsin(np.clip(c[..., 1], -1, 1)))
    map_x = (np.mod(caz + 180.0, 360.0) / 360.0 * width - 0.5).astype(np.float32)
    map_x = np.where(map_x < 0, map_x + width, map_x).astype(np.float32)
    map_y = ((90.0 - cel) / 180.0 * height - 0.5).astype(np.float32)
    return map_x, map_y


def perspective_view_maps(width: int, height: int, img_hfov_deg: float, size: int,
                          hfov_deg: float, offset_deg: float
                          ) -> tuple[np.ndarray, np.ndarray, float]:
    """Remap maps of a view ``offset_deg`` clockwise of a pinhole image's axis, and the share
    of the view's centre row the image covers."""
    fc = (size / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fi = (width / 2.0) / math.tan(math.radians(img_hfov_deg) / 2.0)
    c = np.arange(size, dtype=np.float64) + 0.5 - size / 2.0
    x, y = np.meshgrid(c, c)
    d = math.radians(offset_deg)
    rx = x * math.cos(d) + fc * math.sin(d)
    rz = -x * math.sin(d) + fc * math.cos(d)
    front = rz > 1e-6
    safe = np.where(front, rz, 1.0)
    u = np.where(front, fi * rx / safe + width / 2.0 - 0.5, -1e6)
    v = np.where(front, fi * y / safe + height / 2.0 - 0.5, -1e6)
    mid = size // 2
    inside = front[mid] & (u[mid] >= -0.5) & (u[mid] <= width - 0.5)
    return u.astype(np.float32), v.astype(np.float32), float(inside.mean())


def capture_views(img: np.ndarray, cap: Capture, cfg: LocateConfig,
                  crop_hfov_deg: float = 90.0) -> tuple[np.ndarray, np.ndarray]:
    """(4, S, S, 3) BGR crops in VIEWS order and (4,) bool: the view is seen."""
    h, w = img.shape[:2]
    s = cfg.crop_size
    head = cap.heading_deg if cap.heading_deg is not None else 0.0
    yaw = cap.yaw_deg if cap.yaw_deg is not None else head
    out = np.zeros((4, s, s, 3), np.uint8)
    seen = np.zeros(4, bool)
    for k, off in enumerate(VIEW_OFFSETS_DEG):
        rel = float(wrap_signed_deg(head + off - yaw))
        if cap.projection == "panorama":
            mx, my = panorama_view_maps(w, h, s, crop_hfov_deg, rel, cap.pitch_deg, cap.roll_deg)
            out[k] = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            seen[k] = True
        else:
            mx, my, cover = perspective_view_maps(w, h, float(cap.hfov_deg), s, crop_hfov_deg, rel)
            if cover >= cfg.min_coverage:
                out[k] = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
                seen[k] = True
    return out, seen


def decode_image(path: Path, cap: Capture) -> np.ndarray:
    buf = path.read_bytes()
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("image data could not be decoded (corrupt)")
    if cap.projection == "panorama":
        h, w = img.shape[:2]
        if abs(w / h - 2.0) > 0.02:
            raise ValueError(f"aspect ratio {w}x{h} is not 2:1 (not an equirectangular panorama; "
                             "give projection=perspective and hfov_deg)")
    return img


# ---------------------------------------------------------------------------------------
# model
# ---------------------------------------------------------------------------------------

class ViewClassifier:
    """The two nets of a trained model folder; ``probs`` -> (4,) P(bit) in FBLR view order."""

    def __init__(self, model_dir: str | Path, threads: int = 1):
        import torch

        from bsdpipe.vision.classify import load_model

        torch.set_num_threads(threads)
        self.dir = Path(model_dir)
        self.junc, mj = load_model(self.dir, "junc")
        self.bgap, mb = load_model(self.dir, "bgap")
        self.size = int(mj["input_size"])
        self.meta = {"junc": mj, "bgap": mb}

    def probs(self, crops_bgr: np.ndarray, seen: np.ndarray) -> np.ndarray:
        from bsdpipe.vision.classify import predict_proba

        x = np.stack([cv2.resize(c, (self.size, self.size), interpolation=cv2.INTER_AREA)[..., ::-1]
                      for c in crops_bgr])
        p = np.full(4, 0.5)
        if seen[:2].any():
            p[:2] = predict_proba(self.junc, x[:2])
        if seen[2:].any():
            p[2:] = predict_proba(self.bgap, x[2:])
        return np.where(seen, p, 0.5)


def find_model(version: Any, name: str | None) -> Path:
    """The folder of model ``name`` (or ``best``) of the city of ``version``; with no name,
    the only model there (:func:`bsdpipe.vision.models.find_model`)."""
    from bsdpipe.vision.models import find_model as find

    return find(version, name)[0]


# ---------------------------------------------------------------------------------------
# filter step by step
# ---------------------------------------------------------------------------------------

def _filter_step(ff: Any, alpha: np.ndarray, obs: Any) -> tuple[np.ndarray, float]:
    """``ForwardFilter.step``; a move whose heading change is unknown (a capture without a
    compass heading) uses every move of the model, unweighted by heading."""
    if obs.heading_change is None and obs.sign is None and obs.turn is None:
        ms, lw = ff._sets["all"], None
        sd = ff.cfg.distance_sigma_m
        if sd > 0 and obs.distance_m is not None:
            d = (float(obs.distance_m) - ms.length) / sd
            lw = ms.logw - 0.5 * d * d
        w = ms.w if lw is None else np.exp(lw)
        new = np.bincount(ms.to, weights=alpha[ms.frm] * w, minlength=ff.S)
        new *= ff._state_lik(obs)
        z = new.sum()
        return (new / z, float(np.log(z))) if z > 0 else (new, -np.inf)
    return ff.step(alpha, obs)


def _haversine(lon1: float, lat1: float, lon2: float, lat2: float) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    a = (math.sin((p2 - p1) / 2) ** 2
         + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2)
    return 2 * EARTH_R * math.asin(math.sqrt(min(1.0, a)))


class Locator:
    """A city's graph + filter + a model: ``run(sequence)`` -> per-step estimates."""

    def __init__(self, version: Any, model_dir: str | Path, method: str = DEFAULT_METHOD,
                 cfg: LocateConfig | None = None, ext_config: Any = None):
        from bsdpipe.localise.beyond.observation import ObservationModel
        from bsdpipe.localise.beyond.runner import ExtendedContext

        if method not in FILTER_METHODS:
            raise InputError(f"locate --method {method!r}: choose from {list(FILTER_METHODS)} "
                             "(forward filters, step by step).")
        self.cfg = cfg or LocateConfig()
        self.method = method
        self.version = version
        self.classifier = ViewClassifier(model_dir, self.cfg.threads)
        self.ctx = ExtendedContext.from_version(version, ObservationModel.symmetric(0.75),
                                                ext_config)
        motion = {"hmm": "signed", "hmm+heading": "heading", "hmm+odometry": "heading"}[method]
        self.ff = self.ctx.forward_filter(motion, odometry=method == "hmm+odometry")
        self.ga = self.ctx.ga

    def classify(self, seq: CaptureSequence) -> tuple[list[Capture], np.ndarray, list[dict],
                                                       list[float]]:
        """Per-capture probabilities (n, 4); unreadable images become rejects."""
        caps, probs, rejects, secs = [], [], [], []
        self.seen: list[str] = []
        for cap in seq.captures:
            t0 = time.perf_counter()
            try:
                img = decode_image(cap.file, cap)
            except (OSError, ValueError) as e:
                rejects.append({"capture_id": cap.capture_id, "file": str(cap.file),
                                "reason": f"unreadable image ({e})"})
                continue
            crops, seen = capture_views(img, cap, self.cfg)
            probs.append(self.classifier.probs(crops, seen))
            self.seen.append("".join(v for v, ok in zip(VIEWS, seen) if ok))
            caps.append(cap)
            secs.append(time.perf_counter() - t0)
        return caps, np.array(probs).reshape(-1, 4), rejects, secs

    def run(self, seq: CaptureSequence, truth: list[dict] | None = None) -> dict[str, Any]:
        from bsdpipe.localise.beyond.hmm import Observation
        from bsdpipe.localise.beyond.observation import soft_likelihood, turn_class

        t_all = time.perf_counter()
        caps, probs, rejects, cls_secs = self.classify(seq)
        if not caps:
            raise InputError(f"{seq.source}: no usable capture (all {seq.rows} rejected: "
                             + "; ".join(sorted({r['reason'] for r in seq.rejects + rejects}))
                             + ").")
        lik = soft_likelihood(probs)
        ga, ff = self.ga, self.ff
        tau = ga.turn_threshold_deg
        steps: list[dict[str, Any]] = []
        first = None
        alpha = None
        resets = 0
        t_loc = []
        for i, cap in enumerate(caps):
            t0 = time.perf_counter()
            hc = None
            if i and cap.heading_deg is not None and caps[i - 1].heading_deg is not None:
                hc = float(wrap_signed_deg(cap.heading_deg - caps[i - 1].heading_deg))
            sign = None if hc is None else int(turn_class(hc, tau, ga.turn_strict))
            obs = Observation(bsd=None, likelihood=lik[i], sign=sign,
                              turn=None if sign is None else sign != 0, heading_change=hc,
                              distance_m=cap.distance_m if i else None)
            if alpha is None:
                alpha = ff.initial(obs)
            else:
                new, lz = _filter_step(ff, alpha, obs)
                if not np.isfinite(lz):
                    resets += 1
                    new = ff.initial(obs)
                alpha = new
            node, loc, conf = ff.best(alpha)
            lp = ff.location_posterior(alpha)
            cands = int((lp >= self.cfg.candidate_ratio * lp.max()).sum())
            localised = bool(conf >= ff.cfg.localise_threshold)
            if localised and first is None:
                first = i + 1
            t_loc.append(time.perf_counter() - t0)
            rec = {"step": i + 1, "capture_id": cap.capture_id, "file": cap.file.name,
                   "node_id": node, "location_id": loc,
                   "lon": float(ga.loc_lon[loc]), "lat": float(ga.loc_lat[loc]),
                   "confidence": round(conf, 4), "localised": localised,
                   "localised_once": first is not None, "candidates": cands,
                   "heading_change_deg": None if hc is None else round(hc, 1),
                   "views_seen": self.seen[i],
                   "p": [round(float(x), 3) for x in probs[i]],
                   "bsd": format(int(sum((probs[i][k] >= 0.5) << b
                                         for k, b in enumerate((3, 2, 1, 0)))), "04b")}
            tr = _truth_for(cap, truth, i)
            if tr is not None:
                rec["truth_lon"], rec["truth_lat"] = tr
                rec["error_m"] = round(_haversine(rec["lon"], rec["lat"], tr[0], tr[1]), 1)
            steps.append(rec)
        final = steps[-1]
        per_capture = [a + b for a, b in zip(cls_secs, t_loc)]
        return {
            "city": self.version.city if hasattr(self.version, "city") else None,
            "version": getattr(self.version, "name", None) or str(self.version.path.name),
            "method": self.method, "model": self.classifier.dir.name,
            "convention": seq.convention, "source": seq.source,
            "captures": len(caps), "rows": seq.rows,
            "rejected": len(seq.rejects) + len(rejects), "rejects": seq.rejects + rejects,
            "notes": seq.notes, "headings": seq.has_headings,
            "localised_at": first, "final": {k: final.get(k) for k in (
                "lon", "lat", "confidence", "localised", "candidates", "error_m")},
            "steps": steps, "filter_resets": resets,
            "seconds": round(time.perf_counter() - t_all, 3),
            "seconds_per_capture": round(float(np.median(per_capture)), 4),
            "credit": CREDIT,
        }


def _truth_for(cap: Capture, truth: list[dict] | None, i: int) -> tuple[float, float] | None:
    if truth is not None:
        by_id = {str(t.get("capture_id")): t for t in truth}
        t = by_id.get(cap.capture_id)
        if t is not None:
            return float(t["lon"]), float(t["lat"])
        return None
    if cap.lat is not None and cap.lon is not None:
        return cap.lon, cap.lat
    return None


def read_truth(path: str | Path) -> list[dict]:
    import polars as pl

    p = Path(path)
    if not p.is_file():
        raise InputError(f"--truth {p}: file not found (a CSV of capture_id, lon, lat).")
    df = pl.read_csv(p)
    need = {"capture_id", "lon", "lat"}
    if not need <= set(df.columns):
        raise InputError(f"--truth {p}: need columns {sorted(need)}, found {df.columns}.")
    return df.with_columns(pl.col("capture_id").cast(pl.Utf8)).to_dicts()


# ---------------------------------------------------------------------------------------
# outputs
# ---------------------------------------------------------------------------------------

def track_geojson(result: dict[str, Any]) -> dict[str, Any]:
    feats = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": [
        [s["lon"], s["lat"]] for s in result["steps"]]},
        "properties": {"kind": "estimated track", "method": result["method"],
                       "model": result["model"], "credit": CREDIT}}]
    for s in result["steps"]:
        props = {k: s.get(k) for k in ("step", "capture_id", "confidence", "localised",
                                       "candidates", "error_m", "bsd")}
        feats.append({"type": "Feature", "geometry": {"type": "Point",
                                                      "coordinates": [s["lon"], s["lat"]]},
                      "properties": props})
    return {"type": "FeatureCollection", "features": feats,
            "properties": {"credit": CREDIT}}


def map_figure(result: dict[str, Any], ga: Any, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lon, lat = ga.loc_lon, ga.loc_lat
    src = np.repeat(np.arange(len(ga.node_location)), np.diff(ga.indptr))
    a, b = ga.node_location[src], ga.node_location[ga.dst]
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    segs = np.stack([np.c_[lon[a], lat[a]], np.c_[lon[b], lat[b]]], 1)
    from matplotlib.collections import LineCollection

    ax.add_collection(LineCollection(segs, colors="0.75", linewidths=0.8, zorder=1))
    st = result["steps"]
    ex = np.array([[s["lon"], s["lat"]] for s in st])
    if "truth_lon" in st[-1]:
        tr = np.array([[s.get("truth_lon", np.nan), s.get("truth_lat", np.nan)] for s in st])
        ax.plot(tr[:, 0], tr[:, 1], "-", color="tab:green", lw=2.5, label="true track", zorder=2)
    conf = np.array([s["confidence"] for s in st])
    sc = ax.scatter(ex[:, 0], ex[:, 1], c=conf, cmap="viridis", vmin=0, vmax=1, s=18, zorder=3,
                    label="estimate per step")
    f = result["final"]
    ax.scatter([f["lon"]], [f["lat"]], marker="*", s=320, c="tab:red", edgecolors="k", zorder=4,
               label=f"final estimate ({'localised' if f['localised'] else 'not localised'}, "
                     f"conf {f['confidence']:.2f})")
    ax.set_aspect(1 / math.cos(math.radians(float(np.nanmean(lat)))))
    ax.set_xlim(np.nanmin(lon), np.nanmax(lon))
    ax.set_ylim(np.nanmin(lat), np.nanmax(lat))
    ax.set_xlabel("longitude")
    ax.set_ylabel("latitude")
    err = f.get("error_m")
    ax.set_title(f"bsdpipe locate: {result.get('city') or ''} {result['captures']} captures, "
                 f"{result['method']}" + (f", final error {err:.0f} m" if err is not None else ""))
    fig.colorbar(sc, ax=ax, shrink=0.6, label="confidence")
    ax.legend(loc="lower left", fontsize=8)
    ax.text(0.99, 0.01, CREDIT, transform=ax.transAxes, ha="right", va="bottom", fontsize=8,
            bbox={"facecolor": "white", "alpha": 0.8, "edgecolor": "none"})
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_outputs(result: dict[str, Any], ga: Any, out: str | Path) -> dict[str, str]:
    """track.geojson, map.png, locate.json into ``out`` (written to a temp folder, renamed)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".tmp-{out.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        (tmp / "track.geojson").write_text(json.dumps(track_geojson(result)))
        map_figure(result, ga, tmp / "map.png")
        (tmp / "locate.json").write_text(json.dumps(result, indent=1, default=str))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        shutil.rmtree(out)
    os.rename(tmp, out)
    return {k: str(out / k) for k in ("track.geojson", "map.png", "locate.json")}


def locate(version: Any, images: str | Path, model_dir: str | Path,
           method: str = DEFAULT_METHOD, truth: str | Path | None = None,
           convention: str | None = None, hfov_deg: float | None = None,
           out: str | Path | None = None, cfg: LocateConfig | None = None) -> dict[str, Any]:
    """Read a capture sequence, localise it step by step, optionally write outputs."""
    from bsdpipe.vision.manifests import read_sequence

    seq = read_sequence(images, convention, hfov_deg)
    loc = Locator(version, model_dir, method, cfg)
    res = loc.run(seq, read_truth(truth) if truth else None)
    res["city"] = getattr(version, "city", None) or Path(version.path).parent.name
    if out is not None:
        res["outputs"] = write_outputs(res, loc.ga, out)
    return res
