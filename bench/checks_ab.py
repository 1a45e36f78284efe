"""What the read checks cost, A/B: one whole command run with the checks on
(``BSDPIPE_READ_CHECKS=1``, the default) and off (``=0``: no checksum compare, no page CRCs
written or verified), in turn A B A B ..., after one warm-up run of each. Prints per side the
median wall and CPU seconds (the child's own rusage) and the median of the pair-by-pair A/B
ratios (robust to the machine's speed drifting between pairs).

    python bench/checks_ab.py [--n 9] -- bsdpipe search --warehouse W --city C --bsd ...
    python bench/checks_ab.py --n 7 -- bsdpipe build --warehouse W --city C --osm F --force -q

``bsdpipe ARGS`` runs as ``python -m bsdpipe ARGS`` with this interpreter; output is discarded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def run(argv: list[str], checks: bool) -> tuple[float, float, int]:
    env = {**os.environ, "BSDPIPE_READ_CHECKS": "1" if checks else "0"}
    t = time.perf_counter()
    p = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t
    p.returncode = os.waitstatus_to_exitcode(status)
    return wall, ru.ru_utime + ru.ru_stime, p.returncode


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=9, help="counted pairs")
    ap.add_argument("cmd", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.cmd[1:] if a.cmd[:1] == ["--"] else a.cmd
    if cmd[:1] == ["bsdpipe"]:
        cmd = [sys.executable, "-m", "bsdpipe", *cmd[1:]]
    for checks in (True, False):  # warm-up
        run(cmd, checks)
    on, off = [], []
    for _ in range(a.n):
        on.append(run(cmd, True))
        off.append(run(cmd, False))
    bad = [r for r in on + off if r[2] != 0]
    med = statistics.median
    out = {
        "command": " ".join(cmd), "pairs": a.n, "nonzero_exits": len(bad),
        "on": {"wall_s": round(med(r[0] for r in on), 3), "cpu_s": round(med(r[1] for r in on), 3)},
        "off": {"wall_s": round(med(r[0] for r in off), 3),
                "cpu_s": round(med(r[1] for r in off), 3)},
        "on_over_off": {"wall": round(med(x[0] / y[0] for x, y in zip(on, off)), 4),
                        "cpu": round(med(x[1] / y[1] for x, y in zip(on, off)), 4)},
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
