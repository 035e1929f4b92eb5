"""Training/validation samples: windows of N aligned scans from SemanticKITTI-layout sequences.

A sample holds the window's points (current scan first) with their time offsets, the current
scan's MOS labels and its ground-truth boxes, after augmentation (DESIGN §4: flip y, rotation
about z, scaling — on all aligned scans and the boxes jointly) and, in training, a crop to the
detection range.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .data.boxes import empty_boxes
from .data.kitti import MOS_UNLABELED, Sequence, sequence_dirs
from .losses import motion_loss_scans
from .scan_window import Frame, aligned, sample_tensors, stack_window, valid_mask, window_cells, window_indices


def scan_skip(seq: Sequence, delta_t: float) -> int:
    """Scans between window steps: delta_t over the sequence's median scan period."""
    period = float(np.median(np.diff(seq.times))) if len(seq.times) > 1 else 0.1
    skip = max(1, int(round(delta_t / period)))
    return skip


class WindowDataset(torch.utils.data.Dataset):
    def __init__(self, roots, cfg: dict, train: bool, full_windows_only: bool = True, stride: int = 1,
                 require_labels: bool = True):
        self.cfg = cfg
        self.train = train
        win = cfg["window"]
        self.n_scans, self.delta_t, self.max_range = win["n_scans"], win["delta_t"], win["max_range"]
        # train.min_label_confidence: points whose confidence/NNNNNN.bin value is below it are
        # ignored in the loss (sequences without confidence files count in full); configs saved
        # before the key existed had no such files to read
        self.min_confidence = float(cfg["train"].get("min_label_confidence", 0.0))
        # train.motion_loss_scans = "window": MotionNet's loss reads every window scan's labels
        self.window_labels = motion_loss_scans(cfg) == "window"
        self.point_range = cfg["detector"]["point_range"]
        self.sequences, self.items = [], []
        dirs = [d for root in ([roots] if isinstance(roots, (str, bytes)) or hasattr(roots, "__fspath__") else roots)
                for d in sequence_dirs(root)]
        if not dirs:
            raise FileNotFoundError(f"no sequences under {roots}")
        for d in dirs:
            seq = Sequence(d)
            skip = scan_skip(seq, self.delta_t)
            first = (self.n_scans - 1) * skip if full_windows_only else 0
            k = len(self.sequences)
            self.sequences.append((seq, skip))
            self.items.extend((k, i) for i in range(first, len(seq), stride) if seq.has_labels(i) or not require_labels)
        self.rng = np.random.default_rng(cfg["train"]["seed"])

    def __len__(self) -> int:
        return len(self.items)

    def load(self, k: int, i: int, n_scans: int | None = None):
        """The window's scans [(j, Frame of its valid points)] (the newest ``n_scans``, default N),
        the MOS labels of the current scan's points (with ``window_labels``: of every window point,
        in the scans' order) and the current boxes (no augmentation)."""
        seq, skip = self.sequences[k]
        scans, labels = [], []
        for j, idx in enumerate(window_indices(i, n_scans or self.n_scans, skip)):
            points = seq.scan(idx)
            mask = valid_mask(points, self.max_range)
            if j == 0 or self.window_labels:
                labels.append(self.scan_labels(seq, idx, len(points))[mask])
            scans.append((j, Frame(points[mask], seq.pose(idx), float(seq.time(idx)))))
        boxes = seq.boxes(i) if seq.has_labels(i) or seq.has_boxes(i) else empty_boxes()
        return scans, np.concatenate(labels), boxes

    def scan_labels(self, seq: Sequence, i: int, n_points: int) -> np.ndarray:
        """MOS labels of scan i's points (unlabeled where the scan has none)."""
        # uncertain automatic labels count as unlabeled: loss weight 0 (losses.py)
        return seq.counted_mos_labels(i, n_points, self.min_confidence)

    def __getitem__(self, index: int) -> dict:
        k, i = self.items[index]
        scans, mos, boxes = self.load(k, i, self.window_length() if self.train else self.n_scans)
        points, t = stack_window(aligned(scans))
        n_current = len(scans[0][1].points)
        box_array = np.asarray(boxes["boxes"], np.float64).copy()
        transform = None
        if self.train and self.cfg["train"]["augment"]:
            points, box_array, transform = augment(points, box_array, self.rng)
        cells = window_cells(points, t, scans, self.cfg["motion_net"], transform)
        if self.train:
            keep = in_xy_range(points, self.point_range)
            mos = mos[keep if self.window_labels else keep[:n_current]]
            points, cells = points[keep], cells[keep]
            n_current = int(keep[:n_current].sum())
        sample = sample_tensors(points, cells, n_current)
        sample["mos"] = torch.from_numpy(mos[:n_current].astype(np.int64))
        if self.window_labels:
            sample["window_mos"] = torch.from_numpy(mos.astype(np.int64))
        sample["boxes"] = dict(boxes=box_array, labels=np.asarray(boxes["labels"]), moving=np.asarray(boxes["moving"]),
                               complete=self.sequences[k][0].boxes_complete)
        sample["meta"] = (self.sequences[k][0].name, i)
        return sample

    def window_length(self) -> int:
        """Scans of a training window: N, or for a share ``train.partial_window_share`` of the
        windows k drawn uniformly from 1 .. N - 1 — what the network sees in the N - 1 scans after
        a start or a reset, while the window fills (ScanWindow holds what has arrived)."""
        share = float(self.cfg["train"]["partial_window_share"])
        if self.n_scans < 2 or share <= 0.0 or self.rng.random() >= share:
            return self.n_scans
        return int(self.rng.integers(1, self.n_scans))

    def worker_init(self, worker_id: int) -> None:
        self.rng = np.random.default_rng([self.cfg["train"]["seed"], worker_id, torch.initial_seed() % (1 << 31)])


