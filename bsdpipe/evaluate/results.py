"""The evaluation's result types: one method's per-step arrays, a whole evaluation, its inputs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bsdpipe.core.config import ExtendedConfig, LocaliseConfig
from bsdpipe.evaluate.inputs import Setting, TestRoutes
from bsdpipe.localise import Criterion
from bsdpipe.store.graph_io import GraphArrays
from bsdpipe.store.warehouse import Version

# --------------------------------------------------------------------------------------------
# the batch evaluation
# --------------------------------------------------------------------------------------------
STEP_FIELDS = ("found", "h1", "h2", "n_best", "tied", "tied_elsewhere", "margin",
                "log10_conf", "best_start", "best_path", "end_node", "end_loc", "share",
                "correct_loc", "top1_last5", "top1_end")


@dataclass
class MethodRun:
    """Per-step arrays (N, W) of one (setting, method) and the localisation per criterion."""

    setting: Setting
    method: str
    steps: dict[str, np.ndarray]
    first: dict[str, np.ndarray]  # criterion -> (N,) first localised step (0 = never)
    correct: dict[str, np.ndarray]  # criterion -> (N,) bool
    track_node: np.ndarray  # (N, W) int32, -1 where no tracking
    track_loc: np.ndarray
    seconds: float
    queries: int


@dataclass
class EvalResult:
    routes: TestRoutes
    criteria: list[Criterion]
    runs: list[MethodRun]
    seconds: float
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def primary(self) -> Criterion:
        return self.criteria[0]


# --------------------------------------------------------------------------------------------
# a whole evaluation over a warehouse version
# --------------------------------------------------------------------------------------------
@dataclass
class EvalInputs:
    version: Version
    index: GraphArrays
    routes: TestRoutes
    settings: list[Setting]
    cfg: LocaliseConfig
    criteria: list[Criterion]
    max_len: int
    sweep: bool = False
    estimates: str | None = None
    #: settings of the methods beyond the paper (``Config.extended``)
    extended: ExtendedConfig = field(default_factory=ExtendedConfig)

    @property
    def main_setting(self) -> Setting:
        """The setting the single-q tables and figures use (q = cfg.q when swept)."""
        for s in self.settings:
            if s.q is not None and abs(s.q - self.cfg.q) < 1e-9:
                return s
        return self.settings[0]
