"""Moving-object segmentation IoU (LiDAR-MOS benchmark semantics) and BEV average precision of boxes."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import box_ops
from .data.boxes import CLASS_NAMES
from .data.kitti import MOS_MOVING, MOS_UNLABELED

# BEV IoU thresholds of a true positive, KITTI's: 0.7 for cars, 0.5 for pedestrians and cyclists.
AP_IOU = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}


@dataclass
class MovingIoU:
    """Confusion counts of the moving class over all points; unlabeled ground truth is ignored."""

    tp: int = 0
    fp: int = 0
    fn: int = 0
    tn: int = 0

    def add(self, predicted_moving: np.ndarray, mos_truth: np.ndarray) -> None:
        predicted_moving = np.asarray(predicted_moving, bool)
        truth = np.asarray(mos_truth)
        if predicted_moving.shape != truth.shape:
            raise ValueError(f"{predicted_moving.shape[0]} predictions for {truth.shape[0]} labelled points")
        labelled = truth != MOS_UNLABELED
        gt_moving = truth == MOS_MOVING
        self.tp += int((predicted_moving & gt_moving & labelled).sum())
        self.fp += int((predicted_moving & ~gt_moving & labelled).sum())
        self.fn += int((~predicted_moving & gt_moving & labelled).sum())
        self.tn += int((~predicted_moving & ~gt_moving & labelled).sum())

    def merge(self, other: "MovingIoU") -> None:
        self.tp += other.tp
        self.fp += other.fp
        self.fn += other.fn
        self.tn += other.tn

    @property
    def iou(self) -> float:
        denominator = self.tp + self.fp + self.fn
        return self.tp / denominator if denominator else float("nan")

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else float("nan")

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else float("nan")

    def as_dict(self) -> dict:
        return dict(moving_iou=self.iou, precision=self.precision, recall=self.recall,
                    tp=self.tp, fp=self.fp, fn=self.fn, tn=self.tn)


@dataclass
class BevAP:
    """Per-class BEV average precision (all-point interpolation) over many scans."""

    iou: dict = field(default_factory=lambda: dict(AP_IOU))
    max_range: float | None = None
    _scored: dict = field(default_factory=lambda: {c: [] for c in CLASS_NAMES})  # (score, tp)
    _n_truth: dict = field(default_factory=lambda: {c: 0 for c in CLASS_NAMES})

    def add(self, predicted: dict, truth: dict) -> None:
        for cls_id, name in enumerate(CLASS_NAMES):
            pred_mask = np.asarray(predicted["labels"]) == cls_id
            true_mask = np.asarray(truth["labels"]) == cls_id
            pred_boxes = np.asarray(predicted["boxes"]).reshape(-1, 7)[pred_mask]
            pred_scores = np.asarray(predicted["scores"]).reshape(-1)[pred_mask]
            true_boxes = np.asarray(truth["boxes"]).reshape(-1, 7)[true_mask]
            self._n_truth[name] += len(true_boxes)
            taken = np.zeros(len(true_boxes), bool)
            for k in np.argsort(-pred_scores, kind="stable"):
                best, best_iou = -1, self.iou[name]
                for g in range(len(true_boxes)):
                    if taken[g]:
                        continue
                    iou = box_ops.bev_iou(pred_boxes[k], true_boxes[g])
                    if iou >= best_iou:
                        best, best_iou = g, iou
                if best >= 0:
                    taken[best] = True
                self._scored[name].append((float(pred_scores[k]), best >= 0))

    def matches(self, name: str) -> list[tuple[float, bool]]:
        """(score, true positive) of every predicted box of the class, as matched for the AP
        (greedily, best score first): a box's match does not depend on the boxes scored below it,
        so the boxes at or above any score threshold are matched as these say."""
        return list(self._scored[name])

    def truth(self, name: str) -> int:
        return self._n_truth[name]

    def ap(self, name: str) -> float:
        n_truth = self._n_truth[name]
        if n_truth == 0:
            return float("nan")
        scored = sorted(self._scored[name], key=lambda st: -st[0])
        tp = np.cumsum([t for _, t in scored], dtype=np.float64)
        fp = np.cumsum([not t for _, t in scored], dtype=np.float64)
        if len(scored) == 0:
            return 0.0
        recall = tp / n_truth
        precision = tp / np.maximum(tp + fp, 1e-12)
        # all-point interpolated AP (precision envelope)
        mrec = np.concatenate([[0.0], recall, [1.0]])
        mpre = np.concatenate([[0.0], precision, [0.0]])
        mpre = np.maximum.accumulate(mpre[::-1])[::-1]
        steps = np.flatnonzero(mrec[1:] != mrec[:-1])
        return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))

    def as_dict(self) -> dict:
        """Per class the AP and, of all the predicted boxes, the true positives (at the AP's IoU)
        with their precision and recall: what a user sees of the boxes answered."""
        out = {}
        for name in CLASS_NAMES:
            predicted, truth = len(self._scored[name]), self._n_truth[name]
            tp = sum(t for _, t in self._scored[name])
            out[name] = dict(ap=self.ap(name), truth=truth, predicted=predicted, tp=tp,
                             precision=tp / predicted if predicted else float("nan"),
                             recall=tp / truth if truth else float("nan"))
        return out
