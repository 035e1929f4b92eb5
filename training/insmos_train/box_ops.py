"""Box geometry shared by decoding, NMS, training targets, the instance pyramid and evaluation.

Boxes are ``[x, y, z, l, w, h, yaw]`` (z = centre). The rotated-BEV IoU and the greedy NMS here are
mirrored line by line in ``src/core/box_ops.cpp``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from . import sparse_native


# ---------------------------------------------------------------- rotated BEV IoU
def bev_corners(box) -> list[tuple[float, float]]:
    """Counter-clockwise BEV corners of one box."""
    x, y, _, l, w, _, yaw = (float(v) for v in box[:7])
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for u, v in ((0.5 * l, 0.5 * w), (-0.5 * l, 0.5 * w), (-0.5 * l, -0.5 * w), (0.5 * l, -0.5 * w)):
        out.append((x + c * u - s * v, y + s * u + c * v))
    return out


def _clip(polygon, a, b):
    """Sutherland-Hodgman: the part of a convex polygon left of the directed edge a -> b."""
    def side(p):
        return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])

    out = []
    n = len(polygon)
    for i in range(n):
        p, q = polygon[i], polygon[(i + 1) % n]
        sp, sq = side(p), side(q)
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            t = sp / (sp - sq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _area(polygon) -> float:
    area = 0.0
    n = len(polygon)
    for i in range(n):
        (x0, y0), (x1, y1) = polygon[i], polygon[(i + 1) % n]
        area += x0 * y1 - x1 * y0
    return 0.5 * abs(area)


def bev_iou(a, b) -> float:
    """IoU of the BEV rectangles of two boxes."""
    if math.hypot(float(a[0]) - float(b[0]), float(a[1]) - float(b[1])) > 0.5 * (
        math.hypot(float(a[3]), float(a[4])) + math.hypot(float(b[3]), float(b[4]))
    ):
        return 0.0
    polygon = bev_corners(a)
    corners_b = bev_corners(b)
    for i in range(4):
        polygon = _clip(polygon, corners_b[i], corners_b[(i + 1) % 4])
        if not polygon:
            return 0.0
    inter = _area(polygon)
    union = float(a[3]) * float(a[4]) + float(b[3]) * float(b[4]) - inter
    return inter / union if union > 0 else 0.0


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float, max_keep: int) -> np.ndarray:
    """Greedy class-agnostic rotated-BEV NMS; boxes are visited by score (ties: lower index first).

    Only pairs whose bounding circles overlap get the exact polygon IoU.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    ordered = boxes[order]
    radius = 0.5 * np.hypot(ordered[:, 3], ordered[:, 4])
    suppressed = np.zeros(len(order), bool)
    keep = []
    for rank in range(len(order)):
        if suppressed[rank]:
            continue
        keep.append(int(order[rank]))
        if len(keep) >= max_keep:
            break
        rest = np.arange(rank + 1, len(order))
        near = rest[~suppressed[rest] & (np.hypot(ordered[rest, 0] - ordered[rank, 0], ordered[rest, 1] - ordered[rank, 1])
                                         <= radius[rest] + radius[rank])]
        for later in near:
            if bev_iou(ordered[rank], ordered[later]) > iou_threshold:
                suppressed[later] = True
    return np.asarray(keep, np.int64)


