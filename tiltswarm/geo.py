"""Local NED and the globe: the simulated vehicles' home and a flat-earth conversion about it
(what GLOBAL_POSITION_INT reports, what the viewers' maps show)."""

from __future__ import annotations

import math
from collections.abc import Sequence

EARTH_RADIUS_M = 6_378_137.0
#: Home of the simulated vehicles (latitude, longitude [deg], altitude AMSL [m]).
DEFAULT_HOME = (47.397742, 8.545594, 488.0)


def geodetic(
    home: Sequence[float], north_m: float, east_m: float, down_m: float
) -> tuple[float, float, float]:
    """Latitude, longitude [deg] and altitude AMSL [m] of a local NED point [m] from ``home``
    (latitude, longitude [deg], altitude AMSL [m]), on a flat earth about home."""
    lat0, lon0, alt0 = home
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - down_m
