"""``bsdpipe bench build``: the whole city build and the route stage alone, timed in fresh
processes: wall time, peak RSS, bytes on disk per route. Medians over the runs (peak RSS:
the maximum over runs).

- ``build``: ``python -m bsdpipe build --force`` into a throw-away warehouse (OSM ->
  published version: map, graph + BSDs, route passes, publish). Wall time includes
  interpreter start and imports; peak RSS is the child's ``ru_maxrss`` (``os.wait4``).
- ``routes``: ``python -m bsdpipe.benchmarks.build`` on a copy of the graph stage that the
  first build wrote: ``stages.passes.build_routes`` only (count, passes), reporting its own
  count / search-sort-write split.

Targets (2-core machine): whole build <= 60 s, peak RSS <= 2 GB, <= 16 B/route.
``--city london-service`` means the registry city ``london`` with service roads.
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bsdpipe.cli import command

TARGET_BUILD_S = 60.0
TARGET_RSS_MB = 2048.0
TARGET_BYTES_PER_ROUTE = 16.0


def _run_child(argv: list[str], env: dict[str, str] | None = None
               ) -> tuple[float, float, str, str, int]:
    """Run a fresh process; (wall s, peak RSS MB, stdout, stderr, returncode)."""
    t0 = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        proc = subprocess.Popen(argv, stdout=out, stderr=err, env=env)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        return wall, ru.ru_maxrss / 1024.0, out.read(), err.read(), proc.returncode


def _child_routes(version_path: str, cfg_json: str, workers: int) -> dict[str, Any]:
    """One route-stage repetition (runs inside the fresh process)."""
    import resource

    t_imp = time.perf_counter()
    from bsdpipe.core.config import Config
    from bsdpipe.core.progress import set_enabled
    from bsdpipe.stages import routes as R
    from bsdpipe.store.warehouse import Version

    set_enabled(False)
    imports_s = time.perf_counter() - t_imp
    v = Version(Path(version_path))
    cfg = Config.from_dict(json.loads(cfg_json))
    t0 = time.perf_counter()
    from bsdpipe.stages.passes import build_routes

    build_routes(v, cfg, workers=workers)
    wall = time.perf_counter() - t0
    info = R.routes_info(v)
    du = R.disk_usage(v)
    return {"imports_s": imports_s, "stage_s": wall, "enumerate_s": info["count_seconds"],
            "write_s": info["write_seconds"], "routes": info["total"], "bytes": du["bytes"],
            "bytes_per_route": du["bytes_per_route"], "max_path_bits": info["max_path_bits"],
            "files": info["files"],
            "per_length": {n: info["lengths"].get(str(n), {}).get("rows")
                           for n in (5, 10, 20, 30, 40)},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _median(xs: list[float]) -> float:
    return round(statistics.median(xs), 3)


def run_benchmark(city: str, osm: str | Path | None = None, cfg_args: list[str] | None = None,
                  runs: int = 3, workers: int = 2, stages: str = "both",
                  keep: str | Path | None = None) -> dict[str, Any]:
    import argparse

    from bsdpipe.cli._common import add_config_args, config_from_args
    from bsdpipe.core.errors import InputError
    from bsdpipe.ingest.data import locate_extract

    base, service = city, False
    if city.endswith("-service"):
        base, service = city[: -len("-service")], True
    osm_path = Path(locate_extract(base, explicit=osm, download=False)) if osm else \
        Path(locate_extract(base, download=False))
    cfg_args = list(cfg_args or []) + (["--service"] if service else [])
    p = argparse.ArgumentParser()
    add_config_args(p)
    cfg = config_from_args(p.parse_args(cfg_args))
    if runs < 1:
        raise InputError(f"`runs` must be >= 1, got {runs}.")
    tmp = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="bsdpipe-bench-build-"))
    tmp.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    result: dict[str, Any] = {"city": city, "osm": str(osm_path), "service": service,
                              "workers": workers, "runs": runs,
                              "config_routes": cfg.to_dict()["routes"],
                              "targets": {"build_s": TARGET_BUILD_S, "peak_rss_mb": TARGET_RSS_MB,
                                          "bytes_per_route": TARGET_BYTES_PER_ROUTE}}
    try:
        builds = []
        graph_src = None
        for i in range(runs if stages in ("both", "build") else 1):
            wh = tmp / f"build-{i}"
            shutil.rmtree(wh, ignore_errors=True)
            argv = [sys.executable, "-m", "bsdpipe", "build", "--warehouse", str(wh), "--city",
                    "bench", "--osm", str(osm_path), "--workers", str(workers), "--force",
                    "--json", *cfg_args]
            wall, rss, out, err, rc = _run_child(argv, env)
            if rc != 0:
                raise InputError(f"bench build: `{' '.join(argv)}` failed (exit {rc}): "
                                 f"{err.strip().splitlines()[-1] if err.strip() else ''}")
            r = json.loads(out)
            from bsdpipe.store.warehouse import Warehouse

            v = Warehouse(wh).current("bench")
            routes_bytes = sum(f.stat().st_size for f in v.stage_path("routes").rglob("*.parquet"))
            builds.append({"wall_s": round(wall, 3), "peak_rss_mb": round(rss, 1),
                           "timings_s": r.get("timings_s"), "routes": r.get("routes_total"),
                           "bytes_per_route": round(routes_bytes / r["routes_total"], 3)})
            graph_src = v.stage_path("graph")
        if stages in ("both", "build"):
            result["build"] = {
                "wall_s": _median([b["wall_s"] for b in builds]),
                "peak_rss_mb": max(b["peak_rss_mb"] for b in builds),
                "routes_s": _median([b["timings_s"]["routes"] for b in builds]),
                "routes": builds[0]["routes"], "bytes_per_route": builds[0]["bytes_per_route"],
                "runs": builds,
            }
        if stages in ("both", "routes"):
            rr = []
            for i in range(runs):
                vdir = tmp / f"routes-{i}"
                shutil.rmtree(vdir, ignore_errors=True)
                vdir.mkdir()
                shutil.copytree(graph_src, vdir / "graph")
                (vdir / "manifest.json").write_text(json.dumps(
                    {"schema_version": _schema_version(), "city": "bench"}))
                argv = [sys.executable, "-m", "bsdpipe.benchmarks.build", str(vdir),
                        json.dumps(cfg.to_dict()), str(workers)]
                wall, rss, out, err, rc = _run_child(argv, env)
                if rc != 0:
                    raise InputError(f"bench build: route stage child failed (exit {rc}): "
                                     f"{err.strip().splitlines()[-1] if err.strip() else ''}")
                c = json.loads(out.strip().splitlines()[-1])
                c.update(process_wall_s=round(wall, 3), process_peak_rss_mb=round(rss, 1))
                rr.append(c)
                shutil.rmtree(vdir, ignore_errors=True)
            result["routes"] = {
                "stage_s": _median([c["stage_s"] for c in rr]),
                "enumerate_s": _median([c["enumerate_s"] for c in rr]),
                "write_s": _median([c["write_s"] for c in rr]),
                "process_wall_s": _median([c["process_wall_s"] for c in rr]),
                "peak_rss_mb": max(c["process_peak_rss_mb"] for c in rr),
                "routes": rr[0]["routes"], "bytes": rr[0]["bytes"],
                "bytes_per_route": round(rr[0]["bytes_per_route"], 3),
                "max_path_bits": rr[0]["max_path_bits"], "files": rr[0]["files"],
                "per_length": rr[0]["per_length"], "runs": rr,
            }
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)
    met = {}
    if "build" in result:
        met["build_s"] = result["build"]["wall_s"] <= TARGET_BUILD_S
        met["peak_rss_mb"] = result["build"]["peak_rss_mb"] <= TARGET_RSS_MB
        met["bytes_per_route"] = result["build"]["bytes_per_route"] <= TARGET_BYTES_PER_ROUTE
    if "routes" in result:
        met["bytes_per_route"] = result["routes"]["bytes_per_route"] <= TARGET_BYTES_PER_ROUTE
        met.setdefault("peak_rss_mb", result["routes"]["peak_rss_mb"] <= TARGET_RSS_MB)
    result["targets_met"] = met
    try:
        result["load_avg_1m"] = round(os.getloadavg()[0], 2)
    except OSError:
        pass
    return result


def _schema_version() -> int:
    from bsdpipe.store.warehouse import SCHEMA_VERSION

    return SCHEMA_VERSION


def _render(r: dict[str, Any]) -> str:
    lines = [(f"bench build: {r['city']} ({r['osm']}), {r['runs']} run(s), {r['workers']} "
              f"workers, load avg {r.get('load_avg_1m')}")]
    if "build" in r:
        b = r["build"]
        lines.append(f"  whole build  {b['wall_s']:8.2f} s (target {TARGET_BUILD_S:.0f})  peak RSS "
                     f"{b['peak_rss_mb']:7.0f} MB (target {TARGET_RSS_MB:.0f})  routes step "
                     f"{b['routes_s']:.2f} s")
        lines.append(f"               {b['routes']:,} routes, {b['bytes_per_route']:.2f} B/route")
    if "routes" in r:
        s = r["routes"]
        lines.append(f"  route stage  {s['stage_s']:8.2f} s (count {s['enumerate_s']:.2f}, "
                     "passes: search, sort, write "
                     f"{s['write_s']:.2f}; process {s['process_wall_s']:.2f})  peak RSS "
                     f"{s['peak_rss_mb']:7.0f} MB")
        lines.append(f"  routes       {s['routes']:,} in {s['files']} files, {s['bytes']:,} B = "
                     f"{s['bytes_per_route']:.2f} B/route (target {TARGET_BYTES_PER_ROUTE:.0f}), "
                     f"path codes <= {s['max_path_bits']} bits")
        lines.append("  per length   " + "  ".join(f"n={k}:{v}"
                                                   for k, v in s["per_length"].items()))
    lines.append("  targets met: " + ", ".join(f"{k}={'yes' if v else 'NO'}"
                                             for k, v in r["targets_met"].items()))
    lines.append("  map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def _handler(args) -> dict[str, Any]:
    cfg_args = []
    for flag, val in (("--preset", args.preset), ("--config", args.config),
                      ("--max-len", args.max_len)):
        if val is not None:
            cfg_args += [flag, str(val)]
    return run_benchmark(args.city, args.osm, cfg_args, runs=args.runs, workers=args.workers,
                         stages=args.stages, keep=args.keep_dir)


def register(sub) -> None:
    p = command(sub, "build", _handler, "time the whole build and the route stage in fresh "
                "processes: wall time, peak RSS, bytes per route", _render)
    p.add_argument("--city", default="london-service",
                   help="registry city, '-service' suffix for service roads "
                        "(default london-service)")
    p.add_argument("--osm", type=Path, help="OSM extract (default: the registry city's file)")
    p.add_argument("--runs", type=int, default=3, help="repetitions (medians reported)")
    p.add_argument("--workers", type=int, default=2, help="route shard threads")
    p.add_argument("--stages", choices=("both", "build", "routes"), default="both",
                   help="what to time (routes needs one build for its graph stage)")
    p.add_argument("--preset", default=None, help="config preset (default paper)")
    p.add_argument("--config", type=Path, default=None, help="TOML config overrides")
    p.add_argument("--max-len", type=int, default=None, help="longest route M")
    p.add_argument("--keep-dir", type=Path, default=None,
                   help="keep the throw-away warehouses in this folder")


if __name__ == "__main__":  # the route-stage child: python -m bsdpipe.benchmarks.build V CFG W
    print(json.dumps(_child_routes(sys.argv[1], sys.argv[2], int(sys.argv[3])), default=str))
