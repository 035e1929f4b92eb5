"""The whole InsMOS network: MotionNet -> instance detection -> upsample fusion -> per-point logits.

(``network.py`` beside the C++ ``network.hpp``; "model" on both sides means the exported file,
``export.py`` here, ``model.hpp`` there.)

Input batch (built by ``scan_window.collate``)::

    coords4d       (V, 5) int64   unique 4D voxels [batch, x, y, z, t] of the aligned windows
    point_site4d   (P,)   int64   4D voxel of every current-scan point
    points         (P, 4) float32 current-scan points x, y, z, intensity (current sensor frame)
    point_batch    (P,)   int64   sample of every current-scan point
    batch_size     int

Output: ``motion_logits`` and ``logits`` (P, 3) over (unlabeled, static, moving), the detector's
heatmap and box codes, the decoded boxes per sample, and the intermediate tensors (for export
fixtures).
"""
from __future__ import annotations

import torch
from torch import nn

from .decision import argmax_moving
from .detector import Detector, empty_detections
from .fusion import Fusion
from .motion_net import MotionNet, check_window, window_tensor


class InsMOS(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        self.cfg = cfg
        check_window(cfg)
        self.motion_net = MotionNet(cfg["motion_net"])
        det_cfg = cfg["detector"]
        self.detector = Detector(det_cfg) if det_cfg["enabled"] else None
        fusion_on = cfg["fusion"]["enabled"]
        if fusion_on and self.detector is None:
            raise ValueError("the fusion module needs the detector (detector.enabled)")
        self.fusion = Fusion(cfg["fusion"], det_cfg) if fusion_on else None

    def forward(self, batch: dict, prune: bool = True) -> dict:
        """``prune``: MotionNet computes only what the current scan's logits need (exact: the
        same logits as prune=False, motion_net.py); its ``motion_sites`` then hold the current
        scan's sites only."""
        x4d = window_tensor(batch["coords4d"])
        motion_site_logits = self.motion_net(x4d, depth=0 if prune else None)
        site_rows = x4d.manager.rows_within(motion_site_logits.set_id, x4d.set_id)
        point_site = batch["point_site4d"]
        if site_rows is not None:  # full-window row -> row of the current scan's slice
            slice_row = torch.full((len(x4d),), -1, dtype=torch.long, device=point_site.device)
            slice_row[site_rows] = torch.arange(len(site_rows), device=point_site.device)
            point_site = slice_row[point_site]
        motion_logits = motion_site_logits.feats[point_site]
        out = dict(motion_logits=motion_logits, motion_sites=motion_site_logits)
        if site_rows is None and "window_point_site4d" in batch:  # unpruned: every window point's logits
            out["window_motion_logits"] = motion_site_logits.feats[batch["window_point_site4d"]]
        if self.detector is None:
            out["logits"] = motion_logits
            out["detections"] = [empty_detections() for _ in range(batch["batch_size"])]
            return out
        # With detach_motion the detector sees MotionNet's logits as plain inputs: only L_motion
        # trains MotionNet (steadier on small training budgets; the paper trains through).
        motion_input = motion_logits.detach() if self.cfg["detector"]["detach_motion"] else motion_logits
        points7 = torch.cat([batch["points"], motion_input], dim=1)
        x3d, point_voxel = self.detector.voxelize(points7, batch["point_batch"])
        det = self.detector(x3d, batch["batch_size"])
        detections = self.detector.decode(det["heatmap"], det["codes"])
        out.update(det_input=x3d, point_voxel=point_voxel, detections=detections, **det)
        if self.fusion is None:
            out["logits"] = motion_logits
            return out
        fused = self.fusion(det["levels"], detections)
        voxel_logits = fused["logits"].feats
        logits = torch.zeros(len(points7), 3, dtype=voxel_logits.dtype, device=voxel_logits.device)
        inside = point_voxel >= 0
        logits[inside] = voxel_logits[point_voxel[inside]]
        out.update(fused=fused["fused"], voxel_logits=fused["logits"], logits=logits)
        return out


# The paper's per-head rule (argmax); the deployed rule of a model is its ``decision`` (decision.py).
moving_label = argmax_moving


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
