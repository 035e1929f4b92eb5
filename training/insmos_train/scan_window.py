"""The window of the last N scans, aligned into the current sensor frame, and the network's input.

Two ways to fill a window, with the same result on regularly timed data:

* offline (training, ``predict`` on a sequence folder): scan i and the scans i - j * skip,
  skip = round(delta_t / scan period), j = 1 .. N-1 (fewer at the start of a sequence);
* online (:class:`ScanWindow`, like the C++ core and the ROS node): for each j the stored scan whose
  stamp is closest to ``stamp - j * delta_t``, if within delta_t / 2.

Window points are ordered current scan first, then j = 1, 2, ...; their time coordinate is -j.
A point is used when it is finite and within ``max_range`` of its own sensor; the others of the
current scan are answered "static" without entering the network.

MotionNet's 4D cells (:func:`window_cells`) are those of the aligned points (``motion_net.frame =
"sensor"``) or, ``"odometry"``, of each scan's own points through its own pose, relative to an
anchor cell of the current pose (docs/DESIGN.md "Streaming MotionNet"); the detector sees the
current scan's points in its own sensor frame either way.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch


@dataclass
class Frame:
    points: np.ndarray  # (N, 4) float32 in its own sensor frame, valid points only
    pose: np.ndarray  # (4, 4) float64 sensor pose in the odometry frame
    stamp: float


def valid_mask(points: np.ndarray, max_range: float) -> np.ndarray:
    """Finite points within max_range (computed in float32 like the C++ core)."""
    xyz = points[:, :3]
    finite = np.isfinite(points).all(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        r2 = (xyz * xyz).sum(axis=1, dtype=np.float32)
    return finite & (r2 <= np.float32(max_range) ** 2)


def transform_points(xyz: np.ndarray, T: np.ndarray, dtype=np.float64) -> np.ndarray:
    """(N, 3) array of ``dtype``: the points ``xyz`` (N, >= 3) through the rigid transform ``T``
    (4x4 or 3x4), per axis ``x * T[d, 0] + y * T[d, 1] + z * T[d, 2] + T[d, 3]``, left to right in
    float64, rounded once to ``dtype``: what the C++ core computes (scan_window.cpp,
    transform_rows). Element-wise on purpose, not ``xyz @ R.T``: numpy hands a matrix product to
    BLAS, whose summation order and use of FMAs depend on the machine, and for (N, 3) @ (3, 3) the
    call costs about ten times these passes (30 against 3 ms a 120k-point scan)."""
    xyz = np.asarray(xyz)
    T = np.asarray(T, np.float64)
    x, y, z = (xyz[:, d].astype(np.float64) for d in range(3))
    out = np.empty((len(xyz), 3), dtype)
    for d in range(3):
        out[:, d] = x * T[d, 0] + y * T[d, 1] + z * T[d, 2] + T[d, 3]
    return out


def align(points: np.ndarray, pose_from: np.ndarray, pose_to: np.ndarray) -> np.ndarray:
    """Points of a scan taken at pose_from, expressed in the frame of pose_to (float64 math)."""
    T = np.linalg.inv(pose_to) @ pose_from
    out = np.empty_like(points)
    out[:, :3] = transform_points(points, T, np.float32)  # rounded once, whatever the input
    out[:, 3:] = points[:, 3:]
    return out


def aligned(scans: list[tuple[int, Frame]]) -> list[tuple[int, np.ndarray]]:
    """[(j, points aligned into the frame of the first (current) scan)] of [(j, Frame)]."""
    current = scans[0][1]
    return [(j, f.points if k == 0 else align(f.points, f.pose, current.pose)) for k, (j, f) in enumerate(scans)]


def stack_window(frames: list[tuple[int, np.ndarray]]):
    """(points (M, 4) float32, t (M,) int64) from [(j, aligned points)], in the given order."""
    if not frames:
        return np.zeros((0, 4), np.float32), np.zeros(0, np.int64)
    points = np.concatenate([p for _, p in frames]).astype(np.float32, copy=False)
    t = np.concatenate([np.full(len(p), -j, np.int64) for j, p in frames])
    return points, t


def odometry_cells(points: np.ndarray, pose: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) int64 cells of a scan's points in the odometry frame (``motion_net.frame =
    "odometry"``): x_o = R p + T per axis as ``R[d, 0] * x + R[d, 1] * y + R[d, 2] * z + T[d]``,
    summed left to right in float64 from the float32 point, then floor(x_o / voxel_size) in
    float64. A past scan's cells are then the same in every window it belongs to."""
    return np.floor(transform_points(points, pose) / float(voxel_size)).astype(np.int64)


