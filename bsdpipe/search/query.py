"""Query parsing and packing: BSD sequences and turn flags (ints, strings, arrays) -> packed words."""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.stages import routes

BSD_TOKEN = re.compile(r"^[01]{4}$")
U64 = np.uint64
MASK32 = np.uint64(0xFFFFFFFF)


# -- query parsing and packing ------------------------------------------------------------
def parse_descriptor(descriptor: Any) -> np.ndarray:
    """A query descriptor -> uint8 array of n BSDs (0..15).

    Accepts ``"0000,0101,..."`` (comma separated 4-character FBLR tokens of 0/1), a sequence
    of such tokens, or a sequence/array of ints 0..15.
    """
    if isinstance(descriptor, str):
        tokens: Sequence[Any] = [t.strip() for t in descriptor.split(",")]
    elif isinstance(descriptor, np.ndarray):
        tokens = descriptor.ravel().tolist() if descriptor.ndim <= 1 else None  # type: ignore
        if tokens is None:
            raise InputError(f"query descriptor: expected one sequence of BSDs, got an array "
                             f"of shape {descriptor.shape}; use search_batch for many queries.")
    else:
        try:
            tokens = list(descriptor)
        except TypeError:
            raise InputError(f"query descriptor: expected BSDs like '0000,0101' or ints 0..15, "
                             f"got {type(descriptor).__name__}.") from None
    if len(tokens) == 0:
        raise InputError("query descriptor is empty: give at least one BSD, e.g. '0101'.")
    out = np.empty(len(tokens), np.uint8)
    for i, t in enumerate(tokens):
        if isinstance(t, str):
            if not BSD_TOKEN.match(t):
                raise InputError(
                    f"query descriptor: BSD token {i + 1} is {t!r}; each BSD is 4 characters "
                    "of 0/1 in FBLR order (front junction, back junction, left gap, right gap), "
                    "e.g. '0101'.")
            out[i] = int(t, 2)
        elif isinstance(t, (bool, np.bool_)) or not isinstance(t, (int, np.integer)):
            raise InputError(f"query descriptor: BSD {i + 1} is {t!r}; expected an int 0..15 "
                             "or a 4-character string of 0/1 like '0101'.")
        elif not 0 <= int(t) <= 15:
            raise InputError(f"query descriptor: BSD {i + 1} is {int(t)}; a BSD is 4 bits, "
                             "so 0..15.")
        else:
            out[i] = int(t)
    return out


def parse_turns(turns: Any, n: int) -> np.ndarray | None:
    """A turn pattern for a query of n BSDs -> bool array of n-1 (or None: no turn filter).

    Accepts ``"0100"`` (one character 0/1 per step), or a sequence of bools / 0 / 1.
    """
    if turns is None:
        return None
    if isinstance(turns, str):
        bad = sorted(set(turns) - {"0", "1"})
        if bad:
            raise InputError(f"turn pattern {turns!r}: characters {bad} are not 0/1; write one "
                             "0 (no turn) or 1 (turn) per step between BSDs, e.g. '0100'.")
        vals = [c == "1" for c in turns]
    else:
        try:
            raw = list(np.asarray(turns).ravel()) if isinstance(turns, np.ndarray) else list(turns)
        except TypeError:
            raise InputError(f"turn pattern: expected a string of 0/1 or a sequence of bools, "
                             f"got {type(turns).__name__}.") from None
        vals = []
        for i, t in enumerate(raw):
            if isinstance(t, (bool, np.bool_)) or (isinstance(t, (int, np.integer)) and int(t) in (0, 1)):
                vals.append(bool(t))
            else:
                raise InputError(f"turn pattern: entry {i + 1} is {t!r}; expected 0/1 or a bool.")
    if len(vals) != n - 1:
        raise InputError(
            f"turn pattern has {len(vals)} entries but the query has {n} BSDs: it needs n-1 = "
            f"{n - 1} (one per step between consecutive BSDs)."
        )
    return np.asarray(vals, dtype=bool)


