"""A dataset of sequences located in one ``bsdpipe locate`` process against one process per
sequence: wall time, captures per second end to end (imports, model and map loading,
decoding, crops, CNN, filter, outputs), and whether every sequence's result is the same.

usage: python bench/locate_dataset.py --warehouse WH --city C --images DATASET
            [--model NAME] [--workers 2] [--runs 3] [--out DIR] [--singles N]

The dataset command runs ``--runs`` times (median and range quoted); with ``--singles N``
the first N sequences are also located one process each (``--truth <seq>/truth.csv``) and
compared field by field with the dataset's results (timings and paths apart).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DROP = ("seconds", "seconds_per_capture", "outputs", "sequence", "source",
        "artifact_warnings")


def _run(argv: list[str]) -> tuple[float, str, float]:
    """(wall s, stdout, CPU s of the child: user + system, its forked workers included)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run(argv, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if r.returncode not in (0, 1):
        sys.exit(f"{' '.join(argv)}: exit {r.returncode}: {r.stderr.strip()[-500:]}")
    return dt, r.stdout, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--images", required=True, type=Path)
    ap.add_argument("--model")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", type=Path, help="also write the per-sequence outputs here")
    ap.add_argument("--singles", type=int, default=0)
    a = ap.parse_args()
    base = [sys.executable, "-m", "bsdpipe", "locate", "--warehouse", a.warehouse, "--city",
            a.city] + (["--model", a.model] if a.model else [])
    cmd = base + ["--images", str(a.images), "--truth", "truth.csv", "--workers",
                  str(a.workers), "--json", "--keep-steps", "-q"]
    if a.out:
        cmd += ["--out", str(a.out)]
    walls, cpus, res = [], [], None
    for _ in range(a.runs):
        dt, out, cpu = _run(cmd)
        walls.append(dt)
        cpus.append(cpu)
        res = json.loads(out)
    n = res["captures"]
    med = statistics.median(walls)
    report = {"sequences": res["sequences"], "captures": n, "workers": a.workers,
              "with_outputs": bool(a.out), "runs": a.runs,
              "wall_s": {"median": round(med, 2), "min": round(min(walls), 2),
                         "max": round(max(walls), 2)},
              "captures_per_s_end_to_end": round(n / med, 1),
              "cpu_s_median": round(statistics.median(cpus), 2),
              "load_average_1min_at_end": round(os.getloadavg()[0], 2),
              "in_process_captures_per_s": res["captures_per_s"]}
    if a.singles:
        same, t_single = 0, 0.0
        with tempfile.TemporaryDirectory():
            for r in res["results"][:a.singles]:
                d = a.images / r["sequence"]
                dt, out, _ = _run(base + ["--images", str(d), "--truth", str(d / "truth.csv"),
                                       "--json", "-q"])
                t_single += dt
                s = json.loads(out)
                same += ({k: v for k, v in r.items() if k not in DROP}
                         == {k: v for k, v in s.items() if k not in DROP})
        report["one_process_per_sequence"] = {"sequences": a.singles,
                                              "wall_s": round(t_single, 1),
                                              "identical_results": same}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
