"""``bsdpipe locate`` (where am I? from a sequence of images) and ``bsdpipe render-routes``
(rendered capture sequences of random routes, for judging ``locate``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from bsdpipe.cli import command, precision_arg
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
Datasets: --images a folder of sequence folders, or a manifest with a sequence column
  (sequence | sequence_id | sequence_key | route | route_id): one summary table, --out DIR gets
  DIR/<sequence>/ per sequence and summary.csv; --truth truth.csv names a file in each folder.
Streams: --images - reads one capture per line as JSON (manifest columns; paths relative to
  the current folder); --follow watches a folder. One JSON line per capture as it is located.
Map data (c) OpenStreetMap contributors, ODbL 1.0."""


def _check_args(args) -> None:
    if args.hfov is not None and not 10 <= args.hfov <= 170:
        raise InputError(f"--hfov {args.hfov}: a perspective field of view is 10..170 deg.")
    if args.threads < 1:
        raise InputError(f"--threads {args.threads}: give at least 1 torch thread.")
    if not 0 <= args.in_map_evidence < 700:
        raise InputError(f"--in-map-evidence {args.in_map_evidence}: nats in [0, 700) (0: off).")
    if args.workers < 1:
        raise InputError(f"--workers {args.workers}: give at least 1 worker process.")
    if args.idle_timeout <= 0:
        raise InputError(f"--idle-timeout {args.idle_timeout}: give a positive number of "
                         "seconds.")
    src = str(args.images)
    if src != "-" and not Path(src).exists():
        raise InputError(f"--images {src}: no such folder or manifest file.")
    if args.follow and src == "-":
        raise InputError("--follow watches a folder; `--images -` already reads a stream "
                         "(JSON lines on stdin).")
    if args.calibrate_radius and not args.truth:
        raise InputError("--calibrate-radius needs --truth (the tuning sequences' positions).")
    if args.calibrate_foreign and not args.calibrate_radius:
        raise InputError("--calibrate-foreign fits the tracker beside the radius: give "
                         "--calibrate-radius FILE (and --truth) too.")
    if args.calibrate_foreign and not Path(args.calibrate_foreign).exists():
        raise InputError(f"--calibrate-foreign {args.calibrate_foreign}: no such folder or "
                         "manifest file (sequences from another place than this map).")
    if getattr(args, "observation_model", "soft") != "soft" and not args.calibrate_radius:
        raise InputError("--observation-model is fitted with --calibrate-radius (a calibration "
                         "file keeps it); leave it out otherwise.")
    if args.calibrate_radius and args.radius_calibration:
        raise InputError("--calibrate-radius writes a calibration; leave --radius-calibration "
                         "out.")
    if args.truth is not None and src != "-" and not args.follow:
        t = Path(args.truth)
        if not t.exists() and len(t.parts) != 1:
            raise InputError(f"--truth {t}: file not found (a CSV of capture_id, lon, lat).")


def _locator(args):
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.locate import LocateConfig, Locator, RadiusCalibration
    from bsdpipe.vision.models import resolve_model

    wh = Warehouse(args.warehouse)
    v = wh.current(args.city)
    stale = None
    if args.model_dir:
        model_dir = args.model_dir
    else:
        model_dir, entry = resolve_model(wh, args.model, args.city, args.model_city)
        stale = entry["stale"]
    cal = RadiusCalibration.load(args.radius_calibration) if args.radius_calibration else None
    loc = Locator(v, model_dir, args.method,
                  LocateConfig(threads=args.threads, narrow_views=args.narrow_views,
                               evidence_nats=args.in_map_evidence, precision=args.precision),
                  calibration=cal)
    return loc, [stale] if stale else []


