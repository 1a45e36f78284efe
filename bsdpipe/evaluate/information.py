"""How many bits each observation carries about where the camera is.

Three measures, per city and per feature (the BSD, a descriptor layer, the turn class):

- **Descriptor entropy** ``H(X)`` (bits): the empirical distribution of a node feature over
  the city's directed nodes; the most a noise-free observation of it can tell per capture.
- **Channel information** ``I(X_est; X)`` (bits per capture): what a noisy estimate (every
  bit right with probability q) says about the true feature: ``H(X_est) - H(X_est | X)``.
- **Entropy rate along routes** ``h_k = H(X_1..X_k) - H(X_1..X_{k-1})`` (bits per step): the
  new information a step brings when the previous k-1 are known, from plug-in block
  entropies of random walks that follow the filter's transition model (uniform successor, no
  immediate reversal); consecutive captures are strongly correlated (a gap or a junction is
  seen from several nodes; a road class holds for a whole street), so ``h_k`` falls well
  below ``H(X)``. Plug-in estimates from ``n_walks`` samples are biased low once the number of
  patterns nears the sample size; k stays small (``k_max``) and the sample size is reported.

The information the whole observation sequence gives about the position is measured with the
filter itself (``bsdpipe.evaluate.cityscale.information_curve``): ``log2 L`` minus the mean
entropy of the location posterior after n captures, and the steps at which it reaches
``log2 L`` (localised) are the "steps needed".
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)


def entropy_bits(counts: np.ndarray) -> float:
    """Shannon entropy (bits) of a histogram."""
    c = np.asarray(counts, dtype=np.float64)
    c = c[c > 0]
    if c.size == 0:
        return 0.0
    p = c / c.sum()
    return float(-(p * np.log2(p)).sum())


def descriptor_entropy(values: np.ndarray, n_values: int) -> dict[str, Any]:
    """Entropy of a per-node feature and its most common value's share."""
    c = np.bincount(np.asarray(values, np.int64), minlength=n_values)
    top = int(np.argmax(c))
    return {"bits": round(entropy_bits(c), 4), "top_value": top,
            "top_share": round(float(c[top] / max(c.sum(), 1)), 4)}


def channel_bits(values: np.ndarray, table: np.ndarray) -> float:
    """``I(X_est; X)`` in bits for a feature with per-node ``values`` and confusion ``table``
    ``[true, est]`` (rows sum to 1)."""
    t = np.asarray(table, dtype=np.float64)
    k = t.shape[0]
    if t.shape != (k, k) or not np.allclose(t.sum(1), 1.0):
        raise InputError("channel_bits: the confusion table must be square with rows summing "
                         "to 1.")
    p = np.bincount(np.asarray(values, np.int64), minlength=k).astype(float)
    p /= p.sum()
    pe = p @ t
    with np.errstate(divide="ignore", invalid="ignore"):
        h_e = -np.nansum(np.where(pe > 0, pe * np.log2(pe), 0.0))
        h_cond = -np.nansum(p[:, None] * np.where(t > 0, t * np.log2(t), 0.0))
    return float(h_e - h_cond)


def channel_bits_factored(codes: np.ndarray, tables: list[np.ndarray]) -> float:
    """``I(X_est; X)`` for a code of independent factors (low bits first, factor i with
    confusion ``tables[i]`` ``[true, est]`` of side 2^b_i): ``H(X_est) - H(X_est | X)``
    with the estimate's distribution pushed through each factor in turn, so the (K, K)
    table of a wide code is never formed."""
    ts = [np.asarray(t, dtype=np.float64) for t in tables]
    sides = [t.shape[0] for t in ts]
    k = int(np.prod(sides))
    p = np.bincount(np.asarray(codes, np.int64), minlength=k).astype(float)
    p /= p.sum()
    # code = f0 + s0 * (f1 + s1 * (...)): C-order axes are (f_last, ..., f0)
    pe = p.reshape(sides[::-1])
    h_cond = 0.0
    for i, t in enumerate(ts):
        ax = len(ts) - 1 - i
        pe = np.moveaxis(np.tensordot(pe, t, axes=([ax], [0])), -1, ax)
        marg = p.reshape(sides[::-1]).sum(axis=tuple(a for a in range(len(ts)) if a != ax))
        with np.errstate(divide="ignore", invalid="ignore"):
            h_cond -= float(np.nansum(marg[:, None] * np.where(t > 0, t * np.log2(t), 0.0)))
    q = pe.ravel()
    q = q[q > 0]
    return float(-(q * np.log2(q)).sum() - h_cond)