# Odometry-frame cells are stored relative to an anchor cell near the current scan, to keep them
# small. The anchor is a multiple of MotionNet's coarsest stride (three stride-2 levels: 8 cells),
# so shifting by it shifts every level's sites by whole cells and changes no feature: any such
# anchor gives the same logits (the C++ core keeps one anchor for a whole stream).
ODOMETRY_ANCHOR_STEP = 8


def odometry_anchor(pose: np.ndarray, voxel_size: float) -> np.ndarray:
    """(3,) int64: the multiple of ODOMETRY_ANCHOR_STEP cells at or below the sensor's cell."""
    origin = np.floor(np.asarray(pose, np.float64)[:3, 3] / float(voxel_size)).astype(np.int64)
    return np.floor_divide(origin, ODOMETRY_ANCHOR_STEP) * ODOMETRY_ANCHOR_STEP


def quantize_4d(points: np.ndarray, t: np.ndarray, voxel_size: float) -> np.ndarray:
    """(M, 4) int64 [floor(x / s), floor(y / s), floor(z / s), t], the division in float32."""
    cells = np.floor(points[:, :3] / np.float32(voxel_size)).astype(np.int64)
    return np.concatenate([cells, t[:, None]], axis=1)


FRAMES = ("sensor", "odometry")


def motion_frame(motion_cfg: dict) -> str:
    """``motion_net.frame``: where MotionNet's cells are taken ("sensor", the default of every model
    saved before the key existed, or "odometry"); any other value is an error naming it."""
    frame = motion_cfg.get("frame", "sensor")
    if frame not in FRAMES:
        raise ValueError(f"motion_net.frame: unknown value {frame!r} (expected one of {', '.join(FRAMES)})")
    return frame


def window_cells(points: np.ndarray, t: np.ndarray, scans: list[tuple[int, Frame]], motion_cfg: dict,
                 transform: np.ndarray | None = None) -> np.ndarray:
    """(M, 4) int64 MotionNet cells [x, y, z, t] of the stacked window points.

    ``points``, ``t``: ``stack_window(aligned(scans))``, possibly moved by ``transform`` (4x4, in
    the current sensor frame: the training augmentation). Sensor frame: the cells of these points.
    Odometry frame: the cells of each scan's own points through its own pose
    (:func:`odometry_cells`; with a transform, through ``P_0 A P_0^-1 P_j``, the same motion of
    the scene seen from the odometry frame), minus :func:`odometry_anchor` of the current pose."""
    voxel_size = motion_cfg["voxel_size"]
    if motion_frame(motion_cfg) == "sensor":
        return quantize_4d(points, t, voxel_size)
    current = np.asarray(scans[0][1].pose, np.float64)
    if transform is not None:
        world = current @ np.asarray(transform, np.float64) @ np.linalg.inv(current)
    parts = []
    for _, f in scans:
        pose = f.pose if transform is None else world @ np.asarray(f.pose, np.float64)
        parts.append(odometry_cells(f.points, pose, voxel_size))
    # the augmentation fixes the sensor's origin, so the anchor is the current pose's either way
    cells = (np.concatenate(parts) if parts else np.zeros((0, 3), np.int64)) - odometry_anchor(current, voxel_size)
    return np.concatenate([cells, t[:, None]], axis=1)


