"""``bsdpipe locate`` (where am I? from a sequence of images) and ``bsdpipe render-routes``
(rendered capture sequences of random routes, for judging ``locate``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bsdpipe.cli import command
from bsdpipe.core.errors import InputError

CONVENTIONS_HELP = """manifest conventions (detected from the columns; --convention forces one):
  bsdpipe      pano_id, file, yaw_deg [, heading_deg = travel heading]
  streetlearn  pano_id, lat, lng, yaw [, pitch, roll]  (or pano_yaw_degree, pano_pitch_degree, ...)
  gsv          panoid, lat, lng, heading              (heading = image yaw, not travel heading)
  mapillary    id, compass_angle, computed_geometry | lat, lon, camera_type
               (spherical/equirectangular = panorama, else perspective: needs hfov_deg or --hfov)
  exif         a folder of JPEGs without a manifest: GPano XMP PoseHeadingDegrees / PosePitchDegrees /
               PoseRollDegrees / ProjectionType, else EXIF GPSImgDirection; DateTimeOriginal
               orders; FocalLengthIn35mmFilm gives a perspective image's field of view
common optional columns: file | path | filename, seq | order | sequence_index | frame,
  captured_at | timestamp | time, distance_m | odometry_m (metres since the previous capture),
  hfov_deg | fov, projection (panorama | perspective). Other columns are ignored with a note.
Order: seq column, else capture time, else file name. Positions (lat/lon, EXIF GPS, --truth)
only report the error; the localiser never sees them. Bad rows (missing file, no heading,
unreadable image, bad numbers) are rejected with a reason; the rest is localised.
Map data (c) OpenStreetMap contributors, ODbL 1.0."""


def _locate(args) -> dict[str, Any]:
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.locate import LocateConfig, locate
    from bsdpipe.vision.models import find_model

    wh = Warehouse(args.warehouse)
    v = wh.current(args.city)
    if args.hfov is not None and not 10 <= args.hfov <= 170:
        raise InputError(f"--hfov {args.hfov}: a perspective field of view is 10..170 deg.")
    stale = None
    if args.model_dir:
        model_dir = args.model_dir
    else:
        model_dir, entry = find_model(wh.current(args.model_city or args.city), args.model)
        stale = entry["stale"]
    res = locate(v, args.images, model_dir, method=args.method, truth=args.truth,
                 convention=args.convention, hfov_deg=args.hfov, out=args.out,
                 cfg=LocateConfig(threads=args.threads))
    res["city"] = args.city
    res["artifact_warnings"] = [stale] if stale else []
    return res


def _locate_text(r: dict[str, Any]) -> str:
    lines = [f"{r['city']}: {r['captures']} of {r['rows']} captures ({r['convention']}), method "
             f"{r['method']}, model {r['model']}; headings: {'yes' if r['headings'] else 'no'}"]
    for w in r.get("artifact_warnings") or []:
        lines.append(f"  warning: {w['warning']}")
    for n in r["notes"]:
        lines.append(f"  note: {n}")
    for j in r["rejects"]:
        lines.append(f"  rejected {j['capture_id']} ({j['file']}): {j['reason']}")
    lines.append(" step  capture    lon          lat         conf   loc  cands  bsd   views"
                 + ("  err_m" if "error_m" in r["steps"][0] else ""))
    for s in r["steps"]:
        lines.append(f" {s['step']:4d}  {s['capture_id'][:9]:9s} {s['lon']:11.6f}  {s['lat']:10.6f}"
                     f"  {s['confidence']:.3f}  {'yes' if s['localised'] else ' no'}  "
                     f"{s['candidates']:5d}  {s['bsd']}  {s['views_seen']:5s}"
                     + (f"  {s['error_m']:6.1f}" if "error_m" in s else ""))
    f = r["final"]
    lines.append(f"final: ({f['lon']:.6f}, {f['lat']:.6f}) confidence {f['confidence']:.3f}, "
                 f"{'localised' if f['localised'] else 'NOT localised'} (first at step "
                 f"{r['localised_at']}), {f['candidates']} candidate location(s)"
                 + (f", error {f['error_m']:.1f} m" if f.get("error_m") is not None else ""))
    lines.append(f"  {r['seconds_per_capture'] * 1000:.0f} ms per capture (median)")
    if r.get("outputs"):
        lines.append("  wrote " + ", ".join(r["outputs"].values()))
    lines.append(f"  {r['credit']}")
    return "\n".join(lines)


def _render_routes(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import render_preset
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.sequence import render_routes

    over: dict[str, Any] = {}
    if args.size:
        over.update(width=int(args.size), height=int(args.size) // 2)
    if args.render_seed is not None:
        over["seed"] = args.render_seed
    cfg = render_preset(args.preset, **over)
    v = Warehouse(args.warehouse).current(args.city)
    return render_routes(v, args.out, args.routes, args.length, cfg, seed=args.seed,
                         front_hfov_deg=args.front_hfov, workers=args.workers)


def register(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "locate", _locate, "where am I? localise an ordered sequence of street-level "
                "images (panoramas or perspective) in a city's map, with no position given",
                _locate_text)
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = CONVENTIONS_HELP
    p.add_argument("--city", required=True)
    p.add_argument("--images", type=Path, required=True,
                   help="a folder of images (with manifest.csv, else EXIF/XMP) or a manifest file")
    p.add_argument("--model", help="model name of --model-city (`bsdpipe models list`), or `best` (highest "
                   "held-out balanced accuracy); default: the only one")
    p.add_argument("--model-city", help="city whose current version holds the model (default --city)")
    p.add_argument("--model-dir", type=Path, help="a model folder anywhere")
    p.add_argument("--method", default="hmm+heading",
                   choices=["hmm+heading", "hmm", "hmm+odometry"],
                   help="forward filter (default hmm+heading; hmm+odometry uses distance_m)")
    p.add_argument("--convention", choices=["bsdpipe", "streetlearn", "streetlearn-raw", "gsv",
                                            "mapillary", "exif"])
    p.add_argument("--hfov", type=float, help="horizontal field of view of perspective images "
                   "that do not give one (deg)")
    p.add_argument("--truth", type=Path, help="CSV capture_id, lon, lat: only to report errors")
    p.add_argument("--out", type=Path, help="write track.geojson, map.png, locate.json here")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")

    p = command(sub, "render-routes", _render_routes, "render the panoramas of random routes of a "
                "city, in order, with headings and odometry, without positions (truth.csv apart)")
    p.add_argument("--city", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--routes", type=int, default=10)
    p.add_argument("--length", type=int, default=40)
    p.add_argument("--seed", type=int, default=0, help="route sampling seed")
    p.add_argument("--render-seed", type=int, help="render seed (default: the preset's)")
    p.add_argument("--preset", default="default", help="default | hard")
    p.add_argument("--size", type=int, help="panorama width (default 1024)")
    p.add_argument("--front-hfov", type=float, help="also write forward perspective images of "
                   "this field of view (front/, manifest-front.csv)")
    p.add_argument("--workers", type=int, default=2)
