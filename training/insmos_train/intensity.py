"""The input intensities in the model's range (``insmos::IntensityRange`` in C++).

The model was trained on intensities in [0, 1] (KITTI's remission, the simulator). Drivers send
other ranges - Velodyne's 0-255, 16-bit 0-65535 - which break the labels. The range is decided
once, on the first scan with finite intensities: the smallest of 1, 255 and 65535 that holds the
scan's 99th-percentile value (a few hostile outliers do not decide it). From then on every
intensity is divided by it and clamped into [0, 1]; non-finite values stay as they are.
"""
from __future__ import annotations

import numpy as np

RANGES = (1.0, 255.0, 65535.0)


def divisor_for(p99: float) -> float:
    return next((r for r in RANGES if p99 <= r), RANGES[-1])


def p99(intensity: np.ndarray) -> float | None:
    """The k-th smallest finite value, k = floor(0.99 (n - 1)) (as the C++ nth_element)."""
    v = np.asarray(intensity, np.float32)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return None
    k = int(np.floor(0.99 * (len(v) - 1)))
    return float(np.partition(v, k)[k])


class IntensityRange:
    def __init__(self, auto_range: bool = True):
        self.divisor: float | None = None if auto_range else 1.0

    def normalise(self, points: np.ndarray) -> tuple[np.ndarray, bool]:
        """(points with column 3 in [0, 1] (a copy), whether this scan decided the divisor)."""
        decided = False
        if self.divisor is None:
            high = p99(points[:, 3])
            if high is None:
                return points, False
            self.divisor, decided = divisor_for(high), True
        out = np.array(points, np.float32, copy=True)
        v = out[:, 3]
        finite = np.isfinite(v)
        v[finite] = np.clip(v[finite] / np.float32(self.divisor), np.float32(0), np.float32(1))
        return out, decided