def random_walks(ga: GraphArrays, n_walks: int, length: int, seed: int) -> np.ndarray:
    """(n, length) node ids of random walks with the filter's transition model (uniform
    successor, never straight back to the previous location); walks that hit a dead end
    before ``length`` are dropped (so n <= n_walks)."""
    rng = np.random.default_rng([int(seed), 0x1F0])
    deg = np.diff(ga.indptr)
    cur = rng.integers(0, ga.n_nodes, n_walks).astype(np.int64)
    walk = np.full((n_walks, length), -1, np.int64)
    walk[:, 0] = cur
    prev_loc = np.full(n_walks, -1, np.int64)
    alive = np.ones(n_walks, bool)
    maxdeg = int(deg.max()) if deg.size else 0
    for i in range(1, length):
        # candidates: out-neighbours not at the previous location
        offs = np.arange(maxdeg)[None, :]
        ok = offs < deg[cur][:, None]
        cand = np.where(ok, ga.dst[np.minimum(ga.indptr[cur][:, None] + offs,
                                              max(ga.dst.size - 1, 0))], -1)
        ok &= ga.node_location[np.clip(cand, 0, None)] != prev_loc[:, None]
        keys = np.where(ok, rng.random(ok.shape), -1.0)
        j = keys.argmax(1)
        alive &= ok.any(1)
        nxt = cand[np.arange(n_walks), j]
        prev_loc = ga.node_location[cur]
        cur = np.where(alive, nxt, cur)
        walk[:, i] = cur
    return walk[alive]


def block_entropies(symbols: np.ndarray, n_symbols: int, k_max: int) -> list[float]:
    """Plug-in entropies H_1..H_k_max (bits) of the k-grams at the start of each row."""
    s = np.asarray(symbols, np.int64)
    out = []
    code = np.zeros(s.shape[0], np.int64)
    for k in range(1, k_max + 1):
        code = code * n_symbols + s[:, k - 1]
        _, c = np.unique(code, return_counts=True)
        out.append(entropy_bits(c))
    return out


def entropy_rate(ga: GraphArrays, per_node: np.ndarray, n_symbols: int, k_max: int = 4,
                 n_walks: int = 200_000, seed: int = 0,
                 with_turns: bool = False) -> dict[str, Any]:
    """Conditional entropies h_k (bits per step) of a per-node feature along random walks;
    ``with_turns``: the symbol is (feature, signed turn class of the move into the node)."""
    w = random_walks(ga, n_walks, k_max + 1, seed)
    sym = np.asarray(per_node, np.int64)[w]
    n_sym = n_symbols
    if with_turns:
        sign = ga.edge_sign()
        e = ga.edge_index(w[:, :-1].ravel(), w[:, 1:].ravel()).reshape(w.shape[0], -1)
        t = sign[e].astype(np.int64) + 1  # 0 left, 1 straight, 2 right
        sym = sym[:, 1:] * 3 + t
        n_sym = n_symbols * 3
    else:
        sym = sym[:, 1:]
    H = block_entropies(sym, n_sym, k_max)
    h = [H[0]] + [H[k] - H[k - 1] for k in range(1, len(H))]
    return {"H_block_bits": [round(x, 4) for x in H], "h_bits": [round(x, 4) for x in h],
            "samples": int(w.shape[0]), "k_max": k_max,
            "bias_note": (f"plug-in over {w.shape[0]} walks, {n_sym}^{k_max} = "
                          f"{n_sym ** k_max} possible {k_max}-grams")}


def feature_table(ga: GraphArrays, features: dict[str, tuple[np.ndarray, int, Any]],
                  k_max: int = 4, n_walks: int = 200_000, seed: int = 0) -> list[dict[str, Any]]:
    """One row per feature ``name -> (per-node values, n_values, confusion table at q)`` (a
    list of tables: independent factors, :func:`channel_bits_factored`):
    entropy, channel information per capture, entropy rate h_k along routes (noise-free), and
    the channel information of the last step scaled by h_k / H (a rough per-step estimate of
    the new information a noisy capture brings)."""
    rows = []
    for name, (vals, n, table) in features.items():
        de = descriptor_entropy(vals, n)
        ch = (channel_bits_factored(vals, table) if isinstance(table, list)
              else channel_bits(vals, table))
        er = entropy_rate(ga, vals, n, k_max, n_walks, seed)
        hk = er["h_bits"][-1]
        rows.append({"feature": name, "values": n, "entropy_bits": de["bits"],
                     "top_share": de["top_share"], "nonzero_share": round(float(np.mean(
                         np.asarray(vals) != 0)), 4), "channel_bits_per_capture": round(ch, 4),
                     "h_k_bits": er["h_bits"], "new_bits_per_step_est":
                     round(ch * hk / de["bits"], 4) if de["bits"] > 0 else 0.0,
                     "walks": er["samples"]})
    return rows


def steps_needed(prior_bits: float, bits_per_step: float) -> float:
    """Captures needed to gather ``prior_bits`` at a constant rate (inf at rate 0)."""
    return math.inf if bits_per_step <= 0 else prior_bits / bits_per_step
