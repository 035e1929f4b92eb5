"""Spinning-LiDAR profiles of the simulator: beam elevations, azimuth steps, range and noise models.

A scan is a range image of ``beams x columns`` rays. Beam 0 is the highest one; column ``c`` looks
at azimuth ``-pi + (c + 0.5) * 2 pi / columns`` (counter-clockwise from behind the sensor, x forward,
y left, z up), so every ray direction is fixed for a profile and computed once.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

# KITTI's Velodyne sits 1.73 m above the road.
MOUNT_HEIGHT = 1.73


@dataclass(frozen=True)
class Remission:
    """A compressive intensity response like KITTI's remission (hdl64; measured in docs/SIMULATOR.md).

    ``x`` = reflectivity x laser gain x incidence term, as in the linear model; the remission is
    ``gain * x ** gamma`` (dark asphalt and bright walls differ by a factor 1.6 in KITTI, not 3.5),
    times ``1 / (1 + (range / half_range) ** falloff_power)`` (KITTI's remission fades beyond 30 m),
    plus noise; returns weaker than ``zero_below`` are reported as 0 (9 % of KITTI's points are).
    Car paint is specular at 905 nm: KITTI's cars are dark (median 0.08, 45 % of their points at 0),
    so vehicles get ``vehicle_gain`` of that.
    """

    gain: float = 0.62
    gamma: float = 0.26
    half_range: float = 41.0
    falloff_power: float = 5.0
    noise: float = 0.045
    zero_below: float = 0.13
    vehicle_gain: float = 0.4

    def __call__(self, x: np.ndarray, ranges: np.ndarray, vehicle: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        value = self.gain * np.power(np.maximum(x, 0.0), self.gamma) / (1.0 + (ranges / self.half_range) ** self.falloff_power)
        value = np.where(vehicle, self.vehicle_gain * value, value)
        noisy = np.clip(value + rng.normal(0.0, self.noise, len(value)), 0.0, 1.0)
        return np.where(value < self.zero_below, 0.0, noisy)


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
    # Scale of the materials' no-return probabilities (glass, dark paint, facade windows).
    no_return_scale: float = 1.0
    # Sigma (metres) of the surface texture along the normal: the range moves by texture / cos(incidence),
    # which is what makes far ground, seen at grazing incidence, noisy in real scans. 0 = off.
    surface_texture: float = 0.0
    # Lowest beams blocked by the vehicle itself, per azimuth bin (uniform bins from -180 deg); () = none.
    blocked_beams: tuple = ()
    remission: Remission | None = None  # None: the linear intensity model (docs/SIMULATOR.md)
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def beams(self) -> int:
        return len(self.elevations_deg)

    def fingerprint(self) -> str:
        """A short digest of every parameter of the sensor's look (its repr: all fields but the
        cache): a dataset records it, so data simulated before a profile changed is noticed."""
        return hashlib.sha256(repr(self).encode()).hexdigest()[:16]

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

    def blocked_mask(self) -> np.ndarray:
        """(beams, columns) bool: rays the vehicle's own body blocks (computed once)."""
        if "blocked" not in self._cache:
            mask = np.zeros((self.beams, self.columns), bool)
            if self.blocked_beams:
                bins = len(self.blocked_beams)
                col_bin = np.minimum(((self.azimuths + math.pi) / (2 * math.pi) * bins).astype(np.int64), bins - 1)
                lowest = np.asarray(self.blocked_beams, np.int64)[col_bin]
                mask = np.arange(self.beams)[:, None] >= self.beams - lowest[None, :]
            self._cache["blocked"] = mask
        return self._cache["blocked"]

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

# KITTI's car as its Velodyne sees it: how many of the lowest rings return nothing, in 3 degree
# azimuth bins from -180 deg (behind, going counter-clockwise: right side, front, left side). The
# back of the car hides the lowest 11-16 rings behind, the bonnet 6-7 ahead, and something thin on
# the roof two narrow sectors (-72 and +162 deg). Measured on the 40 real scans with statistics.blocked_beams
# (``train.py simstats --real ... --shadow``, docs/SIMULATOR.md).
KITTI_BLOCKED_BEAMS = (
    11, 11, 11, 11, 11, 10, 14, 9, 7, 3, 1, 1, 0, 0, 0, 1, 0, 2, 7, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    0, 0, 0, 0, 0, 0, 16, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 3, 2, 2, 1, 0, 0, 2, 5, 6, 6, 6, 6,
    7, 7, 7, 6, 6, 4, 2, 0, 1, 1, 0, 1, 3, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 8, 1, 2, 1, 0, 1, 1, 3, 7, 9, 16, 11, 11, 12, 12, 12,
)

# Ouster OS1: beams spread uniformly over a 45 deg vertical field of view (datasheet), 10 Hz.
_OS1_ELEVATIONS = {beams: tuple(np.linspace(22.5, -22.5, beams)) for beams in (64, 128)}

PROFILES = {
    # Real KITTI HDL-64E (docs/SIMULATOR.md, "Real against simulated"): 0.9 cm range noise plus
    # 1 mm of surface texture, 0.3 % random dropout and a third of the materials' no-return
    # probabilities (KITTI's cars lose 6 % of their rays, not 20 %), the car's own shadow, and
    # KITTI's remission.
    "hdl64": LidarProfile("hdl64", _hdl64_elevations(), columns=2048, max_range=120.0, min_range=2.5,
                          range_noise=0.009, dropout=0.003, no_return_scale=0.3, surface_texture=0.001,
                          blocked_beams=KITTI_BLOCKED_BEAMS, remission=Remission()),
    # The idealised 64-beam profile that "hdl64" was before it was matched to KITTI (2 cm noise, 2 %
    # dropout, no shadow, linear intensity): the look the shipped model was trained and tested on.
    "hdl64-v1": LidarProfile("hdl64-v1", _hdl64_elevations(), columns=2048, max_range=120.0, min_range=2.5),
    "vlp32": LidarProfile("vlp32", _VLP32C_ELEVATIONS, columns=1800, max_range=200.0, min_range=1.0),
    "os128": LidarProfile("os128", _OS1_ELEVATIONS[128], columns=2048, max_range=120.0,
                          min_range=0.8, range_noise=0.015),
    "os1-64": LidarProfile("os1-64", _OS1_ELEVATIONS[64], columns=1024, max_range=120.0,
                           min_range=0.8, range_noise=0.015),
    "vlp16": LidarProfile("vlp16", tuple(np.linspace(15.0, -15.0, 16)), columns=1800, max_range=100.0,
                          min_range=1.0, range_noise=0.03),
}
# Other names of the same sensors: the datasheet names next to the project's first ones.
ALIASES = {"vlp32c": "vlp32", "os1-128": "os128", "hdl64e": "hdl64"}
SENSORS = list(PROFILES) + list(ALIASES)


def get_profile(name: str) -> LidarProfile:
    try:
        return PROFILES[ALIASES.get(name, name)]
    except KeyError:
        raise ValueError(f"unknown sensor {name!r}; choose one of {', '.join(SENSORS)}") from None