def _locate(args) -> dict[str, Any]:
    from bsdpipe.vision.locate import read_truth
    from bsdpipe.vision.locate_batch import dataset_truth, locate_dataset, read_dataset, stream
    from bsdpipe.vision.locate_outputs import write_outputs
    from bsdpipe.vision.manifests import read_sequence

    _check_args(args)
    src = str(args.images)
    if src == "-" or args.follow:
        truth = read_truth(args.truth) if args.truth else None
        loc, warns = _locator(args)
        res = stream(loc, src, convention=args.convention, hfov_deg=args.hfov,
                     allow_outside=args.allow_outside_paths, idle_timeout_s=args.idle_timeout,
                     truth=truth)
        if args.out is not None:
            res["outputs"] = write_outputs(res, loc, args.out)
        res["artifact_warnings"] = warns
        args.render_build = _stream_text
        return res
    items = read_dataset(args.images, args.convention, args.hfov, args.manifest,
                         args.allow_outside_paths)
    if items:
        truths = dataset_truth(args.truth, items)
        loc, warns = _locator(args)
        if args.calibrate_radius and args.observation_model == "graded":
            from bsdpipe.vision import locate_rule

            loc.use_graded(locate_rule.fit_graded_model(
                loc, locate_rule.classify(loc, items), truths, str(args.images)))
        res = locate_dataset(loc, items, truths, args.out, args.workers)
        res["artifact_warnings"] = warns
        if args.calibrate_radius:
            res["calibration"] = _calibrate(args, res["results"], (loc, items, truths))
        if not args.keep_steps:
            for r in res["results"]:
                r.pop("steps", None)
        args.render_build = _dataset_text
        if res["failed"]:
            args._exit_code = 1
        return res
    seq = read_sequence(args.images, args.convention, args.hfov, args.allow_outside_paths,
                        args.manifest)
    truth = read_truth(args.truth) if args.truth else None
    loc, warns = _locator(args)
    res = loc.run(seq, truth)
    if args.calibrate_radius:
        if args.calibrate_foreign:
            raise InputError("--calibrate-foreign needs a dataset of tuning sequences as "
                             "--images (a folder of sequence folders, or a manifest with a "
                             "sequence column).")
        res["calibration"] = _calibrate(args, [res])
    if args.out is not None:
        res["outputs"] = write_outputs(res, loc, args.out)
    res["artifact_warnings"] = warns
    return res


def _calibrate(args, results: list[dict[str, Any]], dataset: tuple | None = None
               ) -> dict[str, Any]:
    import json
    import os

    from bsdpipe.vision.locate import fit_radius

    cal = fit_radius(results, source=str(args.images))
    if dataset is not None and dataset[0].graded is not None:
        from dataclasses import replace

        cal = replace(cal, graded=dataset[0].graded.to_dict())
    fitted = None
    if args.calibrate_foreign and dataset is not None:
        from dataclasses import replace

        from bsdpipe.vision import locate_rule
        from bsdpipe.vision.locate_batch import read_dataset

        loc, items, truths = dataset
        fitems = read_dataset(args.calibrate_foreign, args.convention, args.hfov, None,
                              args.allow_outside_paths)
        if not fitems:
            raise InputError(f"--calibrate-foreign {args.calibrate_foreign}: a dataset (a "
                             "folder of sequence folders) is needed.")
        loc.calibration = cal
        chosen, rows = locate_rule.fit(loc, locate_rule.classify(loc, items), truths,
                                       locate_rule.classify(loc, fitems))
        loc.calibration = None
        cal = replace(cal, tracker=chosen)
        fitted = {"foreign": str(args.calibrate_foreign), "tried": len(rows),
                  "qualified": sum(r["qualified"] for r in rows), "rule": locate_rule.RULE,
                  "chosen": next((r for r in rows if chosen and all(
                      r.get(k) == chosen.get(k) for k in (*locate_rule.GRID, "mass_min",
                                                          "p_in_min"))), None)}
    p = Path(args.calibrate_radius)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".tmp-{p.name}-{os.getpid()}")
    tmp.write_text(json.dumps(cal.to_dict(), indent=1))
    os.replace(tmp, p)
    return {"path": str(p), **cal.to_dict(), **({"tracker_fit": fitted} if fitted else {})}


def _step_line(s: dict[str, Any], err: bool) -> str:
    hd = "   -" if s.get("heading_deg") is None else f"{s['heading_deg']:4.0f}"
    return (f" {s['step']:4d}  {s['capture_id'][:9]:9s} {s['lon']:11.6f}  {s['lat']:10.6f}  {hd}"
            f"  {s['radius_m']:7.0f}  {s['confidence']:.3f}  {s['state'][:13]:13s}"
            f"{s['candidates']:6d}  {s['bsd']}  {s['views_seen']:5s}"
            + (f"  {s['error_m']:7.1f}" if err and s.get("error_m") is not None else ""))


def _final_line(r: dict[str, Any]) -> str:
    f = r["final"]
    if f["localised"]:
        when = f"localised since step {r['localised_at']}"
    elif r.get("first_localised"):
        when = (f"NOT localised at the end ({f['state']}; localised at "
                f"{r['localised_steps']} step(s), first at step {r['first_localised']})")
    else:
        when = f"NOT localised ({f['state']})"
    hd = "" if f.get("heading_deg") is None else f" heading {f['heading_deg']:.0f} deg,"
    return (f"final: ({f['lon']:.6f}, {f['lat']:.6f}),{hd} within {f['radius_m']:.0f} m, "
            f"confidence {f['confidence']:.3f}, {when}, {f['candidates']} candidate "
            "location(s)" + (f", error {f['error_m']:.1f} m" if f.get("error_m") is not None
                            else ""))


