"""3D boxes: the per-scan box files, point-in-box tests, and boxes fitted on instance labels.

A box is ``[x, y, z, l, w, h, yaw]`` in the sensor frame: centre (z is the centre too), length along
the heading, width, height, heading in radians. Fitted boxes have yaw in (-pi/2, pi/2].

Box file ``boxes/NNNNNN.txt``, one box a line (ground truth has score 1)::

    <Car|Pedestrian|Cyclist> <score> <moving 0|1> <x> <y> <z> <l> <w> <h> <yaw>
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

CLASS_NAMES = ("Car", "Pedestrian", "Cyclist")
CAR, PEDESTRIAN, CYCLIST = 0, 1, 2

# SemanticKITTI semantic ids -> detection class (DESIGN §6); other ids get no box.
SEMANTIC_TO_CLASS = {
    10: CAR, 13: CAR, 18: CAR, 252: CAR, 257: CAR, 258: CAR,  # car, bus, truck (+ moving)
    30: PEDESTRIAN, 254: PEDESTRIAN,  # person
    31: CYCLIST, 32: CYCLIST, 253: CYCLIST, 255: CYCLIST,  # bicyclist, motorcyclist
}
# The authors' boundingbox_label/*.npy "instance label" -> detection class (car, bus, truck; person;
# bicyclist, motorcyclist).
AUTHORS_LABEL_TO_CLASS = {1: CAR, 3: CAR, 6: CAR, 8: PEDESTRIAN, 9: CYCLIST, 10: CYCLIST}


def empty_boxes() -> dict:
    return dict(
        boxes=np.zeros((0, 7), np.float64),
        labels=np.zeros(0, np.int64),
        scores=np.zeros(0, np.float64),
        moving=np.zeros(0, bool),
    )


def make_boxes(boxes, labels, scores=None, moving=None) -> dict:
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    n = len(boxes)
    return dict(
        boxes=boxes,
        labels=np.asarray(labels, np.int64).reshape(n),
        scores=np.ones(n) if scores is None else np.asarray(scores, np.float64).reshape(n),
        moving=np.zeros(n, bool) if moving is None else np.asarray(moving, bool).reshape(n),
    )


# ---------------------------------------------------------------- files
def write_boxes(path, boxes, labels, scores=None, moving=None) -> None:
    b = make_boxes(boxes, labels, scores, moving)
    lines = []
    for box, label, score, mov in zip(b["boxes"], b["labels"], b["scores"], b["moving"]):
        values = " ".join(f"{v:.6f}" for v in box)
        lines.append(f"{CLASS_NAMES[label]} {score:.6f} {int(mov)} {values}")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    Path(path).write_text("".join(line + "\n" for line in lines))


def read_boxes(path) -> dict:
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 10 or fields[0] not in CLASS_NAMES:
            raise ValueError(f"{path}:{number}: expected '<class> score moving x y z l w h yaw', got {line!r}")
        rows.append((CLASS_NAMES.index(fields[0]), float(fields[1]), int(fields[2]), [float(v) for v in fields[3:]]))
    if not rows:
        return empty_boxes()
    labels, scores, moving, boxes = zip(*rows)
    return make_boxes(boxes, labels, scores, moving)


def read_authors_npy(path) -> dict:
    """The InsMOS authors' ``boundingbox_label/NNNNNN.npy``: rows [name, label, moving, [x y z l w h theta]].

    Rows of classes other than car/bus/truck, person, bicyclist/motorcyclist are dropped. Theta is
    in radians; a file whose headings exceed pi/2 in magnitude is taken to be in degrees.
    """
    rows = np.load(path, allow_pickle=True)
    kept = [r for r in rows if int(r[1]) in AUTHORS_LABEL_TO_CLASS]
    if not kept:
        return empty_boxes()
    boxes = np.array([np.asarray(r[3], np.float64) for r in kept])
    if np.abs(boxes[:, 6]).max() > math.pi / 2 + 1e-3:
        boxes[:, 6] = np.deg2rad(boxes[:, 6])
    labels = [AUTHORS_LABEL_TO_CLASS[int(r[1])] for r in kept]
    return make_boxes(boxes, labels, moving=[int(r[2]) > 0 for r in kept])


# ---------------------------------------------------------------- geometry
def to_box_frame(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Points in the box's own frame (origin at its centre, x along its heading)."""
    c, s = math.cos(box[6]), math.sin(box[6])
    d = np.asarray(xyz, np.float64) - box[:3]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)


def inside_box(xyz: np.ndarray, box: np.ndarray, z_lift: float = 0.0) -> np.ndarray:
    """Mask of the points inside one box; the box is first moved up by z_lift (DESIGN §5 uses 3 cm)."""
    lifted = np.array(box, np.float64)
    lifted[2] += z_lift
    local = np.abs(to_box_frame(xyz, lifted))
    return (local[:, 0] <= lifted[3] / 2) & (local[:, 1] <= lifted[4] / 2) & (local[:, 2] <= lifted[5] / 2)


