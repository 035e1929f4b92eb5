"""SemanticKITTI / KITTI-road sequence layout: scans, labels, poses, calibration, times.

Layout (DESIGN §6)::

    sequences/XX/velodyne/NNNNNN.bin    float32 x, y, z, intensity
    sequences/XX/labels/NNNNNN.label    uint32: semantic id (low 16 bits) | instance id << 16
    sequences/XX/poses.txt              12 floats a line: camera pose of scan i in the frame of scan 0
    sequences/XX/calib.txt              lines "NAME: 12 floats"; "Tr" maps LiDAR -> camera
    sequences/XX/times.txt              seconds, one line a scan
    sequences/XX/boxes/NNNNNN.txt       ground-truth or predicted boxes (see boxes.py)

LiDAR pose of scan i in the odometry frame: inv(Tr) · inv(P_0) · P_i · Tr.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np

# KITTI odometry sequence 00 calibration (velodyne -> rectified camera 0), used when none is given.
KITTI_TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
KITTI_P0 = np.array(
    [[7.188560e02, 0.0, 6.071928e02, 0.0], [0.0, 7.188560e02, 1.852157e02, 0.0], [0.0, 0.0, 1.0, 0.0]]
)

# Semantic ids whose class is "moving" in the MOS benchmark.
MOVING_IDS = range(251, 260)
# MOS classes of the network's three logits.
MOS_UNLABELED, MOS_STATIC, MOS_MOVING = 0, 1, 2
# Values written to prediction .label files.
PRED_STATIC_ID, PRED_MOVING_ID = 9, 251


def mos_class(semantic: np.ndarray) -> np.ndarray:
    """MOS class of SemanticKITTI semantic ids: 0, 1 -> unlabeled; 251-259 -> moving; else static.

    This is the public LiDAR-MOS benchmark's mapping (9 and 10-99 are static).
    """
    semantic = np.asarray(semantic)
    out = np.full(semantic.shape, MOS_STATIC, dtype=np.int64)
    out[semantic <= 1] = MOS_UNLABELED
    out[(semantic >= 251) & (semantic <= 259)] = MOS_MOVING
    return out


# ---------------------------------------------------------------- scans and labels
def read_scan(path) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity."""
    data = np.fromfile(path, dtype=np.float32)
    if data.size % 4:
        raise ValueError(f"{path}: size {data.size * 4} bytes is not a multiple of 16 (x, y, z, i float32)")
    return data.reshape(-1, 4)


def write_scan(path, points: np.ndarray) -> None:
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"scan must be (N, 4), got {points.shape}")
    _ensure_parent(path)
    points.tofile(path)


def read_label(path) -> tuple[np.ndarray, np.ndarray]:
    """(semantic, instance) as uint16 arrays."""
    raw = np.fromfile(path, dtype=np.uint32)
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


def write_label(path, semantic: np.ndarray, instance: np.ndarray | None = None) -> None:
    semantic = np.asarray(semantic).astype(np.uint32)
    instance = np.zeros_like(semantic) if instance is None else np.asarray(instance).astype(np.uint32)
    if semantic.shape != instance.shape or semantic.ndim != 1:
        raise ValueError(f"semantic {semantic.shape} and instance {instance.shape} must be equal 1-D shapes")
    if semantic.max(initial=0) > 0xFFFF or instance.max(initial=0) > 0xFFFF:
        raise ValueError("semantic and instance ids must fit in 16 bits")
    _ensure_parent(path)
    (semantic | (instance << 16)).astype(np.uint32).tofile(path)


def write_prediction(path, moving: np.ndarray) -> None:
    """Prediction file: 251 where moving, 9 elsewhere (the benchmark's submission format)."""
    write_label(path, np.where(np.asarray(moving, dtype=bool), PRED_MOVING_ID, PRED_STATIC_ID))


