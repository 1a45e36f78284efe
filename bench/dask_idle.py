"""CPU an idle local Dask cluster costs (its admin loops and the workers' profiler), with
Dask's defaults or with the flows' ``BATCH_DASK_CONFIG``:

    python bench/dask_idle.py --config default --seconds 30
    python bench/dask_idle.py --config batch --seconds 30

Starts a local cluster of 2 single-thread worker processes (no dashboard), runs one task,
then sleeps ``--seconds`` and prints the user / system CPU seconds of this process (the
scheduler, the nannies and the client run here) and of each worker over the sleep, as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "flows"))


def _times(pid: int) -> tuple[int, int]:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return int(f[11]), int(f[12])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", choices=("default", "batch"), default="default")
    ap.add_argument("--seconds", type=float, default=30.0)
    a = ap.parse_args()
    if a.config == "batch":
        from dask_cluster import use_batch_dask_config

        use_batch_dask_config()
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None,
                      processes=True) as cl, Client(cl) as c:
        c.run(lambda: 1)
        pids = list(c.run(os.getpid).values())
        s0, w0 = os.times(), [_times(p) for p in pids]
        time.sleep(a.seconds)
        s1, w1 = os.times(), [_times(p) for p in pids]
    tck = os.sysconf("SC_CLK_TCK")
    print(json.dumps({
        "config": a.config, "seconds": a.seconds,
        "this_process_user_s": round(s1.user - s0.user, 2),
        "this_process_sys_s": round(s1.system - s0.system, 2),
        "workers_user_s": [round((b[0] - x[0]) / tck, 2) for x, b in zip(w0, w1)],
        "workers_sys_s": [round((b[1] - x[1]) / tck, 2) for x, b in zip(w0, w1)],
        "load": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
