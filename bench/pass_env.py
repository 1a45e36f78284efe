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


def _child(a) -> int:
    from bsdpipe import stitching
    from bsdpipe.stages import passtasks

    p = stitching.plan_stitch(a.out, a.city, a.sources.split(","), a.tiles)
    n = passtasks.pass_count(p.version, p.cfg)
    t = time.perf_counter()
    for i in range(n):
        shutil.rmtree(passtasks.build_pass(p.version, p.cfg, i))
    print(json.dumps({"passes": n, "seconds": round(time.perf_counter() - t, 2)}))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sources-warehouse", type=Path)
    ap.add_argument("--sources", default="london")
    ap.add_argument("--tiles", type=int, default=24)
    ap.add_argument("--city", default="pass-env")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--env", action="append", default=[],
                    help="none, or NAME=VALUE[,NAME=VALUE...] (repeatable)")
    ap.add_argument("--rounds", type=int, default=1)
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
    p = stitching.plan_stitch(a.out, a.city, a.sources.split(","), a.tiles)
    stitching.step_graph(p)
    plan = passtasks.plan(p.version, p.cfg, workers=2)
    base = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    envs = a.env or ["none"]
    rows = []
    for rnd in range(a.rounds):
        for spec in envs:
            env = dict(base)
            if spec != "none":
                env.update(kv.split("=", 1) for kv in spec.split(","))
            cmd = [sys.executable, __file__, "--child", "--out", str(a.out), "--city", a.city,
                   "--sources", a.sources, "--tiles", str(a.tiles)]
            load = os.getloadavg()[0]
            t = time.perf_counter()
            proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE)
            _, status, ru = os.wait4(proc.pid, 0)
            out = proc.stdout.read().decode()
            proc.stdout.close()
            if os.waitstatus_to_exitcode(status) != 0:
                raise SystemExit(f"env {spec}: the child failed")
            row = {"round": rnd, "env": spec, "wall_s": round(time.perf_counter() - t, 2),
                   "user_s": round(ru.ru_utime, 2), "sys_s": round(ru.ru_stime, 2),
                   "minor_faults": ru.ru_minflt, "peak_rss_mb": round(ru.ru_maxrss / 1024, 1),
                   "passes": json.loads(out.strip().splitlines()[-1])["passes"],
                   "load_avg": round(load, 2)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    res = {"city": a.city, "tiles": a.tiles, "routes": sum(plan["rows_per_length"]),
           "pass_rows_limit": plan["pass_rows_limit"], "runs": rows}
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