# ---------------------------------------------------------------- CenterHead decoding
def decode_heads(heatmap: torch.Tensor, codes: torch.Tensor, det_cfg: dict) -> dict:
    """One sample's heatmap logits (C, H, W) and box codes (8, H, W) -> NMS'd boxes (numpy).

    x = (col + dx) * cell + x_min, y = (row + dy) * cell + y_min, sizes = exp(log sizes),
    yaw = atan2(sin, cos); score = max over classes of sigmoid, label = argmax. With ``peak_kernel``
    k > 1 only the cells whose best logit is the maximum of their k x k neighbourhood are candidates
    (CenterNet's peak extraction: the same boxes after NMS, far fewer candidates).
    """
    cell = bev_cell(det_cfg)
    x_min, y_min = det_cfg["point_range"][0], det_cfg["point_range"][1]
    best_logit, labels = heatmap.detach().float().max(dim=0)
    best = torch.sigmoid(best_logit)
    flat = best.flatten()
    keep = flat >= det_cfg["score_threshold"]
    peak = int(det_cfg["peak_kernel"])
    if peak > 1:
        # a cell is a candidate only where its best logit is the maximum of its peak x peak neighbourhood
        pooled = torch.nn.functional.max_pool2d(best_logit[None, None], peak, stride=1, padding=peak // 2)[0, 0]
        keep &= (best_logit >= pooled).flatten()
    candidates = torch.nonzero(keep).flatten()
    if len(candidates):
        # Sort by score (descending) with ties broken by cell index, then keep the top pre_max.
        cand_scores = flat[candidates].double().cpu().numpy()
        order = np.argsort(-cand_scores, kind="stable")[: det_cfg["pre_max"]]
        candidates = candidates[torch.from_numpy(order).to(candidates.device)]
    width = heatmap.shape[2]
    rows, cols = candidates // width, candidates % width
    c = codes.detach().float()[:, rows, cols].cpu().numpy().astype(np.float64)
    rows_np, cols_np = rows.cpu().numpy(), cols.cpu().numpy()
    boxes = np.stack([
        (cols_np + c[0]) * cell + x_min,
        (rows_np + c[1]) * cell + y_min,
        c[2], np.exp(c[3]), np.exp(c[4]), np.exp(c[5]),
        np.arctan2(c[6], c[7]),
    ], axis=1) if len(candidates) else np.zeros((0, 7))
    scores = flat[candidates].double().cpu().numpy()
    labels_np = labels.flatten()[candidates].cpu().numpy().astype(np.int64)
    keep = nms_bev(boxes, scores, det_cfg["nms_iou"], det_cfg["post_max"])
    return dict(boxes=boxes[keep], labels=labels_np[keep], scores=scores[keep])


def bev_cell(det_cfg: dict) -> float:
    """Heatmap cell: the encoder downsamples x8, the BEV backbone upsamples x2."""
    return det_cfg["voxel_size"] * 8 / 2


def bev_shape(det_cfg: dict) -> tuple[int, int]:
    """(rows = y, cols = x) of the heatmap."""
    r = det_cfg["point_range"]
    cell = bev_cell(det_cfg)
    return int(round((r[4] - r[1]) / cell)), int(round((r[3] - r[0]) / cell))


# ---------------------------------------------------------------- instance pyramid
def voxels_in_boxes(cells: torch.Tensor, boxes: np.ndarray, labels: np.ndarray, n_classes: int,
                    origin, voxel_size: float, stride: int) -> torch.Tensor:
    """One-hot (N, n_classes): 1 where the integer voxel index (in units of the level's stride) lies
    in a box of that class, the box scaled into the same units (DESIGN §3.3).

    ``cells``: (N, 3) integer voxel indices of one sample at that level (x, y, z).
    """
    onehot = torch.zeros(len(cells), n_classes, device=cells.device)
    if len(boxes) == 0 or len(cells) == 0:
        return onehot
    scale = voxel_size * stride
    b = torch.as_tensor(np.asarray(boxes, np.float64).reshape(-1, 7), device=cells.device)
    centre = (b[:, :3] - torch.tensor(origin, dtype=torch.float64, device=cells.device)) / scale
    half = b[:, 3:6] / scale / 2
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    labels = torch.as_tensor(np.asarray(labels, np.int64), device=cells.device)
    v = cells.double()
    # Testing every voxel against every box is O(N x boxes). Inside a box |d_x|, |d_y| <= |u| + |w|
    # <= half_l + half_w: only the voxels whose x (a slice of the voxels sorted by x) and y lie in
    # that reach (widened against rounding, as box_ops.cpp's pre-check) can pass, and they run the
    # unchanged test, so the one-hot is the same.
    reach = (half[:, 0] + half[:, 1]) * (1 + 1e-9) + 1e-6
    x_order = torch.argsort(cells[:, 0], stable=True)
    xs = cells[x_order, 0].contiguous()
    x_lo = torch.searchsorted(xs, torch.floor(centre[:, 0] - reach).long() - 1)
    x_hi = torch.searchsorted(xs, torch.ceil(centre[:, 0] + reach).long() + 1, right=True)
    of_a_class = (labels >= 0) & (labels < n_classes)
    x_hi = torch.where(of_a_class, x_hi, x_lo)
    if sparse_native.usable(cells, onehot):  # the same test, one loop over the slices
        sparse_native.voxels_in_boxes(v, x_order, x_lo, x_hi, centre, half, c, s, reach, labels, onehot)
        return onehot
    for j in map(int, torch.nonzero(x_hi > x_lo).flatten()):
        rows = x_order[int(x_lo[j]):int(x_hi[j])]
        rows = rows[(v[rows, 1] - centre[j, 1]).abs() <= reach[j] + 1]
        d = v[rows] - centre[j]
        u = c[j] * d[:, 0] + s[j] * d[:, 1]
        w = -s[j] * d[:, 0] + c[j] * d[:, 1]
        inside = (u.abs() <= half[j, 0]) & (w.abs() <= half[j, 1]) & (d[:, 2].abs() <= half[j, 2])
        onehot[rows[inside], int(labels[j])] = 1.0
    return onehot


# ---------------------------------------------------------------- training targets
def gaussian_radius(height: float, width: float, min_overlap: float) -> float:
    """CornerNet's radius: the largest corner shift keeping IoU >= min_overlap (three cases)."""
    b1 = height + width
    c1 = width * height * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2 = 2 * (height + width)
    c2 = (1 - min_overlap) * width * height
    r2 = (b2 + math.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (height + width)
    c3 = (min_overlap - 1) * width * height
    r3 = (b3 + math.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def draw_gaussian(heatmap: np.ndarray, row: int, col: int, radius: int) -> None:
    """Max-combine a Gaussian bump (sigma = (2r + 1) / 6) centred on (row, col)."""
    sigma = (2 * radius + 1) / 6
    ys, xs = np.ogrid[-radius:radius + 1, -radius:radius + 1]
    bump = np.exp(-(xs * xs + ys * ys) / (2 * sigma * sigma))
    h, w = heatmap.shape
    top, bottom = min(row, radius), min(h - row, radius + 1)
    left, right = min(col, radius), min(w - col, radius + 1)
    if bottom <= 0 or right <= 0 or top < 0 or left < 0:
        return
    region = heatmap[row - top:row + bottom, col - left:col + right]
    np.maximum(region, bump[radius - top:radius + bottom, radius - left:radius + right], out=region)


def normalize_yaw(yaw):
    """Undirected heading in (-pi/2, pi/2] (targets do not depend on which way an object faces)."""
    yaw = np.remainder(np.asarray(yaw, np.float64) + np.pi / 2, np.pi) - np.pi / 2
    return np.where(yaw <= -np.pi / 2 + 1e-12, yaw + np.pi, yaw)
