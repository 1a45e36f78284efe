"""Route descriptors and turn patterns packed into uint64 words, and the bucket of a turn pattern.

Step i's BSD sits at bits [4i, 4i+4) of a 192-bit integer stored as d0 (bits 0-63), d1, d2;
the turn pattern tp has bit i = turn between steps i and i+1 (docs/DESIGN.md)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.store.graph_io import (  # noqa: F401 (the route-key view of the graph)
    GraphArrays,
    decode,
    decode_batch,
    from_graph,
    graph_arrays,
    load_graph_arrays,
    require_columns,
)

if TYPE_CHECKING:  # (a one-shot search imports no configuration)
    from bsdpipe.core.config import RouteConfig

FORMAT_VERSION = 1  # bump when the on-disk route format or enumeration semantics change
MAX_DESCRIPTOR_STEPS = 48  # 3 x 64 bits / 4 bits per step
MAX_TURN_STEPS = 64  # tp is one uint64: 64 edges, so routes of up to 65 nodes
BUCKET_HASH = "splitmix64(tp) % n_buckets"
COLUMNS = ("start", "path", "tp", "d0", "d1", "d2")
SCHEMA = pa.schema([
    ("start", pa.uint32()), ("path", pa.uint64()), ("tp", pa.uint64()),
    ("d0", pa.uint64()), ("d1", pa.uint64()), ("d2", pa.uint64()),
])
U64_MAX = np.uint64(0xFFFFFFFFFFFFFFFF)


# --------------------------------------------------------------------------------------
# graph arrays + validation
# --------------------------------------------------------------------------------------
def check_max_len(max_len: int) -> int:
    """M must be 1..48: 4 bits per step in 192 bits (d0..d2); tp alone would allow 64."""
    if isinstance(max_len, bool) or not isinstance(max_len, (int, np.integer)):
        raise ConfigError(f"routes.max_len (M) must be an integer, got {max_len!r}.")
    m = int(max_len)
    if m < 1 or m > MAX_TURN_STEPS:
        raise ConfigError(f"routes.max_len (M) must be in 1..{MAX_DESCRIPTOR_STEPS}, got {m}: a "
                          "route has at least one node, and the turn pattern tp is one uint64.")
    if m > MAX_DESCRIPTOR_STEPS:
        raise ConfigError(f"routes.max_len (M) = {m} exceeds {MAX_DESCRIPTOR_STEPS}: the packed "
                          f"descriptor d0..d2 holds 192 bits = {MAX_DESCRIPTOR_STEPS} steps of 4 "
                          "bits (tp would hold 64 edges, but a 4th descriptor word is not "
                          f"supported). Use M <= {MAX_DESCRIPTOR_STEPS}.")
    return m


# --------------------------------------------------------------------------------------
# packing
# --------------------------------------------------------------------------------------
def pack(bsd_seq: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pack BSD sequences (n,) or (P, n) of 0..15 into d0, d1, d2 (uint64 arrays of shape (P,)).

    Step i goes to bits [4i, 4i+4) of the 192-bit integer d0 + d1 << 64 + d2 << 128.
    """
    a = np.asarray(bsd_seq)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2:
        raise InputError(f"pack: expected a (n,) or (P, n) array of BSDs, got shape {a.shape}.")
    if a.shape[1] > MAX_DESCRIPTOR_STEPS:
        raise InputError(f"pack: {a.shape[1]} steps exceed {MAX_DESCRIPTOR_STEPS} (192 bits).")
    if a.size and (a.min() < 0 or a.max() > 15):
        raise InputError("pack: BSD values must be in 0..15.")
    # a fixed number of numpy calls whatever n, on bytes: pad to 48 steps, two steps per byte
    # (step 2j in the low nibble), the 24 bytes read as three little-endian uint64 words
    padded = np.zeros((a.shape[0], MAX_DESCRIPTOR_STEPS), dtype=np.uint8)
    padded[:, : a.shape[1]] = a
    nibbles = padded[:, 0::2] | (padded[:, 1::2] << np.uint8(4))
    words = nibbles.view("<u8").astype(np.uint64, copy=False)
    return words[:, 0].copy(), words[:, 1].copy(), words[:, 2].copy()


def unpack(d0: Any, d1: Any, d2: Any, n: int) -> np.ndarray:
    """Inverse of :func:`pack`: (P, n) uint8 BSDs."""
    words = np.stack([np.atleast_1d(np.asarray(d, dtype=np.uint64)) for d in (d0, d1, d2)])
    out = np.empty((words.shape[1], n), dtype=np.uint8)
    for i in range(n):
        out[:, i] = (words[i // 16] >> np.uint64(4 * (i % 16))) & np.uint64(15)
    return out


def turn_pattern(turn_seq: Any) -> np.ndarray:
    """Turn sequences (n-1,) or (P, n-1) of bools -> tp uint64 (P,): bit i = turn of edge i."""
    a = np.asarray(turn_seq, dtype=bool)
    if a.ndim == 1:
        a = a[None, :]
    if a.shape[1] > MAX_TURN_STEPS:
        raise InputError(f"turn_pattern: {a.shape[1]} edges exceed 64 bits.")
    shift = np.arange(a.shape[1], dtype=np.uint64)[None, :]
    return (a.astype(np.uint64) << shift).sum(axis=1, dtype=np.uint64)


def unpack_turns(tp: Any, n: int) -> np.ndarray:
    """Inverse of :func:`turn_pattern` for routes of n nodes: (P, n-1) bool."""
    t = np.atleast_1d(np.asarray(tp, dtype=np.uint64))
    sh = np.arange(max(n - 1, 0), dtype=np.uint64)
    return ((t[:, None] >> sh[None, :]) & np.uint64(1)).astype(bool)


# --------------------------------------------------------------------------------------
# buckets
# --------------------------------------------------------------------------------------
def splitmix64(x: Any) -> np.ndarray:
    """The splitmix64 finaliser (Steele et al.), vectorised over uint64 (wrapping arithmetic)."""
    z = np.atleast_1d(np.asarray(x, dtype=np.uint64)).copy()
    with np.errstate(over="ignore"):
        z += np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return z


def bucket_of(tp: Any, n_buckets: int) -> Any:
    """Bucket of turn pattern(s) ``tp``: ``splitmix64(tp) % n_buckets`` (int, or int64 array).

    splitmix64(x) = z ^ (z >> 31) with z from x + 0x9E3779B97F4A7C15, then
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9, z = (z ^ (z >> 27)) * 0x94D049BB133111EB,
    all mod 2^64. Search computes the same to read only the query's bucket.
    """
    if int(n_buckets) < 1:
        raise InputError(f"bucket_of: n_buckets must be >= 1, got {n_buckets}.")
    scalar = np.ndim(tp) == 0
    b = (splitmix64(tp) % np.uint64(n_buckets)).astype(np.int64)
    return int(b[0]) if scalar else b


def n_buckets_for(length: int, rows: int, rc: RouteConfig) -> int:
    """Buckets for one length: a power of two <= 64 giving ~``rc.bucket_rows`` rows each, and
    never more than the 2^(n-1) possible turn patterns."""
    want = max(1, math.ceil(rows / rc.bucket_rows))
    nb = 1 << (want - 1).bit_length()
    return int(min(nb, rc.max_buckets, 1 << min(length - 1, 62)))
