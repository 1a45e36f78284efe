"""The grid broad phase of the ray cast gives exactly STRtree's pair set (extents that
intersect, touching included), each pair once, ordered by ray."""

from __future__ import annotations

import numpy as np
import shapely
from shapely import STRtree

from bsdpipe.stages.raygrid import EdgeGrid


def _strtree_pairs(a, b, o, dd) -> set[tuple[int, int]]:
    tree = STRtree(shapely.linestrings(np.stack([a, b], axis=1)))
    ri, ei = tree.query(shapely.linestrings(np.stack([o, o + dd], axis=1)))
    return set(zip(ri.tolist(), ei.tolist()))


def _check(a, b, o, dd, cell_m):
    g = EdgeGrid(a, b, cell_m=cell_m)
    ri, ei = g.query(o, dd)
    got = list(zip(ri.tolist(), ei.tolist()))
    assert len(got) == len(set(got))  # once per pair
    assert (np.diff(ri) >= 0).all()
    assert set(got) == _strtree_pairs(a, b, o, dd)


def test_random_segments_and_rays_match_strtree():
    rng = np.random.default_rng(7)
    a = rng.uniform(0, 200, (3000, 2))
    b = a + rng.normal(0, 6, (3000, 2))
    o = rng.uniform(-20, 220, (4000, 2))
    ang = rng.uniform(0, 2 * np.pi, 4000)
    dd = 30 * np.column_stack([np.sin(ang), np.cos(ang)])
    for cell in (3.0, 8.0, 50.0, 1000.0):
        _check(a, b, o, dd, cell)


def test_axis_aligned_and_touching_boxes():
    # walls on a 10 m lattice, rays along lattice lines and ending exactly on walls
    xs = np.arange(0, 60, 10.0)
    a = np.array([[x, y] for x in xs for y in xs] + [[x, y] for x in xs for y in xs])
    b = np.array([[x + 10, y] for x in xs for y in xs] + [[x, y + 10] for x in xs for y in xs])
    o = np.array([[x, y] for x in xs for y in xs] * 4, dtype=float)
    dirs = np.repeat(np.array([[30.0, 0], [0, 30.0], [-30.0, 0], [0, -30.0]]), len(xs) ** 2, 0)
    _check(a, b, o, dirs, 10.0)  # cell edges on the walls
    _check(a, b, o + 1e-12, dirs, 10.0)
    _check(a, b, o, dirs, 7.0)


def test_empty_inputs():
    g = EdgeGrid(np.zeros((0, 2)), np.zeros((0, 2)))
    ri, ei = g.query(np.zeros((3, 2)), np.ones((3, 2)))
    assert len(ri) == len(ei) == 0
    g = EdgeGrid(np.zeros((1, 2)), np.ones((1, 2)))
    ri, _ = g.query(np.zeros((0, 2)), np.zeros((0, 2)))
    assert len(ri) == 0
