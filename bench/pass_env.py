"""The route pass tasks of a stitched city run in one child process per environment, side by
side: user / system CPU seconds, minor page faults and peak RSS of each child (``os.wait4``),
e.g. with and without the malloc setting a Dask nanny gives its workers:

    python bench/pass_env.py --sources-warehouse WH --sources london --tiles 24 --out DIR \\
        --env none --env MALLOC_TRIM_THRESHOLD_=65536 \\
        --env MALLOC_TRIM_THRESHOLD_=67108864,MALLOC_MMAP_THRESHOLD_=33554432 --rounds 2

The stitched city's graph and pass plan are made once in ``DIR`` (``bsdpipe.stitching``,
``stages.passtasks.plan``; ``--sources-warehouse``'s cities are linked, not copied); each
child runs every pass of the plan one after another in one thread (``passtasks.build_pass``,
what a single-thread Dask worker runs) and removes its pass folders. ``none``: this process's
environment without any ``MALLOC_*`` variable. Environments alternate within each round.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from pass_timeline import task_breakdown  # noqa: E402


def _claim(claims: Path | None, n: int):
    """Pass indexes in plan order; with a claims folder, only those this child claims first
    (an exclusive create per pass: the children share the passes as a task queue does)."""
    for i in range(n):
        if claims is not None:
            try:
                os.close(os.open(claims / f"{i:05d}", os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                continue
        yield i


def _child(a) -> int:
    from bsdpipe import stitching
    from bsdpipe.stages import passtasks

    p = stitching.plan_stitch(a.out, a.city, a.sources.split(","), a.tiles,
                              memory_mb=a.memory_mb)
    n = passtasks.pass_count(p.version, p.cfg)
    t = time.perf_counter()
    tasks = []
    for i in _claim(a.claims, n):
        f = passtasks.build_pass(p.version, p.cfg, i, workers=a.threads)
        d = json.loads((f / "done.json").read_text())
        tasks.append({"pass": i, "rows": d["rows"], **d["task"]})
        shutil.rmtree(f)
    print(json.dumps({"passes": n, "seconds": round(time.perf_counter() - t, 2),
                      "tasks": tasks}))
    return 0


def _layout(spec: str) -> tuple[int, int]:
    procs, threads = spec.split("x")
    return int(procs), int(threads)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sources-warehouse", type=Path)
    ap.add_argument("--sources", default="london")
    ap.add_argument("--tiles", type=int, default=24)
    ap.add_argument("--city", default="pass-env")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--env", action="append", default=[],
                    help="none, or NAME=VALUE[,NAME=VALUE...] (repeatable)")
    ap.add_argument("--layout", action="append", default=[],
                    help="PxT: P child processes at once, T pass threads each, sharing the "
                         "passes in plan order (default 1x1; repeatable, alternated)")
    ap.add_argument("--memory-mb", type=int, default=4096)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--claims", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        return _child(a)
    from bsdpipe import stitching
    from bsdpipe.stages import passtasks

    a.out.mkdir(parents=True, exist_ok=True)
    for name in a.sources.split(","):
        if not (a.out / name).exists():
            os.symlink((a.sources_warehouse / name).resolve(), a.out / name)
    p = stitching.plan_stitch(a.out, a.city, a.sources.split(","), a.tiles,
                              memory_mb=a.memory_mb)
    stitching.step_graph(p)
    plan = passtasks.plan(p.version, p.cfg, workers=2)
    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    runs = [(e, lay) for e in (a.env or ["none"]) for lay in (a.layout or ["1x1"])]
    rows = []
    for rnd in range(a.rounds):
        for spec, lay in runs:
            env = dict(base)
            if spec != "none":
                env.update(kv.split("=", 1) for kv in spec.split(","))
            procs, threads = _layout(lay)
            claims = a.out / f"claims-{rnd}-{spec}-{lay}".replace(",", "_").replace("=", "_")
            shutil.rmtree(claims, ignore_errors=True)
            claims.mkdir()
            cmd = [sys.executable, __file__, "--child", "--out", str(a.out), "--city", a.city,
                   "--sources", a.sources, "--tiles", str(a.tiles), "--memory-mb",
                   str(a.memory_mb), "--threads", str(threads), "--claims", str(claims)]
            load = os.getloadavg()[0]
            t = time.perf_counter()
            kids = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE)
                    for _ in range(procs)]
            per = []
            for proc in kids:
                _, status, ru = os.wait4(proc.pid, 0)
                out = proc.stdout.read().decode()
                proc.stdout.close()
                if os.waitstatus_to_exitcode(status) != 0:
                    raise SystemExit(f"env {spec} layout {lay}: a child failed")
                per.append((ru, json.loads(out.strip().splitlines()[-1])))
            shutil.rmtree(claims, ignore_errors=True)
            tasks = [tk for _, o in per for tk in o["tasks"]]
            row = {"round": rnd, "env": spec, "layout": lay,
                   "wall_s": round(time.perf_counter() - t, 2),
                   "user_s": round(sum(ru.ru_utime for ru, _ in per), 2),
                   "sys_s": round(sum(ru.ru_stime for ru, _ in per), 2),
                   "minor_faults": sum(ru.ru_minflt for ru, _ in per),
                   "peak_rss_mb": round(max(ru.ru_maxrss for ru, _ in per) / 1024, 1),
                   "passes": per[0][1]["passes"], "load_avg": round(load, 2),
                   "tasks": task_breakdown(tasks)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    res = {"city": a.city, "tiles": a.tiles, "routes": sum(plan["rows_per_length"]),
           "pass_rows_limit": plan["pass_rows_limit"], "runs": rows}
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
