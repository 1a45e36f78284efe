"""Two processes searching one graph at once, alternated between layouts: ``private:T`` (each
with its own copy of the search kernel's graph arrays, ``passes.csr_arrays``, and T threads)
or ``shared:T`` (both mapping the same ``.npy`` files in ``--scratch``); CPU seconds of each
process's search.

    python bench/graph_share.py --version WH/CITY/vNNNN --scratch DIR --rounds 3 \
        --modes private:1,private:2        # 2 vs 4 search threads on the 2 cores
    python bench/graph_share.py ... --modes private:1,shared:1   # 2 graph copies vs 1

Each child counts the routes of 1..``--depth`` nodes (a pass's search, mode 1: no rows
written) from its own ``--fraction`` of the start nodes (child 0 from the first node, child 1
from the middle; 8 x T ranges over T threads), both starting together.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def _child(a) -> None:
    import numpy as np

    from bsdpipe.stages.passes import csr_arrays
    from bsdpipe.stages.routedfs import FINE, ROW_WORDS, range_pass
    from bsdpipe.stages.routes import graph_for
    from bsdpipe.store.warehouse import Version

    ga = graph_for(Version(a.version), None)
    arrays = csr_arrays(ga)
    if a.mode == "shared":  # the same arrays as views of files every child maps
        views = []
        for k, x in enumerate(arrays[:-1]):
            f = Path(a.scratch) / f"graph-{k}.npy"
            if not f.is_file():
                tmp = f.with_name(f".{f.name}-{os.getpid()}")
                np.save(tmp, x)
                os.replace(tmp, f)
            views.append(np.asarray(np.load(f, mmap_mode="r+")))
        arrays = (*views, arrays[-1])
    n = int(ga.n_nodes)
    lo = int(n * a.child / 2)
    hi = min(n, lo + int(n * a.fraction))
    m = a.depth

    def run(b0: int, b1: int) -> None:
        fc = np.zeros((m, FINE), np.int64)
        range_pass(*arrays, b0, b1, m, 1, fc, np.zeros((1, 1), np.int64),
                   np.empty((0, ROW_WORDS), np.uint64), np.ones(1, np.uint64),
                   np.zeros((1, 1), np.int32))

    run(0, 1)  # the kernel loaded
    time.sleep(max(0.0, a.start_at - time.time()))
    c0, t0 = time.process_time(), time.perf_counter()
    from concurrent.futures import ThreadPoolExecutor
    T = a.threads
    cuts = [lo + (hi - lo) * k // (8 * T) for k in range(8 * T + 1)]
    with ThreadPoolExecutor(T) as ex:
        list(ex.map(lambda k: run(cuts[k], cuts[k + 1]), range(8 * T)))
    print(json.dumps({"cpu_s": round(time.process_time() - c0, 3),
                      "wall_s": round(time.perf_counter() - t0, 3)}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--version", required=True)
    ap.add_argument("--scratch", required=True)
    ap.add_argument("--depth", type=int, default=40)
    ap.add_argument("--fraction", type=float, default=0.25)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--mode", choices=("private", "shared"), help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--modes", default="private,shared")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--start-at", type=float, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child is not None:
        return _child(a)
    Path(a.scratch).mkdir(parents=True, exist_ok=True)
    rows = []
    for rnd in range(a.rounds):
        for mode in a.modes.split(","):
            start = time.time() + 4.0  # both children loaded by then
            kids = [subprocess.Popen([sys.executable, __file__, "--version", a.version,
                                      "--scratch", a.scratch, "--depth", str(a.depth),
                                      "--fraction", str(a.fraction), "--mode", mode.split(":")[0],
                                      "--threads", mode.split(":")[1] if ":" in mode else "1",
                                      "--child", str(k), "--start-at", str(start)],
                                     stdout=subprocess.PIPE, text=True) for k in range(2)]
            outs = [json.loads(k.communicate()[0].strip().splitlines()[-1]) for k in kids]
            row = {"round": rnd, "mode": mode, "load": round(os.getloadavg()[0], 2),
                   "cpu_s": [o["cpu_s"] for o in outs], "wall_s": [o["wall_s"] for o in outs]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    for mode in a.modes.split(","):
        cpu = sorted(sum(r["cpu_s"]) for r in rows if r["mode"] == mode)
        print(json.dumps({"mode": mode, "cpu_s_median": cpu[len(cpu) // 2], "cpu_s": cpu}))


if __name__ == "__main__":
    main()
