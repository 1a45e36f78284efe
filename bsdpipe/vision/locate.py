"""Where am I? An ordered sequence of street-level images -> a position on the city's map.

No position is used: each capture's views are classified by a trained model (DETECT_JUNC on
F / B, DETECT_BGAP on L / R), the heading changes between consecutive captures come from
their compass headings (when they have them), and a forward filter over the city's graph
(``bsdpipe.localise.beyond``) is run capture by capture. Positions that came with the
captures (manifest columns, EXIF GPS, a truth table) are used only to report the error.

Views. A panorama gives all four views, cut relative to the travel direction (the image
yaw unless the manifest gives a travel heading), corrected for the camera's pitch and roll.
A perspective image with horizontal field of view ``hfov`` gives a view when it covers
at least ``min_coverage`` of that view's centre row (a forward 90 deg image: the F view
only); an image narrower than the view (a 55-65 deg phone photo) gives it from the central
sector it does show (``narrow_views``); the bits of unseen views are unknown to the
observation model (p = 0.5, a factor that is the same for every node).

A capture without a compass heading (or the whole sequence) moves the filter along every
move of the graph, unweighted by heading (a twin of the fast filter without the heading
model, same states).

Per step: best location (lon / lat), ``heading_deg`` (travel direction of the best graph
node), confidence (posterior mass within ``localise_radius_m`` of it), localised
(confidence >= ``hmm_threshold``, the extended methods' rule, unless the captures do not
fit the map), ``state`` (``STATES``), ``radius_m`` (:class:`RadiusCalibration`; without
one, the radius holding 95 % of the posterior, at least 5 m), candidates left (locations
whose posterior is at least ``candidate_ratio`` of the best one's), the filter's log
evidence. Decoding checks each image from its header first (``decode_image``).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.core.vision_config import VIEW_OFFSETS_DEG, VIEWS
from bsdpipe.vision.locate_radius import (  # noqa: F401  (the locate API)
    EVIDENCE_QUANTILE,
    EVIDENCE_WINDOW,
    MAX_CANDIDATES_KEPT,
    RADIUS_FLOOR_M,
    RADIUS_LEVEL,
    RESET_WINDOW,
    STATES,
    RadiusCalibration,
    evidence_means,
    fit_radius,
    mass_radius,
    radius_coverage,
)
from bsdpipe.vision.manifests import (  # noqa: F401  (read_truth: the locate API)
    Capture,
    CaptureSequence,
    read_truth,
)

log = logging.getLogger(__name__)

CREDIT = "map data (c) OpenStreetMap contributors, ODbL 1.0"
FILTER_METHODS = ("hmm", "hmm+heading", "hmm+odometry")
DEFAULT_METHOD = "hmm+heading"
EARTH_R = 6371008.8


@dataclass(frozen=True)
class LocateConfig:
    crop_size: int = 227  # crops are cut as ingest cuts them, then resized to the model input
    #: the crops' vertical field of view (0: square, = 90) and centre elevation (deg): the
    #: geometry the model was trained on (core.vision_config.CROP_GEOMETRIES)
    crop_vfov_deg: float = 0.0
    crop_centre_el_deg: float = 0.0
    min_coverage: float = 0.9  # share of a view's centre row a perspective image must cover
    #: a perspective image narrower than a view (a 55-65 deg phone image covers 0.6-0.7 of
    #: the 90 deg front view's centre row) covering at least min_narrow_coverage of it
    #: still gives that view: "zoom" cuts it at the image's own field of view (the central
    #: sector the image shows, resized to the crop), "pad" cuts the 90 deg view with black
    #: outside the image, "off" leaves the view unseen
    narrow_views: str = "zoom"
    min_narrow_coverage: float = 0.4
    candidate_ratio: float = 0.01  # a location is a candidate while its posterior >= this x best
    threads: int = 1
    #: a multi-task model's forward pass: "fp32" or "bf16" (CPU autocast; vision.fused)
    precision: str = "fp32"
    #: the in-map model (bsdpipe.localise.beyond.inmap): P(in this map) per capture, a fix
    #: declared on confidence x P, "not in this map" below lost_below, a fresh track after a
    #: jump; 0 turns it off (the fast filter only)
    evidence_nats: float = 12.0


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
                       pitch_deg: float = 0.0, roll_deg: float = 0.0, vfov_deg: float = 0.0,
                       centre_el_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Remap maps of a level view ``offset_deg`` clockwise of the panorama centre, for a
    panorama taken with the given pitch / roll (both 0: ``panorama.crop_maps``)."""
    from bsdpipe.vision.panorama import crop_maps, pinhole_rays

    if pitch_deg == 0 and roll_deg == 0:
        return crop_maps(width, height, size, hfov_deg, offset_deg, vfov_deg, centre_el_deg)
    az, el = pinhole_rays(size, hfov_deg, vfov_deg, centre_el_deg)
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
                          hfov_deg: float, offset_deg: float, vfov_deg: float = 0.0,
                          centre_el_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Remap maps of a view ``offset_deg`` clockwise of a pinhole image's axis, and the share
    of the view's centre row the image covers."""
    fc = (size / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    fi = (width / 2.0) / math.tan(math.radians(img_hfov_deg) / 2.0)
    c = np.arange(size, dtype=np.float64) + 0.5 - size / 2.0
    x, y = np.meshgrid(c, c)
    if vfov_deg or centre_el_deg:  # the view's rows at its own vertical scale and shift
        fy = (size / 2.0) / math.tan(math.radians(vfov_deg or hfov_deg) / 2.0)
        y = (y / fy - math.tan(math.radians(centre_el_deg))) * fc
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
                  crop_hfov_deg: float = 90.0, cache: dict | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(4, S, S, 3) BGR crops in VIEWS order and (4,) bool: the view is seen. ``cache``
    (a dict kept by the caller) holds the remap maps of the geometries already seen."""
    h, w = img.shape[:2]
    s = cfg.crop_size
    head = cap.heading_deg if cap.heading_deg is not None else 0.0
    yaw = cap.yaw_deg if cap.yaw_deg is not None else head
    out = np.zeros((4, s, s, 3), np.uint8)
    seen = np.zeros(4, bool)
    for k, off in enumerate(VIEW_OFFSETS_DEG):
        rel = float(wrap_signed_deg(head + off - yaw))
        key = (cap.projection, w, h, s, crop_hfov_deg, rel, cap.pitch_deg, cap.roll_deg,
               cap.hfov_deg, cfg.narrow_views, cfg.min_coverage, cfg.min_narrow_coverage,
               cfg.crop_vfov_deg, cfg.crop_centre_el_deg)
        vf, ce = cfg.crop_vfov_deg, cfg.crop_centre_el_deg
        maps = None if cache is None else cache.get(key)
        if maps is None:
            if cap.projection == "panorama":
                maps = (*panorama_view_maps(w, h, s, crop_hfov_deg, rel, cap.pitch_deg,
                                            cap.roll_deg, vf, ce), 1.0)
            else:
                ih = float(cap.hfov_deg)
                maps = perspective_view_maps(w, h, ih, s, crop_hfov_deg, rel, vf, ce)
                if (cfg.narrow_views == "zoom" and cfg.min_narrow_coverage <= maps[2]
                        < cfg.min_coverage and ih < crop_hfov_deg):
                    mx, my, _ = perspective_view_maps(w, h, ih, s, ih, rel)
                    maps = (mx, my, maps[2])
            if cache is not None:
                if len(cache) > 512:
                    cache.clear()
                cache[key] = maps
        mx, my, cover = maps
        if cap.projection == "panorama":
            out[k] = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            seen[k] = True
        elif cover >= cfg.min_coverage or (
                cfg.narrow_views != "off" and cover >= cfg.min_narrow_coverage
                and float(cap.hfov_deg) < crop_hfov_deg):
            out[k] = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            seen[k] = True
    return out, seen


def decode_image(path: Path, cap: Capture, crop_size: int = 227,
                 crop_hfov_deg: float = 90.0, crop_vfov_deg: float = 0.0) -> np.ndarray:
    """Decode one capture (BGR), checked as ingest checks panoramas: signature, the size from
    the header against the decode limit before any pixel is decoded, completeness, 2:1 for a
    panorama. A JPEG panorama is decoded at a reduced scale while that keeps the crops' pixel
    density. Raises ``ValueError`` with the reason (a reject)."""
    from bsdpipe.vision.panorama import (
        MAX_DECODE_PIXELS,
        REDUCED_DECODE,
        BadImage,
        check_complete,
        header_size,
        sniff,
    )

    buf = path.read_bytes()
    try:
        if not buf:
            raise BadImage("empty file")
        kind = sniff(buf)
        w, h = header_size(buf, kind)
        if w <= 0 or h <= 0:
            raise BadImage(f"bad image size {w} x {h}")
        if cap.projection == "panorama" and abs(w / h - 2.0) > 0.02:
            raise BadImage(f"aspect ratio {w}x{h} is not 2:1 (not an equirectangular panorama; "
                           "give projection=perspective and hfov_deg)")
        check_complete(buf, kind)
        r = 1
        if kind == "jpeg" and cap.projection == "panorama":
            need = 360.0 / min(crop_hfov_deg, crop_vfov_deg or crop_hfov_deg) * crop_size
            while r < 8 and w / (2 * r) >= need:
                r *= 2
        if (w // r) * (h // r) > MAX_DECODE_PIXELS:
            raise BadImage(f"{w} x {h} pixels is over the limit of {MAX_DECODE_PIXELS:,} "
                           "decoded pixels; downscale the image (e.g. to 8192 x 4096)")
    except BadImage as e:
        raise ValueError(str(e)) from None
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), REDUCED_DECODE[r])
    if img is None:
        raise ValueError("image data could not be decoded (corrupt)")
    return img


# ---------------------------------------------------------------------------------------
# model
# ---------------------------------------------------------------------------------------

class ViewClassifier:
    """The two nets of a trained model folder; ``probs`` -> (4,) P(bit) in FBLR view order."""

    def __init__(self, model_dir: str | Path, threads: int = 1, precision: str = "fp32"):
        import torch

        from bsdpipe.vision.classify import load_model

        torch.set_num_threads(threads)
        self.dir = Path(model_dir)
        from bsdpipe.vision.eyes import EyesClassifier, is_multitask

        self.eyes = (EyesClassifier(self.dir, threads, precision) if is_multitask(self.dir)
                     else None)
        if self.eyes is None and precision != "fp32":
            raise InputError(f"{model_dir}: precision {precision} needs a multi-task model "
                             "(`bsdpipe train --arch effnet-lite0`); this one runs in fp32.")
        if self.eyes is not None:
            self.size = self.eyes.size
            self.meta = {"multitask": self.eyes.meta}
            return
        self.junc, mj = load_model(self.dir, "junc")
        self.bgap, mb = load_model(self.dir, "bgap")
        self.size = int(mj["input_size"])
        self.meta = {"junc": mj, "bgap": mb}

    def probs_batch(self, crops_bgr: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """(n, 4) P(bit) of n captures' crops (n, 4, S, S, 3) with their (n, 4) seen flags;
        every capture's crops go through the nets one capture at a time (4 crops), so a
        capture's probabilities never depend on the others in the batch."""
        import torch

        from bsdpipe.vision.classify import to_tensor

        def predict_proba(net: Any, x: np.ndarray) -> np.ndarray:
            # classify.predict_proba without its per-call net.eval() (the nets are loaded in
            # eval mode): the same operations, so the same numbers
            with torch.inference_mode():
                return torch.sigmoid(net(to_tensor(x))[:, 0]).numpy()

        if self.eyes is not None:
            return self.eyes.probs_batch(crops_bgr, seen)
        n = len(crops_bgr)
        p = np.full((n, 4), 0.5)
        for i in range(n):
            if not seen[i].any():
                continue
            x = np.stack([cv2.resize(c, (self.size, self.size),
                                     interpolation=cv2.INTER_AREA)[..., ::-1]
                          for c in crops_bgr[i]])
            if seen[i, :2].any():
                p[i, :2] = predict_proba(self.junc, x[:2])
            if seen[i, 2:].any():
                p[i, 2:] = predict_proba(self.bgap, x[2:])
        return np.where(seen, p, 0.5)

    def probs(self, crops_bgr: np.ndarray, seen: np.ndarray) -> np.ndarray:
        return self.probs_batch(crops_bgr[None], np.asarray(seen)[None])[0]


def find_model(version: Any, name: str | None) -> Path:
    """The folder of model ``name`` (or ``best``) of the city of ``version``; with no name,
    the only model there (:func:`bsdpipe.vision.models.find_model`)."""
    from bsdpipe.vision.models import find_model as find

    return find(version, name)[0]


# ---------------------------------------------------------------------------------------
# filter step by step
# ---------------------------------------------------------------------------------------

def _no_heading_filter(ff: Any) -> Any:
    """The filter of a move whose heading change is unknown (a capture without a compass
    heading): every move of the model, unweighted by heading or turn; odometry kept. Same
    states as ``ff`` (the fast engine), so its beliefs carry over."""
    from dataclasses import replace

    from bsdpipe.localise.beyond.fastfilter import FastFilter

    return FastFilter(ff.ga, ff.model, replace(ff.cfg, turn=None, heading=None),
                      emission=ff.emission)


def _filter_step(ff: Any, alpha: Any, obs: Any, nohead: Any = None) -> tuple[Any, float]:
    """``ff.step``; a move whose heading change is unknown uses every move of the model,
    unweighted by heading (``nohead``: the filter's twin from :func:`_no_heading_filter`)."""
    if nohead is not None and obs.heading_change is None and obs.sign is None and obs.turn is None:
        return nohead.step(alpha, obs)
    return ff.step(alpha, obs)


def _haversine(lon1: float, lat1: float, lon2: float, lat2: float) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    a = (math.sin((p2 - p1) / 2) ** 2
         + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2)
    return 2 * EARTH_R * math.asin(math.sqrt(min(1.0, a)))


# ---------------------------------------------------------------------------------------
# one sequence, capture by capture
# ---------------------------------------------------------------------------------------

class Track:
    """The filter's state over one sequence: ``push`` one classified capture -> its step."""

    def __init__(self, loc: Locator, truth: list[dict] | None = None):
        self.loc = loc
        self.truth = None if truth is None else {str(t.get("capture_id")): t for t in truth}
        self.alpha: Any = None
        self.prev: Capture | None = None
        self.i = 0
        self.first: int | None = None
        self.since: int | None = None  # first step of the current localised run
        self.resets: list[int] = []
        self.was_localised = False
        self.evidence: list[float] = []
        self.mass = 0.0  # the last capture's mass near the best location (0 while in doubt)
        self.misfit = False  # the last capture's evidence below the calibrated threshold
        self.tracker = loc.in_map_tracker()

    def push(self, cap: Capture, p: np.ndarray, seen: str) -> dict[str, Any]:
        from bsdpipe.localise.beyond.hmm import Observation
        from bsdpipe.localise.beyond.observation import soft_likelihood, turn_class

        loc = self.loc
        ga, ff = loc.ga, loc.ff
        if loc.graded is not None:
            ll = loc.graded.logliks(np.asarray(p, float), np.array([v in seen for v in VIEWS]))
            lik = np.exp(ll - ll.max())
        else:
            lik = soft_likelihood(np.asarray(p, float)[None])[0]
        hc = None
        if self.prev is not None and cap.heading_deg is not None \
                and self.prev.heading_deg is not None:
            hc = float(wrap_signed_deg(cap.heading_deg - self.prev.heading_deg))
        sign = None if hc is None else int(turn_class(hc, ga.turn_threshold_deg, ga.turn_strict))
        obs = Observation(bsd=None, likelihood=lik, sign=sign,
                          turn=None if sign is None else sign != 0, heading_change=hc,
                          distance_m=cap.distance_m if self.i else None)
        lz = None
        p_in = bf = None
        if self.tracker is not None:
            first = self.alpha is None
            bf, restarted = self.tracker.push(obs)
            self.alpha, p_in = self.tracker.belief, self.tracker.P
            if restarted:
                self.resets.append(self.i + 1)
            if not first:
                lz = self.tracker.log_z  # the filter's log normaliser, as without the model
        elif self.alpha is None:
            self.alpha = ff.initial(obs)
        else:
            new, lz = _filter_step(ff, self.alpha, obs, loc.nohead_filter(obs))
            if not np.isfinite(lz):
                self.resets.append(self.i + 1)
                new = ff.initial(obs)
                lz = None
            self.alpha = new
        self.i += 1
        step = self.i
        node, lid, conf = ff.best(self.alpha)
        lp = ff.location_posterior(self.alpha)
        keep = np.flatnonzero(lp >= loc.cfg.candidate_ratio * lp.max())
        cands = int(keep.size)
        top = keep[np.argsort(-lp[keep], kind="stable")[:MAX_CANDIDATES_KEPT]]
        if lz is not None:
            self.evidence.append(float(lz))
        cal = loc.calibration
        ev_mean = None
        if len(self.evidence) >= EVIDENCE_WINDOW:
            ev_mean = float(np.mean(self.evidence[-EVIDENCE_WINDOW:]))
        misfit = (cal is not None and cal.evidence_threshold is not None and ev_mean is not None
                  and ev_mean < cal.evidence_threshold)
        self.misfit = bool(misfit)
        rule = (cal.tracker if cal is not None else None) or {}
        if p_in is not None:  # the mass near the best location and P(in this map); no fix
            self.mass = 0.0 if self.tracker.in_doubt else float(conf)  # while a challenger
            conf = self.mass * p_in  # runs
        if p_in is not None and "mass_min" in rule:
            localised = (self.mass >= rule["mass_min"] and p_in >= rule["p_in_min"]
                         and not misfit)
        else:
            localised = bool(conf >= ff.cfg.localise_threshold) and not misfit
        recent = [s for s in self.resets if s > step - RESET_WINDOW]
        lost = p_in is not None and self.tracker.lost
        if misfit or (lost and not localised):
            state = "not in this map"
            self.since = None
        elif localised:
            state = "localised"
            if self.since is None:
                self.since = step
            if self.first is None:
                self.first = step
            self.was_localised = True
        else:
            self.since = None
            if len(recent) >= 2 and p_in is None:
                state = "not in this map"
            elif self.was_localised:
                state = "re-localising"
            else:
                state = "searching"
        mr = mass_radius(ga, lp, lid)
        radius = cal.radius(state, mr) if cal is not None else max(mr, RADIUS_FLOOR_M)
        heading = None if ga.heading is None else round(float(ga.heading[node]) % 360.0, 1)
        rec = {"step": step, "capture_id": cap.capture_id, "file": cap.file.name,
               "node_id": int(node), "location_id": int(lid),
               "lon": float(ga.loc_lon[lid]), "lat": float(ga.loc_lat[lid]),
               "heading_deg": heading, "radius_m": round(radius, 1),
               "mass_radius_m": round(mr, 1),
               "confidence": round(conf, 4), "localised": localised, "state": state,
               "log_evidence": None if lz is None else round(float(lz), 4),
               "p_in_map": None if p_in is None else round(float(p_in), 4),
               "in_map_evidence": None if bf is None else round(float(bf), 4),
               "localised_once": self.first is not None, "candidates": cands,
               "heading_change_deg": None if hc is None else round(hc, 1),
               "candidate_locations": [[int(c), round(float(lp[c] / lp.max()), 3)]
                                       for c in top],
               "views_seen": seen,
               "p": [round(float(x), 3) for x in p],
               "bsd": format(int(sum((p[k] >= 0.5) << b for k, b in enumerate((3, 2, 1, 0)))),
                             "04b")}
        tr = _truth_for(cap, self.truth)
        if tr is not None:
            rec["truth_lon"], rec["truth_lat"] = tr
            rec["error_m"] = round(_haversine(rec["lon"], rec["lat"], tr[0], tr[1]), 1)
        self.prev = cap
        return rec


class Locator:
    """A city's graph + filter + a model: ``run(sequence)`` -> per-step estimates. One
    locator serves any number of sequences (the model and the map are loaded once)."""

    def __init__(self, version: Any, model_dir: str | Path, method: str = DEFAULT_METHOD,
                 cfg: LocateConfig | None = None, ext_config: Any = None,
                 calibration: RadiusCalibration | None = None):
        from bsdpipe.localise.beyond.observation import ObservationModel
        from bsdpipe.localise.beyond.runner import ExtendedContext

        if method not in FILTER_METHODS:
            raise InputError(f"locate `method` {method!r}: choose from {list(FILTER_METHODS)} "
                             "(forward filters, step by step).")
        self.cfg = cfg or LocateConfig()
        self.method = method
        self.version = version
        self.calibration = calibration
        self.classifier = ViewClassifier(model_dir, self.cfg.threads, self.cfg.precision)
        geo = (self.classifier.meta.get("multitask") or {}).get("crop")
        if geo and (self.cfg.crop_vfov_deg, self.cfg.crop_centre_el_deg) == (0.0, 0.0):
            from dataclasses import replace

            # the views are cut at the geometry the model was trained on
            self.cfg = replace(self.cfg, crop_vfov_deg=float(geo.get("vfov_deg") or 0.0),
                               crop_centre_el_deg=float(geo.get("centre_el_deg") or 0.0))
        self.ctx = ExtendedContext.from_version(version, ObservationModel.symmetric(0.75),
                                                ext_config)
        motion = {"hmm": "signed", "hmm+heading": "heading", "hmm+odometry": "heading"}[method]
        self.ff = self.ctx.forward_filter(motion, odometry=method == "hmm+odometry")
        self.ga = self.ctx.ga
        self._nohead: Any = None
        self._maps: dict = {}
        self.graded: Any = None
        if calibration is not None and calibration.graded is not None:
            from bsdpipe.localise.beyond.graded import GradedModel

            self.use_graded(GradedModel.from_dict(calibration.graded))

    def use_graded(self, model: Any) -> None:
        """Score each capture by ``model`` (``graded.GradedModel``) against every node's
        graded BSD (``layers.graded_bsd``) instead of its probabilities over the 16 BSDs."""
        from bsdpipe.localise.beyond.fastfilter import CodeEmission, FastFilter

        codes = self.graded_codes()
        # captures bring their likelihood over the 256 graded codes; an observed graded code
        # (never given here) would be exact
        em = CodeEmission(codes, np.eye(256), name="graded BSD")
        self.ff = FastFilter(self.ga, self.ff.model, self.ff.cfg, emission=em)
        self._nohead = None
        self._bg = self._bg_nohead = None
        self.graded = model

    def graded_codes(self) -> np.ndarray:
        """(N,) every node's graded BSD (``layers.graded_bsd``; computed once)."""
        if getattr(self, "_graded_codes", None) is None:
            from bsdpipe.stages.layers import graded_bsd

            self._graded_codes = graded_bsd(self.version, self.ga)
        return self._graded_codes

    def base_map(self) -> Any:
        """Roads and buildings for ``map.png`` (loaded on first use, then kept)."""
        if getattr(self, "_base", None) is None:
            from bsdpipe.vision.locate_outputs import BaseMap

            self._base = BaseMap(self.version)
        return self._base

    def in_map_tracker(self) -> Any:
        """A fresh in-map tracker for one sequence (None: the model is off)."""
        from bsdpipe.localise.beyond.inmap import Background, InMapConfig, InMapTracker

        if not self.cfg.evidence_nats:
            return None
        if getattr(self, "_bg", None) is None:
            self._bg = Background(self.ff)
        bg = self._bg

        def step(b: Any, obs: Any) -> tuple[Any, float]:
            return _filter_step(self.ff, b, obs, self.nohead_filter(obs))

        def log_bg(obs: Any, prev: Any) -> float:
            nh = self.nohead_filter(obs)
            if nh is None:
                return bg.log_z(obs, prev)
            if getattr(self, "_bg_nohead", None) is None:
                self._bg_nohead = Background(nh)
            return self._bg_nohead.log_z(obs, prev)

        cal = self.calibration
        below = 0.0 if cal is None or cal.challenge_below is None else cal.challenge_below
        t = (cal.tracker if cal is not None else None) or {}
        cfg = InMapConfig(evidence_nats=self.cfg.evidence_nats,
                          prior_nats=t.get("prior_nats"),
                          challenge_below=t.get("challenge_below", below),
                          challenger_min=int(t.get("challenger_min", InMapConfig.challenger_min)))
        return InMapTracker(self.ff, cfg, bg, step=step, log_bg=log_bg)

    def nohead_filter(self, obs: Any) -> Any:
        if obs.heading_change is not None or obs.sign is not None or obs.turn is not None:
            return None
        if self._nohead is None:
            self._nohead = _no_heading_filter(self.ff)
        return self._nohead

    def views(self, cap: Capture) -> tuple[np.ndarray, np.ndarray]:
        """Decode one capture and cut its views (ValueError / OSError: a reject)."""
        img = decode_image(cap.file, cap, self.cfg.crop_size, crop_vfov_deg=self.cfg.crop_vfov_deg)
        return capture_views(img, cap, self.cfg, cache=self._maps)

    def classify(self, seq: CaptureSequence) -> tuple[list[Capture], np.ndarray, list[str],
                                                       list[dict], list[float]]:
        """Per-capture probabilities (n, 4); unreadable images become rejects."""
        caps, crops, seen, rejects, secs = [], [], [], [], []
        for cap in seq.captures:
            t0 = time.perf_counter()
            try:
                c, s = self.views(cap)
            except (OSError, ValueError, cv2.error) as e:
                rejects.append({"capture_id": cap.capture_id, "file": str(cap.file),
                                "reason": f"unreadable image ({e})"})
                continue
            crops.append(c)
            seen.append(s)
            caps.append(cap)
            secs.append(time.perf_counter() - t0)
        if not caps:
            return caps, np.zeros((0, 4)), [], rejects, secs
        t0 = time.perf_counter()
        probs = self.classifier.probs_batch(np.stack(crops), np.stack(seen))
        per = (time.perf_counter() - t0) / len(caps)
        secs = [s + per for s in secs]
        seen_s = ["".join(v for v, ok in zip(VIEWS, s) if ok) for s in seen]
        return caps, probs, seen_s, rejects, secs

    def run(self, seq: CaptureSequence, truth: list[dict] | None = None) -> dict[str, Any]:
        t_all = time.perf_counter()
        caps, probs, seen, rejects, cls_secs = self.classify(seq)
        if not caps:
            raise InputError(f"{seq.source}: no usable capture (all {seq.rows} rejected: "
                             + "; ".join(sorted({r['reason'] for r in seq.rejects + rejects}))
                             + ").")
        track = Track(self, truth)
        steps, t_loc = [], []
        for i, cap in enumerate(caps):
            t0 = time.perf_counter()
            steps.append(track.push(cap, probs[i], seen[i]))
            t_loc.append(time.perf_counter() - t0)
        per_capture = [a + b for a, b in zip(cls_secs, t_loc)]
        res = self.header(seq)
        res.update({
            "captures": len(caps), "rejected": len(seq.rejects) + len(rejects),
            "rejects": seq.rejects + rejects, "headings": seq.has_headings,
            **summarise(steps, track), "steps": steps,
            "seconds": round(time.perf_counter() - t_all, 3),
            "seconds_per_capture": round(float(np.median(per_capture)), 4)})
        return res

    def header(self, seq: CaptureSequence) -> dict[str, Any]:
        v = self.version
        return {"city": getattr(v, "city", None) or Path(v.path).parent.name,
                "version": getattr(v, "name", None) or str(v.path.name),
                "method": self.method, "model": self.classifier.dir.name,
                "convention": seq.convention, "source": seq.source, "rows": seq.rows,
                "notes": seq.notes,
                "radius": ({"calibrated": True, **self.calibration.to_dict()}
                           if self.calibration is not None else
                           {"calibrated": False, "level": RADIUS_LEVEL,
                            "floor_m": RADIUS_FLOOR_M,
                            "rule": "uncalibrated: the radius holding 95 % of the posterior"}),
                "credit": CREDIT}


def summarise(steps: list[dict[str, Any]], track: Track) -> dict[str, Any]:
    """The end of a sequence: final estimate, state, localised since (the current run of
    localised steps), localised steps overall, filter resets."""
    final = steps[-1]
    loc_steps = [s["step"] for s in steps if s["localised"]]
    return {"localised_at": track.since, "first_localised": track.first,
            "localised_steps": len(loc_steps), "filter_resets": len(track.resets),
            "final": {k: final.get(k) for k in (
                "lon", "lat", "heading_deg", "radius_m", "confidence", "localised", "state",
                "candidates", "error_m")}}


def _truth_for(cap: Capture, truth: dict[str, dict] | None) -> tuple[float, float] | None:
    if truth is not None:
        t = truth.get(cap.capture_id)
        if t is not None:
            return float(t["lon"]), float(t["lat"])
        return None
    if cap.lat is not None and cap.lon is not None:
        return cap.lon, cap.lat
    return None


def locate(version: Any, images: str | Path, model_dir: str | Path,
           method: str = DEFAULT_METHOD, truth: str | Path | None = None,
           convention: str | None = None, hfov_deg: float | None = None,
           out: str | Path | None = None, cfg: LocateConfig | None = None,
           allow_outside: bool = False,
           calibration: RadiusCalibration | None = None) -> dict[str, Any]:
    """Read a capture sequence, localise it step by step, optionally write outputs."""
    from bsdpipe.vision.locate_outputs import write_outputs
    from bsdpipe.vision.manifests import read_sequence

    seq = read_sequence(images, convention, hfov_deg, allow_outside=allow_outside)
    tr = read_truth(truth) if truth else None
    loc = Locator(version, model_dir, method, cfg, calibration=calibration)
    res = loc.run(seq, tr)
    if out is not None:
        res["outputs"] = write_outputs(res, loc, out)
    return res
