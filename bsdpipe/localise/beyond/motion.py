"""Motion: what the simulator does (``SimMotion``) kept apart from what a filter assumes
(``FilterMotion``).

The simulator walks a true route (a node path of the graph) and takes one capture per step,
advancing 0, 1 or 2 route nodes with probabilities ``SimMotion.advance`` (0: the camera
stopped, 2: a capture was missed). Each capture is ON a map location (its node); the
observed heading change since the previous capture is the change between the two nodes'
headings plus Gaussian noise (``heading_noise_deg``), replaced with probability
``heading_outlier_p`` by a uniform error in +-``heading_outlier_deg``; the observed travelled
distance (odometry) is the route length between the two locations times a per-route scale
error (``odometry_scale_sd``) plus Gaussian noise (``odometry_noise_m``), clipped at 0. The
observed turn flag / signed turn is the class of the observed heading change (graph tau).
The compass reading of each capture (a phone's magnetometer: used only by methods with a
compass) is the node's bearing plus a per-route bias (``compass_bias_deg``, drawn once per
route: a badly calibrated phone) and Gaussian noise per capture (``compass_noise_deg``), from a
random stream of its own (the other sensors' draws do not depend on it).

A filter's assumptions (``FilterMotion``) are separate: its advance probabilities, the sigma
of its heading-change likelihood (plus a floor for outliers), of its odometry likelihood and
of its compass likelihood (independent per capture: it knows nothing of the bias).
``SIM_PRESETS["standard"]`` and ``FILTER_PRESETS["standard"]`` differ in every parameter (the
standard evaluation case); ``SIM_PRESETS["exact"]`` with ``FILTER_PRESETS["known"]`` is the
older setting in which the filter knows that every capture advances exactly one node.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from bsdpipe.core.errors import ConfigError, InputError
from bsdpipe.core.geo import wrap_signed_deg
from bsdpipe.localise.beyond.hmm import FilterConfig
from bsdpipe.localise.beyond.observation import turn_class
from bsdpipe.store.graph_io import GraphArrays


def _check_advance(a: Any, what: str) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in a)
    except (TypeError, ValueError):
        raise ConfigError(f"{what}.advance must be 3 probabilities, got {a!r}.") from None
    if len(t) != 3 or min(t) < 0 or abs(sum(t) - 1) > 1e-9 or t[1] + t[2] == 0:
        raise ConfigError(f"{what}.advance must be 3 probabilities (advance 0, 1, 2 nodes) "
                          f"summing to 1 with P(1) + P(2) > 0, got {a!r}.")
    return t


@dataclass(frozen=True)
class SimMotion:
    """How simulated captures move and what their motion sensors report."""

    advance: tuple[float, float, float] = (0.0, 1.0, 0.0)
    heading_noise_deg: float = 5.0
    heading_outlier_p: float = 0.0
    heading_outlier_deg: float = 45.0
    odometry_noise_m: float = 0.5
    odometry_scale_sd: float = 0.0
    compass_noise_deg: float = 15.0  # per capture
    compass_bias_deg: float = 5.0  # per route (sd of a constant offset drawn once per route)
    name: str = "custom"

    def __post_init__(self) -> None:
        object.__setattr__(self, "advance", _check_advance(self.advance, "sim motion"))
        for k in ("heading_noise_deg", "heading_outlier_deg", "odometry_noise_m",
                  "odometry_scale_sd", "compass_noise_deg", "compass_bias_deg"):
            if not getattr(self, k) >= 0:
                raise ConfigError(f"sim motion: {k} must be >= 0, got {getattr(self, k)}.")
        if not 0 <= self.heading_outlier_p < 1:
            raise ConfigError(f"sim motion: heading_outlier_p must be in [0, 1), got "
                              f"{self.heading_outlier_p}.")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class FilterMotion:
    """What a forward filter assumes about the motion between captures."""

    advance: tuple[float, float, float] = (0.0, 1.0, 0.0)
    heading_sigma_deg: float = 10.0
    heading_floor: float = 0.0  # weight of a heading change the Gaussian finds impossible
    distance_sigma_m: float = 4.0  # odometry likelihood (methods that use odometry)
    distance_floor: float = 0.0  # added to the odometry Gaussian (a wider tail; node filters)
    edge_sigma_m: float = 1.2  # odometry likelihood of the sub-node filters (+ bin quantisation)
    compass_sigma_deg: float = 20.0  # compass likelihood (methods with a compass)
    name: str = "custom"

    def __post_init__(self) -> None:
        object.__setattr__(self, "advance", _check_advance(self.advance, "filter motion"))
        if not (self.heading_sigma_deg > 0 and self.distance_sigma_m > 0
                and self.compass_sigma_deg > 0):
            raise ConfigError("filter motion: heading_sigma_deg, distance_sigma_m and "
                              "compass_sigma_deg must be > 0.")
        if not 0 <= self.heading_floor < 1:
            raise ConfigError(f"filter motion: heading_floor must be in [0, 1), got "
                              f"{self.heading_floor}.")

    def filter_config(self, motion: str = "heading", odometry: bool = False,
                      radius_m: float = 0.0, threshold: float = 0.99) -> FilterConfig:
        return FilterConfig(advance=self.advance, motion=motion,
                            heading_sigma_deg=self.heading_sigma_deg,
                            motion_floor=self.heading_floor,
                            distance_sigma_m=self.distance_sigma_m if odometry else 0.0,
                            distance_floor=self.distance_floor if odometry else 0.0,
                            localise_threshold=threshold, localise_radius_m=radius_m)

    def edge_config(self, radius_m: float = 0.0, bin_m: float = 2.5) -> Any:
        from bsdpipe.localise.beyond.edge import EdgeFilterConfig

        return EdgeFilterConfig(bin_m=bin_m, distance_sigma_m=self.edge_sigma_m,
                                heading_sigma_deg=self.heading_sigma_deg,
                                motion_floor=self.heading_floor, localise_radius_m=radius_m)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


SIM_PRESETS = {
    "exact": SimMotion(name="exact"),
    "standard": SimMotion(advance=(0.02, 0.93, 0.05), heading_noise_deg=6.0,
                          heading_outlier_p=0.03, heading_outlier_deg=40.0,
                          odometry_noise_m=0.7, odometry_scale_sd=0.03, name="standard"),
}
FILTER_PRESETS = {
    "known": FilterMotion(advance=(0.0, 1.0, 0.0), heading_sigma_deg=10.0, heading_floor=0.0,
                          distance_sigma_m=4.0, name="known"),
    "standard": FilterMotion(advance=(0.05, 0.90, 0.05), heading_sigma_deg=10.0,
                             heading_floor=0.02, distance_sigma_m=2.0, name="standard"),
}


def preset_pair(name: str) -> tuple[SimMotion, FilterMotion]:
    """("standard" | "exact") -> (simulator, filter) settings: "standard" = deliberately
    different, "exact" = the filter knows one node per capture."""
    if name == "standard":
        return SIM_PRESETS["standard"], FILTER_PRESETS["standard"]
    if name == "exact":
        return SIM_PRESETS["exact"], FILTER_PRESETS["known"]
    raise ConfigError(f"motion preset {name!r} unknown; choose 'standard' (simulator and filter "
                      "deliberately different) or 'exact' (the filter knows the simulator's "
                      "one node per capture).")


@dataclass
class Captures:
    """On-location captures of R routes, (R, W) / (R, W-1) arrays; past ``length`` padding."""

    nodes: np.ndarray  # int32 node of each capture (-1 padding)
    length: np.ndarray  # (R,) captures per route
    heading_change: np.ndarray  # observed, degrees (nan padding)
    signs: np.ndarray  # int8 observed signed turn class
    distance: np.ndarray  # observed travelled distance, metres (nan padding)
    advanced: np.ndarray  # int8 route nodes advanced
    xy: np.ndarray | None = None  # (R, W, 2) capture positions (off-location captures)
    true_bsd: np.ndarray | None = None  # (R, W) the capture's own BSD (off-location)
    compass: np.ndarray | None = None  # (R, W) observed bearing, degrees (nan padding)

    FIELDS = ("nodes", "length", "heading_change", "signs", "distance", "advanced", "xy",
              "true_bsd", "compass")

    def rows(self, idx: np.ndarray) -> Captures:
        return Captures(*(None if getattr(self, f) is None else getattr(self, f)[idx]
                          for f in self.FIELDS))

    @property
    def turns(self) -> np.ndarray:
        return self.signs != 0


def simulate(ga: GraphArrays, routes: np.ndarray, route_len: np.ndarray, sim: SimMotion,
             width: int, seed: int, follow_routes: bool = False) -> Captures:
    """Up to ``width`` captures along each route (R, K) (see the module docstring). With
    ``follow_routes`` every capture is the next route node (advance 1: published routes whose
    nodes are the captures); only the sensor noise is simulated."""
    nodes_in = np.asarray(routes, dtype=np.int64)
    n_r = nodes_in.shape[0]
    rng = np.random.default_rng([int(seed), 0x5A1D])
    adv_p = (0.0, 1.0, 0.0) if follow_routes else sim.advance
    adv = rng.choice(3, size=(n_r, max(width - 1, 0)), p=adv_p).astype(np.int64)
    pos = np.concatenate([np.zeros((n_r, 1), np.int64), np.cumsum(adv, axis=1)], axis=1)
    rl = np.asarray(route_len, dtype=np.int64)
    ok = pos < rl[:, None]
    length = ok.all(1) * width + (~ok.all(1)) * np.argmin(ok, axis=1)
    length = length.astype(np.int32)
    valid = np.arange(width)[None, :] < length[:, None]
    pos_c = np.where(valid, pos, 0)
    cap = np.where(valid, np.take_along_axis(nodes_in, pos_c, axis=1), -1).astype(np.int32)
    pair = valid[:, 1:] & valid[:, :-1]
    # observed heading changes
    h = ga.heading[np.clip(cap, 0, None)]
    ch = wrap_signed_deg(h[:, 1:] - h[:, :-1])
    noise = rng.normal(0.0, sim.heading_noise_deg, ch.shape) if sim.heading_noise_deg else 0.0
    out_m = rng.random(ch.shape) < sim.heading_outlier_p
    outl = rng.uniform(-sim.heading_outlier_deg, sim.heading_outlier_deg, ch.shape)
    obs_ch = wrap_signed_deg(ch + np.where(out_m, outl, noise))
    obs_ch = np.where(pair, obs_ch, np.nan)
    signs = np.where(pair, turn_class(np.nan_to_num(obs_ch), ga.turn_threshold_deg,
                                          ga.turn_strict), 0)
    # odometry: route length between the two captures' positions along the route
    xy = _loc_xy(ga)[ga.node_location[np.clip(nodes_in, 0, None)]]
    seg = np.hypot(*(xy[:, 1:] - xy[:, :-1]).transpose(2, 0, 1))
    seg = np.where(np.isfinite(seg), seg, np.nan)
    cum = np.concatenate([np.zeros((n_r, 1)), np.nancumsum(seg, axis=1)], axis=1)
    arc = np.take_along_axis(cum, pos_c, axis=1)
    scale = 1.0 + (rng.normal(0.0, sim.odometry_scale_sd, (n_r, 1)) if sim.odometry_scale_sd
                   else 0.0)
    d = (arc[:, 1:] - arc[:, :-1]) * scale
    if sim.odometry_noise_m:
        d = d + rng.normal(0.0, sim.odometry_noise_m, d.shape)
    if not np.isfinite(_loc_xy(ga)).all():
        d = np.full(d.shape, np.nan)
    d = np.where(pair, np.maximum(d, 0.0), np.nan)
    # compass: its own stream, so the captures above are those of a run without it
    crng = np.random.default_rng([int(seed), 0xC0A5])
    bias = crng.normal(0.0, sim.compass_bias_deg, (n_r, 1)) if sim.compass_bias_deg else 0.0
    cn = crng.normal(0.0, sim.compass_noise_deg, h.shape) if sim.compass_noise_deg else 0.0
    compass = np.where(valid, (h + bias + cn) % 360.0, np.nan)
    return Captures(cap, length, obs_ch, signs.astype(np.int8), d,
                    np.where(pair, adv, 0).astype(np.int8), compass=compass)


def from_offmap(c: Any) -> Captures:
    """``bsdpipe.offmap.Captures`` (captures between the map's locations) as Captures: the
    node is the route node nearest to the capture, ``xy`` its position, ``true_bsd`` the BSD
    the map gives at the capture itself."""
    return Captures(c.nearest_node.astype(np.int32), c.length.astype(np.int32),
                    c.heading_change, c.signs.astype(np.int8), c.distance,
                    c.advanced.astype(np.int8), np.stack([c.x, c.y], axis=-1),
                    c.true_bsd.astype(np.uint8))


def check_odometry(ga: GraphArrays, method: str) -> None:
    """A method that uses odometry needs the graph's location positions (x_m, y_m)."""
    xy = _loc_xy(ga)
    if not np.isfinite(xy).all():
        n = int((~np.isfinite(xy).all(1)).sum())
        raise InputError(f"method {method}: uses odometry (travelled distances between "
                         f"captures), but {n} of the graph's {xy.shape[0]} locations have "
                         "no position (x_m / y_m); import the capture graph with lon / lat, or "
                         "choose a method without odometry (e.g. hmm+heading).")


def _loc_xy(ga: GraphArrays) -> np.ndarray:
    """(L, 2) metric positions of the locations (NaN where the graph has none)."""
    if ga.loc_xy is None:
        return np.full((ga.n_locations, 2), np.nan)
    return ga.loc_xy
