"""Reference search engines, for tests and the benchmark baseline only (slow on purpose).

- ``python_search``: reads every route file of the length with pyarrow, scores each row in a
  plain Python loop (``int.bit_count``), filters the turn pattern, sorts by the total order
  (hamming, start, path). Obviously correct; shares no code with the engines in search.py
  beyond the query parsing.
- ``BKTreeSearch``: the paper's structure, a BK-tree (``pybktree``) over the 192-bit packed
  descriptors, one tree per (length, turn pattern) (or per length without the turn filter),
  built lazily on first use. Exact top-k by growing the search radius until it holds k routes.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pybktree

from bsdpipe.search import (
    RoutesStage,
    as_version,
    load_length,
    pack_descriptors,
    pack_turns,
    parse_descriptor,
    parse_turns,
    routes_stage,
)
from bsdpipe.store import layout
from bsdpipe.store.warehouse import Version


def _query(stage: RoutesStage, descriptor: Any, turns: Any) -> tuple[int, int, int | None]:
    bsd = parse_descriptor(descriptor)
    n = len(bsd)
    stage.check_length(n)
    t = parse_turns(turns, n)
    w = pack_descriptors(bsd[None, :])[0]
    d = int(w[0]) | (int(w[1]) << 64) | (int(w[2]) << 128)
    tp = None if t is None else int(pack_turns(t[None, :])[0])
    return n, d, tp


@functools.lru_cache(maxsize=256)
def _file_rows(path: str, mtime_ns: int) -> list[tuple[int, ...]]:
    cols = pq.read_table(path, columns=["start", "path", "tp", "d0", "d1", "d2"]).to_pydict()
    return list(zip(cols["start"], cols["path"], cols["tp"], cols["d0"], cols["d1"], cols["d2"]))


def python_search(version: Version | str | Path, descriptor: Any, turns: Any = None,
                  k: int = 10) -> list[tuple[int, int, int]]:
    """[(start, path, hamming)] of the top-k, by a plain loop over every row of the length
    (the rows of each file read with pyarrow as Python ints, cached per file)."""
    stage = routes_stage(version)
    n, qd, qtp = _query(stage, descriptor, turns)
    scored = []
    for f in layout.length_files(stage.root, n):
        for s, p, tp, d0, d1, d2 in _file_rows(str(f), f.stat().st_mtime_ns):
            if qtp is not None and tp != qtp:
                continue
            d = d0 | (d1 << 64) | (d2 << 128)
            scored.append(((d ^ qd).bit_count(), s, p))
    scored.sort()
    return [(s, p, h) for h, s, p in scored[:k]]


def _hamming(a: tuple[int, int, int], b: tuple[int, int, int]) -> int:
    return (a[0] ^ b[0]).bit_count()


class BKTreeSearch:
    """BK-trees over one version's routes, built lazily.

    ``per_tp=True``: one tree per (length, turn pattern), so a turn-filtered query searches
    only routes with its pattern (the strongest BK-tree baseline). ``per_tp=False``: one tree
    per length (the paper's structure); a turn-filtered query then grows the radius until it
    holds k routes with the pattern and filters the rest out.
    """

    def __init__(self, version: Version | str | Path, per_tp: bool = True):
        self.stage = routes_stage(as_version(version))
        self.per_tp = per_tp
        self.trees: dict[tuple[int, int | None], pybktree.BKTree] = {}
        self.sizes: dict[tuple[int, int | None], int] = {}

    def tree(self, n: int, tp: int | None) -> pybktree.BKTree:
        key = (n, tp)
        if key not in self.trees:
            arr = load_length(self.stage, n)
            if tp is None:
                rows = range(arr.rows)
            else:
                lo = int(arr.tp_sorted.searchsorted(tp, "left"))
                hi = int(arr.tp_sorted.searchsorted(tp, "right"))
                rows = arr.tp_perm[lo:hi].tolist()
            words = [w.tolist() for w in arr.words]  # rows of the (w, N) array
            starts, paths = arr.start.tolist(), arr.path.tolist()
            items = []
            tps = None
            if tp is None and not self.per_tp:
                tps = [0] * arr.rows
                for t, r in zip(arr.tp_sorted.tolist(), arr.tp_perm.tolist()):
                    tps[r] = t
            for r in rows:
                d = 0
                for j, w in enumerate(words):
                    d |= w[r] << (64 * j)
                items.append((d, starts[r], paths[r], tps[r] if tps is not None else tp))
            self.trees[key] = pybktree.BKTree(_hamming, items)
            self.sizes[key] = len(items)
        return self.trees[key]

    def search(self, descriptor: Any, turns: Any = None, k: int = 10
               ) -> list[tuple[int, int, int]]:
        """[(start, path, hamming)] of the top-k by (hamming, start, path)."""
        n, qd, qtp = _query(self.stage, descriptor, turns)
        key = (n, qtp if self.per_tp else None)
        tree = self.tree(*key)
        size = self.sizes[key]
        radius = max(8, n)  # a query with 25% of its 4n bits wrong is ~n from its route
        while True:
            found = tree.find((qd, -1, -1, -1), radius)
            if not self.per_tp and qtp is not None:
                found = [hit for hit in found if hit[1][3] == qtp]
            if len(found) >= min(k, size) or radius >= 4 * n:
                break
            radius *= 2
        found.sort(key=lambda hit: (hit[0], hit[1][1], hit[1][2]))
        return [(item[1], item[2], h) for h, item in found[:k]]
