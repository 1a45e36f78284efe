"""Emission models of the fast filter: a capture's likelihood over the codes of the nodes.

A node's code packs what the map says it should look like (the BSD, map layers); an
emission turns a capture's estimates into a likelihood over the codes (``lik``), and the
filter reads each state's entry at ``lik_index`` of its node.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bsdpipe.core.errors import InputError
from bsdpipe.localise.beyond.hmm import Observation
from bsdpipe.localise.beyond.observation import ObservationModel
from bsdpipe.store.graph_io import GraphArrays


@dataclass
class Capture(Observation):
    """An :class:`~bsdpipe.localise.beyond.hmm.Observation` with an absolute heading reading
    (compass) and, optionally, the BSD's soft likelihood: ``bsd_lik`` (16,) over true BSDs,
    which a :class:`FactorEmission` uses for its BSD factor (the code's low 4 bits) in place
    of its confusion column of the estimated bits (or over the true values of a soft-only
    first factor: 256 graded BSDs); ``factor_bins``, per factor of the code, the confidence
    bin of its estimate (for a factor whose table is binned)."""

    compass_deg: float | None = None
    bsd_lik: np.ndarray | None = None
    factor_bins: tuple[int, ...] | None = None


class CodeEmission:
    """Descriptor likelihood over integer node codes: ``codes`` (N,) per node, ``table``
    (K, K) ``P(estimate | true)`` indexed ``[true, estimate]``. An observation's ``bsd`` is
    the estimated code; ``likelihood`` (K,) a soft vector."""

    def __init__(self, codes: np.ndarray, table: np.ndarray, name: str = "code"):
        self.codes = np.asarray(codes, dtype=np.int64)
        self.table = np.asarray(table, dtype=np.float64)
        self.name = name
        k = self.table.shape[0]
        if self.table.ndim != 2 or self.table.shape != (k, k):
            raise InputError(f"{name} emission: the table must be square, got {self.table.shape}.")
        if self.codes.size and (self.codes.min() < 0 or self.codes.max() >= k):
            raise InputError(f"{name} emission: node codes outside 0..{k - 1}.")

    @property
    def n_codes(self) -> int:
        return int(self.table.shape[0])

    @property
    def lik_index(self) -> np.ndarray:
        """(N,) each node's entry in ``lik`` and ``pair_rest`` (here its code)."""
        return self.codes

    def pair(self, prev: Observation, obs: Observation) -> np.ndarray | None:
        """(K, K) likelihood of ``obs`` over (code of the previous capture's state, code of
        this one's) given the previous observation ``prev``; or, per factor f of the code,
        (tables (F, P, P), shifts (F,), masks (F,)) int64: the move's likelihood the product of
        ``tables[f]`` at the two codes' bits ``(code >> shifts[f]) & masks[f]``; None: the
        per-code term alone (independent captures)."""
        return None

    def pair_rest(self, obs: Observation) -> np.ndarray:
        """(K,) the per-code likelihood of what ``pair`` does not score (the factors of the
        code without an error chain); all ones here."""
        return np.ones(self.n_codes)

    def lik(self, obs: Observation) -> np.ndarray:
        """(K,) P(obs | true code)."""
        k = self.n_codes
        if obs.likelihood is not None:
            v = np.asarray(obs.likelihood, dtype=np.float64)
            if v.shape != (k,):
                raise InputError(f"observation likelihood must have {k} entries, got {v.shape}.")
            return v
        if obs.bsd is None:
            raise InputError("observation has neither an estimate nor a likelihood vector.")
        b = int(obs.bsd)
        if not 0 <= b < k:
            raise InputError(f"observed {self.name} {b} outside 0..{k - 1}.")
        return self.table[:, b]


class FactorEmission(CodeEmission):
    """A code made of independent factors (low bits first): ``tables[i]`` (2^b_i, 2^b_i)
    ``P(estimate | true)`` of factor i, or (bins, 2^b_i, 2^b_i) ``P(estimate | true,
    confidence bin)`` indexed ``[bin, true, estimate]`` (each capture's bin in
    ``factor_bins``); the
    likelihood of an estimated code is the product of
    the factors' (their Kronecker product), computed per observation, so the (K, K) table of
    a wide code is never formed.

    ``soft_bits`` > 0: factor 0 (``tables[0]`` None) has that many bits and no table; every
    capture brings its likelihood over them (``bsd_lik``). ``compact``: the likelihood is
    computed only at the codes the nodes have (``lik_index`` their positions among
    them) by gathering each factor's column, not over all 2^bits codes: for a wide code
    whose few values occur."""

    def __init__(self, codes: np.ndarray, tables: list[np.ndarray | None], name: str = "code",
                 soft_bits: int = 0, compact: bool = False):
        self.codes = np.asarray(codes, dtype=np.int64)
        self.name = name
        self.soft_bits = int(soft_bits)
        self.tables, self.bits = [], []
        for f, t in enumerate(tables):
            if f == 0 and self.soft_bits:
                if t is not None:
                    raise InputError(f"{name} emission: a soft-only first factor takes no "
                                     "table (None).")
                self.tables.append(None)
                self.bits.append(self.soft_bits)
                continue
            t = np.asarray(t, dtype=np.float64)
            k = t.shape[-1]
            if t.ndim not in (2, 3) or t.shape[-2:] != (k, k) or k & (k - 1):
                raise InputError(f"{name} emission: each factor's table must be square with a "
                                 f"power-of-two side (per bin: bins x K x K), got {t.shape}.")
            self.tables.append(t)
            self.bits.append(k.bit_length() - 1)
        k = 1 << sum(self.bits)
        if self.codes.size and (self.codes.min() < 0 or self.codes.max() >= k):
            raise InputError(f"{name} emission: node codes outside 0..{k - 1}.")
        self._k = k
        self._shifts = np.concatenate([[0], np.cumsum(self.bits)[:-1]]).astype(np.int64)
        self.compact = bool(compact)
        if self.compact:
            self._ucodes, inv = np.unique(self.codes, return_inverse=True)
            self._index = inv.astype(np.int64).ravel()
            self._fields = [(self._ucodes >> s) & ((1 << nb) - 1)
                            for s, nb in zip(self._shifts, self.bits, strict=True)]

    @property
    def n_codes(self) -> int:
        return self._k

    @property
    def lik_index(self) -> np.ndarray:
        return self._index if self.compact else self.codes

    #: the power a capture's ``bsd_lik`` is taken to (1 / T of a tempered emission)
    soft_power: float = 1.0

    def lik(self, obs: Observation) -> np.ndarray:
        if obs.likelihood is not None or obs.bsd is None:
            if self.compact or self.soft_bits:
                raise InputError(f"{self.name} emission: every capture needs its estimated "
                                 "code (a likelihood vector over codes is not taken here).")
            return super().lik(obs)
        return self._product(int(obs.bsd), obs, range(len(self.tables)))

    def _product(self, b: int, obs: Observation, factors: Sequence[int]) -> np.ndarray:
        """The likelihood over codes (compact: over ``lik_index``) of the factors
        ``factors`` (the others count 1) for the estimated code ``b``."""
        if not 0 <= b < self._k:
            raise InputError(f"observed {self.name} {b} outside 0..{self._k - 1}.")
        use = set(factors)
        if self.compact:
            acc = np.ones(self._ucodes.size)
            for f, (t, nb) in enumerate(zip(self.tables, self.bits, strict=True)):
                if f in use:
                    acc = self.column(f, t, (b >> int(self._shifts[f])) & ((1 << nb) - 1),
                                      obs)[self._fields[f]] * acc
            return acc
        col = np.ones(1)
        for f, (t, nb) in enumerate(zip(self.tables, self.bits, strict=True)):
            v = self.column(f, t, (b >> int(self._shifts[f])) & ((1 << nb) - 1), obs) \
                if f in use else np.ones(1 << nb)
            col = np.kron(v, col)
        return col

    def column(self, f: int, table: np.ndarray | None, value: int, obs: Observation
               ) -> np.ndarray:
        """Factor ``f``'s likelihood over its true values: its table's column of the
        estimated ``value``, or for factor 0 a capture's ``bsd_lik`` (the BSD's 16 values,
        or the ``soft_bits`` of a soft-only factor)."""
        soft = getattr(obs, "bsd_lik", None)
        if f == 0 and soft is None and table is None:
            raise InputError(f"{self.name} emission: its first factor is scored by each "
                             "capture's soft likelihood, and a capture has none.")
        if f or soft is None:
            if table.ndim == 3:
                bins = getattr(obs, "factor_bins", None)
                if bins is None:
                    raise InputError(f"{self.name} emission: factor {f} is scored per "
                                     "confidence bin, and a capture has no bins.")
                return table[int(bins[f]), :, value]
            return table[:, value]
        v = np.asarray(soft, dtype=np.float64)
        want = self.soft_bits or 4
        if self.bits[0] != want or v.shape != (1 << want,):
            raise InputError(f"{self.name} emission: a soft likelihood of the first factor "
                             f"needs {1 << self.bits[0]} values, got {v.shape}.")
        return v if self.soft_power == 1.0 else v ** self.soft_power


class BsdEmission(CodeEmission):
    """The paper's 4-bit BSD with an :class:`ObservationModel`'s confusion."""

    def __init__(self, ga: GraphArrays, model: ObservationModel):
        super().__init__(ga.bsd.astype(np.int64), model.likelihood_table(), name="BSD")
        self.model = model
