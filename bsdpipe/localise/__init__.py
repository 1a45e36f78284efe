"""Localisation by route matching: bootstrapping, the consistency criterion, tracking.

The paper (section "Localisation and bootstrapping"): at step n the query is the last n
estimated BSDs and the n-1 observed turns; the best route r*_n is the route of length n with
the lowest Hamming distance among those with the identical turn pattern (``bsd+turns``), among
all routes (``bsd``), or, for ``turns``, any route with the turn pattern (all tie at distance 0).
The query grows (bootstrapping) until the consistency criterion holds; after that the query
length is fixed at the length it had then and the window slides one step at a time (tracking).
Before localisation the query grows to at most the warehouse's longest route M and then slides
at M.

Consistency (``Criterion``). Step k is *consistent* when its best route shares at least
``share`` of the previous step's best route's locations::

    share_k = |locs(r*_k) & locs(r*_(k-1))| / |locs(r*_(k-1))|

and the sequence is localised at the first step n at which ``steps`` successive steps
(n-steps+1 .. n) are consistent; with the paper's 5 steps the earliest is n = 6 (routes
r*_1 .. r*_6, five comparisons).

Ties. Search returns candidates in the total order (hamming, start, path), so among routes tied
at the best distance the one with the lowest (start, path) is "best"; that fixed order lets one
family of tied routes keep winning as the query grows and fakes consistency. Criteria:

- ``paper``: the rule above, ties resolved by the fixed order (the paper does not say more).
- ``untied``: a step counts as consistent only if no route ending at a *different location*
  is at the best distance (a tie with a route that ends where the best one ends does not change
  the estimate and is allowed).
- ``margin:N``: a step counts only if every route ending at a different location is at least N
  bits further from the query than the best one (``untied`` == ``margin:1``); N bits are a
  likelihood ratio of (q / (1 - q))^N (3^N at q = 0.75).
- ``confident:N``: ``untied`` at every step of the streak, and at the step where it is
  declared the best route beats every route ending elsewhere by at least N bits (N = 3 was
  chosen on London test routes drawn with seeds 1 and 2, never on the reported seed 0).

The margin is measured within the top-k candidates; when all k end where the best one ends
the margin is bounded below by (k-th distance - best distance), so it is never overstated.

Confidence (section "Probabilistic formulation"): the likelihood ratio of the best route over
the second best, P(r1|s)/P(r2|s) = ((1 - q) / q)^(H1 - H2) = (q / (1 - q))^(H2 - H1); with
separate junction / gap accuracies the exponent is split by bit type. Returned as log10.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import asdict, dataclass
from typing import Any, Callable, Sequence

import numpy as np

from bsdpipe.core.config import LOCALISE_METHODS, LocaliseConfig
from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.search import parse_descriptor, parse_turns
from bsdpipe.store.graph_io import GraphArrays, load_graph_arrays
from bsdpipe.store.graph_io import from_tables as graph_from_tables  # noqa: F401

log = logging.getLogger(__name__)

#: margin value meaning "no route ending elsewhere exists at all"
NO_COMPETITOR = 10_000
JUNCTION_BITS = 0b1100  # F (bit 3), B (bit 2)
GAP_BITS = 0b0011  # L (bit 1), R (bit 0)


# --------------------------------------------------------------------------------------------
# candidates (top-k search output for Q queries of one length) and per-step summaries
# --------------------------------------------------------------------------------------------
@dataclass
class Candidates:
    """Top-k routes for Q queries of length n, padded; rows in the order (hamming, start, path)."""

    n: int
    hamming: np.ndarray  # (Q, k) int32, -1 where there is no k-th candidate
    start: np.ndarray  # (Q, k) int64
    path: np.ndarray  # (Q, k) uint64
    nodes: np.ndarray  # (Q, k, n) int32, -1 pad

    @property
    def found(self) -> np.ndarray:
        return self.hamming[:, 0] >= 0

    @classmethod
    def empty(cls, n_queries: int, k: int, n: int) -> "Candidates":
        return cls(n, np.full((n_queries, k), -1, np.int32), np.full((n_queries, k), -1, np.int64),
                   np.zeros((n_queries, k), np.uint64), np.full((n_queries, k, n), -1, np.int32))


#: (descriptors (Q, n) uint8 | None, turns (Q, n-1) bool | None, n, k) -> Candidates
SearchFn = Callable[[np.ndarray | None, np.ndarray | None, int, int], Candidates]


@dataclass
class StepBatch:
    """What one search step says about each of Q queries (arrays of length Q)."""

    n: int
    found: np.ndarray  # bool
    best_start: np.ndarray  # int64
    best_path: np.ndarray  # uint64
    best_nodes: np.ndarray  # (Q, n) int32
    end_node: np.ndarray  # int32 (-1 if not found)
    end_loc: np.ndarray  # int32
    h1: np.ndarray  # int32 best distance (-1 if not found)
    h2: np.ndarray  # int32 second-best distance (-1 if none)
    n_best: np.ndarray  # int16 candidates at the best distance (within top-k)
    tied: np.ndarray  # bool: second best at the same distance
    tied_elsewhere: np.ndarray  # bool: a route ending at another location at the best distance
    margin: np.ndarray  # int32: best distance of a route ending elsewhere - h1 (lower bound)
    log10_conf: np.ndarray  # float64: log10 likelihood ratio best / second best


def _qlogit(q: float) -> float:
    """log10(q / (1 - q)), +-inf at the ends."""
    if q >= 1.0:
        return math.inf
    if q <= 0.0:
        return -math.inf
    return math.log10(q / (1.0 - q))


def summarise(c: Candidates, index: GraphArrays, query: np.ndarray | None,
              q_junction: float, q_gap: float) -> StepBatch:
    """Best route, ties, margin and confidence per query, vectorised over queries."""
    nq, k = c.hamming.shape
    found = c.hamming[:, 0] >= 0
    valid = c.hamming >= 0
    end_nodes = c.nodes[:, :, -1] if c.n else np.full((nq, k), -1, np.int32)
    end_locs = np.where(valid & (end_nodes >= 0),
                        index.node_location[np.clip(end_nodes, 0, None)], -1).astype(np.int32)
    h1 = c.hamming[:, 0].astype(np.int32)
    h2 = c.hamming[:, 1].astype(np.int32) if k > 1 else np.full(nq, -1, np.int32)
    at_best = valid & (c.hamming == h1[:, None])
    n_best = at_best.sum(1).astype(np.int16)
    elsewhere = valid & (end_locs != end_locs[:, :1])
    tied_elsewhere = (at_best & elsewhere).any(1)
    big = np.iinfo(np.int32).max
    alt = np.where(elsewhere, c.hamming, big).min(1)
    full = valid[:, -1]
    # no competitor within top-k: bound by the k-th distance if the list was full, else none
    alt = np.where(alt == big, np.where(full, c.hamming[:, -1], h1 + NO_COMPETITOR), alt)
    margin = np.where(found, alt - h1, 0).astype(np.int32)
    tied = found & (h2 >= 0) & (h2 == h1)
    # confidence: per bit type Hamming of best and second best from their node sequences
    if query is not None and c.n and k > 1:
        both = c.nodes[:, :2, :]
        bsd = index.bsd[np.clip(both, 0, None)]
        x = np.bitwise_xor(bsd, query[:, None, :].astype(np.uint8))
        hj = np.bitwise_count(x & JUNCTION_BITS).sum(2).astype(np.int64)
        hg = np.bitwise_count(x & GAP_BITS).sum(2).astype(np.int64)
        dj, dg = hj[:, 1] - hj[:, 0], hg[:, 1] - hg[:, 0]
        with np.errstate(invalid="ignore"):
            lj = np.where(dj == 0, 0.0, dj * _qlogit(q_junction))
            lg = np.where(dg == 0, 0.0, dg * _qlogit(q_gap))
        log10_conf = lj + lg
    else:
        log10_conf = np.zeros(nq)
    has2 = found & (h2 >= 0)
    log10_conf = np.where(has2, log10_conf, np.where(found, np.inf, np.nan))
    return StepBatch(
        n=c.n, found=found, best_start=c.start[:, 0], best_path=c.path[:, 0],
        best_nodes=c.nodes[:, 0, :], end_node=np.where(found, end_nodes[:, 0], -1).astype(np.int32),
        end_loc=np.where(found, end_locs[:, 0], -1).astype(np.int32), h1=h1, h2=h2,
        n_best=n_best, tied=tied, tied_elsewhere=tied_elsewhere, margin=margin,
        log10_conf=log10_conf,
    )


def location_share(prev_nodes: np.ndarray, cur_nodes: np.ndarray,
                   node_location: np.ndarray) -> np.ndarray:
    """share_k = |locs(cur) & locs(prev)| / |locs(prev)| per row; nan where prev is empty.

    prev_nodes (Q, a), cur_nodes (Q, b): node ids, -1 = padding / no route."""
    pl = np.where(prev_nodes >= 0, node_location[np.clip(prev_nodes, 0, None)], -1)
    cl = np.where(cur_nodes >= 0, node_location[np.clip(cur_nodes, 0, None)], -2)
    # a route repeats no location, so counting prev's locations found in cur is the intersection
    common = ((pl[:, :, None] == cl[:, None, :]).any(2) & (pl >= 0)).sum(1)
    size = (pl >= 0).sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(size > 0, common / np.maximum(size, 1), np.nan)


# --------------------------------------------------------------------------------------------
# the consistency criterion
# --------------------------------------------------------------------------------------------
_CRIT = re.compile(r"^(paper|untied|margin:([0-9]{1,3})|confident:([0-9]{1,3}))$")


@dataclass(frozen=True)
class Criterion:
    """When a sequence of best routes counts as localised (see the module docstring)."""

    name: str = "paper"
    steps: int = 5
    share: float = 0.8
    margin: int = 0  # bits to the best route ending elsewhere; 0: ties allowed (paper)
    final_margin: int = 0  # bits required at the step where localisation is declared

    @classmethod
    def parse(cls, spec: str, steps: int = 5, share: float = 0.8) -> "Criterion":
        m = _CRIT.match(spec.strip()) if isinstance(spec, str) else None
        if not m:
            raise ConfigError(f"criterion {spec!r} unknown; use paper, untied, margin:N or "
                              "confident:N (N bits, e.g. margin:2, confident:3).")
        if steps < 1 or not 0 < share <= 1:
            raise ConfigError(f"criterion: steps must be >= 1 and share in (0, 1], got "
                              f"steps={steps}, share={share}.")
        name = m.group(1)
        if name in ("paper", "untied"):
            return cls(name=name, steps=steps, share=share, margin=int(name == "untied"))
        if name.startswith("margin:"):
            return cls(name=name, steps=steps, share=share, margin=int(m.group(2)))
        return cls(name=name, steps=steps, share=share, margin=1, final_margin=int(m.group(3)))

    @property
    def describe(self) -> str:
        tie = ("ties resolved by the fixed (hamming, start, path) order" if self.margin == 0
               else "a step counts only if every route ending elsewhere is >= "
                    f"{self.margin} bit(s) further than the best")
        if self.final_margin:
            tie += (f", and >= {self.final_margin} bits at the step that declares "
                    "localisation")
        return (f"{self.name}: {self.steps} successive steps whose best route shares >= "
                f"{self.share:.0%} of the previous best route's locations; {tie}")

    def good(self, share: np.ndarray, found: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """Whether each step counts towards the streak (arrays of one step, or (Q, T))."""
        with np.errstate(invalid="ignore"):
            ok = found & (np.nan_to_num(share, nan=-1.0) >= self.share - 1e-12)
        if self.margin > 0:
            ok &= margin >= self.margin
        return ok

    def final(self, margin: np.ndarray) -> np.ndarray:
        """Whether a step may declare localisation (its margin, for ``confident:N``)."""
        return np.asarray(margin) >= self.final_margin

    def declares(self, streak: np.ndarray | int, margin: np.ndarray | int) -> np.ndarray:
        """Localised at this step: ``steps`` successive good steps end here (and the final
        margin holds)."""
        return (np.asarray(streak) >= self.steps) & self.final(margin)

    def first_localised(self, good: np.ndarray, margin: np.ndarray | None = None) -> np.ndarray:
        """(Q, T) bool of good steps (column j = step j+1) [and (Q, T) margins] -> first step
        (1-based) at which the criterion declares localisation; 0 where never."""
        nq, t = good.shape
        if margin is None:
            margin = np.full(good.shape, NO_COMPETITOR, np.int32)
        streak = np.zeros(nq, np.int32)
        first = np.zeros(nq, np.int32)
        for j in range(t):  # over steps (<= M), vectorised over queries
            streak = np.where(good[:, j], streak + 1, 0)
            hit = self.declares(streak, margin[:, j]) & (first == 0)
            first[hit] = j + 1
        return first


def criteria_from_config(cfg: LocaliseConfig, extra: Sequence[str] = ()) -> list[Criterion]:
    names = [cfg.criterion, *[e for e in extra if e != cfg.criterion]]
    return [Criterion.parse(n, cfg.consistency_steps, cfg.consistency_share) for n in names]


# --------------------------------------------------------------------------------------------
# queries per method
# --------------------------------------------------------------------------------------------
def method_query(method: str, bsd: np.ndarray, turns: np.ndarray
                 ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(descriptors, turns) to send to search for ``method``: ``turns`` drops the descriptor,
    ``bsd`` the turn filter."""
    if method not in LOCALISE_METHODS:
        raise ConfigError(f"method {method!r} unknown; choose from {list(LOCALISE_METHODS)}.")
    return (None if method == "turns" else bsd), (None if method == "bsd" else turns)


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
                                  f"--method {self.method} --headings ...).")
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
        qj = self.cfg.q if self.cfg.q_junction is None else self.cfg.q_junction
        qg = self.cfg.q if self.cfg.q_gap is None else self.cfg.q_gap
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