def points_in_boxes(xyz: np.ndarray, boxes: np.ndarray, z_lift: float = 0.0) -> np.ndarray:
    """(N,) index of the first box that contains each point, -1 for none.

    Only points within the box's bounding circle are tested, so a scan of 120k points and tens
    of boxes takes milliseconds.
    """
    xyz = np.asarray(xyz, np.float64)
    owner = np.full(len(xyz), -1, np.int64)
    for k, box in enumerate(np.asarray(boxes, np.float64).reshape(-1, 7)):
        near = near_box(xyz, box, owner < 0)
        if near.size:
            owner[near[inside_box(xyz[near], box, z_lift)]] = k
    return owner


def near_box(xyz: np.ndarray, box: np.ndarray, among: np.ndarray | bool = True) -> np.ndarray:
    """Indices of the points (of ``among``) within the square around the box's bounding circle:
    the only ones ``inside_box`` needs to test."""
    radius = 0.5 * math.hypot(box[3], box[4])
    return np.flatnonzero((np.abs(xyz[:, 0] - box[0]) <= radius) & (np.abs(xyz[:, 1] - box[1]) <= radius) & among)


def points_in_each_box(xyz: np.ndarray, boxes: np.ndarray, z_lift: float = 0.0) -> list[np.ndarray]:
    """Indices of the points inside each box; a point may belong to several boxes."""
    xyz = np.asarray(xyz, np.float64)
    sets = []
    for box in np.asarray(boxes, np.float64).reshape(-1, 7):
        near = near_box(xyz, box)
        sets.append(near[inside_box(xyz[near], box, z_lift)])
    return sets


def box_corners_bev(box: np.ndarray) -> np.ndarray:
    """(4, 2) BEV corners, counter-clockwise."""
    c, s = math.cos(box[6]), math.sin(box[6])
    half = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * (box[3] / 2, box[4] / 2)
    return box[:2] + half @ np.array([[c, s], [-s, c]])


def fit_box(xyz: np.ndarray) -> np.ndarray:
    """Oriented box around points: heading from the 2-D principal axis, tight extents along it."""
    xyz = np.asarray(xyz, np.float64)
    xy = xyz[:, :2] - xyz[:, :2].mean(axis=0)
    if len(xyz) >= 3:
        eigvals, eigvecs = np.linalg.eigh(np.cov(xy.T) + 1e-12 * np.eye(2))
        axis = eigvecs[:, np.argmax(eigvals)]
        yaw = math.atan2(axis[1], axis[0])
    else:
        yaw = 0.0
    yaw = normalize_half_pi(yaw)
    c, s = math.cos(yaw), math.sin(yaw)
    u = xyz[:, 0] * c + xyz[:, 1] * s
    v = -xyz[:, 0] * s + xyz[:, 1] * c
    (u0, u1), (v0, v1), (z0, z1) = (u.min(), u.max()), (v.min(), v.max()), (xyz[:, 2].min(), xyz[:, 2].max())
    uc, vc = (u0 + u1) / 2, (v0 + v1) / 2
    # Tiny margins keep the boundary points inside despite rounding.
    return np.array([uc * c - vc * s, uc * s + vc * c, (z0 + z1) / 2,
                     u1 - u0 + 1e-3, v1 - v0 + 1e-3, z1 - z0 + 1e-3, yaw])


def normalize_half_pi(yaw: float) -> float:
    """Heading of an undirected box in (-pi/2, pi/2]."""
    yaw = math.remainder(yaw, math.pi)
    return math.pi / 2 if yaw <= -math.pi / 2 else yaw


def boxes_from_instances(xyz: np.ndarray, semantic: np.ndarray, instance: np.ndarray, min_points: int = 5) -> dict:
    """Boxes fitted on the points of each Car/Pedestrian/Cyclist instance; moving if its points are."""
    semantic = np.asarray(semantic).astype(np.int64)
    instance = np.asarray(instance).astype(np.int64)
    classes = np.full(len(semantic), -1)
    for sem_id, cls in SEMANTIC_TO_CLASS.items():
        classes[semantic == sem_id] = cls
    keep = (classes >= 0) & (instance > 0)
    boxes, labels, moving = [], [], []
    # One object = one (instance id, class) pair: SemanticKITTI instance ids are unique per class.
    keys = instance[keep] * 8 + classes[keep]
    for key in np.unique(keys):
        members = np.flatnonzero(keep)[keys == key]
        if members.size < min_points:
            continue
        boxes.append(fit_box(xyz[members]))
        labels.append(int(key % 8))
        moving.append(bool(np.mean(semantic[members] >= 251) > 0.5))
    if not boxes:
        return empty_boxes()
    return make_boxes(boxes, labels, moving=moving)
