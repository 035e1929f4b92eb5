"""Instance-based refinement (paper Alg. 1, DESIGN §5), with the history of past instances.

Mirrored by ``src/core/refinement.cpp``; ``tests/test_refinement.py`` and the gtest cases check the
rules one by one.

The history keeps each scan's *refined* box states, rule 3's verdicts included (as the authors'
code does): a box matched to a moving box in more than theta1 of theta0 scans stays moving for as
long as it keeps matching, even once the network sees no motion in it. That holds slow or
intermittently seen movers, and can latch a parked car. Keeping only rules 1-2's evidence
instead was measured and scored lower (docs/TRAINING.md, "Rule 3's history"), so this latch is
the semantics; ``calibrate`` chooses theta1.

Only scans the network saw with a full window of N scans join the history (the segmenter says so
with ``remember``): training only ever shows full windows, and on the first N - 1 scans of a run
(or after a reset) the network calls most objects moving, parked cars included; rule 3 would latch
them for as long as they stay in view.

``alpha_static`` (not in the paper; 0 switches it off) is rule 1 the other way round: a box that no
rule moves and whose share of moving points is below it is static, so are all its points (a point
also inside a moving box stays moving).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .data.boxes import CAR, points_in_each_box


@dataclass
class PastInstances:
    """What the history keeps of one scan (copies, never views of live arrays)."""

    boxes: np.ndarray  # (K, 7) in that scan's sensor frame
    moving: np.ndarray  # (K,) bool, the refined states
    pose: np.ndarray  # (4, 4) sensor pose in the odometry frame


DEFAULTS = dict(alpha0=0.6, alpha1=0.3, beta0=1e-5, beta1=5, theta0=5, theta1=3,
                z_lift=0.03, match_xy=1.0, match_z=0.5, match_size=0.3, alpha_static=0.0)


class Refiner:
    def __init__(self, cfg: dict | None = None):
        self.cfg = dict(DEFAULTS, **(cfg or {}))
        self.history: deque[PastInstances] = deque(maxlen=int(self.cfg["theta0"]))

    def reset(self) -> None:
        self.history.clear()

    def __call__(self, xyz: np.ndarray, moving: np.ndarray, prob: np.ndarray, boxes: np.ndarray,
                 labels: np.ndarray, pose: np.ndarray, members: list[np.ndarray] | None = None,
                 remember: bool = True):
        """Refined per-point moving labels and per-box moving states; with ``remember`` (the
        network saw a full window) the scan joins the history."""
        refined, box_moving = refine(xyz, moving, prob, boxes, labels, pose, list(self.history), self.cfg, members)
        if remember:
            self.history.appendleft(PastInstances(np.array(boxes, np.float64).reshape(-1, 7),
                                                  box_moving.copy(), np.array(pose, np.float64)))
        return refined, box_moving


def box_point_sets(xyz: np.ndarray, boxes: np.ndarray, z_lift: float) -> list[np.ndarray]:
    """Indices of the points inside each (lifted) box; a point may belong to several boxes."""
    return points_in_each_box(xyz, boxes, z_lift)


def refine(xyz, moving, prob, boxes, labels, pose, history: list[PastInstances], cfg: dict, members=None):
    """Alg. 1. ``history`` is newest first; returns (moving labels, box moving states). ``members``:
    box_point_sets of (xyz, boxes, z_lift) when the caller already has them (calibrate scores many
    configs on the same scans)."""
    moving = np.asarray(moving, bool)
    prob = np.asarray(prob, np.float64)
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    labels = np.asarray(labels, np.int64)
    n = len(boxes)
    state = np.zeros(n, bool)
    members = box_point_sets(xyz, boxes, cfg["z_lift"]) if members is None else members
    # Rule 1 and the counts for rule 2.
    moving_cars = 0
    dynamic_candidate = np.zeros(n, bool)
    shares = np.zeros(n)
    for k, idx in enumerate(members):
        share = shares[k] = moving[idx].mean() if len(idx) else 0.0
        if share > cfg["alpha0"]:
            state[k] = True
        if labels[k] == CAR:
            if share > cfg["alpha1"]:
                moving_cars += 1
            if len(idx) and (prob[idx] > cfg["beta0"]).mean() > 0.5:
                dynamic_candidate[k] = True
    # Rule 2: a highly dynamic scene (more than beta1 moving cars).
    if moving_cars > cfg["beta1"]:
        state |= dynamic_candidate
    # Rule 3: instances that were moving in the past.
    if n and history:
        matches = count_moving_matches(boxes, pose, history[: int(cfg["theta0"])], cfg)
        state |= matches > cfg["theta1"]
    # Rule 4: points in moving boxes move; those of static boxes with a moving share below
    # alpha_static are static; all others keep the network's label.
    refined = moving.copy()
    for k in np.flatnonzero(~state & (shares < cfg["alpha_static"])):
        refined[members[k]] = False
    for k in np.flatnonzero(state):
        refined[members[k]] = True
    return refined, state


def count_moving_matches(boxes: np.ndarray, pose: np.ndarray, history: list[PastInstances], cfg: dict) -> np.ndarray:
    """For each current box, the number of past scans in which it matches a moving box."""
    counts = np.zeros(len(boxes), np.int64)
    centres = np.concatenate([boxes[:, :3], np.ones((len(boxes), 1))], axis=1)
    for past in history:
        was_moving = past.boxes[np.asarray(past.moving, bool)]
        if len(was_moving) == 0:
            continue
        to_past = np.linalg.inv(past.pose) @ np.asarray(pose, np.float64)
        moved = (centres @ to_past.T)[:, :3]
        d = np.abs(was_moving[None, :, :3] - moved[:, None, :])  # (current, past moving, xyz)
        size = np.abs(was_moving[None, :, 3:6] - boxes[:, None, 3:6])
        match = ((d[..., 0] < cfg["match_xy"]) & (d[..., 1] < cfg["match_xy"]) & (d[..., 2] < cfg["match_z"])
                 & (size < cfg["match_size"]).all(axis=2))
        counts += match.any(axis=1)
    return counts
