"""The paper's consistency criterion and its variants (the one rule every method that claims the
paper's criterion uses): localised at the first step where the best routes of ``steps``
successive steps each share >= ``share`` of the previous step's best-route locations."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bsdpipe.core.config import LocaliseConfig
from bsdpipe.core.errors import ConfigError

#: margin value meaning "no route ending elsewhere exists at all"
NO_COMPETITOR = 10_000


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
CRITERION_SPEC = re.compile(r"^(paper|untied|margin:([0-9]{1,3})|confident:([0-9]{1,3}))$")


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
        m = CRITERION_SPEC.match(spec.strip()) if isinstance(spec, str) else None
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

    def holds(self, good: np.ndarray) -> np.ndarray:
        """(T,) bool of good steps of one sequence -> (T,) whether the criterion holds at each
        step (``steps`` successive good steps end there)."""
        streak = 0
        out = np.zeros(len(good), dtype=bool)
        for j, g in enumerate(np.asarray(good, dtype=bool)):
            streak = streak + 1 if g else 0
            out[j] = bool(self.declares(streak, NO_COMPETITOR))
        return out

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


def path_shares(paths: Sequence[np.ndarray], node_location: np.ndarray) -> np.ndarray:
    """(T,) share of each step's best path's locations that the previous step's best path
    also has, as a share of the previous one's locations (NaN at the first step)."""
    out = np.full(len(paths), np.nan)
    for k in range(1, len(paths)):
        prev = set(node_location[paths[k - 1]].tolist())
        cur = set(node_location[paths[k]].tolist())
        out[k] = len(prev & cur) / max(len(prev), 1)
    return out