def _locate_text(r: dict[str, Any], quiet: bool = False) -> str:
    if quiet:
        return _final_line(r)
    lines = [f"{r['city']}: {r['captures']} of {r['rows']} captures ({r['convention']}), method "
             f"{r['method']}, model {r['model']}; headings: {'yes' if r['headings'] else 'no'}"]
    for w in r.get("artifact_warnings") or []:
        lines.append(f"  warning: {w['warning']}")
    for n in r["notes"]:
        lines.append(f"  note: {n}")
    for j in r["rejects"]:
        lines.append(f"  rejected {j['capture_id']} ({j['file']}): {j['reason']}")
    err = any(s.get("error_m") is not None for s in r["steps"])
    lines.append(" step  capture    lon          lat         head  radius_m  conf   state        "
                 " cands  bsd   views" + ("    err_m" if err else ""))
    for s in r["steps"]:
        lines.append(_step_line(s, err))
    lines.append(_final_line(r))
    if not r["radius"]["calibrated"]:
        lines.append("  radius: uncalibrated (posterior 95 % radius; calibrate with "
                     "--calibrate-radius on tuning sequences)")
    if r.get("seconds_per_capture") is not None:
        lines.append(f"  {r['seconds_per_capture'] * 1000:.0f} ms per capture (median)")
    if r.get("calibration"):
        lines.append(f"  wrote radius calibration {r['calibration']['path']}")
    if r.get("outputs"):
        lines.append("  wrote " + ", ".join(r["outputs"].values()))
    lines.append(f"  {r['credit']}")
    return "\n".join(lines)


def _stream_text(r: dict[str, Any], quiet: bool = False) -> str:
    return _final_line(r) + ("" if quiet else f"\n  {r['captures']} captures, "
                             f"{r['rejected']} rejected\n  {r['credit']}")


