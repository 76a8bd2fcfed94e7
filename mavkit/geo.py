"""The mission frame: local ENU metres about a geodetic origin, shared by the agent and the sitl."""
from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_378_137.0


@dataclass(frozen=True)
class Origin:
    """Geodetic origin of the local frame (degrees, metres AMSL)."""

    lat: float = 1.2966  # near Singapore, where the paper's experiment flew
    lon: float = 103.7764
    alt: float = 0.0

    def to_global(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """Local ENU metres to (lat°, lon°, alt m AMSL), flat-earth about the origin."""
        lat = self.lat + math.degrees(y / EARTH_RADIUS_M)
        lon = self.lon + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(self.lat))))
        return lat, lon, self.alt + z

    def to_local(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        y = math.radians(lat - self.lat) * EARTH_RADIUS_M
        x = math.radians(lon - self.lon) * EARTH_RADIUS_M * math.cos(math.radians(self.lat))
        return x, y, alt - self.alt
