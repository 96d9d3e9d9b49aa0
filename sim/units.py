"""Unit conversions, in one place: JSBSim works in feet, knots and slugs; the bus, MAVLink and
X-Plane Connect speak metres and metres per second. Nothing here loads JSBSim, so the adapters
that only talk to the bus can import it."""

import math

FPS_PER_KT = 1.6878098571011957  # feet per second in one knot (1852 m / 3600 s / 0.3048)
M_PER_FT = 0.3048
MPS_PER_KT = FPS_PER_KT * M_PER_FT
EARTH_RADIUS_M = 6_371_008.8  # the mean radius


def north_east_m(
    lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float
) -> tuple[float, float]:
    """The local offset (north, east; metres) of a point from an origin, on a sphere of
    :data:`EARTH_RADIUS_M` (equirectangular: good to well under 1 % within tens of km)."""
    north = math.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    east = math.radians(lon_deg - lon0_deg) * EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    return north, east


def lat_lon_at(
    lat0_deg: float, lon0_deg: float, north_m: float, east_m: float
) -> tuple[float, float]:
    """The point at a local offset from an origin: the inverse of :func:`north_east_m`."""
    lat = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
    return lat, lon


def lat_lon_ahead(
    lat0_deg: float, lon0_deg: float, course_deg: float, ahead_m: float, right_m: float
) -> tuple[float, float]:
    """The point ``ahead_m`` along ``course_deg`` from an origin and ``right_m`` to its right."""
    c = math.radians(course_deg)
    north = ahead_m * math.cos(c) - right_m * math.sin(c)
    east = ahead_m * math.sin(c) + right_m * math.cos(c)
    return lat_lon_at(lat0_deg, lon0_deg, north, east)