class ScanWindow:
    """Online window of past scans, chosen by timestamp (mirrors ``insmos::ScanWindow``)."""

    def __init__(self, n_scans: int, delta_t: float, max_range: float):
        self.n_scans, self.delta_t, self.max_range = n_scans, delta_t, max_range
        self.history: list[Frame] = []  # oldest first, current last
        self.resets = 0

    def push(self, points: np.ndarray, pose: np.ndarray, stamp: float) -> np.ndarray:
        """Add the newest scan; returns its mask of valid points. A stamp that does not increase
        (a looped bag, a time jump backwards) clears the history first."""
        if self.history and stamp <= self.history[-1].stamp:
            self.history.clear()
            self.resets += 1
        mask = valid_mask(points, self.max_range)
        self.history.append(Frame(points[mask].astype(np.float32, copy=False), np.asarray(pose, np.float64), float(stamp)))
        horizon = (self.n_scans - 1) * self.delta_t + self.delta_t / 2
        self.history = [f for f in self.history if stamp - f.stamp <= horizon]
        return mask

    def frames(self) -> list[tuple[int, np.ndarray]]:
        """[(j, points aligned into the newest scan's frame)] for j = 0 .. N-1 where a scan exists."""
        return aligned(self.scans())

    def scans(self) -> list[tuple[int, Frame]]:
        """[(j, stored scan)] for j = 0 .. N-1 where a scan exists (the newest first)."""
        current = self.history[-1]
        out = [(0, current)]
        used = {len(self.history) - 1}
        for j in range(1, self.n_scans):
            target = current.stamp - j * self.delta_t
            best, best_gap = None, self.delta_t / 2
            for k, frame in enumerate(self.history[:-1]):
                gap = abs(frame.stamp - target)
                if gap < best_gap and k not in used:
                    best, best_gap = k, gap
            if best is not None:
                used.add(best)
                out.append((j, self.history[best]))
        return out


def window_indices(i: int, n_scans: int, skip: int) -> list[int]:
    """Offline window: scan i and i - j * skip (j = 1 .. N-1) that exist."""
    return [i - j * skip for j in range(n_scans) if i - j * skip >= 0]


def sample_tensors(points: np.ndarray, cells4d: np.ndarray, n_current: int) -> dict:
    """Network input of one window whose first n_current points (and cells, window_cells) are the
    current scan's."""
    return dict(coords4d=cells4d, points=points[:n_current], n_current=n_current)


def window_sample(scans: list[tuple[int, Frame]], motion_cfg: dict) -> dict:
    """The network input of an unaugmented window [(j, Frame)] (the current scan first). In the
    odometry frame the past scans' points are not aligned: only their cells are read (as in the
    C++ core); the current scan's points, which the detector reads, are the same either way."""
    odometry = motion_frame(motion_cfg) == "odometry"
    points, t = stack_window([(j, f.points) for j, f in scans] if odometry else aligned(scans))
    return sample_tensors(points, window_cells(points, t, scans, motion_cfg), len(scans[0][1].points))


def collate(samples: list[dict], device="cpu") -> dict:
    """Batch samples: 4D sites deduplicated per sample (first-appearance order), batch column first."""
    from .sparse import voxelize

    coords, point_site, window_site, points, point_batch = [], [], [], [], []
    offset = 0
    for b, s in enumerate(samples):
        c = torch.from_numpy(s["coords4d"])
        c = torch.cat([torch.full((len(c), 1), b, dtype=torch.long), c], dim=1)
        sites, p2s = voxelize(c)
        coords.append(sites)
        point_site.append(p2s[: s["n_current"]] + offset)
        window_site.append(p2s + offset)
        offset += len(sites)
        points.append(torch.from_numpy(np.ascontiguousarray(s["points"], dtype=np.float32)))
        point_batch.append(torch.full((s["n_current"],), b, dtype=torch.long))
    batch = dict(
        coords4d=torch.cat(coords).to(device),
        point_site4d=torch.cat(point_site).to(device),
        points=torch.cat(points).to(device),
        point_batch=torch.cat(point_batch).to(device),
        batch_size=len(samples),
    )
    for key in ("mos", "boxes", "window_mos"):
        if key in samples[0]:
            batch[key] = [s[key] for s in samples]
    if "window_mos" in batch:  # train.motion_loss_scans = "window": the site of every window point
        batch["window_point_site4d"] = torch.cat(window_site).to(device)
    return batch
