"""Spinning-LiDAR profiles of the simulator: beam elevations, azimuth steps, range and noise models.

A scan is a range image of ``beams x columns`` rays. Beam 0 is the highest one; column ``c`` looks
at azimuth ``-pi + (c + 0.5) * 2 pi / columns`` (counter-clockwise from behind the sensor, x forward,
y left, z up), so every ray direction is fixed for a profile and computed once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# KITTI's Velodyne sits 1.73 m above the road.
MOUNT_HEIGHT = 1.73


@dataclass(frozen=True)
class LidarProfile:
    name: str
    elevations_deg: tuple  # one per beam, any order (sorted high to low on use)
    columns: int  # azimuth steps a revolution
    max_range: float  # no return beyond (metres)
    min_range: float = 1.0  # returns closer than this are dropped (the sensor's blind zone)
    range_noise: float = 0.02  # Gaussian range noise sigma (metres)
    dropout: float = 0.02  # probability that a valid return is lost
    mount_height: float = MOUNT_HEIGHT
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    @property
    def elevations(self) -> np.ndarray:
        """Beam elevations in radians, highest first."""
        return np.sort(np.radians(np.asarray(self.elevations_deg, np.float64)))[::-1].copy()

    @property
    def azimuths(self) -> np.ndarray:
        return -math.pi + (np.arange(self.columns) + 0.5) * (2 * math.pi / self.columns)

    def ray_directions(self) -> np.ndarray:
        """(beams, columns, 3) unit ray directions in the sensor frame (computed once)."""
        if "dirs" not in self._cache:
            el = self.elevations[:, None]
            az = self.azimuths[None, :]
            dirs = np.stack(
                np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1
            )
            self._cache["dirs"] = np.ascontiguousarray(dirs)
        return self._cache["dirs"]

    def column_of(self, azimuth: np.ndarray) -> np.ndarray:
        """Fractional column coordinate of an azimuth (column c spans [c, c + 1))."""
        return (np.asarray(azimuth) + math.pi) * (self.columns / (2 * math.pi))


def _hdl64_elevations() -> tuple:
    # HDL-64E S2: an upper block of 32 lasers from +2 deg to -8.33 deg (~1/3 deg apart) and a lower
    # block of 32 from -8.83 deg to -24.9 deg (~1/2 deg apart).
    upper = np.linspace(2.0, -8.33, 32)
    lower = np.linspace(-8.83, -24.9, 32)
    return tuple(np.round(np.concatenate([upper, lower]), 4))


# VLP-32C laser elevations (datasheet): dense around the horizon, sparse towards +15 and -25 deg.
_VLP32C_ELEVATIONS = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0,
    -2.667, -2.333, -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333,
    1.667, 2.333, 3.333, 4.667, 7.0, 10.333, 15.0,
)

PROFILES = {
    "hdl64": LidarProfile("hdl64", _hdl64_elevations(), columns=2048, max_range=120.0, min_range=2.5),
    "vlp32": LidarProfile("vlp32", _VLP32C_ELEVATIONS, columns=1800, max_range=200.0, min_range=1.0),
    "os128": LidarProfile("os128", tuple(np.linspace(22.5, -22.5, 128)), columns=2048, max_range=120.0,
                          min_range=0.8, range_noise=0.015),
    "vlp16": LidarProfile("vlp16", tuple(np.linspace(15.0, -15.0, 16)), columns=1800, max_range=100.0,
                          min_range=1.0, range_noise=0.03),
}
SENSORS = list(PROFILES)


def get_profile(name: str) -> LidarProfile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}") from None