def in_xy_range(points: np.ndarray, point_range) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    return (x >= point_range[0]) & (x < point_range[3]) & (y >= point_range[1]) & (y < point_range[4])


def augment(points: np.ndarray, boxes: np.ndarray, rng: np.random.Generator):
    """Flip y (p = 0.5), rotate about z by U(-pi/4, pi/4), scale by U(0.95, 1.05): points and boxes;
    also returns the 4x4 matrix of the three (for odometry-frame cells, window_cells)."""
    points = points.copy()
    boxes = boxes.copy()
    flip = np.eye(4)
    if rng.random() < 0.5:
        flip[1, 1] = -1.0
        points[:, 1] = -points[:, 1]
        boxes[:, 1] = -boxes[:, 1]
        boxes[:, 6] = -boxes[:, 6]
    angle = rng.uniform(-math.pi / 4, math.pi / 4)
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    points[:, :2] = rotate_xy(points, c, s)
    boxes[:, :2] = rotate_xy(boxes, c, s)
    boxes[:, 6] += angle
    scale = rng.uniform(0.95, 1.05)
    points[:, :3] = (points[:, :3] * scale).astype(np.float32)
    boxes[:, :6] *= scale
    turn = np.eye(4)
    turn[:2, :2] = rot
    return points, boxes, np.diag([scale, scale, scale, 1.0]) @ turn @ flip


def rotate_xy(rows: np.ndarray, c: float, s: float) -> np.ndarray:
    """(N, 2) float64: the first two columns of ``rows`` turned by the angle of cosine c and sine
    s, element-wise in float64 (x c - y s, x s + y c; not a BLAS product, see
    scan_window.transform_points)."""
    x, y = rows[:, 0].astype(np.float64), rows[:, 1].astype(np.float64)
    return np.stack([x * c + y * -s, x * s + y * c], axis=1)


def moving_share(dataset: WindowDataset) -> float:
    """Share of labelled current-scan points that move (for logs and sanity checks)."""
    moving = total = 0
    for k, i in dataset.items:
        mos = dataset.sequences[k][0].mos_labels(i)
        moving += int((mos == 2).sum())
        total += int((mos != MOS_UNLABELED).sum())
    return moving / max(total, 1)
