"""A stitched city built one process vs on Dask, side by side, same files:

    python bench/stitch_dask.py --sources-warehouse WH --tiles 120 --modes library,local,external \
        --out DIR --json out.json

Modes (each a whole command under ``/usr/bin/time -v``, into its own warehouse ``DIR/<mode>``
whose source cities are links to ``--sources-warehouse``'s, one city name for all so that the
files' metadata match):

- ``library``: ``bsdpipe stitch --workers 2`` (the pass builder, 2 threads, one process);
- ``local``: ``python flows/stitch_city.py --dask local:2`` (plan, one task per pass, finalize
  on a local cluster of 2 single-thread worker processes; the cluster's start inside);
- ``external``: the same flow given the address of an external ``dask scheduler`` + 2 ``dask
  worker`` commands (``flows.dask_cluster``) and a temporary Prefect server they all use.

Reported per mode: the command's wall time, the build's own wall (``timings_s.total``),
user + sys CPU of the command and its children, the largest process's peak RSS
(``/usr/bin/time``), the largest pass task's peak RSS (manifest ``task_peak_rss_mb``), routes,
files, passes, the partition hash (``bsdpipe.stages.routes.partition_hash``) and, with
``--file-digests``, whether every file is byte-identical to the first mode's. ``tasks``: the
passes' timeline per process (``bench/pass_timeline.py``); ``flow``: a flow run's graph,
count, task submission and wait for its first pass (``pass_timeline.flow_marks``);
``process_cpu``: user, sys and
minor faults of the command's own process and of its Dask workers, before, during and after
the passes (``bench/proc_sampler.py``, sampled every second). ``--keep``
keeps the built warehouses (default: each is removed once compared).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "flows"))

import _prefect_env  # noqa: E402,I001  (Prefect settings first)

sys.path.insert(0, str(REPO / "bench"))
from pass_timeline import flow_marks, task_breakdown  # noqa: E402
from proc_sampler import ProcTreeSampler, at  # noqa: E402


def _role(cmd: str) -> str:
    if "resource_tracker" in cmd:
        return "other"
    if "uvicorn" in cmd or "prefect.server" in cmd or " server start" in cmd:
        return "prefect_server"
    if "stitch_dask.py" in cmd:
        return "bench"
    if "spawn_main" in cmd or "multiprocessing" in cmd:
        return "worker"
    if cmd.startswith("/usr/bin/time"):
        return "time"
    return "main"


def process_split(procs: dict[int, dict], t_first: float | None,
                  t_last: float | None) -> dict:
    """user / sys / minor faults per process role (``main``: the command's own process;
    ``worker``: Dask worker processes; ``prefect_server``: the temporary Prefect server this
    script starts for the flows; ``bench``: this script), before the first pass, during the passes and after
    the last one (sampled every second: the edges are +-1 s)."""
    out: dict = {}
    for p in procs.values():
        role = _role(p["cmd"])
        if role == "time" or not p["samples"]:
            continue
        base = p["samples"][0] if role in ("bench", "prefect_server") else [0, 0.0, 0.0, 0]
        p["samples"] = [[s[0], *(s[k] - base[k] for k in (1, 2, 3))] for s in p["samples"]]
        last = p["samples"][-1]
        cuts = [at(p["samples"], t) for t in (t_first, t_last)] if t_first else []
        r = out.setdefault(role, {"processes": 0, "total": [0.0, 0.0, 0], "before": [0.0, 0.0, 0],
                                  "during": [0.0, 0.0, 0], "after": [0.0, 0.0, 0]})
        r["processes"] += 1
        for k in range(3):
            r["total"][k] += last[k + 1]
            if cuts:
                r["before"][k] += cuts[0][k + 1]
                r["during"][k] += cuts[1][k + 1] - cuts[0][k + 1]
                r["after"][k] += last[k + 1] - cuts[1][k + 1]
    for r in out.values():
        for key in ("total", "before", "during", "after"):
            r[key] = [round(r[key][0], 2), round(r[key][1], 2), int(r[key][2])]
    return out

MODES = ("library", "local", "external")


def _time_v(stderr: str, key: str) -> float | None:
    m = re.search(rf"{re.escape(key)}: ([0-9.:]+)", stderr)
    return None if m is None else m.group(1)


def _digests(path: Path) -> dict[str, str]:
    root = path / "routes"
    out = {}
    for p in sorted(root.rglob("*.parquet")):
        h = hashlib.sha256()
        with open(p, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 22), b""):
                h.update(chunk)
        out[str(p.relative_to(root))] = h.hexdigest()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sources-warehouse", required=True)
    ap.add_argument("--sources", default="london,munich,monaco,nyc")
    ap.add_argument("--tiles", type=int, required=True)
    ap.add_argument("--city", default=None, help="default stitched-<tiles>t")
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--memory-mb", type=int, default=4096)
    ap.add_argument("--out", required=True, help="folder for the per-mode warehouses")
    ap.add_argument("--file-digests", action="store_true")
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    modes = [m for m in a.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise SystemExit(f"--modes: unknown {bad}; choose from {list(MODES)}")
    city = a.city or f"stitched-{a.tiles}t"
    src = Path(a.sources_warehouse).resolve()
    out = Path(a.out)
    common = ["--city", city, "--sources", a.sources, "--tiles", str(a.tiles), "--memory-mb",
              str(a.memory_mb)]
    res: dict = {"tiles": a.tiles, "sources": a.sources, "city": city, "builds": []}
    first_digests = None
    with _prefect_env.shared_api() as url:
        env = {**os.environ, "PREFECT_API_URL": url}
        for mode in modes:
            wh = out / mode
            if wh.exists():
                raise SystemExit(f"{wh} exists: pass another --out or remove it")
            wh.mkdir(parents=True)
            for name in a.sources.split(","):
                os.symlink(src / name, wh / name)
            cluster = None
            if mode == "library":
                cmd = [sys.executable, "-m", "bsdpipe", "stitch", *common, "--warehouse",
                       str(wh), "--workers", "2", "--json", "--partition-hash"]
            else:
                if mode == "external":
                    from flows.dask_cluster import external_cluster

                    cluster = external_cluster(2, env={"PREFECT_API_URL": url}, log_dir=out)
                    c = cluster.__enter__()
                    res["external_cluster_startup_s"] = round(c.startup_s, 2)
                    address = c.address
                else:
                    address = "local:2"
                cmd = [sys.executable, str(REPO / "flows" / "stitch_city.py"), *common,
                       "--warehouse", str(wh), "--dask", address, "--partition-hash"]
            load = round(os.getloadavg()[0], 2)
            t0 = time.perf_counter()
            try:
                proc = subprocess.Popen(["/usr/bin/time", "-v", *cmd], env=env, text=True,
                                        stdout=subprocess.PIPE, stderr=subprocess.PIPE)
                with ProcTreeSampler(os.getpid()) as sampler:  # and the Prefect server
                    stdout, stderr = proc.communicate()
                r = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
            finally:
                if cluster is not None:
                    cluster.__exit__(None, None, None)
            wall = time.perf_counter() - t0
            if r.returncode != 0:
                raise SystemExit(f"{mode}: exit {r.returncode}\n{r.stderr[-4000:]}")
            s = json.loads(r.stdout[r.stdout.index("{"):])
            v = Path(s["path"])
            man = json.loads((v / "manifest.json").read_text())
            ri = man["stages"]["routes"]
            row = {"mode": mode, "command_wall_s": round(wall, 1),
                   "build_wall_s": (s.get("timings_s") or {}).get("total"),
                   "cpu_user_s": float(_time_v(r.stderr, "User time (seconds)")),
                   "cpu_sys_s": float(_time_v(r.stderr, "System time (seconds)")),
                   "max_process_rss_mb": round(int(_time_v(
                       r.stderr, "Maximum resident set size (kbytes)")) / 1024, 1),
                   "task_peak_rss_mb": ri.get("task_peak_rss_mb"),
                   "builder": ri.get("builder"), "passes": ri.get("n_passes"),
                   "routes": ri["total"], "files": ri["files"],
                   "bytes_per_route": ri["bytes_per_route"],
                   "partition_hash": s["partition_hash"],
                   "partition_hash_s": s.get("partition_hash_s"), "load_avg_start": load,
                   "load_avg_end": round(os.getloadavg()[0], 2),
                   "tasks": task_breakdown(ri.get("pass_tasks", []))}
            pt = ri.get("pass_tasks") or []
            row["flow"] = flow_marks(man.get("timings") or {}, pt)
            row["process_cpu"] = process_split(
                sampler.processes(), min((t["start"] for t in pt), default=None),
                max((t["end"] for t in pt), default=None))
            if a.file_digests:
                d = _digests(v)
                if first_digests is None:
                    first_digests = d
                row["files_identical_to_first"] = d == first_digests
            res["builds"].append(row)
            print(json.dumps(row), flush=True)
            if not a.keep and mode != modes[0]:
                shutil.rmtree(wh, ignore_errors=True)
    res["same_partition_hash"] = len({b["partition_hash"] for b in res["builds"]}) == 1
    print(json.dumps({"same_partition_hash": res["same_partition_hash"]}), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