# --------------------------------------------------------------------------------------------
# the extended methods over one observed sequence
# --------------------------------------------------------------------------------------------
#: what each extended method's motion model needs besides the BSDs
_EXT_NEEDS = {"turn": "turn flags (--turns) or heading changes (--headings)",
              "signed": "signed turns, i.e. heading changes (--headings, degrees, + = right)",
              "heading": "heading changes (--headings, degrees, + = right)"}


def _float_list(values: Any, n: int, what: str, flag: str) -> np.ndarray | None:
    if values is None:
        return None
    if isinstance(values, str):
        parts = [p.strip() for p in values.split(",") if p.strip()]
    else:
        parts = list(values)
    try:
        out = np.asarray([float(p) for p in parts], np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{what} {values!r}: expected {n - 1} numbers separated by commas "
                         f"({flag} 0,90,-5 ...).") from None
    if out.size != n - 1:
        raise InputError(f"{what}: {n} BSDs need {n - 1} values between consecutive captures, "
                         f"got {out.size} ({flag}).")
    if not np.isfinite(out).all():
        raise InputError(f"{what}: every value must be a finite number ({flag}).")
    return out


def localise_extended(version: Any, method: str, bsds: Sequence[int | str] | str,
                      turns: Sequence[bool] | str | None = None,
                      headings: Sequence[float] | str | None = None,
                      distances: Sequence[float] | str | None = None,
                      config: LocaliseConfig | None = None, ext_config: Any = None,
                      index: GraphArrays | None = None) -> dict[str, Any]:
    """Run extended method ``method`` (``bsdpipe.localise.beyond.runner``) over one observed
    sequence; one entry per step, each computed from the observations up to that step only
    (forward filter: the posterior after the step; route database: the query ending at the
    step; Viterbi: the best path of the prefix), so the list is what an online localiser
    reports step by step.

    Inputs: ``bsds`` (n estimated BSDs), and per move between captures (n - 1 values)
    ``turns`` (0/1 flags: enough for ``ll+turns`` only), ``headings`` (observed heading
    changes in degrees, positive clockwise: their signed turn class (graph's tau) feeds the
    signed methods, the values themselves the ``heading`` methods) and ``distances``
    (metres travelled, ``hmm+odometry``). A method whose inputs are missing is one clear
    InputError. The observation model is symmetric with the config's q (q_junction/q_gap).
    """
    from dataclasses import asdict

    from bsdpipe.evaluate import extended_rule
    from bsdpipe.localise.beyond.observation import ObservationModel, turn_class
    from bsdpipe.localise.beyond.runner import EXTENDED_METHODS, ExtendedContext, run_method

    cfg = config or LocaliseConfig()
    if method not in EXTENDED_METHODS:
        raise ConfigError(f"method {method!r} is not an extended method; choose from "
                          f"{list(EXTENDED_METHODS)} (the paper's {list(LOCALISE_METHODS)} "
                          "run through Localiser).")
    spec = EXTENDED_METHODS[method]
    seq = parse_descriptor(bsds)
    n = len(seq)
    if n == 0:
        raise InputError("observed BSDs: the sequence is empty (--bsd 0000,0101,...).")
    tr = parse_turns(turns, n)
    heads = _float_list(headings, n, "heading changes", "--headings")
    dists = _float_list(distances, n, "travelled distances", "--distances")
    if dists is not None and (dists < 0).any():
        raise InputError("travelled distances: must be >= 0 metres (--distances).")
    motion = spec["motion"]
    if n > 1:
        if motion == "turn" and tr is None and heads is None:
            raise InputError(f"method {method} needs {_EXT_NEEDS['turn']}.")
        if motion in ("signed", "heading") and heads is None:
            extra = (" (0/1 turn flags do not say left or right)" if tr is not None else "")
            raise InputError(f"method {method} needs {_EXT_NEEDS[motion]}{extra}.")
        if spec.get("odometry") == "yes" and dists is None:
            raise InputError(f"method {method} needs the travelled distances between captures "
                             "(--distances, metres).")
    qj = cfg.q if cfg.q_junction is None else cfg.q_junction
    qg = cfg.q if cfg.q_gap is None else cfg.q_gap
    ctx = ExtendedContext.from_version(version, ObservationModel.symmetric(qj, qg), ext_config)
    index = index or load_graph_arrays(version)
    signs = None
    if n > 1:
        if heads is not None:
            signs = turn_class(heads, ctx.ga.turn_threshold_deg).astype(np.int8)
            if tr is not None and not np.array_equal(signs != 0, tr):
                bad = np.flatnonzero((signs != 0) != tr) + 1
                raise InputError(f"--turns and --headings disagree at move(s) {bad[:5].tolist()} "
                                 f"(a heading change of at least tau = "
                                 f"{ctx.ga.turn_threshold_deg:g} deg is a turn); pass one of them.")
        else:
            signs = np.asarray(tr, np.int8)  # binary pattern (ll+turns only)
    else:
        signs = np.zeros(0, np.int8)
    trace = run_method(method, ctx, np.asarray(seq, np.uint8), signs,
                       heads if motion == "heading" else None, distances=dists)
    steps = []
    first = None
    for i in range(n):
        node = int(trace.node[i])
        found = node >= 0
        loc = int(trace.location[i]) if found else None
        holds = bool(trace.localised[i])
        if holds and first is None:
            first = i + 1
        path = trace.paths[i] if trace.paths is not None and i < len(trace.paths) else None
        steps.append({
            "step": i + 1, "found": found, "node_id": node if found else None,
            "location_id": loc,
            "lon": float(index.loc_lon[loc]) if found else None,
            "lat": float(index.loc_lat[loc]) if found else None,
            "confidence": float(trace.confidence[i]) if found else None,
            "criterion_holds": holds, "localised": first is not None, "localised_at": first,
            "path": [] if path is None else [int(x) for x in path],
            "blocked": bool(trace.info["blocked"][i]) if "blocked" in trace.info else False,
        })
    return {"method": method, "rule": extended_rule(method, {"config": asdict(ctx.cfg)}),
            "q_junction": qj, "q_gap": qg, "localised_at": first, "steps": steps}
