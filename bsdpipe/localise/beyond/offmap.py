"""Captures that do not sit on the map's locations (the paper's "future work").

Along a true route (a node sequence of the graph), captures are taken at arc-length spacings
drawn uniformly from ``[spacing_min_m, spacing_max_m]`` along the polyline through the route's
locations, each displaced by isotropic Gaussian position noise (``position_noise_m`` per
axis). A capture looks along the road of the route node nearest to it (its grid heading).
Its TRUE descriptor is computed from the map at the capture's own position and heading with
``bsdpipe.stages.descriptors.compute_bsd`` (the same junctions and buildings as the graph's BSDs);
the estimate is that descriptor corrupted by the observation model (flip rate 1 - q). The
travelled distance between captures (odometry) is the arc-length spacing plus Gaussian noise
(``odometry_noise_m``). The
observed heading change between captures is the change of the nearest nodes' headings plus
Gaussian noise (``heading_noise_deg``); its signed turn class uses the graph's tau.

For evaluation a capture's "true location" is the map location of the route node nearest
to it; ``advanced`` counts how many route nodes the traveller passed between captures
(the forward filter models 0, 1 or 2; see :func:`advance_probabilities`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from bsdpipe.core.config import OffMapConfig
from bsdpipe.core.errors import InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.observation import ObservationModel, turn_class
from bsdpipe.store.graph_io import GraphArrays

log = logging.getLogger(__name__)


@dataclass
class Captures:
    """(N, W) arrays; entries past ``length[r]`` are padding (-1 / nan / 0)."""

    x: np.ndarray
    y: np.ndarray
    grid_heading: np.ndarray
    true_bsd: np.ndarray  # uint8, from the map at the capture
    nearest_node: np.ndarray  # int32 route node nearest to the capture (along the route)
    nearest_loc: np.ndarray  # int32
    heading_change: np.ndarray  # (N, W-1) observed, degrees
    signs: np.ndarray  # (N, W-1) int8 observed signed turn class
    advanced: np.ndarray  # (N, W-1) int32 route nodes passed between captures
    distance: np.ndarray  # (N, W-1) observed travelled distance (odometry), metres
    offset_m: np.ndarray  # distance from the capture to its nearest node's location
    length: np.ndarray  # (N,) captures per route

    def estimates(self, model: ObservationModel, seed: int) -> np.ndarray:
        rng = np.random.default_rng([int(seed), 0x0FF3])
        est = model.sample(self.true_bsd, rng)
        valid = np.arange(self.true_bsd.shape[1])[None, :] < self.length[:, None]
        return np.where(valid, est, 0).astype(np.uint8)


def simulate_captures(ga: GraphArrays, grid_heading: np.ndarray, nodes: np.ndarray,
                      lengths: np.ndarray, cfg: OffMapConfig, seed: int,
                      junctions_xy: np.ndarray, buildings: Any,
                      descriptor_cfg: Any = None) -> Captures:
    """Captures along N true routes (node sequences (N, K)); see the module docstring."""
    from bsdpipe.stages.descriptors import compute_bsd

    if not np.isfinite(ga.loc_xy).all():
        raise InputError("offmap: the graph has no location positions (a capture graph?); "
                         "off-location captures need x_m / y_m.")
    gh = np.asarray(grid_heading, dtype=np.float64)
    if gh.shape != (ga.n_nodes,):
        raise InputError(f"offmap: grid_heading needs one value per node ({ga.n_nodes}), got "
                         f"{gh.shape}.")
    rng = np.random.default_rng([int(seed), 0xCA97])
    n_r = nodes.shape[0]
    W = cfg.captures
    x = np.full((n_r, W), np.nan)
    y = np.full((n_r, W), np.nan)
    hh = np.full((n_r, W), np.nan)
    near = np.full((n_r, W), -1, np.int32)
    k_of = np.full((n_r, W), -1, np.int32)
    arc = np.full((n_r, W), np.nan)
    off = np.full((n_r, W), np.nan)
    length = np.zeros(n_r, np.int32)
    for r in range(n_r):  # per route: a few dozen vectorised ops each
        v = nodes[r, :int(lengths[r])]
        pts = ga.loc_xy[ga.node_location[v]]
        seg = np.hypot(*np.diff(pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        steps = rng.uniform(cfg.spacing_min_m, cfg.spacing_max_m, W - 1)
        s = np.concatenate([[0.0], np.cumsum(steps)])
        s = s[s <= cum[-1]]
        m = s.size
        i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, max(seg.size - 1, 0))
        if seg.size:
            t = np.where(seg[i] > 0, (s - cum[i]) / np.where(seg[i] > 0, seg[i], 1), 0.0)
            p = pts[i] + t[:, None] * (pts[i + 1] - pts[i])
            k = np.where(t < 0.5, i, i + 1)
        else:
            p = pts[:1].repeat(m, 0)
            k = np.zeros(m, np.int64)
        noise = rng.normal(0.0, cfg.position_noise_m, (m, 2)) if cfg.position_noise_m else 0.0
        q = p + noise
        x[r, :m], y[r, :m] = q[:, 0], q[:, 1]
        near[r, :m] = v[k]
        arc[r, :m] = s
        k_of[r, :m] = k
        hh[r, :m] = gh[v[k]]
        off[r, :m] = np.hypot(*(q - pts[k]).T)
        length[r] = m
    valid = near >= 0
    bsd = np.zeros((n_r, W), np.uint8)
    if valid.any():
        bsd[valid] = np.asarray(compute_bsd(x[valid], y[valid], hh[valid], junctions_xy,
                                            buildings, descriptor_cfg), dtype=np.uint8)
    # observed heading changes: nearest nodes' true headings, plus noise
    th = np.where(valid, ga.heading[np.clip(near, 0, None)], np.nan)
    ch = wrap_signed_deg(th[:, 1:] - th[:, :-1])
    if cfg.heading_noise_deg > 0:
        ch = wrap_signed_deg(ch + rng.normal(0.0, cfg.heading_noise_deg, ch.shape))
    pair = valid[:, 1:] & valid[:, :-1]
    ch = np.where(pair, ch, np.nan)
    signs = np.where(pair, turn_class(np.nan_to_num(ch), ga.turn_threshold_deg,
                                          ga.turn_strict), 0).astype(np.int8)
    adv = np.where(pair, k_of[:, 1:] - k_of[:, :-1], 0).astype(np.int32)
    dist = arc[:, 1:] - arc[:, :-1]
    if cfg.odometry_noise_m > 0:
        dist = dist + rng.normal(0.0, cfg.odometry_noise_m, dist.shape)
    dist = np.where(pair, dist, np.nan)
    return Captures(x, y, hh, bsd, near, np.where(valid, ga.node_location[np.clip(near, 0, None)], -1)
                    .astype(np.int32), ch, signs, adv, dist, off, length)


def advance_probabilities(caps: Captures, floor: float = 0.01) -> tuple[float, float, float]:
    """Frequencies of advancing 0, 1, >=2 nodes between captures (>= 2 lumped into 2), with a
    floor so no advance is impossible. Calibrate on captures NOT used for testing."""
    valid = np.arange(caps.advanced.shape[1])[None, :] < (caps.length[:, None] - 1)
    a = np.clip(caps.advanced[valid], 0, 2)
    if a.size == 0:
        raise InputError("advance_probabilities: no capture pairs.")
    p = np.bincount(a, minlength=3).astype(float) / a.size
    p = np.maximum(p, floor)
    return tuple(float(v) for v in p / p.sum())


def load_map_inputs(version: Any) -> tuple[np.ndarray, Any, np.ndarray, Any]:
    """(junctions_xy, buildings, node grid headings, descriptor config) of a version."""
    from bsdpipe.stages.bsdfield import map_inputs

    return map_inputs(version)
