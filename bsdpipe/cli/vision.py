"""``bsdpipe render | ingest-panoramas | train | classify``: the vision side.

render            panoramas rendered from a city's map at its graph nodes -> <city>/renders/<version>/<set>/
                  (--views: the four crops rendered directly -> artifacts/panoramas/<set>/)
render-oracle     how much of each BSD label the rendered views can show (the render's geometry)
ingest-panoramas  a folder of equirectangular JPEG/PNG + manifest -> artifacts/panoramas/<set>/
train             DETECT_JUNC + DETECT_BGAP CNNs on some cities, tested on a held-out one
                  -> artifacts/models/<name>/ of the test city
classify          every panorama of a city -> artifacts/estimates/<name>/
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from bsdpipe.cli import command, precision_arg
from bsdpipe.core.errors import ConfigError, InputError


def _version(args):
    from bsdpipe.store.warehouse import Warehouse

    return Warehouse(args.warehouse).current(args.city)


def _overrides(pairs: list[str] | None) -> dict[str, Any]:
    """``--set-option key=value`` pairs (values parsed as JSON when possible)."""
    out: dict[str, Any] = {}
    for p in pairs or []:
        if "=" not in p:
            raise ConfigError(f"option {p!r}: expected KEY=VALUE.")
        k, v = p.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


# -- render -------------------------------------------------------------------------------

def render_build(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import render_preset
    from bsdpipe.vision.render import render_stage

    if args.n is not None and args.n < 1:
        raise InputError(f"--n {args.n}: render at least 1 location (leave --n out for all).")
    over = _overrides(args.option)
    if args.seed is not None:
        over["seed"] = args.seed
    if args.size:
        w = int(args.size)
        over.update(width=w, height=w // 2)
    cfg = render_preset(args.preset, **over)
    name = args.set or f"render-{args.preset}"
    if name == "default":
        raise InputError("render --set default: 'default' is the name of the unnamed panorama set "
                         "(ingest-panoramas without --set); choose another name, e.g. "
                         f"render-{args.preset} (the default).")
    from bsdpipe.vision.panorama import stage_name

    stage_name(name)  # the same name is the panorama set's: check it before rendering
    v = _version(args)
    if args.views:
        from bsdpipe.vision.viewsets import render_view_set

        info = render_view_set(v, cfg, _crop(args), name=name, n=args.n, workers=args.workers)
        return {"city": args.city, "set": name, "preset": args.preset, "folder": info["path"],
                "panoramas": info["ingested"], "size": [info["crop"]["size"]] * 2,
                "crop": info["crop"], "panoramas_per_s": info["captures_per_s"],
                "render_seconds": info["render_seconds"], "scene_seconds": info["scene_seconds"],
                "scene": info["scene"], "next": f"bsdpipe train --set {name} ...",
                "credit": info["credit"]}
    info = render_stage(v, cfg, name=name, n=args.n, workers=args.workers)
    return {"city": args.city, "set": name, "preset": args.preset, "folder": info["folder"],
            "panoramas": info["panoramas"], "size": info["size"],
            "panoramas_per_s": info["panoramas_per_s"], "render_seconds": info["render_seconds"],
            "scene_seconds": info["scene_seconds"], "scene": info["scene"],
            "next": f"bsdpipe ingest-panoramas --city {args.city} --rendered {name}",
            "credit": info["credit"]}


def _crop(args) -> Any:
    from bsdpipe.core.vision_config import CROP_GEOMETRIES, CropConfig

    if args.crop_geometry not in CROP_GEOMETRIES:
        raise InputError(f"--crop-geometry {args.crop_geometry!r}: choose from "
                         f"{sorted(CROP_GEOMETRIES)}.")
    return CropConfig(size=args.crop_size, **CROP_GEOMETRIES[args.crop_geometry])


def _oracle(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import render_preset
    from bsdpipe.vision.oracle import visibility_report

    cfg = render_preset(args.preset, **_overrides(args.option))
    sizes = tuple(int(s) for s in args.model_sizes.split(","))
    out = visibility_report(_version(args), cfg, _crop(args), n=args.n, seed=args.seed,
                            model_sizes=sizes)
    out.update({"city": args.city, "preset": args.preset,
                "credit": "map data (c) OpenStreetMap contributors, ODbL 1.0"})
    return out


def _oracle_text(r: dict[str, Any]) -> str:
    c = r["crop"]
    lines = [f"{r['city']}: {r['nodes']} nodes, crop {c['size']} px {c['hfov_deg']:g} x "
             f"{c['vfov_deg']:g} deg (centre {c['centre_el_deg']:+g} deg), camera "
             f"{r['camera_height_m']} m; 30 m line {r['line_30m']['rows_below_centre']} rows "
             f"below centre, rows per m {r['line_30m']['rows_per_m']}"]
    for view, row in r["bits"].items():
        for s, v in row.items():
            if isinstance(v, dict):
                lines.append(f"  {view} @{s}px (positive {row['positive']} of {row['labels']}): "
                             + ", ".join(f"{k} {x}" for k, x in v.items()))
    lines.append(f"  {r['credit']}")
    return "\n".join(lines)


def _render_text(r: dict[str, Any]) -> str:
    what = "captures (4 views each)" if r.get("crop") else "panoramas"
    return (f"rendered {r['panoramas']} {what} ({r['size'][0]}x{r['size'][1]}, preset "
            f"{r['preset']}) of {r['city']} into {r['folder']}\n"
            f"  {r['panoramas_per_s']} {what.split()[0]}/s (scene {r['scene_seconds']} s); scene: "
            f"{r['scene']}\n  next: {r['next']}\n  {r['credit']}")


# -- ingest -------------------------------------------------------------------------------

def _ingest(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import CropConfig, SnapConfig
    from bsdpipe.vision.panorama import ingest_panoramas

    v = _version(args)
    if (args.folder is None) == (args.rendered is None):
        raise InputError("ingest-panoramas: pass exactly one of --folder DIR or --rendered SET.")
    set_name = args.set
    if args.rendered is not None:
        from bsdpipe.vision.render import render_folder

        folder = render_folder(v, args.rendered)
        if not folder.is_dir():
            have = sorted({p.name for d in (folder.parent, v.stage_path("renders")) if d.is_dir()
                           for p in d.glob("*") if p.is_dir() and not p.name.startswith(".")})
            raise InputError(f"no rendered set {args.rendered!r} of {v.path} (have "
                             f"{have or 'none'}); run `bsdpipe render --city {args.city} --set "
                             f"{args.rendered}` first.")
        # one name from render to train; a set rendered as `default` (the unnamed panorama
        # set's name) is stored as render-default
        set_name = set_name or (args.rendered if args.rendered != "default" else
                                "render-default")
    else:
        folder = args.folder
    from bsdpipe.core.vision_config import CROP_GEOMETRIES

    geom = dict(CROP_GEOMETRIES.get(args.crop_geometry or "square", {}))
    if args.crop_geometry and args.crop_geometry not in CROP_GEOMETRIES:
        raise InputError(f"--crop-geometry {args.crop_geometry!r}: choose from "
                         f"{sorted(CROP_GEOMETRIES)}.")
    if args.hfov is not None:
        geom["hfov_deg"] = args.hfov
    crop = CropConfig(size=args.crop_size, workers=args.workers, **geom)
    snap = SnapConfig(max_distance_m=args.max_distance, max_heading_diff_deg=args.max_heading_diff)
    info = ingest_panoramas(v, folder, manifest=args.manifest, crop=crop, snap=snap,
                            set_name=set_name)
    secs = info["seconds"] or 1e-9
    return {"city": args.city, "stage": info["stage"], "path": info["path"], "folder": info["folder"],
            "manifest_rows": info["manifest_rows"], "ingested": info["ingested"],
            "rejected": info["rejected"], "reject_reasons": info["reject_reasons"],
            "crops": info["crops"], "seconds": info["seconds"],
            "panoramas_per_s": round(info["manifest_rows"] / secs, 1)}


def _ingest_text(r: dict[str, Any]) -> str:
    lines = [f"{r['city']}/{r['stage']}: {r['ingested']} of {r['manifest_rows']} panoramas "
             f"ingested, {r['rejected']} rejected, {r['crops']} crops, {r['seconds']} s "
             f"({r['panoramas_per_s']}/s)"]
    for k, n in sorted(r["reject_reasons"].items(), key=lambda kv: -kv[1]):
        lines.append(f"  rejected {n:5d}  {k}")
    return "\n".join(lines)


# -- train / classify ---------------------------------------------------------------------

def _train(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import TrainConfig, from_dict
    from bsdpipe.vision.classify import train_classifiers

    over = _overrides(args.option)
    for k in ("arch", "epochs", "input_size", "max_per_class", "seed", "threads", "lr",
              "batch_size", "width", "finetune_blocks", "hidden"):
        val = getattr(args, k, None)
        if val is not None:
            over[k] = val
    if args.layers:
        over["layers"] = tuple(x.strip() for x in args.layers.split(",") if x.strip())
    if args.junction_bands:
        try:
            over["junction_bands"] = tuple(float(x) for x in args.junction_bands.split(",")
                                           if x.strip())
        except ValueError:
            raise InputError(f"train --junction-bands: {args.junction_bands!r} is not a "
                             "comma-separated list of metres, e.g. 10,20,30,45,60.") from None
    train = [c.strip() for c in args.train_cities.split(",") if c.strip()]
    if over.get("arch") == "effnet-lite0":
        from bsdpipe.vision.eyes import train_eyes

        if not args.val_city:
            raise InputError("train --arch effnet-lite0: pass --val-city C (a city held out "
                             "from training that calibrates the heads).")
        cfg = from_dict(TrainConfig, over, "train")
        sets = [x.strip() for x in (args.train_sets or "").split(",") if x.strip()]
        return train_eyes(args.warehouse, train, args.val_city, args.test_city,
                          set_name=args.set, cfg=cfg, name=args.name, test_set=args.test_set,
                          train_sets=sets or None)
    if args.val_city or args.layers or args.finetune_blocks is not None or args.train_sets \
            or args.junction_bands:
        raise InputError("train: --val-city, --layers, --finetune-blocks, --train-sets and "
                         "--junction-bands are for --arch effnet-lite0.")
    cfg = from_dict(TrainConfig, over, "train")
    res = train_classifiers(args.warehouse, train, args.test_city, set_name=args.set,
                            cfg=cfg, name=args.name, test_set=args.test_set)
    return res


def _train_text(r: dict[str, Any]) -> str:
    if r["arch"] == "effnet-lite0":
        return _eyes_text(r)
    lines = [f"model {r['name']} ({r['arch']}, input {r['input_size']}px) trained on "
             f"{', '.join(r['train_cities'])}, tested on {r['test_city']} -> {r['path']}"]
    for task in ("junc", "bgap"):
        m = r["metrics"][task]
        for split in ("test_balanced", "test_all"):
            t = m[split]
            lines.append(
                f"  {task.upper():4s} {split:13s} n={t['n']:5d} acc={t['accuracy']:.3f} "
                f"P1={t['precision_1']:.3f} R1={t['recall_1']:.3f} "
                f"P0={t['precision_0']:.3f} R0={t['recall_0']:.3f}")
        lines.append(f"  {task.upper():4s} train n={m['train']['n']} ({m['train_seconds']:.0f} s)")
    return "\n".join(lines)


def _eyes_text(r: dict[str, Any]) -> str:
    lines = [f"model {r['name']} ({r['arch']}, input {r['input_size']}px, "
             f"{r['config']['finetune_blocks']} backbone blocks trained) trained on "
             f"{', '.join(r['train_cities'])} ({r['train_captures']} captures), calibrated on "
             f"{r['val_city']}, tested on {r['test_city']} -> {r['path']}",
             f"  backbone {r['backbone']['name']} from {r['backbone']['package']} "
             f"{r['backbone']['package_version']} ({r['backbone']['licence']}); "
             f"{r['seconds']['total']:.0f} s; model file {r['model_bytes']:,} bytes",
             "  head        val bal.acc  val ECE   test bal.acc  test ECE"]
    for k, t in r["test"].items():
        v = r["validation"][k]
        lines.append(f"  {k:10s}  {v['balanced_accuracy']:11.3f}  {v['ece']:7.3f}   "
                     f"{t['balanced_accuracy']:12.3f}  {t['ece']:8.3f}")
    lines.append("  (observations estimated from rendered images; ECE after temperature scaling "
                 "fitted on the validation city)")
    return "\n".join(lines)


def _estimate_routes(args) -> dict[str, Any]:
    from bsdpipe.core.vision_config import render_preset
    from bsdpipe.store.warehouse import Warehouse
    from bsdpipe.vision.models import resolve_model
    from bsdpipe.vision.route_estimates import estimate_routes

    over = _overrides(args.option)
    if args.size:
        over.update(width=int(args.size), height=int(args.size) // 2)
    cfg = render_preset(args.preset, **over)
    wh = Warehouse(args.warehouse)
    model_dir = args.model_dir
    if model_dir is None:
        model_dir, _ = resolve_model(wh, args.model, city=args.city, model_city=args.model_city)
    seed = args.seed
    tune_seed = seed + 1000 if args.tuning_seed is None else args.tuning_seed
    name = args.name or f"{Path(model_dir).name}-{args.preset}-s{seed}-n{args.routes}-" \
                        f"t{args.tuning_routes}-L{args.length}"
    res = estimate_routes(wh.current(args.city), model_dir, name, args.routes, args.length, seed,
                          args.tuning_routes, tune_seed, cfg, workers=args.workers,
                          threads=args.threads, precision=args.precision)
    res["city"] = args.city
    res["next"] = (f"bsdpipe evaluate --city {args.city} --preset cityscale --set "
                   f"world.observations=estimated --set world.estimates={name} --set "
                   f"routes.count={args.routes} --set routes.length={args.length} --set "
                   f"routes.seed={seed} --set routes.tuning_count={args.tuning_routes} --set "
                   f"routes.tuning_seed={tune_seed}")
    return res


def _estimate_routes_text(r: dict[str, Any]) -> str:
    s = r["seconds"]
    return (f"{r['city']}: {r['captures']} captures of {r['routes']} test + {r['tuning_routes']} "
            f"tuning routes x {r['length']} rendered and classified -> {r['path']}\n"
            f"  {r['captures_per_s']} captures/s (render {s['render']} s, classify "
            f"{s['classify']} s = {r.get('classify_captures_per_s')} captures/s, scene "
            f"{s['scene']} s)\n"
            f"  bit accuracy (estimated from rendered images): {r['bit_accuracy']}\n"
            f"  next: {r['next']}\n  {r['credit']}")


def _classify(args) -> dict[str, Any]:
    from bsdpipe.vision.classify import classify_city

    return classify_city(args.warehouse, args.city, args.model, set_name=args.set,
                         model_city=args.model_city, model_dir=args.model_dir,
                         name=args.name, threads=args.threads, precision=args.precision)


def _classify_text(r: dict[str, Any]) -> str:
    warn = "".join(f"warning: {w['warning']}\n" for w in r.get("artifact_warnings") or [])
    return warn + (f"{r['city']}: {r['panoramas']} panoramas classified with {r['model']} -> "
            f"{r['path']} ({r['nodes']} nodes, {r['crops_per_s']} crops/s"
            + (f", {r['captures_per_s']} captures/s" if r.get("captures_per_s") else "") + ")\n"
            f"  bit accuracy vs ground truth: {r['bit_accuracy']}\n"
            f"  next: bsdpipe evaluate --city {r['city']} --estimates {r['name']}")


def _figure(args) -> dict[str, Any]:
    import polars as pl

    from bsdpipe.vision.figures import example_figure

    v = _version(args)
    est = None
    if args.estimates:
        from bsdpipe.evaluate.inputs import estimates_path

        est = pl.read_parquet(estimates_path(v, args.estimates))
    pats = [int(x, 2) for x in args.patterns.split(",")] if args.patterns else None
    kw = {"patterns": pats} if pats else {}
    shown = example_figure(v, args.out, set_name=args.set, pano_ids=args.pano, estimates=est,
                           title=args.title or f"{args.city} {args.set or 'panoramas'}",
                           seed=args.seed, **kw)
    return {"out": str(args.out), "panoramas": shown}


def register(sub: argparse._SubParsersAction) -> None:
    p = command(sub, "vision-figure", _figure, "PNG of panoramas with their four crops and "
                "ground-truth bits (and estimates if given)")
    p.add_argument("--city", required=True)
    p.add_argument("--set", help="panorama set (e.g. render-default)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--pano", action="append", help="panorama id (repeatable; default: examples "
                   "of --patterns)")
    p.add_argument("--patterns", help="comma-separated BSDs to show, e.g. 1010,1001,0000")
    p.add_argument("--estimates", help="estimates name to print next to the truth")
    p.add_argument("--title")
    p.add_argument("--seed", type=int, default=0)

    p = command(sub, "render", render_build, "render street-view panoramas of a city from its map "
                "(buildings, roads, occluders; seeded difficulty preset) into <city>/renders/<version>/<set>/",
                _render_text)
    p.add_argument("--city", required=True)
    p.add_argument("--preset", default="default", help="preset: default | hard | train "
                   "(domain randomised) | heldout (randomised, the held-out appearance family)")
    p.add_argument("--views", action="store_true", help="render the four crops of each capture "
                   "directly into the panorama set artifacts/panoramas/<set>/ (no panorama JPEGs, "
                   "no ingest); their geometry from --crop-geometry / --crop-size")
    p.add_argument("--crop-geometry", default="square", help="--views: square (90 x 90 deg) | "
                   "horizon (90 x 40 deg, centred 2 deg below the horizon)")
    p.add_argument("--crop-size", type=int, default=227, help="--views: crop size in px")
    p.add_argument("--set", help="name of the rendered set, kept by ingest-panoramas --rendered "
                   "and used by train --set (default: render-<preset>, e.g. render-default)")
    p.add_argument("--n", type=int, help="render this many locations (seeded sample; default all)")
    p.add_argument("--seed", type=int, help="render seed (default 0)")
    p.add_argument("--size", type=int, help="panorama width in px (height = width / 2; default 1024)")
    p.add_argument("--workers", type=int, default=2, help="render threads (default 2)")
    p.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="override one render config key (repeatable), e.g. cars_per_100m=10")

    p = command(sub, "render-oracle", _oracle, "how much of each BSD label a rendered view can "
                "show: junction openings, their rows from the 30 m line, see-through gaps, per "
                "bit at the model input sizes (reads the render's own geometry)", _oracle_text)
    p.add_argument("--city", required=True)
    p.add_argument("--preset", default="default")
    p.add_argument("--n", type=int, default=300, help="nodes (seeded sample; default 300)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--crop-geometry", default="square", help="square | horizon")
    p.add_argument("--crop-size", type=int, default=227)
    p.add_argument("--model-sizes", default="48,224", help="input sizes the counts are made at")
    p.add_argument("--option", action="append", metavar="KEY=VALUE",
                   help="override one render config key (repeatable), e.g. markings=false")

    p = command(sub, "ingest-panoramas", _ingest, "ingest equirectangular panoramas (folder + "
                "manifest) into panoramas[-<set>]/: snap to graph nodes, cut 4 crops; bad items "
                "go to rejects", _ingest_text)
    p.add_argument("--city", required=True)
    p.add_argument("--folder", type=Path, help="folder of panoramas (+ manifest.csv)")
    p.add_argument("--rendered", help="ingest the rendered set <SET> of the city's current version")
    p.add_argument("--manifest", type=Path, help="manifest CSV/Parquet (default FOLDER/manifest.csv)")
    p.add_argument("--set", help="panorama set name (default: the unnamed set `default`; with "
                   "--rendered SET: SET, the name render gave it)")
    p.add_argument("--crop-size", type=int, default=227)
    p.add_argument("--hfov", type=float, help="crop field of view (default 90)")
    p.add_argument("--crop-geometry", help="square (default: 90 x 90 deg) | horizon (90 x 40 "
                   "deg, centred 2 deg below the horizon)")
    p.add_argument("--max-distance", type=float, default=8.0, help="snap distance tolerance (m)")
    p.add_argument("--max-heading-diff", type=float, default=45.0, help="snap heading tolerance (deg)")
    p.add_argument("--workers", type=int, default=2)
    from bsdpipe.cli._locking import hold_city_lock

    hold_city_lock(p, "ingest-panoramas", create=False)

    p = command(sub, "train", _train, "train DETECT_JUNC and DETECT_BGAP on the panorama crops of "
                "some cities and test on a held-out city -> the test city's model artifact <name> "
                "(artifacts/models/<name>/, kept across rebuilds)",
                _train_text)
    p.add_argument("--train-cities", required=True, help="comma-separated, e.g. munich,monaco,nyc")
    p.add_argument("--test-city", required=True)
    p.add_argument("--set", help="panorama set: the name given to render / ingest-panoramas "
                   "(e.g. render-default); default: the unnamed set `default`")
    p.add_argument("--name", help="model name (default <arch>-<set>)")
    p.add_argument("--arch", choices=["small", "alexnet", "effnet-lite0"],
                   help="small / alexnet: two CNNs from scratch; effnet-lite0: the pretrained "
                   "backbone (from its wheel) with multi-task heads")
    p.add_argument("--val-city", help="effnet-lite0: the city that calibrates the heads "
                   "(held out from training and test)")
    p.add_argument("--test-set", dest="test_set", help="the test city's panorama set (default "
                   "--set; e.g. one rendered with an appearance kept out of training)")
    p.add_argument("--layers", help="effnet-lite0: map layers the heads learn beside the BSD, "
                   "comma-separated (road, oneway, lanes, signals, crossing, tree, shop, height, open)")
    p.add_argument("--finetune-blocks", dest="finetune_blocks", type=int,
                   help="effnet-lite0: the backbone's last blocks trained (0: frozen; default 2)")
    p.add_argument("--train-sets", dest="train_sets", help="effnet-lite0: the training "
                   "cities' panorama sets, comma-separated and pooled (default --set)")
    p.add_argument("--junction-bands", dest="junction_bands", help="effnet-lite0: band "
                   "edges in metres of the auxiliary junction-distance head, comma-separated "
                   "(e.g. 10,20,30,45,60; default: the train config's)")
    p.add_argument("--hidden", type=int, help="effnet-lite0: crop embedding width (default 256)")
    p.add_argument("--epochs", type=int)
    p.add_argument("--input-size", dest="input_size", type=int)
    p.add_argument("--max-per-class", dest="max_per_class", type=int)
    p.add_argument("--batch-size", dest="batch_size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--width", type=float)
    p.add_argument("--seed", type=int)
    p.add_argument("--threads", type=int)
    p.add_argument("--option", action="append", metavar="KEY=VALUE")

    p = command(sub, "classify", _classify, "classify every panorama of a city with a trained "
                "model -> the city's estimates artifact <name> (node_id, bsd, p_front..p_right)",
                _classify_text)
    p.add_argument("--city", required=True)
    p.add_argument("--model", required=True, help="model name (`bsdpipe models list`) or `best`")
    p.add_argument("--model-city", help="city whose artifacts hold the model (default --city)")
    p.add_argument("--model-dir", type=Path, help="a model folder anywhere (overrides --model-city)")
    p.add_argument("--set", help="panorama set (default: panoramas)")
    p.add_argument("--name", help="estimates name (default: the model name)")
    p.add_argument("--threads", type=int, default=1, help="classification threads (a "
                   "multi-task model: worker threads of one torch thread each; default 1)")
    precision_arg(p)

    p = command(sub, "estimate-routes", _estimate_routes, "render and classify every capture of "
                "the city-scale evaluation's test and tuning routes -> the city's route-estimates "
                "artifact (read by `evaluate --preset cityscale --set world.observations=estimated`)",
                _estimate_routes_text)
    p.add_argument("--city", required=True)
    p.add_argument("--model", help="a multi-task model name (`bsdpipe models list`) or `best`")
    p.add_argument("--model-city", help="city whose artifacts hold the model")
    p.add_argument("--model-dir", type=Path, help="a model folder anywhere")
    p.add_argument("--routes", type=int, default=150, help="test routes (default 150)")
    p.add_argument("--tuning-routes", dest="tuning_routes", type=int, default=100,
                   help="tuning routes (default 100)")
    p.add_argument("--length", type=int, default=200, help="captures per route (default 200)")
    p.add_argument("--seed", type=int, default=3, help="test routes' seed (default 3)")
    p.add_argument("--tuning-seed", dest="tuning_seed", type=int,
                   help="tuning routes' seed (default seed + 1000)")
    p.add_argument("--preset", default="default", help="render appearance preset")
    p.add_argument("--size", type=int, help="panorama width in px (default the preset's)")
    p.add_argument("--name", help="artifact name (default from the model, preset and routes)")
    p.add_argument("--workers", type=int, default=2, help="render threads (default 2)")
    p.add_argument("--threads", type=int, default=1, help="classification threads (worker "
                   "threads of one torch thread each; default 1)")
    precision_arg(p)
    p.add_argument("--option", action="append", metavar="KEY=VALUE", help="render option")
