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
from .scan_window import ScanWindow, collate, window_sample


@dataclass
class Result:
    moving: np.ndarray  # (N,) bool, final label of every input point
    probability: np.ndarray  # (N,) float32 network moving probability of the decision (0 for unused points)
    instance: np.ndarray  # (N,) int32: 1 + index of the box holding the point, 0 for none
    boxes: dict  # boxes (K, 7), labels, scores, moving: those at or above their class's min_box_score
    network_moving: np.ndarray  # (N,) bool before refinement
    valid: np.ndarray  # (N,) bool, points that entered the network
    head_probability: np.ndarray  # (N, 2) float32 moving probability of the final and MotionNet heads
    window_scans: int = 0  # scans in the window (N, fewer after a start or reset); only full ones join the history
    intensity_divisor_decided: float | None = None  # on the scan that decided the intensity range (intensity.py)
    timings: dict = field(default_factory=dict)  # milliseconds per stage
    boxes_below_min_score: int = 0  # detected boxes not answered (publication_mask)


def min_box_scores(cfg: dict, overrides=None) -> np.ndarray:
    """Per detection class the score a box needs to be answered: the model's
    ``detector.min_box_score`` (one number a class of ``detector.classes``, chosen by ``train.py
    calibrate``; absent: 0, every box), then ``overrides`` ({class name: value}) over it. The C++
    core's box_filter.hpp reads the same field."""
    det = cfg["detector"]
    classes = list(det["classes"])
    values = np.asarray(det.get("min_box_score", [0.0] * len(classes)), np.float64)
    if values.shape != (len(classes),):
        raise ValueError(f"detector.min_box_score: expected {len(classes)} numbers (one per class of {classes}), "
                         f"got {det.get('min_box_score')!r}")
    for name, value in (overrides or {}).items():
        if name not in classes:
            raise ValueError(f"min_box_score: unknown class {name!r} (classes: {', '.join(classes)})")
        values[classes.index(name)] = float(value)
    for name, value in zip(classes, values):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"min_box_score_{name.lower()}: expected a value in [0, 1], got {value}")
    return values


def publication_mask(labels, scores, min_score: np.ndarray) -> np.ndarray:
    """(K,) bool: the box's score is at or above its class's minimum, compared in float64 as the
    C++ core compares Box::score (a float32 score against a float32-rounded threshold could
    disagree with it at the boundary). A publication filter: the refinement has seen every box."""
    labels = np.asarray(labels, np.int64).reshape(-1)
    return np.asarray(scores, np.float64).reshape(-1) >= np.asarray(min_score, np.float64)[labels]


class Segmenter:
    def __init__(self, model: InsMOS, refine: bool = True, device="cpu", refine_cfg: dict | None = None,
                 min_box_score: dict | None = None):
        self.model = model.eval().to(device)
        self.cfg = model.cfg
        self.device = device
        self.refine = refine
        win = self.cfg["window"]
        self.window = ScanWindow(win["n_scans"], win["delta_t"], win["max_range"])
        self.refiner = Refiner(dict(self.cfg["refinement"], **(refine_cfg or {})))
        self.decision = Decision.from_cfg(self.cfg.get("decision"))
        self.intensity = IntensityRange()
        # {class name: score} over the model's detector.min_box_score; {name: 0.0, ...} answers every box
        self.min_box_score = min_box_scores(self.cfg, min_box_score) if self.cfg["detector"]["enabled"] else None

    def reset(self) -> None:
        self.window = ScanWindow(self.window.n_scans, self.window.delta_t, self.window.max_range)
        self.refiner.reset()

    def _accept(self, points: np.ndarray, pose: np.ndarray, stamp: float):
        """The scan into the window, as process() and remember() take it: (normalised points,
        per-point validity, whether this scan decided the intensity range)."""
        resets = self.window.resets
        intensity = copy.copy(self.intensity)  # kept once the scan is accepted
        points, decided = intensity.normalise(np.asarray(points, np.float32))
        valid = self.window.push(points, pose, stamp)
        self.intensity = intensity
        if self.window.resets != resets:
            self.refiner.reset()
        return points, valid, decided

    def remember(self, points: np.ndarray, pose: np.ndarray, stamp: float) -> np.ndarray:
        """A scan that joins the window without being answered, as ``insmos::Segmenter::remember``:
        a front end that skips scans it cannot keep up with remembers them, so that the scans it
        answers see the full window the model was trained on. No network pass (this reference
        recomputes the window every scan; the C++ core's stream computes the scan's MotionNet
        slice), and the refinement's history does not see the scan. Returns the per-point validity."""
        return self._accept(points, pose, stamp)[1]

    @torch.no_grad()
    def process(self, points: np.ndarray, pose: np.ndarray, stamp: float) -> Result:
        t0 = time.perf_counter()
        points, valid, decided = self._accept(points, pose, stamp)
        intensity = self.intensity
        scans = self.window.scans()
        sample = window_sample(scans, self.cfg["motion_net"])
        batch = collate([sample], self.device)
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
        xyz = sample["points"][:, :3]
        if self.refine:
            moving_valid, box_moving = self.refiner(xyz, net_moving_valid, prob_valid, det["boxes"], det["labels"], pose,
                                                    remember=len(scans) == self.window.n_scans)
        else:
            moving_valid, box_moving = net_moving_valid, np.zeros(len(det["boxes"]), bool)
        # publication (publication_mask): the refinement above saw every box
        keep = (publication_mask(det["labels"], det["scores"], self.min_box_score) if self.min_box_score is not None
                else np.ones(len(det["boxes"]), bool))
        boxes = dict(boxes=np.asarray(det["boxes"]).reshape(-1, 7)[keep], labels=np.asarray(det["labels"])[keep],
                     scores=np.asarray(det["scores"])[keep], moving=np.asarray(box_moving, bool)[keep])
        instance_valid = points_in_boxes(xyz, boxes["boxes"], self.refiner.cfg["z_lift"]) + 1
        t3 = time.perf_counter()
        n = len(points)
        result = Result(
            moving=_scatter(valid, moving_valid, n, False),
            probability=_scatter(valid, prob_valid.astype(np.float32), n, 0.0),
            instance=_scatter(valid, instance_valid.astype(np.int32), n, 0),
            boxes=boxes,
            boxes_below_min_score=int((~keep).sum()),
            network_moving=_scatter(valid, net_moving_valid, n, False),
            valid=valid,
            head_probability=_scatter(valid, heads_valid.astype(np.float32), n, 0.0),
            window_scans=len(scans),
            intensity_divisor_decided=intensity.divisor if decided else None,
            timings=dict(window=1e3 * (t1 - t0), network=1e3 * (t2 - t1), refinement=1e3 * (t3 - t2),
                         total=1e3 * (t3 - t0)),
        )
        return result


def _scatter(mask: np.ndarray, values: np.ndarray, n: int, fill) -> np.ndarray:
    out = np.full((n,) + values.shape[1:], fill, dtype=values.dtype)
    out[mask] = values
    return out