# ---------------------------------------------------------------- calibration, poses, times
def read_calib(path) -> dict[str, np.ndarray]:
    """Every "NAME: floats" line; 12-float entries become 4x4 homogeneous matrices."""
    calib = {}
    for line in Path(path).read_text().splitlines():
        if ":" not in line:
            continue
        name, values = line.split(":", 1)
        numbers = np.array([float(v) for v in values.split()])
        if numbers.size == 12:
            matrix = np.eye(4)
            matrix[:3, :4] = numbers.reshape(3, 4)
            calib[name.strip()] = matrix
        else:
            calib[name.strip()] = numbers
    return calib


def write_calib(path, Tr: np.ndarray | None = None) -> None:
    Tr = KITTI_TR if Tr is None else np.asarray(Tr)
    lines = [f"P{i}: " + _row12(KITTI_P0) for i in range(4)]
    lines.append("Tr: " + _row12(Tr[:3, :4]))
    _ensure_parent(path)
    Path(path).write_text("\n".join(lines) + "\n")


def read_poses(seq_dir) -> np.ndarray:
    """LiDAR poses (n, 4, 4) float64 in the odometry frame of scan 0.

    Without calib.txt the poses are taken to be LiDAR poses already (Tr = I).
    """
    seq_dir = Path(seq_dir)
    rows = np.loadtxt(seq_dir / "poses.txt", dtype=np.float64, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{seq_dir / 'poses.txt'}: expected 12 numbers a line, got {rows.shape[1]}")
    cam = np.tile(np.eye(4), (len(rows), 1, 1))
    cam[:, :3, :4] = rows.reshape(-1, 3, 4)
    calib_path = seq_dir / "calib.txt"
    Tr = read_calib(calib_path)["Tr"] if calib_path.exists() else np.eye(4)
    Tr_inv = np.linalg.inv(Tr)
    P0_inv = np.linalg.inv(cam[0])
    return Tr_inv @ P0_inv @ cam @ Tr


def write_poses(path, lidar_poses: np.ndarray, Tr: np.ndarray | None = None) -> None:
    """Camera-frame poses.txt such that read_poses() returns the LiDAR poses relative to scan 0."""
    Tr = KITTI_TR if Tr is None else np.asarray(Tr)
    lidar_poses = np.asarray(lidar_poses, dtype=np.float64)
    relative = np.linalg.inv(lidar_poses[0]) @ lidar_poses
    cam = Tr @ relative @ np.linalg.inv(Tr)
    _ensure_parent(path)
    np.savetxt(path, cam[:, :3, :4].reshape(-1, 12), fmt="%.12e")


def read_times(path) -> np.ndarray:
    return np.loadtxt(path, dtype=np.float64, ndmin=1)


def write_times(path, times) -> None:
    _ensure_parent(path)
    np.savetxt(path, np.asarray(times, dtype=np.float64), fmt="%.6e")


# ---------------------------------------------------------------- a sequence folder
class Sequence:
    """One sequence folder (sequences/XX) of the SemanticKITTI layout."""

    def __init__(self, seq_dir):
        self.dir = Path(seq_dir)
        velodyne = self.dir / "velodyne"
        if not velodyne.is_dir():
            raise FileNotFoundError(f"{self.dir}: no velodyne/ folder (not a SemanticKITTI sequence)")
        self.frames = sorted(p.stem for p in velodyne.glob("*.bin"))
        if not self.frames:
            raise FileNotFoundError(f"{velodyne}: no .bin scans")
        self._poses = read_poses(self.dir) if (self.dir / "poses.txt").exists() else None
        if self._poses is not None and len(self._poses) < len(self.frames):
            raise ValueError(f"{self.dir}: {len(self.frames)} scans but {len(self._poses)} poses")
        times_path = self.dir / "times.txt"
        self.times = read_times(times_path) if times_path.exists() else 0.1 * np.arange(len(self.frames))

    @property
    def name(self) -> str:
        return self.dir.name

    def __len__(self) -> int:
        return len(self.frames)

    def index(self, frame: str) -> int:
        return self.frames.index(frame)

    def scan(self, i: int) -> np.ndarray:
        return read_scan(self.dir / "velodyne" / f"{self.frames[i]}.bin")

    def has_labels(self, i: int) -> bool:
        return (self.dir / "labels" / f"{self.frames[i]}.label").exists()

    def labels(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return read_label(self.dir / "labels" / f"{self.frames[i]}.label")

    def mos_labels(self, i: int) -> np.ndarray:
        return mos_class(self.labels(i)[0])

    def has_confidence(self, i: int) -> bool:
        return (self.dir / "confidence" / f"{self.frames[i]}.bin").exists()

    def confidence(self, i: int, n_points: int) -> np.ndarray:
        """Per-point label confidence (float32, 0..1) of ``confidence/NNNNNN.bin`` (``train.py
        autolabel`` writes it), checked against the scan's ``n_points``."""
        path = self.dir / "confidence" / f"{self.frames[i]}.bin"
        conf = np.fromfile(path, dtype=np.float32)
        if len(conf) != n_points:
            raise ValueError(f"{path}: {len(conf)} confidences for the {n_points} points of scan {self.frames[i]}")
        return conf

    def counted_mos_labels(self, i: int, n_points: int, min_confidence: float = 0.0) -> np.ndarray:
        """MOS labels of scan i's ``n_points`` points as training and calibration count them:
        unlabeled where the scan has no labels, and (``min_confidence`` > 0, an autolabelled scan
        with ``confidence/``) where the label's confidence is below it."""
        mos = self.mos_labels(i) if self.has_labels(i) else np.zeros(n_points, np.int64)
        if min_confidence > 0 and self.has_confidence(i):
            mos = np.where(self.confidence(i, n_points) < min_confidence, MOS_UNLABELED, mos)
        return mos

    @property
    def poses(self) -> np.ndarray:
        if self._poses is None:
            raise FileNotFoundError(f"{self.dir}: no poses.txt")
        return self._poses

    def pose(self, i: int) -> np.ndarray:
        return self.poses[int(self.frames[i]) if self._frames_are_indices() else i]

    def time(self, i: int) -> float:
        return float(self.times[int(self.frames[i]) if self._frames_are_indices() else i])

    def has_boxes(self, i: int) -> bool:
        return (self.dir / "boxes" / f"{self.frames[i]}.txt").exists()

    @functools.cached_property
    def boxes_complete(self) -> bool:
        """Whether boxes/ holds every object of its scans. ``train.py autolabel`` (which writes
        ``autolabel.json``) boxes the moving tracks only: trained on them, the detector would learn
        every parked car as background, so ``fit`` takes no detection loss from such a sequence."""
        return not (self.dir / "autolabel.json").exists()

    def boxes(self, i: int) -> dict:
        """Ground-truth boxes: boxes/NNNNNN.txt when present, else fitted on the instance labels."""
        from . import boxes as box_io

        box_file = self.dir / "boxes" / f"{self.frames[i]}.txt"
        if box_file.exists():
            return box_io.read_boxes(box_file)
        npy_file = self.dir / "boundingbox_label" / f"{self.frames[i]}.npy"
        if npy_file.exists():
            return box_io.read_authors_npy(npy_file)
        semantic, instance = self.labels(i)
        return box_io.boxes_from_instances(self.scan(i)[:, :3], semantic, instance)

    def _frames_are_indices(self) -> bool:
        # Frame names are the scan numbers, so a partial folder (scans 20-39) still finds pose 20.
        return self._poses is not None and int(self.frames[-1]) < len(self._poses)


def sequence_dirs(root) -> list[Path]:
    """A sequence folder itself, or every sequences/XX under a dataset root."""
    root = Path(root)
    if (root / "velodyne").is_dir():
        return [root]
    base = root / "sequences" if (root / "sequences").is_dir() else root
    return sorted(p for p in base.iterdir() if (p / "velodyne").is_dir())


def _row12(matrix: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(matrix)[:3, :4].reshape(-1))


def _ensure_parent(path) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
