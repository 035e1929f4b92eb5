"""``train.py baseline``: a training-free free-space (visibility) check, the yardstick of the learned model.

A point of the current scan is called moving when earlier scans *saw through* the place where it
is now: seen from an earlier scan's sensor pose, the point lies on a ray along which that scan
measured a surface clearly farther away. Then the place was free space then and is occupied now.

Per earlier scan j of the window (the same scans the network sees: ``ScanWindow``, up to N - 1):

1. j's points, in j's sensor frame, go into a spherical range image (azimuth x elevation cells of
   ``cell_deg``) holding the *nearest* range per cell; a min-filter over ``halo`` cells each side
   in azimuth, and in elevation over half the scan's own ring spacing (measured from the image:
   the median gap between its well-filled rows), makes the test conservative (any nearer return
   around the ray blocks it) and bridges the gaps between the rings of any sensor.
2. The current points go into j's frame (the poses); a point at range r whose cell holds range R
   is *seen through* by j when ``R > r + margin + margin_rel * r`` (range noise, beam width). An
   empty cell says nothing (no return: sky, or a dropped ray).
3. A point is moving when at least ``min_votes`` earlier scans saw through it.

It needs no labels and no training, works for any sensor (no beam table: cells of a fixed angle),
and misses what a visibility check cannot see: the parts of an object that stood in the same
place before (the back of a car driving away), and objects moving along the rays. Its false
positives are mostly ground seen at grazing angles by sparse sensors, which ``margin_rel`` trades
against recall. The defaults were set on two scratch simulated sequences (hdl64 seed 7, vlp16
seed 5; moving IoU 0.53 and 0.34), none of them a validation or test split.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .data.kitti import Sequence, write_prediction
from .scan_window import ScanWindow, transform_points


@dataclass(frozen=True)
class FreeSpaceConfig:
    cell_deg: float = 0.4      # azimuth and elevation size of a range-image cell
    halo: int = 1              # neighbouring cells each side that can block a ray
    margin: float = 0.5        # m: how much farther the earlier surface must be ...
    margin_rel: float = 0.05   # ... plus this fraction of the range (ground seen at grazing angles)
    min_votes: int = 2         # earlier scans that must have seen through the point
    min_range: float = 2.0     # m: nearer points (the ego vehicle) are never called moving


class RangeImage:
    """Nearest range per spherical cell of one scan, in its own sensor frame, min-filtered."""

    def __init__(self, xyz: np.ndarray, cfg: FreeSpaceConfig):
        self.cfg = cfg
        self.n_az = int(np.ceil(360.0 / cfg.cell_deg))
        self.n_el = int(np.ceil(180.0 / cfg.cell_deg))
        r, row, col = self._cells(xyz)
        image = np.full(self.n_el * self.n_az, np.inf, np.float32)
        np.minimum.at(image, row * self.n_az + col, r)
        image = image.reshape(self.n_el, self.n_az)
        self.ring_gap = ring_spacing(image)
        self.image = min_filter(image, cfg.halo, max(cfg.halo, (self.ring_gap + 1) // 2))

    def _cells(self, xyz: np.ndarray):
        xyz = xyz.astype(np.float64)
        r = np.linalg.norm(xyz, axis=1)
        az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0])) + 180.0
        el = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(r, 1e-9), -1.0, 1.0))) + 90.0
        col = np.minimum((az / self.cfg.cell_deg).astype(np.int64), self.n_az - 1)
        row = np.minimum((el / self.cfg.cell_deg).astype(np.int64), self.n_el - 1)
        return r.astype(np.float32), row, col

    def seen_through(self, xyz: np.ndarray) -> np.ndarray:
        """Per point (in this scan's frame): did this scan measure clearly beyond it?"""
        return self.evidence(xyz)[0]

    def evidence(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point (in this scan's frame): (seen through: the nearest return around its ray is
        clearly beyond it; seen on a surface: that return is within the margin of it, either
        side). Neither: no return that way, or something nearer hides it."""
        r, row, col = self._cells(xyz)
        measured = self.image[row, col]
        tolerance = self.cfg.margin + self.cfg.margin_rel * r
        finite = np.isfinite(measured)
        return finite & (measured > r + tolerance), finite & (np.abs(measured - r) <= tolerance)


def ring_spacing(image: np.ndarray, filled: float = 0.05) -> int:
    """The scan's ring spacing in cells: the median gap between rows with at least ``filled`` of
    their cells holding a return (1 when fewer than two such rows)."""
    rows = np.flatnonzero(np.isfinite(image).mean(axis=1) >= filled)
    return int(np.median(np.diff(rows))) if len(rows) >= 2 else 1


def min_filter(image: np.ndarray, halo_az: int, halo_el: int) -> np.ndarray:
    """Minimum over (2 halo_el + 1) x (2 halo_az + 1) cells; axis 1 (azimuth) wraps around, axis 0
    (elevation) not."""
    out = image.copy()
    for dc in range(-halo_az, halo_az + 1):  # azimuth first, then elevation over that minimum
        if dc:
            np.minimum(out, np.roll(image, dc, axis=1), out=out)
    across = out.copy()
    for dr in range(1, halo_el + 1):
        np.minimum(out[dr:], across[:-dr], out=out[dr:])
        np.minimum(out[:-dr], across[dr:], out=out[:-dr])
    return out


def free_space_moving(points: np.ndarray, pose: np.ndarray, past: list, cfg: FreeSpaceConfig) -> np.ndarray:
    """Moving labels of ``points`` (N, >= 3, current sensor frame, sensor pose ``pose``) from the
    earlier scans ``past`` = [(points in their own frame, their pose)]."""
    xyz = points[:, :3].astype(np.float64)
    votes = np.zeros(len(xyz), np.int32)
    for past_points, past_pose in past:
        to_past = np.linalg.inv(past_pose) @ pose
        in_past = transform_points(xyz, to_past)
        votes += RangeImage(past_points[:, :3], cfg).seen_through(in_past)
    near = np.linalg.norm(xyz, axis=1) < cfg.min_range
    return (votes >= cfg.min_votes) & ~near


class FreeSpaceBaseline:
    """Scan by scan, like the Segmenter: the same online window of earlier scans."""

    def __init__(self, n_scans: int = 10, delta_t: float = 0.1, max_range: float = 150.0,
                 cfg: FreeSpaceConfig = FreeSpaceConfig()):
        self.window = ScanWindow(n_scans, delta_t, max_range)
        self.cfg = cfg

    def process(self, points: np.ndarray, pose: np.ndarray, stamp: float) -> np.ndarray:
        points = np.asarray(points, np.float32)
        valid = self.window.push(points, pose, stamp)
        current = self.window.history[-1]
        past = [(f.points, f.pose) for f in self.window.history[:-1]][-(self.window.n_scans - 1):]
        moving = np.zeros(len(points), bool)
        moving[valid] = free_space_moving(current.points, current.pose, past, self.cfg)
        return moving


def baseline_sequence(sequence_dir, out_dir, n_scans: int = 10, first: int = 0, last: int | None = None,
                      cfg: FreeSpaceConfig = FreeSpaceConfig(), progress: bool = True) -> Path:
    """Writes OUT/predictions/NNNNNN.label (9 static, 251 moving) for scans first..last."""
    seq = Sequence(sequence_dir)
    out = Path(out_dir) / "predictions"
    out.mkdir(parents=True, exist_ok=True)
    baseline = FreeSpaceBaseline(n_scans=n_scans, cfg=cfg)
    last = len(seq) - 1 if last is None else min(last, len(seq) - 1)
    for i in tqdm(range(first, last + 1), desc=f"baseline {seq.name}", disable=not progress, unit="scan"):
        moving = baseline.process(seq.scan(i), seq.pose(i), seq.time(i))
        write_prediction(out / f"{seq.frames[i]}.label", moving)
    return out

