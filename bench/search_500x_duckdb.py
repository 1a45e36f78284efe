"""DuckDB turn-filtered search on a large stitched city: queries taken from stored routes of
length 40 with 25 % of their bits flipped, timed one by one (the first includes opening the
stage). Usage: python bench/search_500x_duckdb.py [WAREHOUSE] [CITY] [QUERIES]."""

from __future__ import annotations

import glob
import json
import logging
import sys
import time

import numpy as np
import pyarrow.parquet as pq

from bsdpipe.search import search
from bsdpipe.stages.routes.pack import unpack, unpack_turns
from bsdpipe.store.warehouse import Warehouse

log = logging.getLogger("bench.search_500x_duckdb")
SHIFTS = np.arange(3, -1, -1)


def noisy(bsd: np.ndarray, rng: np.random.Generator, p: float = 0.25) -> list[int]:
    """The BSDs with each of their 4 bits flipped with probability p."""
    bits = ((bsd[:, None] >> SHIFTS) & 1).astype(bool) ^ (rng.random((bsd.size, 4)) < p)
    return (bits * (1 << SHIFTS)).sum(axis=1).astype(int).tolist()


def main(root: str, city: str, n_queries: int) -> dict:
    v = Warehouse(root).current(city)
    files = sorted(glob.glob(str(v.path / "routes/length=40/bucket=*/*.parquet")))
    rng = np.random.default_rng(0)
    ms = []
    for i in range(n_queries):
        t = pq.read_table(files[rng.integers(len(files))])
        t = t.slice(int(rng.integers(t.num_rows)), 1)
        bsd = unpack(t["d0"].to_numpy(), t["d1"].to_numpy(), t["d2"].to_numpy(), 40)[0]
        turns = unpack_turns(t["tp"].to_numpy(), 40)[0]
        t0 = time.perf_counter()
        r = search(v, noisy(np.asarray(bsd, np.uint8), rng), turns.tolist(), k=10,
                   engine="duckdb")
        ms.append((time.perf_counter() - t0) * 1000)
        log.info("query %d: %.1f ms, %d rows", i, ms[-1], r.height)
    return {"city": city, "duckdb_turns_ms": ms, "median_warm_ms": float(np.median(ms[1:]))}


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args = sys.argv[1:]
    print(json.dumps(main(args[0] if args else "warehouse",
                          args[1] if len(args) > 1 else "stitched-500x",
                          int(args[2]) if len(args) > 2 else 8)))
