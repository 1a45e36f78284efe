"""Graded ground truth: each BSD bit of a node as one of 4 grades of how clearly it holds.

The BSD bits are thresholds on the map's geometry (``descriptors``): a junction within
``radius_m`` in the sector, a run of open rays or a passage between two buildings. The grades
keep what the threshold throws away, 2 bits per FBLR bit (``GRADE_SHIFTS``), and a grade of
2 or 3 is a 1 bit, so :func:`bsd_of_grades` gives the BSD back. What a classifier of images
gets wrong is mostly near the thresholds (``bsdpipe.localise.beyond.graded``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from shapely import STRtree

from bsdpipe.core.config import DescriptorConfig
from bsdpipe.stages.descriptors import (
    TILE_M,
    gap_sector_hits,
    junction_distances_from,
    per_tile,
    ray_splits,
    unique_locations,
)

#: the F / B grades, as fractions of ``radius_m``: the nearest junction of the F / B rule
#: within 2/3 of it (grade 3), within it (2), a near miss within 1.5 times it (1), none (0)
JUNCTION_GRADE_BANDS = (2.0 / 3.0, 1.0, 1.5)
#: the field of each FBLR bit in a graded code (2 bits each): F 6-7, B 4-5, L 2-3, R 0-1
GRADE_SHIFTS = (6, 4, 2, 0)


def gap_grades_from_hits(hits: np.ndarray, touch_keys: np.ndarray, n_buildings: int,
                         min_open: int) -> np.ndarray:
    """(S, n) first-hit ids -> (S,) uint8 grade of the BGAP label: 3 a gap by an open run,
    2 a gap only by two buildings that do not touch, 1 no gap though some ray is open (a run
    too short, or no building at all), 0 no ray open. ``grade >= 2`` is the gap bit."""
    s, n = hits.shape
    if s == 0:
        return np.zeros(0, np.uint8)
    open_ = hits < 0
    any_hit = ~open_.all(axis=1)
    if min_open <= n:
        win = np.lib.stride_tricks.sliding_window_view(open_, min_open, axis=1)
        long_open = any_hit & win.all(axis=2).any(axis=1)
    else:
        long_open = np.zeros(s, bool)
    split = any_hit & ray_splits(hits, touch_keys, n_buildings).any(axis=1)
    return np.select([long_open, split, open_.any(axis=1)], [3, 2, 1], 0).astype(np.uint8)


def junction_grades(dist_m: np.ndarray, cfg: DescriptorConfig) -> np.ndarray:
    """Metres to the nearest junction (``inf``: none) -> uint8 grade by
    ``JUNCTION_GRADE_BANDS``; ``grade >= 2`` is the F / B bit."""
    r = cfg.radius_m
    a, b, c = (f * r for f in JUNCTION_GRADE_BANDS)
    d = np.asarray(dist_m, np.float64)
    return np.select([d <= a, d <= b, d <= c], [3, 2, 1], 0).astype(np.uint8)


def bsd_of_grades(grades: Any) -> np.ndarray:
    """Graded codes -> their BSDs (the high bit of each 2-bit field)."""
    g = np.asarray(grades).astype(np.uint8)
    return (((g >> 4) & 0x8) | ((g >> 3) & 0x4) | ((g >> 2) & 0x2) | ((g >> 1) & 0x1)
            ).astype(np.uint8)


def grade_bsd(x: Any, y: Any, grid_heading_deg: Any, junctions_xy: Any, buildings: Any,
              cfg: DescriptorConfig | None = None, node_layer: Any = None,
              junction_layers: Any = None, tile_m: float | None = TILE_M) -> np.ndarray:
    """(N,) uint8 graded BSD of each node (arguments as :func:`compute_bsd`): each FBLR bit
    a 2-bit grade at ``GRADE_SHIFTS``, the junction's by :func:`junction_grades` of the F /
    B rule's nearest distance (radius widened to the last band), the gap's by
    :func:`gap_grades_from_hits` of the label's own rays. A grade of 2 or 3 is a 1 bit, so
    ``bsd_of_grades(grade_bsd(...)) == compute_bsd(...)``; the grades tell a junction 35 m
    ahead (a near miss, grade 1) from none, and a gap only by a passage between two
    buildings (grade 2) from a wide opening (3)."""
    cfg = cfg or DescriptorConfig()
    halo = _reach_m(cfg) + 1.0
    return per_tile(x, y, grid_heading_deg, junctions_xy, buildings, cfg, node_layer,
                    junction_layers, tile_m, tile_grades, halo, "grade_bsd")


def _reach_m(cfg: DescriptorConfig) -> float:
    """How far the grades look for a junction: the last band."""
    return cfg.radius_m * max(1.0, JUNCTION_GRADE_BANDS[-1])


def tile_grades(x: np.ndarray, y: np.ndarray, h: np.ndarray, jxy: np.ndarray,
                bld: np.ndarray, cfg: DescriptorConfig, layers: Any) -> np.ndarray:
    """Graded BSDs of one tile's nodes (``descriptors.per_tile``'s ``fn``)."""
    n = len(x)
    loc = unique_locations(x, y)
    btree = STRtree(bld) if len(bld) else None
    d = junction_distances_from(x, y, h, jxy, bld, cfg, _reach_m(cfg), loc, btree, layers)
    g = (junction_grades(d[:, 0], cfg).astype(np.uint16) << GRADE_SHIFTS[0]
         | junction_grades(d[:, 1], cfg).astype(np.uint16) << GRADE_SHIFTS[1])
    if n and len(bld):
        hit, sidx, touch = gap_sector_hits(x, y, h, bld, cfg, loc, btree)
        gg = gap_grades_from_hits(hit, touch, len(bld), cfg.gap_min_open_rays)
        g |= gg[sidx[:n]].astype(np.uint16) << GRADE_SHIFTS[2]
        g |= gg[sidx[n:]].astype(np.uint16) << GRADE_SHIFTS[3]
    return g.astype(np.uint8)