def _dataset_text(r: dict[str, Any], quiet: bool = False) -> str:
    head = (f"{r['city']}: {r['sequences']} sequences, {r['captures']} captures, method "
            f"{r['method']}, model {r['model']}: {r['localised_at_end']} localised at the end, "
            f"{r['failed']} failed; {r['wall_seconds']} s ({r['captures_per_s']} captures/s, "
            f"{r['workers']} worker(s))")
    cov = r.get("radius_coverage")
    covl = (f"  radius holds the truth at {100 * cov['coverage']:.1f} % of {cov['steps']} steps"
            if cov and cov.get("coverage") is not None else None)
    if quiet:
        return head + ("" if covl is None else "\n" + covl)
    lines = [head]
    for w in r.get("artifact_warnings") or []:
        lines.append(f"  warning: {w['warning']}")
    err = any(x.get("error_m") is not None for x in r["rows"])
    lines.append(f"  {'sequence':<16} {'caps':>4} {'rej':>3}  {'state':<15} {'since':>5} "
                 f"{'conf':>6} {'radius_m':>8}  {'lon':>11} {'lat':>10}"
                 + ("  err_m" if err else ""))
    for x in r["rows"]:
        if x.get("error"):
            lines.append(f"  {x['sequence'][:16]:<16} error: {x['error']}")
            continue
        since = "-" if x["localised_at"] is None else str(x["localised_at"])
        lines.append(f"  {x['sequence'][:16]:<16} {x['captures']:4d} {x['rejected']:3d}  "
                     f"{x['state']:<15} {since:>5} {x['confidence']:6.3f} {x['radius_m']:8.0f}"
                     f"  {x['lon']:11.6f} {x['lat']:10.6f}"
                     + (f"  {x['error_m']:5.1f}" if err and x.get("error_m") is not None
                        else ""))
    if covl:
        lines.append(covl + " (per state: " + ", ".join(
            f"{k} {100 * v['coverage']:.1f} % of {v['steps']}"
            for k, v in cov["per_state"].items()) + ")")
    if r.get("calibration"):
        lines.append(f"  wrote radius calibration {r['calibration']['path']}")
    if r.get("out"):
        lines.append(f"  wrote {r['out']}/<sequence>/ and {r['out']}/summary.csv")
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
    p.add_argument("--images", required=True,
                   help="a folder of images (with manifest.csv, else EXIF/XMP), a manifest file, "
                   "a dataset (a folder of sequence folders, or a manifest with a sequence "
                   "column), or - for captures as JSON lines on stdin")
    p.add_argument("--manifest", help="the manifest's file name inside each sequence folder "
                   "(e.g. manifest-front.csv; default manifest.csv / .parquet / metadata.csv)")
    p.add_argument("--model", help="model name in any city of the warehouse (`bsdpipe models "
                   "list`), or `best` (highest held-out balanced accuracy); default: the only one")
    p.add_argument("--model-city", help="look for the model only in this city")
    p.add_argument("--model-dir", type=Path, help="a model folder anywhere")
    p.add_argument("--method", default="hmm+heading",
                   choices=["hmm+heading", "hmm", "hmm+odometry"],
                   help="forward filter (default hmm+heading; hmm+odometry uses distance_m)")
    p.add_argument("--convention", choices=["bsdpipe", "streetlearn", "streetlearn-raw", "gsv",
                                            "mapillary", "exif"])
    p.add_argument("--hfov", type=float, help="horizontal field of view of perspective images "
                   "that do not give one (deg)")
    p.add_argument("--narrow-views", choices=["zoom", "pad", "off"], default="zoom",
                   help="a perspective image narrower than the 90 deg view (a phone photo): "
                   "the front bit from the sector it shows (zoom, default), from the 90 deg "
                   "view with black outside the image (pad), or none (off)")
    p.add_argument("--truth", help="CSV capture_id, lon, lat: only to report errors (a dataset: "
                   "a CSV with a sequence column, or a file name in each sequence folder, e.g. "
                   "truth.csv)")
    p.add_argument("--out", type=Path, help="write locate.json, locate.gpkg, steps.geojson, "
                   "track.geojson, map.png here (a dataset: one folder per sequence + "
                   "summary.csv)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    precision_arg(p)
    p.add_argument("--in-map-evidence", type=float, default=12.0, metavar="NATS",
                   help="the in-map model: a fix needs this much more evidence for a track of "
                        "this map than for the city's background, and a sequence that fits no "
                        "track is 'not in this map' (bsdpipe.localise.beyond.inmap; default 12; "
                        "0: off, every sequence is assumed to be in the map)")
    p.add_argument("--workers", type=int, default=2, help="a dataset: sequences located in this "
                   "many processes at once (default 2)")
    p.add_argument("--follow", action="store_true", help="stream: watch the --images folder and "
                   "locate captures as they are added (one JSON line per capture); write each "
                   "image before its manifest row (or under a temporary name, then rename)")
    p.add_argument("--idle-timeout", type=float, default=30.0, help="--follow: stop after this "
                   "many seconds without a new capture (default 30)")
    p.add_argument("--allow-outside-paths", action="store_true", help="let manifest paths lead "
                   "outside the images folder (absolute paths, ..)")
    p.add_argument("--radius-calibration", type=Path, help="radius calibration JSON (from "
                   "--calibrate-radius): per-step radius_m holding the truth 95 %% of the time")
    p.add_argument("--calibrate-radius", type=Path, metavar="FILE", help="fit the radius "
                   "calibration on these (tuning) sequences with --truth and write it to FILE")
    p.add_argument("--calibrate-foreign", metavar="DIR", help="with --calibrate-radius: "
                   "sequences from another place (in no place of this map); the in-map "
                   "tracker's prior, challenger and declaration rule are fitted on the tuning "
                   "sequences and these (none declared wrongly or at all) and written to the "
                   "calibration")
    p.add_argument("--observation-model", dest="observation_model", choices=("soft", "graded"),
                   default="soft", help="with --calibrate-radius on a dataset: how a capture "
                   "is scored; soft (default): its probabilities over the 16 BSDs; graded: "
                   "the classifier's logit per grade of every node's graded BSD (a junction "
                   "35 m ahead apart from none), fitted on the tuning sequences (truth with "
                   "node_id) and written to the calibration")
    p.add_argument("--keep-steps", action="store_true", help="a dataset: keep every sequence's "
                   "steps in the --json result (default: summary rows; steps are in "
                   "<out>/<sequence>/locate.json)")

    p = command(sub, "render-routes", _render_routes, "render the panoramas of random routes of a "
                "city, in order, with headings and odometry, without positions (truth.csv apart)")
    p.add_argument("--city", required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--routes", type=int, default=10)
    p.add_argument("--length", type=int, default=40)
    p.add_argument("--seed", type=int, default=0, help="route sampling seed")
    p.add_argument("--render-seed", type=int, help="render seed (default: the preset's)")
    p.add_argument("--preset", default="default", help="default | hard | train | heldout")
    p.add_argument("--size", type=int, help="panorama width (default 1024)")
    p.add_argument("--front-hfov", type=float, help="also write forward perspective images of "
                   "this field of view (front/, manifest-front.csv)")
    p.add_argument("--workers", type=int, default=2)
