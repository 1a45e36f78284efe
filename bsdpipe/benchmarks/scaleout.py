"""``bsdpipe bench scaleout``: the task-parallel speed-up of a city build with 1 vs 2 workers,
measured side by side in one run.

Every repetition builds the city from scratch (into a throw-away warehouse) four times, in
alternating order (1, 2 workers; then 2, 1 on the next repetition) so that machine-load drift
hits both sides alike:

- ``process``: map and graph in this process, the pass plan (``passtasks.plan``), then the
  pass tasks (``passtasks.build_pass``: search, sort and write of a pass's partitions) on a
  ``ProcessPoolExecutor(N)`` (spawned workers: true parallelism, no shared GIL, the way a Dask
  cluster runs them), ``passtasks.finalize``, publish. The pool is started and warmed (every
  worker imported ``bsdpipe.stages.passtasks``) before the route stage clock starts; its
  start-up time is reported on its own and counted in the whole build.
- ``thread``: ``build.build_city(workers=N)``, exactly what ``bsdpipe build --workers N`` runs
  (one pass plan, each pass searched by N threads).

Reported per mode and N: medians of the route stage (enumerate = the pass tasks or the
passes' count and search, write = finalize or the passes' sort and write) and
the whole build, and its CPU time (this process + reaped pool workers; ``cores`` = CPU / wall:
how many cores the build actually got); ratios 1-worker / 2-worker (of the medians, and the median of the per-repetition
pair ratios); the 1-minute load average before every build (the machine is shared: a speed-up
needs a free second core). The published routes of every mode are checked to have the same
content hash.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import shutil
import statistics
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from bsdpipe.cli import command

MODES = ("process", "thread")


def _warm(_: int) -> int:
    """Pool warm-up job: import the route module in the worker."""
    from bsdpipe.core.progress import set_enabled
    from bsdpipe.stages import passtasks  # noqa: F401

    set_enabled(False)
    time.sleep(0.2)  # keep this worker busy so the next warm-up job starts another one
    return os.getpid()


def _pass_job(version_path: str, cfg_dict: dict, index: int) -> tuple[str, int]:
    """One pass task in a pool worker; returns (pass folder, worker pid)."""
    from bsdpipe.core.config import Config
    from bsdpipe.stages import passtasks
    from bsdpipe.store.warehouse import Version

    out = passtasks.build_pass(Version(Path(version_path)), Config.from_dict(cfg_dict), index)
    return str(out), os.getpid()


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and its reaped children so far."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _load1() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _build_process(wh: Path, osm: Path, cfg, bbox, workers: int) -> dict[str, Any]:
    from bsdpipe import build
    from bsdpipe.stages import passtasks

    t0 = time.perf_counter()
    plan = build.plan_build(wh, "bench", osm, cfg, bbox, force=True)
    build.start(plan)
    t = time.perf_counter()
    build.step_map(plan)
    t_map = time.perf_counter() - t
    t = time.perf_counter()
    build.step_graph(plan)
    t_graph = time.perf_counter() - t
    v = plan.version
    t = time.perf_counter()
    n = passtasks.pass_count(v, cfg, workers=workers)
    t_count = time.perf_counter() - t
    cfg_dict = cfg.to_dict()
    t = time.perf_counter()
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
        warm_pids = set(ex.map(_warm, range(workers)))
        t_pool = time.perf_counter() - t
        t = time.perf_counter()
        res = list(ex.map(_pass_job, [str(v.path)] * n, [cfg_dict] * n, range(n)))
        t_enum = time.perf_counter() - t + t_count
    task_pids = {pid for _, pid in res}
    t = time.perf_counter()
    passtasks.finalize(v, cfg, [Path(f) for f, _ in res])
    t_write = time.perf_counter() - t
    build.record_timing(plan, "routes", t_enum + t_write)
    build.record_timing(plan, "total", time.perf_counter() - t0)
    pub = build.step_publish(plan)
    total = time.perf_counter() - t0
    return {"map_s": t_map, "graph_s": t_graph, "pool_start_s": t_pool, "enumerate_s": t_enum,
            "write_s": t_write, "routes_s": t_enum + t_write, "total_s": total, "tasks": n,
            "pool_processes": len(warm_pids), "task_processes": len(task_pids),
            "version": pub}


def _build_thread(wh: Path, osm: Path, cfg, bbox, workers: int) -> dict[str, Any]:
    from bsdpipe import build
    from bsdpipe.stages import routes
    from bsdpipe.store.warehouse import Warehouse

    t0 = time.perf_counter()
    build.build_city(wh, "bench", osm, cfg, bbox, workers=workers, force=True)
    total = time.perf_counter() - t0
    v = Warehouse(wh).current("bench")
    tm = v.manifest().get("timings") or {}
    info = routes.routes_info(v)
    write = float(info["write_seconds"])
    return {"map_s": tm.get("map"), "graph_s": tm.get("graph"),
            "enumerate_s": float(tm["routes"]) - write, "write_s": write,
            "routes_s": float(tm["routes"]), "total_s": total,
            "tasks": info.get("n_passes"),
            "version": v}


def _median(xs: list[float]) -> float:
    return round(statistics.median(xs), 3)


def _summary(reps: list[dict[str, Any]]) -> dict[str, Any]:
    keys = [k for k in ("map_s", "graph_s", "pool_start_s", "enumerate_s", "write_s",
                        "routes_s", "total_s", "cpu_s", "cores_used") if reps[0].get(k) is not None]
    return {k: _median([r[k] for r in reps]) for k in keys}


def run_benchmark(city: str = "london", osm: str | Path | None = None, service: bool = False,
                  runs: int = 3, max_len: int | None = None,
                  memory_mb: int | None = None, modes: tuple[str, ...] = MODES,
                  keep: str | Path | None = None,
                  tmp_dir: str | Path | None = None) -> dict[str, Any]:
    from bsdpipe.build import default_bbox
    from bsdpipe.core.config import preset
    from bsdpipe.core.errors import InputError
    from bsdpipe.core.progress import Progress
    from bsdpipe.ingest.data import locate_extract
    from bsdpipe.stages import routes

    if runs < 1:
        raise InputError(f"bench scaleout: `runs` must be >= 1, got {runs}.")
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise InputError(f"bench scaleout: unknown mode(s) {bad}; choose from {list(MODES)}.")
    osm_path = Path(locate_extract(city, explicit=osm, download=False)) if osm else \
        Path(locate_extract(city, download=False))
    bbox = default_bbox(city, osm_path)
    cfg = preset("paper-service" if service else "paper")
    if service and "service" not in cfg.map.road_classes:
        cfg = cfg.replace(map={"road_classes": [*cfg.map.road_classes, "service"]})
    over: dict[str, Any] = {}
    if max_len is not None:
        over["max_len"] = max_len
    if memory_mb is not None:
        over["memory_mb"] = memory_mb
    if over:
        cfg = cfg.replace(routes=over)
    if tmp_dir is not None and not Path(tmp_dir).is_dir():
        raise InputError(f"bench scaleout: `tmp_dir` {tmp_dir}: no such folder; pass an existing "
                         "folder (e.g. /dev/shm to keep disk I/O out of the timings).")
    tmp = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="bsdpipe-bench-scaleout-",
                                                        dir=tmp_dir))
    tmp.mkdir(parents=True, exist_ok=True)
    reps: dict[str, dict[int, list[dict[str, Any]]]] = {m: {1: [], 2: []} for m in modes}
    hashes: dict[str, str] = {}
    loads: list[float] = []
    fns = {"process": _build_process, "thread": _build_thread}
    prog = Progress(runs * 2 * len(modes), "bench scaleout: builds")
    try:
        for i in range(runs):
            order = (1, 2) if i % 2 == 0 else (2, 1)
            for mode in modes:
                for w in order:
                    wh = tmp / f"{mode}-{w}-{i}"
                    shutil.rmtree(wh, ignore_errors=True)
                    routes.write.GRAPH_CACHE.clear()  # no graph arrays carried between builds
                    load = _load1()
                    c0 = _cpu_s()
                    r = fns[mode](wh, osm_path, cfg, bbox, w)
                    r["cpu_s"] = _cpu_s() - c0  # pool workers are reaped inside the build
                    r["cores_used"] = r["cpu_s"] / r["total_s"]
                    v = r.pop("version")
                    key = f"{mode}-{w}"
                    if key not in hashes:
                        hashes[key] = routes.content_hash(v)
                        r["routes"] = routes.routes_info(v)["total"]
                    r.update(run=i, load_avg_1m=load)
                    if load is not None:
                        loads.append(load)
                    reps[mode][w].append({k: (round(x, 3) if isinstance(x, float) else x)
                                          for k, x in r.items()})
                    if not keep:
                        shutil.rmtree(wh, ignore_errors=True)
                    prog.update()
        prog.close()
    finally:
        if not keep:
            shutil.rmtree(tmp, ignore_errors=True)

    first = next(iter(reps.values()))[1][0]
    result: dict[str, Any] = {
        "city": city, "osm": str(osm_path), "service": service, "runs": runs,
        "cpu_count": os.cpu_count(), "build_folder": str(tmp.parent if not keep else tmp),
        "max_len": cfg.routes.max_len,
        "tasks": first["tasks"],
        "routes": first.get("routes"),
        "same_content": len(set(hashes.values())) == 1, "content_hashes": hashes,
        "load_avg_1m": {"min": min(loads), "median": _median(loads), "max": max(loads)}
        if loads else None,
    }
    for mode in modes:
        one, two = reps[mode][1], reps[mode][2]
        s1, s2 = _summary(one), _summary(two)
        out: dict[str, Any] = {"workers_1": s1, "workers_2": s2, "speedup": {}}
        for k in ("enumerate_s", "write_s", "routes_s", "total_s"):
            pair = [a[k] / b[k] for a, b in zip(one, two) if b[k] > 0]
            out["speedup"][k.removesuffix("_s")] = {
                "ratio_of_medians": round(s1[k] / s2[k], 3) if s2[k] > 0 else None,
                "median_pair_ratio": _median(pair) if pair else None}
        if mode == "process":
            out["pool_processes"] = {w: sorted({r["task_processes"] for r in reps[mode][w]})
                                     for w in (1, 2)}
        out["runs"] = {"workers_1": one, "workers_2": two}
        result[mode] = out
    # with n tasks over 2 workers the route enumeration can at best gain n / ceil(n / 2)
    n = result["tasks"]
    result["ideal_enumerate_speedup"] = round(n / -(-n // 2), 3)
    return result


def _render(r: dict[str, Any]) -> str:
    la = r.get("load_avg_1m") or {}
    head = (f"bench scaleout: {r['city']}{' +service' if r['service'] else ''} ({r['osm']}), "
            f"{r['runs']} run(s) per side, {r['routes']:,} routes of <= {r['max_len']} nodes, "
            f"{r['tasks']} pass task(s), "
            f"{r['cpu_count']} CPUs, builds in {r['build_folder']}")
    load = (f"  load average (1 min) before each build: min {la.get('min')}, median "
            f"{la.get('median')}, max {la.get('max')}")
    cols = (f"  {'mode':8s} {'workers':>7s} {'enumerate':>10s} {'write':>8s} {'routes':>8s} "
            f"{'pool':>6s} {'build':>8s} {'CPU':>7s} {'cores':>6s}  (medians, seconds)")
    lines = [head, load, cols]
    for mode in MODES:
        if mode not in r:
            continue
        for w in (1, 2):
            s = r[mode][f"workers_{w}"]
            pool = f"{s['pool_start_s']:6.2f}" if "pool_start_s" in s else f"{'-':>6s}"
            lines.append(f"  {mode:8s} {w:7d} {s['enumerate_s']:10.2f} {s['write_s']:8.2f} "
                         f"{s['routes_s']:8.2f} {pool} {s['total_s']:8.2f} {s['cpu_s']:7.2f} "
                         f"{s['cores_used']:6.2f}")
        sp = r[mode]["speedup"]
        lines.append(f"  {mode:8s} {'1 / 2':>7s} " + " ".join(
            f"{sp[k]['ratio_of_medians']:>{wd}.2f}x" for k, wd in
            (("enumerate", 9), ("write", 7), ("routes", 7))) + f" {'':6s} "
            f"{sp['total']['ratio_of_medians']:7.2f}x   (median pair ratio: routes "
            f"{sp['routes']['median_pair_ratio']:.2f}x, build {sp['total']['median_pair_ratio']:.2f}x)")
    lines.append(f"  ideal enumerate speed-up with {r['tasks']} task(s) on 2 workers: "
                 f"{r['ideal_enumerate_speedup']:.2f}x")
    lines.append(f"  same routes content in every mode: {'yes' if r['same_content'] else 'NO'}")
    lines.append("  map data (c) OpenStreetMap contributors, ODbL 1.0")
    return "\n".join(lines)


def _handler(args) -> dict[str, Any]:
    modes = MODES if args.mode == "both" else (args.mode,)
    return run_benchmark(args.city, args.osm, service=args.service, runs=args.runs,
                         max_len=args.max_len, memory_mb=args.memory_mb,
                         modes=modes, keep=args.keep_dir, tmp_dir=args.tmp_dir)


def register(sub) -> None:
    p = command(sub, "scaleout", _handler, "task-parallel build speed-up, 1 vs 2 workers side "
                "by side (process pool and the default thread pool)", _render)
    p.add_argument("--city", default="london", help="registry city (default london)")
    p.add_argument("--osm", type=Path, help="OSM extract (default: the registry city's file)")
    p.add_argument("--service", action="store_true", help="include highway=service roads")
    p.add_argument("--runs", type=int, default=3, help="repetitions per side (medians reported)")
    p.add_argument("--mode", choices=("both", *MODES), default="both",
                   help="process pool, thread pool (bsdpipe build --workers), or both")
    p.add_argument("--max-len", type=int, default=None, help="longest route M (default 40)")
    p.add_argument("--memory-mb", type=int, default=None,
                   help="routes.memory_mb: a pass holds half of it (less: more pass tasks)")
    p.add_argument("--tmp-dir", type=Path, default=None,
                   help="where the throw-away warehouses go (default: the system temp folder; "
                        "/dev/shm keeps disk I/O out of the timings)")
    p.add_argument("--keep-dir", type=Path, default=None,
                   help="build the throw-away warehouses in this folder and keep it")
