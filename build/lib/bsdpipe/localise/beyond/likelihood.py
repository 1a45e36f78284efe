"""Log-likelihood scoring over the route warehouse, with signed turns as an exact filter.

Score of a route with packed descriptor ``d`` against the packed query ``q`` (see
``bsdpipe.localise.beyond.observation``): for each term ``t`` (a bit type, or a confidence level of soft
probabilities) ``cost = w_miss[t] * bit_count(d & ~q & mask_t) + w_false[t] * bit_count(~d & q
& mask_t)``, summed over the descriptor words, in fixed point (int64): the numpy engine here
and the DuckDB query ``sql/search/weighted.sql`` give identical integers. Lower cost = more
likely; ties are broken by the search contract's total order ``(cost, start, path)``.

Signed turns. The warehouse stores the binary turn pattern ``tp`` only. The right-turn bits
``rt`` (bit i set when step i -> i+1 turns right; left = ``tp & ~rt``) are derived here, once
per length and process, by decoding every route key against the graph's CSR and the nodes'
headings (streamed, O(rows) memory). A signed query is the exact pair (tp, rt). Proposal to
the routes stage: store ``rt`` as a column next to ``tp`` (same sort order) so that the SQL
engine can filter on it directly; until then the DuckDB engine filters signed turns after the
scan.

Arrays come from ``bsdpipe.search.load_length`` (the numpy engine's per-process cache); no
Parquet is read here except by the SQL engine.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.beyond.observation import N_TERMS, N_WORDS, WEIGHT_SCALE, Term
from bsdpipe.stages import routes
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)

_U64 = np.uint64
_ALL = 0xFFFF_FFFF_FFFF_FFFF


# ---------------------------------------------------------------------------------------
# query packing
# ---------------------------------------------------------------------------------------
def pack_query(bsd: Sequence[int]) -> tuple[int, int, int]:
    """Packed query words (Python ints) of a BSD sequence (step i at bits [4i, 4i+4))."""
    b = np.asarray(bsd, dtype=np.int64)
    if b.ndim != 1 or b.size == 0 or b.size > 16 * N_WORDS:
        raise InputError(f"query: expected 1..{16 * N_WORDS} BSDs, got shape {b.shape}.")
    if b.min() < 0 or b.max() > 15:
        raise InputError("query: BSD values must be 0..15.")
    return tuple(int(w[0]) for w in routes.pack(b))


def pack_bits(bits: Sequence[bool] | np.ndarray) -> int:
    out = 0
    for i, v in enumerate(np.asarray(bits, dtype=bool).tolist()):
        out |= int(v) << i
    return out


def signed_pattern(signs: Sequence[int] | np.ndarray) -> tuple[int, int]:
    """(tp, rt) of a signed turn sequence (-1 left, 0 straight, +1 right)."""
    s = np.asarray(signs, dtype=np.int64)
    if s.size and not np.isin(s, (-1, 0, 1)).all():
        raise InputError("signed turns must be -1 (left), 0 (straight) or +1 (right).")
    return pack_bits(s != 0), pack_bits(s > 0)


def _check_terms(terms: Sequence[Term]) -> None:
    if not 1 <= len(terms) <= N_TERMS:
        raise ConfigError(f"weighted query: 1..{N_TERMS} terms, got {len(terms)}.")


# ---------------------------------------------------------------------------------------
# scoring: numpy engine and a Python reference
# ---------------------------------------------------------------------------------------
def weighted_cost(words: Sequence[np.ndarray], q: Sequence[int], terms: Sequence[Term],
                  n: int) -> np.ndarray:
    """int64 cost per row; ``words`` = (d0[, d1[, d2]]) uint64 arrays (missing words are 0)."""
    _check_terms(terms)
    rows = words[0].shape[0] if len(words) else 0
    cost = np.zeros(rows, dtype=np.int64)
    for t in terms:
        m = t.mask_words(n)
        for j, d in enumerate(words):
            mj, qj = int(m[j]), int(q[j])
            if mj == 0:
                continue
            a = _U64(~qj & mj & _ALL)  # d & ~q & mask
            b = _U64(qj & mj)  # ~d & q & mask
            if t.w_miss and a:
                cost += t.w_miss * np.bitwise_count(d & a).astype(np.int64)
            if t.w_false and b:
                cost += t.w_false * np.bitwise_count(~d & b).astype(np.int64)
    return cost


def reference_cost(d: Sequence[int], q: Sequence[int], terms: Sequence[Term], n: int) -> int:
    """Obviously-correct per-route cost with Python big ints (for tests)."""
    dd = sum(int(w) << (64 * i) for i, w in enumerate(d))
    qq = sum(int(w) << (64 * i) for i, w in enumerate(q))
    full = (1 << (64 * N_WORDS)) - 1
    total = 0
    for t in terms:
        m = sum(int(w) << (64 * i) for i, w in enumerate(t.mask_words(n)))
        total += t.w_miss * bin(dd & (~qq & full) & m).count("1")
        total += t.w_false * bin((~dd & full) & qq & m).count("1")
    return total


# ---------------------------------------------------------------------------------------
# signed turns per route (derived from route keys + node headings)
# ---------------------------------------------------------------------------------------
def decode_signed(start: np.ndarray, path: np.ndarray, n: int, ga: GraphArrays,
                  chunk: int = 1 << 20) -> tuple[np.ndarray, np.ndarray]:
    """(rt uint64, end node int32) of route keys, streamed: O(rows) memory."""
    esign = ga.edge_sign()
    rows = start.shape[0]
    rt = np.zeros(rows, dtype=_U64)
    end = np.zeros(rows, dtype=np.int32)
    indptr = ga.indptr
    for lo in range(0, rows, chunk):
        hi = min(rows, lo + chunk)
        cur = start[lo:hi].astype(np.int64)
        p = path[lo:hi].astype(_U64).copy()
        r = np.zeros(hi - lo, dtype=_U64)
        for i in range(n - 1):
            deg = (indptr[cur + 1] - indptr[cur]).astype(_U64)
            if (deg == 0).any():
                raise InputError(f"route keys of length {n}: a route reaches a dead end before "
                                 f"{n} nodes; the routes stage does not belong to this graph.")
            c = p % deg
            p //= deg
            e = indptr[cur] + c.astype(np.int64)
            r |= (esign[e] > 0).astype(_U64) << _U64(i)
            cur = ga.dst[e].astype(np.int64)
        if (p != 0).any():
            raise InputError(f"route keys of length {n}: path code not used up; the routes stage "
                             "does not belong to this graph.")
        rt[lo:hi] = r
        end[lo:hi] = cur
    return rt, end


@dataclass
class SignedIndex:
    """One length's rows (in the arrays' (start, path) order) indexed by (tp, rt)."""

    n: int
    rt: np.ndarray  # uint64 per row
    end: np.ndarray  # int32 end node per row
    perm: np.ndarray  # int64 rows sorted by (tp, rt, row)
    tp_sorted: np.ndarray
    rt_sorted: np.ndarray

    @classmethod
    def build(cls, start: np.ndarray, path: np.ndarray, tp: np.ndarray, n: int,
              ga: GraphArrays) -> SignedIndex:
        rt, end = decode_signed(start, path, n, ga)
        perm = np.lexsort((np.arange(rt.size), rt, tp)).astype(np.int64)
        return cls(n, rt, end, perm, tp[perm], rt[perm])

    def rows(self, tp: int | None, rt: int | None) -> np.ndarray:
        """Row indices (ascending) with turn pattern tp and right-turn bits rt (None = any)."""
        if tp is None:
            return np.arange(self.rt.size, dtype=np.int64)
        lo = int(np.searchsorted(self.tp_sorted, _U64(tp), side="left"))
        hi = int(np.searchsorted(self.tp_sorted, _U64(tp), side="right"))
        if rt is not None:
            sub = self.rt_sorted[lo:hi]
            lo, hi = (lo + int(np.searchsorted(sub, _U64(rt), side="left")),
                      lo + int(np.searchsorted(sub, _U64(rt), side="right")))
        return np.sort(self.perm[lo:hi])


# ---------------------------------------------------------------------------------------
# a route table with everything the likelihood methods need
# ---------------------------------------------------------------------------------------
class RouteTable:
    """Rows of one length: start, path, tp, descriptor words, + signed index (lazy)."""

    def __init__(self, n: int, start: np.ndarray, path: np.ndarray, tp: np.ndarray,
                 words: Sequence[np.ndarray], ga: GraphArrays):
        self.n = n
        self.start = start
        self.path = path
        self.tp = tp
        self.words = tuple(words)
        self.ga = ga
        self._signed: SignedIndex | None = None

    @property
    def signed(self) -> SignedIndex:
        if self._signed is None:
            self._signed = SignedIndex.build(self.start, self.path, self.tp, self.n, self.ga)
        return self._signed

    @classmethod
    def from_columns(cls, cols: dict[str, np.ndarray], n: int, ga: GraphArrays) -> RouteTable:
        order = np.lexsort((cols["path"], cols["start"]))
        words = [np.ascontiguousarray(cols[c][order]) for c in ("d0", "d1", "d2")]
        return cls(n, cols["start"][order], cols["path"][order], cols["tp"][order], words, ga)

    def candidates(self, tp: int | None, rt: int | None) -> np.ndarray:
        if rt is None:
            if tp is None:
                return np.arange(self.start.size, dtype=np.int64)
            return np.flatnonzero(self.tp == _U64(tp))
        return self.signed.rows(tp, rt)


_tables: dict[tuple[str, str, int], RouteTable] = {}
_lock = threading.RLock()


def warehouse_table(version: Any, n: int, ga: GraphArrays) -> RouteTable:
    """A version's routes of length n through the numpy engine's loader (``search.load_length``),
    cached per process; the signed index is built on first use."""
    from bsdpipe import search as _search

    stage = _search.routes_stage(version)
    key = (str(stage.version.path), stage.written, n)
    with _lock:
        hit = _tables.get(key)
    if hit is not None:
        return hit
    arr = _search.load_length(stage, n)
    tp = np.empty(arr.rows, dtype=_U64)
    tp[arr.tp_perm] = arr.tp_sorted
    t = RouteTable(n, arr.start, arr.path, tp, arr.words, ga)
    with _lock:
        _tables[key] = t
    return t


def clear_cache() -> None:
    with _lock:
        _tables.clear()


# ---------------------------------------------------------------------------------------
# search (top-k) and posterior
# ---------------------------------------------------------------------------------------
@dataclass
class Scored:
    rows: np.ndarray  # row indices, in (cost, start, path) order
    cost: np.ndarray  # int64


def score(table: RouteTable, q: Sequence[int], terms: Sequence[Term], tp: int | None,
          rt: int | None) -> Scored:
    rows = table.candidates(tp, rt)
    words = tuple(w[rows] for w in table.words)
    cost = weighted_cost(words, q, terms, table.n) if rows.size else np.zeros(0, np.int64)
    order = np.lexsort((table.path[rows], table.start[rows], cost))
    return Scored(rows[order], cost[order])


def search_weighted(table: RouteTable, bsd: Sequence[int], terms: Sequence[Term],
                    signs: Sequence[int] | None = None, turns: Sequence[bool] | None = None,
                    k: int = 10) -> dict[str, np.ndarray]:
    """Top-k routes by weighted cost: exact signed turns (``signs``), or the binary turn
    pattern (``turns``), or no motion filter. Columns start, path, cost, end_node."""
    n = table.n
    if len(bsd) != n:
        raise InputError(f"weighted search: query has {len(bsd)} BSDs, the table holds routes of "
                         f"{n} nodes.")
    tp = rt = None
    if signs is not None:
        if len(signs) != n - 1:
            raise InputError(f"weighted search: {n} BSDs need {n - 1} signed turns, got "
                             f"{len(signs)}.")
        tp, rt = signed_pattern(signs)
    elif turns is not None:
        if len(turns) != n - 1:
            raise InputError(f"weighted search: {n} BSDs need {n - 1} turn flags, got "
                             f"{len(turns)}.")
        tp = pack_bits(turns)
    s = score(table, pack_query(bsd), terms, tp, rt)
    top = s.rows[:k]
    return {"start": table.start[top], "path": table.path[top], "cost": s.cost[:k],
            "end_node": table.signed.end[top] if signs is not None else None}


def posterior_step(table: RouteTable, bsd: Sequence[int], terms: Sequence[Term],
                   signs: Sequence[int] | None, node_location: np.ndarray,
                   by: str = "location") -> dict[str, Any]:
    """Posterior over end locations (``by="location"``) or end nodes (``by="node"``), every
    candidate route weighted by exp(-cost).

    Returns best_row, best_loc (location of the place with most posterior), confidence (its
    posterior), tie_elsewhere (routes at the lowest cost end at more than one location)."""
    if by not in ("location", "node"):
        raise ConfigError(f"posterior_step: by must be 'location' or 'node', got {by!r}.")
    tp, rt = signed_pattern(signs) if signs is not None else (None, None)
    s = score(table, pack_query(bsd), terms, tp, rt)
    if s.rows.size == 0:
        return {"found": False}
    end = table.signed.end[s.rows]
    locs = node_location[end]
    place = locs if by == "location" else end
    w = np.exp(-(s.cost - s.cost[0]) / WEIGHT_SCALE)
    uniq, inv = np.unique(place, return_inverse=True)
    pl = np.bincount(inv, weights=w)
    pl /= pl.sum()
    b = int(np.argmax(pl))
    at_best = s.cost == s.cost[0]
    tie = np.unique(locs[at_best]).size > 1
    first_at = int(np.flatnonzero(place == uniq[b])[0])  # best route ending at that place
    best_loc = int(locs[first_at])
    return {"found": True, "best_row": int(s.rows[first_at]), "best_loc": best_loc,
            "best_node": int(end[first_at]), "confidence": float(pl[b]),
            "tie_elsewhere": bool(tie), "top_row": int(s.rows[0]),
            "top_node": int(end[0]), "n_candidates": int(s.rows.size)}


# ---------------------------------------------------------------------------------------
# DuckDB engine
# ---------------------------------------------------------------------------------------
def sql_params(q: Sequence[int], terms: Sequence[Term], n: int) -> dict[str, int]:
    """Bound parameters of ``sql/search/weighted.sql`` for a query (unused terms: mask 0)."""
    _check_terms(terms)
    p: dict[str, int] = {f"q{j}": int(q[j]) for j in range(N_WORDS)}
    for t in range(N_TERMS):
        if t < len(terms):
            m = terms[t].mask_words(n)
            wm, wf = terms[t].w_miss, terms[t].w_false
        else:
            m, wm, wf = (0, 0, 0), 0, 0
        for j in range(N_WORDS):
            p[f"m{t}_{j}"] = int(m[j])
        p[f"wm{t}"] = int(wm)
        p[f"wf{t}"] = int(wf)
    return p


def duckdb_scores(glob: str, n: int, bucket: int | None, tp: int | None, q: Sequence[int],
                  terms: Sequence[Term], k: int | None = None, con: Any = None
                  ) -> dict[str, np.ndarray]:
    """Run ``sql/search/weighted.sql``: (start, path, cost) in (cost, start, path) order;
    ``tp``/``bucket`` None = every turn pattern; ``k`` None = all rows."""
    import duckdb

    from bsdpipe.search import load_sql

    sql = load_sql("search/weighted.sql")
    params: dict[str, Any] = {"glob": glob, "length": int(n),
                              "any_tp": tp is None, "tp": int(tp or 0),
                              "bucket": int(bucket if bucket is not None else -1),
                              "k": None if k is None else int(k)}
    params.update(sql_params(q, terms, n))
    c = con or duckdb.connect()
    res = c.execute(sql, params).fetchnumpy()
    return {"start": np.asarray(res["start"], dtype=np.uint32),
            "path": np.asarray(res["path"], dtype=np.uint64),
            "cost": np.asarray(res["cost"], dtype=np.int64)}
