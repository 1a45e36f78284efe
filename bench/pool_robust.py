"""Pool the reported routes of several `bsdpipe robust` runs (e.g. seeds 0, 1, 2: different
routes) per method: % within 20 / within 40 / false with 95 % Wilson intervals.

    python bench/pool_robust.py RUN_DIR [RUN_DIR ...] [--json]

RUN_DIR: an evaluation folder (artifacts/eval/<run>/ with per_route.parquet)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import polars as pl

from bsdpipe.core.stats import fmt_ci
from bsdpipe.evaluate.robust import outcome


def pool(folders: list[Path]) -> dict[str, dict]:
    frames = []
    for i, f in enumerate(folders):
        p = Path(f) / "per_route.parquet"
        if not p.is_file():
            raise SystemExit(f"pool_robust: {p} not found; pass `bsdpipe robust` run folders.")
        frames.append(pl.read_parquet(p).with_columns(pl.lit(i).alias("run")))
    d = pl.concat(frames)
    common = set.intersection(*(set(x["method"].unique()) for x in frames))
    out = {}
    for m in sorted(common, key=lambda x: (not x.startswith("bsd+"), x)):
        s = d.filter(pl.col("method") == m).sort("run", "route")
        out[m] = outcome(s["localised_at"].to_numpy(), s["correct"].to_numpy().astype(bool))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    res = pool(a.runs)
    if a.json:
        print(json.dumps({"runs": [str(r) for r in a.runs], "methods": res}, indent=1,
                         default=lambda x: x.item() if isinstance(x, np.generic) else str(x)))
        return
    print(f"{'method':<26} {'routes':>6} {'within 20':>19} {'within 40':>20} {'false':>17}")
    for m, o in res.items():
        print(f"{m:<26} {o['routes']:>6} {fmt_ci(o['within']['20']):>19} "
              f"{fmt_ci(o['within']['40']):>20} {fmt_ci(o['false']):>17}")


if __name__ == "__main__":
    main()
