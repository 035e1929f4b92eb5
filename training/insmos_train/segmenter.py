"""Scan-by-scan inference: window -> network -> refinement, as ``insmos::Segmenter`` does in C++."""
from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .data.boxes import points_in_boxes
from .decision import Decision, head_probability
from .intensity import IntensityRange
from .network import InsMOS
from .refinement import Refiner
from .scan_window import ScanWindow, sample_tensors, stack_window, collate


@dataclass
class Result:
    moving: np.ndarray  # (N,) bool, final label of every input point
    probability: np.ndarray  # (N,) float32 network moving probability of the decision (0 for unused points)
    instance: np.ndarray  # (N,) int32: 1 + index of the box holding the point, 0 for none
    boxes: dict  # boxes (K, 7), labels, scores, moving
    network_moving: np.ndarray  # (N,) bool before refinement
    valid: np.ndarray  # (N,) bool, points that entered the network
    head_probability: np.ndarray  # (N, 2) float32 moving probability of the final and MotionNet heads
    window_scans: int = 0  # scans in the window (N, fewer after a start or reset); only full ones join the history
    intensity_divisor_decided: float | None = None  # on the scan that decided the intensity range (intensity.py)
    timings: dict = field(default_factory=dict)  # milliseconds per stage


class Segmenter:
    def __init__(self, model: InsMOS, refine: bool = True, device="cpu", refine_cfg: dict | None = None):
        self.model = model.eval().to(device)
        self.cfg = model.cfg
        self.device = device
        self.refine = refine
        win = self.cfg["window"]
        self.window = ScanWindow(win["n_scans"], win["delta_t"], win["max_range"])
        self.refiner = Refiner(dict(self.cfg["refinement"], **(refine_cfg or {})))
        self.decision = Decision.from_cfg(self.cfg.get("decision"))
        self.intensity = IntensityRange()

    def reset(self) -> None:
        self.window = ScanWindow(self.window.n_scans, self.window.delta_t, self.window.max_range)
        self.refiner.reset()

    @torch.no_grad()
    def process(self, points: np.ndarray, pose: np.ndarray, stamp: float) -> Result:
        t0 = time.perf_counter()
        resets = self.window.resets
        intensity = copy.copy(self.intensity)  # kept once the scan is accepted
        points, decided = intensity.normalise(np.asarray(points, np.float32))
        valid = self.window.push(points, pose, stamp)
        self.intensity = intensity
        if self.window.resets != resets:
            self.refiner.reset()
        frames = self.window.frames()
        win_points, t = stack_window(frames)
        n_current = len(frames[0][1])
        batch = collate([sample_tensors(win_points, t, n_current, self.cfg["motion_net"]["voxel_size"])], self.device)
        t1 = time.perf_counter()
        out = self.model(batch)
        t2 = time.perf_counter()
        logits, motion_logits = out["logits"], out["motion_logits"]
        p_final, p_motion = head_probability(logits), head_probability(motion_logits)
        prob = self.decision.mix(p_final, p_motion)
        net_moving_valid = self.decision.label_of(logits, prob).cpu().numpy()
        prob_valid = prob.cpu().numpy()
        heads_valid = torch.stack([p_final, p_motion], dim=1).cpu().numpy()
        det = out["detections"][0]
        xyz = win_points[:n_current, :3]
        if self.refine:
            moving_valid, box_moving = self.refiner(xyz, net_moving_valid, prob_valid, det["boxes"], det["labels"], pose,
                                                    remember=len(frames) == self.window.n_scans)
        else:
            moving_valid, box_moving = net_moving_valid, np.zeros(len(det["boxes"]), bool)
        instance_valid = points_in_boxes(xyz, det["boxes"], self.refiner.cfg["z_lift"]) + 1
        t3 = time.perf_counter()
        n = len(points)
        result = Result(
            moving=_scatter(valid, moving_valid, n, False),
            probability=_scatter(valid, prob_valid.astype(np.float32), n, 0.0),
            instance=_scatter(valid, instance_valid.astype(np.int32), n, 0),
            boxes=dict(boxes=det["boxes"], labels=det["labels"], scores=det["scores"], moving=box_moving),
            network_moving=_scatter(valid, net_moving_valid, n, False),
            valid=valid,
            head_probability=_scatter(valid, heads_valid.astype(np.float32), n, 0.0),
            window_scans=len(frames),
            intensity_divisor_decided=intensity.divisor if decided else None,
            timings=dict(window=1e3 * (t1 - t0), network=1e3 * (t2 - t1), refinement=1e3 * (t3 - t2),
                         total=1e3 * (t3 - t0)),
        )
        return result


def _scatter(mask: np.ndarray, values: np.ndarray, n: int, fill) -> np.ndarray:
    out = np.full((n,) + values.shape[1:], fill, dtype=values.dtype)
    out[mask] = values
    return out
