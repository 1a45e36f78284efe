"""Race: two `bsdpipe build --force` of one city started together, N trials, with a reader
loop (resolve `current`, numpy search for a known route, expect distance 0) running meanwhile.

Counts per run: incomplete `current` after a trial (manifest status not "published", or a
fast verify that fails), failed reads, mixed reads (a read whose version's route total
differs from its manifest), builds that exited non-zero, and the trial wall time.

    python bench/race_london.py --trials 50 --warehouse /tmp/wh-race [--bbox W,S,E,N]

Map data (c) OpenStreetMap contributors, ODbL 1.0.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OSM = REPO.parent / "shared" / "data" / "osm" / "london-farringdon-stpauls.osm.pbf"
SMALL = "-0.1010,51.5125,-0.0945,51.5155"


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=50)
    ap.add_argument("--warehouse", type=Path, required=True)
    ap.add_argument("--bbox", default=SMALL, help="clip box (default: the small test clip); "
                    "'none' for the extract's header box")
    ap.add_argument("--osm", type=Path, default=OSM)
    a = ap.parse_args()

    from bsdpipe.search import search
    from bsdpipe.stages import routes
    from bsdpipe.store import integrity
    from bsdpipe.store.warehouse import Warehouse

    bbox = [] if a.bbox == "none" else [f"--bbox={a.bbox}"]
    cmd = [sys.executable, "-m", "bsdpipe", "build", "--city", "race", "--osm", str(a.osm),
           *bbox, "--warehouse", str(a.warehouse)]
    subprocess.run(cmd, check=True, cwd=REPO, capture_output=True)
    v0 = Warehouse(a.warehouse).current("race")
    t = routes.routes_table(v0, 6)
    row = {c: int(t.column(c)[0].as_py()) for c in ("tp", "d0", "d1", "d2")}
    bsd = routes.unpack(row["d0"], row["d1"], row["d2"], 6)[0].tolist()
    turns = routes.unpack_turns(row["tp"], 6)[0]

    out = {"trials": a.trials, "incomplete_current": 0, "reads": 0, "failed_reads": 0,
           "mixed_reads": 0, "failed_builds": 0, "waited": 0, "trial_seconds": []}
    errors: list[str] = []
    for i in range(a.trials):
        t0 = time.perf_counter()
        procs = [subprocess.Popen([*cmd, "--force"], cwd=REPO, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True) for _ in range(2)]
        while any(p.poll() is None for p in procs):
            try:
                v = Warehouse(a.warehouse).current("race")
                res = search(v, bsd, turns, k=1, engine="numpy")
                out["reads"] += 1
                if res.height < 1 or int(res["hamming"][0]) != 0:
                    out["mixed_reads"] += 1
            except Exception as e:  # noqa: BLE001
                out["failed_reads"] += 1
                errors.append(f"trial {i} read: {e}")
            time.sleep(0.01)
        for p in procs:
            err = p.stderr.read()
            out["waited"] += "waiting for the writer lock" in err
            if p.returncode != 0:
                out["failed_builds"] += 1
                errors.append(f"trial {i} build rc {p.returncode}: {err.strip()[-300:]}")
        cur = Warehouse(a.warehouse).current("race")
        m = cur.manifest()
        rep = integrity.verify(cur.path, m)
        if m.get("status") != "published" or not rep["ok"]:
            out["incomplete_current"] += 1
            errors.append(f"trial {i}: {cur.name} status {m.get('status')} {rep['problems'][:2]}")
        out["trial_seconds"].append(round(time.perf_counter() - t0, 2))
    ts = out.pop("trial_seconds")
    out["trial_seconds_median"] = statistics.median(ts)
    out["final_version"] = Warehouse(a.warehouse).current("race").name
    out["errors"] = errors[:20]
    print(json.dumps(out, indent=1))
    return 0 if not (out["incomplete_current"] or out["failed_reads"] or out["mixed_reads"]) else 1


if __name__ == "__main__":
    sys.exit(main())
