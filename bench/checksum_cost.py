"""Cost of the per-file record (sizes, Parquet row counts, checksums) at publish: times
``integrity.file_records`` with and without checksums on a published version (median of N).

    python bench/checksum_cost.py VERSION_DIR [--n 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("version", type=Path)
    ap.add_argument("--n", type=int, default=3)
    a = ap.parse_args()
    from bsdpipe.store import integrity

    out = {"version": str(a.version.resolve()), "algo": integrity.CHECKSUM}
    for checks in (False, True):
        ts = []
        for _ in range(a.n):
            t = time.perf_counter()
            rec = integrity.file_records(a.version, checksums=checks)
            ts.append(time.perf_counter() - t)
        out["with" if checks else "without"] = {"median_s": round(statistics.median(ts), 3),
                                                "runs_s": [round(x, 3) for x in ts]}
    out["files"] = len(rec)
    out["bytes"] = sum(r["bytes"] for r in rec.values())
    t = time.perf_counter()
    rep = integrity.verify(a.version, {**json.loads((a.version / "manifest.json").read_text()),
                                       "files": rec}, deep=False)
    out["verify_fast_s"] = round(time.perf_counter() - t, 3)
    out["verify_ok"] = rep["ok"]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
