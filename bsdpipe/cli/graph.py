"""``bsdpipe graph``: OSM extract -> map + location graph + ground-truth BSDs, published as a
new version of the city (or a capture graph imported from node + edge tables)."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from pathlib import Path
from typing import Any

from bsdpipe.cli import command
from bsdpipe.cli._common import add_config_args, config_from_args
from bsdpipe.core.credit import OSM_ATTRIBUTION

log = logging.getLogger(__name__)
ATTRIBUTION = f"map data {OSM_ATTRIBUTION}"


def graph_digest(input_sha256: list[str], cfg, bbox, kind: str) -> str:
    """Build digest of a graph-only version: inputs + the config sections the graph reads.

    ``kind`` ("osm-graph" / "capture-graph") keeps these versions apart from full builds."""
    blob = json.dumps({"kind": kind, "inputs": input_sha256,
                       "config": cfg.digest("map", "graph", "descriptors"),
                       "bbox": list(bbox) if bbox else None}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _summary(version, skipped: bool) -> dict[str, Any]:
    m = version.manifest()
    st = m.get("stages", {})
    mp, gr = st.get("map") or {}, st.get("graph") or {}
    return {
        "city": m.get("city"), "version": version.name, "path": str(version.path),
        "skipped": skipped, "source": gr.get("source", "osm"),
        "road_km": mp.get("road_km"), "junctions": mp.get("junctions"),
        "buildings": mp.get("buildings"), "segments": mp.get("segments"),
        "locations": gr.get("locations"), "nodes": gr.get("nodes"), "edges": gr.get("edges"),
        "turn_edges": gr.get("turn_edges"), "bsd_histogram": gr.get("bsd_histogram"),
        "crs": gr.get("crs") or mp.get("crs"), "bbox": mp.get("bbox"),
        "attribution": ATTRIBUTION if mp else None,
    }


def _cleanup_failed(version, city, root: Path, root_existed: bool, city_existed: bool) -> None:
    """Remove a build folder this run created and that holds no completed stage."""
    try:
        stages = version.manifest().get("stages") or {}
    except Exception:  # noqa: BLE001 - an unreadable manifest is not worth keeping either
        stages = {}
    if not stages:
        shutil.rmtree(version.path, ignore_errors=True)
        if not city_existed and city.path.is_dir() and \
                not [q for q in city.path.iterdir() if q.name != ".lock"]:
            shutil.rmtree(city.path, ignore_errors=True)  # with the lock file (we hold it)
        if not root_existed and root.is_dir() and not any(root.iterdir()):
            root.rmdir()


def _run(args) -> dict[str, Any]:
    from bsdpipe.core.errors import InputError
    from bsdpipe.store.warehouse import Warehouse, check_city, sha256_file

    check_city(args.city)  # before anything touches the disk
    if args.keep < 1:
        raise InputError(f"--keep {args.keep}: keep at least 1 published version.")
    capture = args.nodes is not None or args.edges is not None
    if capture and args.osm is not None:
        raise InputError("pass either --osm FILE or --nodes FILE --edges FILE, not both.")
    if capture and (args.nodes is None or args.edges is None):
        raise InputError("a capture graph needs both --nodes FILE and --edges FILE.")
    cfg = config_from_args(args)
    bbox = None
    if args.bbox is not None:
        from bsdpipe.ingest.osm import check_bbox

        bbox = check_bbox(args.bbox, "--bbox")
    if capture:
        for what, p in (("--nodes", args.nodes), ("--edges", args.edges)):
            if not Path(p).is_file():
                raise InputError(f"{what} {p}: no such file; pass a .parquet or .csv table.")
        shas = [sha256_file(args.nodes), sha256_file(args.edges)]
        digest = graph_digest(shas, cfg, None, "capture-graph")
    else:
        osm_path = _locate(args)
        shas = [sha256_file(osm_path)]
        digest = graph_digest(shas, cfg, bbox, "osm-graph")

    wh = Warehouse(args.warehouse)
    city = wh.city(args.city)
    published = city.find_published(digest)
    if published is not None and not args.force and city.has_current() and \
            city.current().path == published.path:
        log.info("%s: inputs and config unchanged, current version %s kept", args.city,
                 published.name)
        return _summary(published, skipped=True)
    if not args.force and city.has_current() and city.current().has_stage("routes"):
        cur = city.current()
        raise InputError(
            f"city {args.city!r}: the current version {cur.name} is a full build (with routes); "
            "publishing a graph-only version over it would make search / localise / evaluate "
            f"fail until the next build. Use another --city name (e.g. {args.city}-graph), or "
            "pass --force to publish it anyway.")

    root_existed, city_existed = wh.root.exists(), city.path.exists()
    v = city.build_dir(digest)
    try:
        if capture:
            inputs = {"nodes": {"path": str(Path(args.nodes).resolve()), "sha256": shas[0]},
                      "edges": {"path": str(Path(args.edges).resolve()), "sha256": shas[1]}}
        else:
            inputs = {"osm": {"path": str(Path(osm_path).resolve()), "sha256": shas[0],
                              "bytes": Path(osm_path).stat().st_size}}
        v.update_manifest(config=cfg.to_dict(), inputs=inputs, bbox_arg=list(bbox) if bbox else None,
                          kind="capture-graph" if capture else "osm-graph")
        if capture:
            from bsdpipe.stages.graph import import_stage

            if not v.has_stage("graph"):
                import_stage(v, args.nodes, args.edges, cfg)
        else:
            from bsdpipe.ingest.mapstream import ingest_stage
            from bsdpipe.stages.graph import graph_stage

            if not v.has_stage("map"):
                ingest_stage(v, osm_path, cfg, bbox)
            if not v.has_stage("graph"):
                graph_stage(v, cfg)
    except BaseException:
        _cleanup_failed(v, city, wh.root, root_existed, city_existed)
        raise
    pub = city.publish(v, keep=args.keep)
    return _summary(pub, skipped=False)


def _locate(args) -> Path:
    from bsdpipe.core.errors import InputError

    if args.osm is not None:
        from bsdpipe.ingest.osm import check_osm_path

        return check_osm_path(args.osm)
    try:
        from bsdpipe.ingest.data import locate_extract
    except ImportError:  # pragma: no cover - data.py is optional
        raise InputError("no --osm FILE given; pass the extract to read.") from None
    return Path(locate_extract(args.city, download=not args.no_download).path)


def render(r: dict[str, Any]) -> str:
    head = f"{r['city']} {r['version']}" + (" (unchanged: kept the current version)"
                                           if r["skipped"] else "")
    lines = [head, f"  path: {r['path']}"]
    if r.get("road_km") is not None:
        lines.append(f"  road km    {r['road_km']:10.2f}    crs {r['crs']}")
        lines.append(f"  junctions  {r['junctions']:10d}    bbox {r['bbox']}")
        lines.append(f"  buildings  {r['buildings']:10d}")
    lines.append(f"  locations  {r['locations']:10d}")
    lines.append(f"  nodes      {r['nodes']:10d}")
    lines.append(f"  edges      {r['edges']:10d}    ({r['turn_edges']} with a turn)")
    hist = r.get("bsd_histogram") or {}
    total = sum(hist.values()) or 1
    lines.append("  BSD histogram (FBLR: junction front/back, gap left/right):")
    items = list(hist.items())
    for i in range(0, len(items), 4):
        lines.append("    " + "   ".join(f"{k} {v:6d} ({100 * v / total:4.1f}%)"
                                         for k, v in items[i:i + 4]))
    if r.get("attribution"):
        lines.append(f"  {r['attribution']}")
    return "\n".join(lines)


def register(sub) -> None:
    p = command(sub, "graph", _run,
                "build a city's map + location graph + ground-truth BSDs from an OSM extract "
                "(or import a capture graph) and publish it", render)
    p.add_argument("--city", required=True, help="city name (a plain slug, e.g. london)")
    p.add_argument("--osm", type=Path, help="OSM extract (.osm/.osm.pbf/.osm.bz2); default: the "
                   "registry city's extract ($BSDPIPE_DATA, ../shared/data/osm, cache)")
    p.add_argument("--bbox", help="clip box W,S,E,N in degrees (default: the file header's bbox); a "
                   "negative west edge needs the = form: --bbox=-0.1144,51.5106,-0.0885,51.5223")
    p.add_argument("--nodes", type=Path, help="capture graph node table (.parquet/.csv): node_id, "
                   "location_id, lon, lat, heading_deg, bsd")
    p.add_argument("--edges", type=Path, help="capture graph edge table (.parquet/.csv): src, dst")
    p.add_argument("--keep", type=int, default=3, help="published versions to keep")
    p.add_argument("--force", action="store_true", help="rebuild even if inputs are unchanged")
    p.add_argument("--no-download", action="store_true",
                   help="never download the extract (only local files)")
    add_config_args(p)
    from bsdpipe.cli._locking import hold_city_lock

    hold_city_lock(p, "graph")
