"""Top-k search candidates of Q queries of one length and their per-step summaries (best route,
ties, margin, confidence)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from bsdpipe.core.config import LOCALISE_METHODS
from bsdpipe.core.errors import ConfigError
from bsdpipe.localise.criterion import NO_COMPETITOR
from bsdpipe.store.graph_io import GraphArrays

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


def qlogit(q: float) -> float:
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
        # q = 1 makes a bit type's log-odds infinite: types at +inf and -inf (certain bits
        # that disagree) sum to nan, silently
        with np.errstate(invalid="ignore"):
            lj = np.where(dj == 0, 0.0, dj * qlogit(q_junction))
            lg = np.where(dg == 0, 0.0, dg * qlogit(q_gap))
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
