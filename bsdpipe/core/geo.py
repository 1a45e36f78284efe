"""Geometry helpers: the local metric CRS (UTM) of an area and true <-> grid bearings.

Headings in bsdpipe are TRUE compass bearings (clockwise from true north, [0, 360)).
Geometry lives in the UTM zone of the area, whose grid north differs from true north by the
meridian convergence gamma (about +2.3 deg in central London, east of zone 30's central
meridian at 3 deg W). With PROJ's sign convention (``Proj.get_factors().meridian_convergence``)
true north has the grid bearing ``-gamma``, so::

    grid_bearing = true_bearing - gamma        true_bearing = grid_bearing + gamma

(UTM is conformal, so every direction at a point is rotated by the same angle.)
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from bsdpipe.core.errors import InputError

WGS84 = "EPSG:4326"


def utm_crs(lon: float, lat: float) -> str:
    """EPSG code of the UTM zone containing (lon, lat), e.g. ``"EPSG:32630"`` for London.

    Plain 6-degree zones (the Norway / Svalbard exceptions are not applied: every zone is a
    valid conformal projection for a city-sized area near it).
    """
    if not (math.isfinite(lon) and math.isfinite(lat)) or not (-180 <= lon <= 180) or not (
        -80 <= lat <= 84
    ):
        raise InputError(
            f"utm_crs: point ({lon}, {lat}) is not a lon/lat inside UTM coverage "
            "(lon in [-180, 180], lat in [-80, 84]); check the extract's coordinates."
        )
    zone = int((lon + 180.0) // 6.0) + 1
    zone = min(zone, 60)
    return f"EPSG:{32600 + zone if lat >= 0 else 32700 + zone}"


def wrap_deg(a: np.ndarray | float) -> np.ndarray:
    """Angles in degrees wrapped to [0, 360) (exactly; 360 - tiny rounds to 0)."""
    out = np.mod(np.asarray(a, dtype=np.float64), 360.0)
    return np.where(out >= 360.0, 0.0, out)


def wrap_signed_deg(a: np.ndarray | float) -> np.ndarray:
    """Signed angles (e.g. heading changes) wrapped to (-180, 180]; positive = clockwise."""
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + 180.0, 360.0) - 180.0
    return np.where(w == -180.0, 180.0, w)


def angle_diff_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest absolute angle between bearings a and b, in [0, 180]."""
    d = np.abs(np.mod(np.asarray(a, np.float64) - np.asarray(b, np.float64), 360.0))
    return np.minimum(d, 360.0 - d)


def grid_bearing(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Bearing (clockwise from grid north, [0, 360)) of the metric vector (dx, dy)."""
    return wrap_deg(np.degrees(np.arctan2(dx, dy)))


class LocalProjection:
    """lon/lat (WGS84) <-> metric CRS, with bearing conversion. Vectorised over numpy arrays."""

    def __init__(self, crs: str):
        import pyproj  # here, not at import: the angle helpers above need numpy only

        try:
            self.crs = pyproj.CRS.from_user_input(crs)
        except pyproj.exceptions.CRSError as e:
            raise InputError(f"CRS {crs!r} is not a valid coordinate reference system ({e}).") from None
        if not self.crs.is_projected:
            raise InputError(f"CRS {crs!r} is not a projected (metric) CRS; use e.g. utm_crs(lon, lat).")
        self.name = crs
        self._fwd = pyproj.Transformer.from_crs(WGS84, self.crs, always_xy=True)
        self._inv = pyproj.Transformer.from_crs(self.crs, WGS84, always_xy=True)
        self._proj = pyproj.Proj(self.crs)

    def __repr__(self) -> str:
        return f"LocalProjection({self.name!r})"

    @classmethod
    def for_area(cls, lon: float, lat: float) -> LocalProjection:
        return cls(utm_crs(lon, lat))

    def to_metric(self, lon, lat) -> tuple[np.ndarray, np.ndarray]:
        x, y = self._fwd.transform(np.asarray(lon, np.float64), np.asarray(lat, np.float64))
        return np.asarray(x, np.float64), np.asarray(y, np.float64)

    def to_lonlat(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        lon, lat = self._inv.transform(np.asarray(x, np.float64), np.asarray(y, np.float64))
        return np.asarray(lon, np.float64), np.asarray(lat, np.float64)

    def grid_convergence_deg(self, lon, lat) -> np.ndarray:
        """Meridian convergence gamma (deg) at lon/lat: ``grid = true - gamma``."""
        lon = np.atleast_1d(np.asarray(lon, np.float64))
        lat = np.atleast_1d(np.asarray(lat, np.float64))
        if lon.size == 0:
            return np.zeros(0)
        f = self._proj.get_factors(lon, lat)
        return np.asarray(f.meridian_convergence, np.float64).reshape(lon.shape)

    def true_to_grid(self, bearing_deg, lon, lat) -> np.ndarray:
        return wrap_deg(np.asarray(bearing_deg, np.float64) - self.grid_convergence_deg(lon, lat))

    def grid_to_true(self, bearing_deg, lon, lat) -> np.ndarray:
        return wrap_deg(np.asarray(bearing_deg, np.float64) + self.grid_convergence_deg(lon, lat))

    def projjson(self) -> dict:
        return self.crs.to_json_dict()


def bbox_polygon_metric(proj: LocalProjection, bbox: Iterable[float], n: int = 16):
    """The lon/lat box (W, S, E, N) as a metric shapely Polygon (edges densified)."""
    import shapely

    w, s, e, nn = map(float, bbox)
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    lon = np.concatenate([w + (e - w) * t, np.full(n, e), e - (e - w) * t, np.full(n, w)])
    lat = np.concatenate([np.full(n, s), s + (nn - s) * t, np.full(n, nn), nn - (nn - s) * t])
    x, y = proj.to_metric(lon, lat)
    return shapely.Polygon(np.column_stack([x, y]))
