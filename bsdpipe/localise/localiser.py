"""The paper's online localiser: bootstrap (growing query) -> consistency criterion -> tracking
(sliding window), fed one observation at a time."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

from bsdpipe.core.config import LOCALISE_METHODS, LocaliseConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.localise.candidates import Candidates, SearchFn, method_query, summarise
from bsdpipe.localise.criterion import NO_COMPETITOR, Criterion, location_share
from bsdpipe.search import parse_descriptor, parse_turns
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays


# --------------------------------------------------------------------------------------------
# the online localiser
# --------------------------------------------------------------------------------------------
@dataclass
class StepResult:
    step: int  # observations so far
    phase: str  # "bootstrap" | "tracking"
    query_len: int
    found: bool
    route_start: int | None  # route key of the best route
    route_path: int | None
    node_ids: list[int]  # best route's node sequence (oldest first)
    node_id: int | None  # current node estimate (last node of the best route)
    location_id: int | None
    lon: float | None
    lat: float | None
    hamming: int | None
    second_hamming: int | None
    tied: bool  # second best at the same distance
    tied_elsewhere: bool  # a route ending at another location at the best distance
    margin: int | None  # bits to the best route ending elsewhere (lower bound; None: none)
    confidence: float | None  # likelihood ratio best / second best (inf: no second best)
    share: float | None  # overlap with the previous step's best route
    streak: int  # successive consistent steps
    localised: bool
    localised_at: int | None  # step at which the criterion first held

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["confidence"] is not None and not math.isfinite(d["confidence"]):
            d["confidence"] = None if math.isnan(d["confidence"]) else "inf"
        return d


def version_search(version: Any, index: GraphArrays, engine: str = "numpy") -> SearchFn:
    """A :data:`SearchFn` over a warehouse version.

    ``bsd`` and ``bsd+turns`` queries go to ``bsdpipe.search.search_batch`` (engine
    ``numpy`` or ``duckdb``). A turn-pattern-only query (``turns``: every route with the
    pattern is at distance 0, so the top-k are the first k in (start, path) order) is a
    slice of the per-length arrays that search loads, whatever the engine: there is no
    distance to compute. Node sequences are decoded with ``routes.decode_batch``.
    """
    from bsdpipe import search as _search
    from bsdpipe.stages import routes as _routes

    if engine not in _search.ENGINES:
        raise ConfigError(f"search engine {engine!r} unknown; choose one of "
                          f"{list(_search.ENGINES)}.")
    stage = _search.routes_stage(version)
    csr = index.csr

    def fn(desc: np.ndarray | None, turns: np.ndarray | None, n: int, k: int) -> Candidates:
        nq = (desc if desc is not None else turns).shape[0]
        if nq == 0:
            return Candidates.empty(0, k, n)
        if desc is None:
            if turns is None:
                raise InputError("a query needs descriptors, a turn pattern, or both.")
            arr = _search.load_length(stage, n)
            tps = _search.pack_turns(turns) if n > 1 else np.zeros(nq, np.uint64)
            lo = np.searchsorted(arr.tp_sorted, tps, side="left")
            hi = np.searchsorted(arr.tp_sorted, tps, side="right")
            pos = lo[:, None] + np.arange(k)[None, :]
            valid = pos < hi[:, None]
            rows = arr.tp_perm[np.minimum(pos, max(arr.rows - 1, 0))] if arr.rows else pos
            start = np.where(valid, arr.start[rows] if arr.rows else 0, 0).astype(np.int64)
            path = np.where(valid, arr.path[rows] if arr.rows else 0, 0).astype(np.uint64)
            ham = np.where(valid, 0, -1).astype(np.int32)
        else:
            br = _search.search_batch(version, desc, turns, k=k, engine=engine)
            start, path = br.start.astype(np.int64), br.path.astype(np.uint64)
            ham = br.hamming.astype(np.int32)
            valid = ham >= 0
        nodes = np.full((nq, k, n), -1, np.int32)
        if valid.any():
            nodes[valid] = _routes.decode_batch(start[valid], path[valid], n, csr)
        c = Candidates(n, ham, np.where(valid, start, -1), path, nodes)
        return c

    return fn


class Localiser:
    """Fed one observation at a time (estimated BSD of the new node, turn since the previous
    node); after each step returns a :class:`StepResult`.

    ``search`` is a warehouse ``Version`` (searched with ``engine``) or a :data:`SearchFn`;
    ``index`` the graph arrays (loaded from the version's graph stage when omitted).
    ``max_len``: longest route in the warehouse (read from the manifest when omitted).
    """

    def __init__(self, search: Any, index: GraphArrays | None = None,
                 method: str | None = None, engine: str | None = None,
                 config: LocaliseConfig | None = None, max_len: int | None = None):
        self.cfg = config or LocaliseConfig()
        self.method = method or self.cfg.method
        if self.method not in LOCALISE_METHODS:
            from bsdpipe.core.config import known_methods

            if self.method in known_methods():
                raise ConfigError(f"Localiser runs the paper's methods {list(LOCALISE_METHODS)}; "
                                  f"{self.method!r} is an extended method: use "
                                  "bsdpipe.localise.localise_extended (CLI: bsdpipe localise "
                                  f"`method` {self.method} `headings` ...).")
        method_query(self.method, np.zeros((1, 1), np.uint8), np.zeros((1, 0), bool))  # validate
        self.criterion = Criterion.parse(self.cfg.criterion, self.cfg.consistency_steps,
                                         self.cfg.consistency_share)
        if callable(search):
            self._search: SearchFn = search
            if index is None:
                raise InputError("Localiser: pass index= (GraphArrays) with a search function.")
        else:
            if index is None:
                index = load_graph_arrays(search)
            self._search = version_search(search, index, engine or self.cfg.engine)
            if max_len is None:
                max_len = int(((search.manifest().get("stages") or {}).get("routes") or {})
                              .get("max_len", 40))
        self.index = index
        self.max_len = int(max_len or 40)
        qj, qg = self.cfg.bit_accuracy()
        self.q_junction, self.q_gap = qj, qg
        self.reset()

    def reset(self) -> None:
        self._bsd: list[int] = []
        self._turns: list[bool] = []
        self._prev_nodes = np.full((1, 0), -1, np.int32)
        self._streak = 0
        self._localised_at: int | None = None
        self._window: int | None = None

    @property
    def localised(self) -> bool:
        return self._localised_at is not None

    def step(self, bsd: int | str, turn: bool | None = None) -> StepResult:
        b = int(parse_descriptor([bsd])[0])
        if self._bsd:
            self._turns.append(bool(turn))
        self._bsd.append(b)
        t = len(self._bsd)
        if self._window is not None:
            w, phase = self._window, "tracking"
        else:
            w, phase = min(t, self.max_len), "bootstrap"
        q_bsd = np.asarray(self._bsd[t - w:], np.uint8)[None, :]
        q_turns = np.asarray(self._turns[t - w:], bool).reshape(1, w - 1)
        desc, turns = method_query(self.method, q_bsd, q_turns)
        cands = self._search(desc, turns, w, self.cfg.k)
        s = summarise(cands, self.index, desc, self.q_junction, self.q_gap)
        share = location_share(self._prev_nodes, s.best_nodes, self.index.node_location)
        good = bool(self.criterion.good(share, s.found, s.margin)[0])
        self._streak = self._streak + 1 if good else 0
        if self._localised_at is None and bool(self.criterion.declares(self._streak,
                                                                      s.margin[0])):
            self._localised_at = t
            if self.cfg.tracking:
                self._window = w
        self._prev_nodes = s.best_nodes if s.found[0] else np.full((1, 0), -1, np.int32)
        found = bool(s.found[0])
        loc = int(s.end_loc[0]) if found else None
        conf = float(10.0 ** s.log10_conf[0]) if found and np.isfinite(s.log10_conf[0]) else (
            math.inf if found else None)
        return StepResult(
            step=t, phase=phase, query_len=w, found=found,
            route_start=int(s.best_start[0]) if found else None,
            route_path=int(s.best_path[0]) if found else None,
            node_ids=[int(x) for x in s.best_nodes[0]] if found else [],
            node_id=int(s.end_node[0]) if found else None, location_id=loc,
            lon=float(self.index.loc_lon[loc]) if found else None,
            lat=float(self.index.loc_lat[loc]) if found else None,
            hamming=int(s.h1[0]) if found else None,
            second_hamming=int(s.h2[0]) if found and s.h2[0] >= 0 else None,
            tied=bool(s.tied[0]), tied_elsewhere=bool(s.tied_elsewhere[0]),
            margin=int(s.margin[0]) if found and s.margin[0] < NO_COMPETITOR else None,
            confidence=conf,
            share=None if np.isnan(share[0]) else float(share[0]), streak=self._streak,
            localised=self.localised, localised_at=self._localised_at,
        )

    def run(self, bsds: Sequence[int | str] | str, turns: Sequence[bool] | str | None = None
            ) -> list[StepResult]:
        seq = parse_descriptor(bsds)
        tr = parse_turns(turns, len(seq))
        if tr is None:
            tr = np.zeros(max(len(seq) - 1, 0), bool)
        out = []
        for i, b in enumerate(seq):
            out.append(self.step(int(b), bool(tr[i - 1]) if i else None))
        return out
