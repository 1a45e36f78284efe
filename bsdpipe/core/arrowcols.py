"""Arrow columns as numpy arrays without pyarrow's pandas shim.

``pyarrow``'s ``Array.to_numpy`` / ``ChunkedArray.to_numpy`` import pandas on first use (about
0.1-0.2 s, more than the rest of a one-shot ``bsdpipe search``). :func:`column_numpy` reads the
data buffer of a null-free integer, float or bool column directly (copying only to join
chunks) and leaves every other column to ``to_numpy``.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _chunk_numpy(a: Any) -> np.ndarray | None:
    import pyarrow.types as pt

    t = a.type
    if a.null_count or not (pt.is_integer(t) or pt.is_floating(t) or pt.is_boolean(t)):
        return None
    n, off = len(a), a.offset
    buf = a.buffers()[1]
    if pt.is_boolean(t):
        if n == 0:
            return np.zeros(0, bool)
        bits = np.frombuffer(buf, np.uint8)
        return np.unpackbits(bits, bitorder="little", count=off + n)[off:].astype(bool)
    if pt.is_floating(t):
        dt = np.dtype(f"<f{t.bit_width // 8}")
    else:
        dt = np.dtype(f"<{'i' if pt.is_signed_integer(t) else 'u'}{t.bit_width // 8}")
    if n == 0:
        return np.zeros(0, dt)
    return np.frombuffer(buf, dt, count=n, offset=off * dt.itemsize)


def column_numpy(col: Any) -> np.ndarray:
    """A pyarrow Array or ChunkedArray as a numpy array (read-only where it is a view)."""
    chunks = col.chunks if hasattr(col, "chunks") else [col]
    parts = [_chunk_numpy(c) for c in chunks]
    if any(p is None for p in parts):
        return col.to_numpy()
    if not parts:
        return col.to_numpy()
    return parts[0] if len(parts) == 1 else np.concatenate(parts)
