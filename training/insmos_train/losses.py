"""Losses and detection targets (DESIGN §4).

``L = L_motion + L_mos + L_cls + reg_weight * L_reg``:
* L_motion, L_mos: cross entropy of the MotionNet and final logits over (unlabeled, static,
  moving) on the labelled points of the current scans (unlabeled points count zero), the moving
  class weighted by ``loss.moving_weight`` (1 = the paper's plain cross entropy); L_motion, with
  ``train.motion_loss_scans = "window"`` (causal MotionNets only), on the points of every window
  scan, whose logits in an unpruned causal pass are those of a stream started at the window's
  first scan (docs/DESIGN.md "Streaming MotionNet");
* L_cls: Gaussian focal loss (alpha 2, beta 4) of the sigmoid heatmaps, over the number of peaks;
* L_reg: L1 of the 8 box-code channels at the object centres, over the number of objects
  (the paper writes smooth-L1; we use L1 as CenterPoint does).
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from . import box_ops
from .data.kitti import MOS_UNLABELED
from .motion_net import is_causal

MOTION_LOSS_SCANS = ("current", "window")


def motion_loss_scans(cfg: dict) -> str:
    """``train.motion_loss_scans``: the scans whose MotionNet logits L_motion reads ("current", the
    default, or "window"); "window" needs a causal MotionNet, since a centred kernel's earlier
    slices read later scans and their logits are no stream's."""
    value = cfg["train"].get("motion_loss_scans", "current")
    if value not in MOTION_LOSS_SCANS:
        raise ValueError(f"train.motion_loss_scans: unknown value {value!r} (expected one of {', '.join(MOTION_LOSS_SCANS)})")
    if value == "window" and not is_causal(cfg["motion_net"]):
        raise ValueError("train.motion_loss_scans = window needs a causal MotionNet (motion_net.causal)")
    return value


def detection_targets(samples_boxes: list[dict], det_cfg: dict, loss_cfg: dict, device="cpu") -> dict:
    """Heatmaps (B, C, H, W), and per object: batch, cell index, code target (8), for every box whose
    centre falls on the heatmap.

    Every such box gets its Gaussian peak; only the regression entries stop at ``max_objects`` a
    sample (in file order). Stopping the heatmap there too, as this did before, taught the focal
    loss that the objects after the 100th of a crowded scan are background: a quarter of the
    default recipe's training scans have more than 100 boxes in range (4 % of its boxes)."""
    rows_n, cols_n = box_ops.bev_shape(det_cfg)
    n_classes = len(det_cfg["classes"])
    cell = box_ops.bev_cell(det_cfg)
    x_min, y_min = det_cfg["point_range"][0], det_cfg["point_range"][1]
    heat = np.zeros((len(samples_boxes), n_classes, rows_n, cols_n), np.float32)
    batch_idx, flat_idx, codes = [], [], []
    for b, boxes in enumerate(samples_boxes):
        count = 0
        for box, label in zip(np.asarray(boxes["boxes"], np.float64).reshape(-1, 7), boxes["labels"]):
            col_f, row_f = (box[0] - x_min) / cell, (box[1] - y_min) / cell
            col, row = int(math.floor(col_f)), int(math.floor(row_f))
            if not (0 <= col < cols_n and 0 <= row < rows_n) or box[3] <= 0 or box[4] <= 0:
                continue
            radius = box_ops.gaussian_radius(box[4] / cell, box[3] / cell, loss_cfg["min_overlap"])
            radius = max(int(loss_cfg["min_radius"]), int(radius))
            box_ops.draw_gaussian(heat[b, int(label)], row, col, radius)
            if count >= loss_cfg["max_objects"]:
                continue
            yaw = float(box_ops.normalize_yaw(box[6]))
            codes.append([col_f - col, row_f - row, box[2], math.log(box[3]), math.log(box[4]), math.log(box[5]),
                          math.sin(yaw), math.cos(yaw)])
            batch_idx.append(b)
            flat_idx.append(row * cols_n + col)
            count += 1
    return dict(
        heatmap=torch.from_numpy(heat).to(device),
        batch=torch.tensor(batch_idx, dtype=torch.long, device=device),
        index=torch.tensor(flat_idx, dtype=torch.long, device=device),
        codes=torch.tensor(codes, dtype=torch.float32, device=device).reshape(-1, 8),
    )


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0):
    pred = torch.sigmoid(logits.float()).clamp(1e-4, 1 - 1e-4)
    positive = target.eq(1).float()
    negative = 1.0 - positive
    pos_loss = torch.log(pred) * (1 - pred) ** alpha * positive
    neg_loss = torch.log(1 - pred) * pred ** alpha * (1 - target) ** beta * negative
    n_pos = positive.sum()
    return -(pos_loss.sum() + neg_loss.sum()) / torch.clamp(n_pos, min=1.0)