_TURN_DIGITS = bytes.maketrans(b"\x00\x01", b"01")
_BSD_VALUES = bytes(range(16))  # b.translate(None, _BSD_VALUES) is empty iff all are 0..15
_M64 = (1 << 64) - 1


def _bsd_bytes(descriptor: Any) -> bytes | None:
    """The BSDs of a 1-D integer array or a list/tuple of Python ints as bytes, when every one
    is in 0..15 and there are 1..48; None for anything else (the full parser decides)."""
    if isinstance(descriptor, np.ndarray):
        if descriptor.ndim != 1 or descriptor.dtype.kind not in "ui":
            return None
        if descriptor.dtype != np.uint8:
            descriptor = descriptor.tolist()
        else:
            b = descriptor.tobytes()
            return b if 0 < len(b) <= 48 and not b.translate(None, _BSD_VALUES) else None
    elif not isinstance(descriptor, (list, tuple)):
        return None
    try:
        b = bytes(descriptor)
    except (TypeError, ValueError):
        return None
    if not 0 < len(b) <= 48 or b.translate(None, _BSD_VALUES) \
            or any(type(x) is bool for x in descriptor):
        return None
    return b


def _turn_bytes(turns: Any, steps: int) -> bytes | None:
    """A bool array or a list/tuple of bools / 0 / 1 of ``steps`` entries as bytes of 0/1;
    None for anything else."""
    if isinstance(turns, np.ndarray):
        if turns.ndim != 1 or turns.dtype != np.bool_:
            return None
        b = turns.tobytes()
    elif isinstance(turns, (list, tuple)):
        try:
            b = bytes(turns)
        except (TypeError, ValueError):
            return None
        if b and max(b) > 1:
            return None
    else:
        return None
    return b if len(b) == steps else None


def quick_query(descriptor: Any, turns: Any) -> tuple[int, np.ndarray, int | None] | None:
    """(n, packed words (3,) uint64, tp or None) of one query given as arrays or lists of ints
    and bools (the common programmatic form), without the per-token checks of
    :func:`parse_descriptor`; None when the input is of another form or not plainly valid, so
    that the full parser handles it (and words its error)."""
    b = _bsd_bytes(descriptor)
    if b is None:
        return None
    n = len(b)
    tp = None
    if turns is not None:
        t = _turn_bytes(turns, n - 1)
        if t is None:
            return None
        tp = int(t.translate(_TURN_DIGITS)[::-1], 2) if t else 0
    v = int(b.hex()[1::2][::-1], 16)  # step i's BSD at bits [4i, 4i + 4)
    return n, np.array((v & _M64, (v >> 64) & _M64, v >> 128), dtype=U64), tp


def n_words(n: int) -> int:
    """Descriptor words (uint64) a route of n steps can use: 4 bits per step."""
    return (4 * n + 63) // 64


def pack_descriptors(bsd: np.ndarray) -> np.ndarray:
    """(Q, n) uint8 BSDs -> (Q, 3) uint64 words d0, d1, d2 (``routes.pack``'s layout)."""
    bsd = np.asarray(bsd, dtype=np.uint8)
    if bsd.shape[1] > 48:
        raise InputError(f"query descriptor of {bsd.shape[1]} BSDs: at most 48 fit the "
                         "192-bit descriptor.")
    return np.stack(routes.pack(bsd), axis=1)


def pack_turns(turns: np.ndarray) -> np.ndarray:
    """(Q, n-1) bool -> (Q,) uint64 turn patterns (``routes.turn_pattern``'s layout)."""
    t = np.asarray(turns, dtype=bool)
    if t.shape[1] > 64:
        raise InputError(f"turn pattern of {t.shape[1]} steps: at most 64 fit in tp (uint64).")
    return routes.turn_pattern(t)