def box_regression_loss(codes: torch.Tensor, targets: dict) -> torch.Tensor:
    if len(targets["index"]) == 0:
        return codes.sum() * 0.0
    b, c = codes.shape[:2]
    flat = codes.reshape(b, c, -1)
    pred = flat[targets["batch"], :, targets["index"]]  # (objects, 8)
    return F.l1_loss(pred, targets["codes"], reduction="sum") / len(targets["index"])


def segmentation_loss(logits: torch.Tensor, mos: torch.Tensor, moving_weight: float = 1.0) -> torch.Tensor:
    """Cross entropy over the 3 classes on labelled points (ignore_index = unlabeled); moving points
    weigh ``moving_weight`` (1 in the paper; more makes the rare class learn faster)."""
    if (mos != MOS_UNLABELED).sum() == 0:
        return logits.sum() * 0.0
    weight = torch.tensor([1.0, 1.0, moving_weight], device=logits.device)
    return F.cross_entropy(logits.float(), mos, weight=weight, ignore_index=MOS_UNLABELED)


def detection_loss(out: dict, samples_boxes: list[dict], cfg: dict) -> dict:
    """L_cls and L_reg over the samples whose boxes are complete (``Sequence.boxes_complete``: not
    autolabelled, where only the moving objects are boxed); 0 when there is none in the batch."""
    keep = [b for b, boxes in enumerate(samples_boxes) if boxes.get("complete", True)]
    if not keep:
        zero = out["heatmap"].sum() * 0.0
        return {"cls": zero, "reg": zero}
    heatmap, codes = out["heatmap"], out["codes"]
    if len(keep) < len(samples_boxes):
        heatmap, codes = heatmap[keep], codes[keep]
    targets = detection_targets([samples_boxes[b] for b in keep], cfg["detector"], cfg["loss"], heatmap.device)
    return {"cls": focal_heatmap_loss(heatmap, targets["heatmap"]), "reg": box_regression_loss(codes, targets)}


def total_loss(out: dict, batch: dict, cfg: dict) -> tuple[torch.Tensor, dict]:
    mos = torch.cat(batch["mos"]).to(out["motion_logits"].device)
    w = cfg["loss"]["moving_weight"]
    if motion_loss_scans(cfg) == "window":
        window_mos = torch.cat(batch["window_mos"]).to(mos.device)
        parts = {"motion": segmentation_loss(out["window_motion_logits"], window_mos, w)}
    else:
        parts = {"motion": segmentation_loss(out["motion_logits"], mos, w)}
    if "heatmap" in out:
        parts.update(detection_loss(out, batch["boxes"], cfg))
    if "voxel_logits" in out:
        parts["mos"] = segmentation_loss(out["logits"], mos, w)
    loss = parts["motion"] + parts.get("mos", 0.0) + parts.get("cls", 0.0) + cfg["loss"]["reg_weight"] * parts.get("reg", 0.0)
    return loss, {k: float(v.detach()) for k, v in parts.items()}
