"""Boxes: files, point-in-box tests, fitted boxes, rotated BEV IoU and NMS."""
import math

import numpy as np
import pytest

from insmos_train import box_ops
from insmos_train.data import boxes as B


def test_box_file_round_trip(tmp_path):
    boxes = np.array([[1, 2, -1, 4, 1.8, 1.5, 0.3], [5, -3, -1.2, 0.6, 0.5, 1.7, -1.2]])
    B.write_boxes(tmp_path / "b.txt", boxes, [0, 1], [0.9, 0.5], [True, False])
    back = B.read_boxes(tmp_path / "b.txt")
    assert np.allclose(back["boxes"], boxes, atol=1e-6)
    assert back["labels"].tolist() == [0, 1] and back["moving"].tolist() == [True, False]
    assert (tmp_path / "b.txt").read_text().splitlines()[0].startswith("Car 0.900000 1 ")


def test_bad_box_line_names_the_line(tmp_path):
    (tmp_path / "b.txt").write_text("Car 1 0 1 2 3\n")
    with pytest.raises(ValueError, match=r"b.txt:1"):
        B.read_boxes(tmp_path / "b.txt")


def test_points_in_rotated_box_and_lift():
    box = np.array([0, 0, 0, 4, 2, 2, math.pi / 2])  # length along y after the rotation
    pts = np.array([[0, 1.9, 0], [1.9, 0, 0], [0, 0, -0.99], [0, 0, 0.99]])
    assert B.points_in_boxes(pts, box[None]).tolist() == [0, -1, 0, 0]
    assert B.points_in_boxes(pts, box[None], z_lift=0.03).tolist() == [0, -1, -1, 0]


def test_fitted_box_contains_its_points_and_finds_the_heading():
    rng = np.random.default_rng(2)
    local = rng.uniform([-2, -0.9, -0.7], [2, 0.9, 0.7], (500, 3))
    yaw = 0.4
    c, s = math.cos(yaw), math.sin(yaw)
    pts = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [10, -5, -1]
    box = B.fit_box(pts)
    assert abs(box[6] - yaw) < 0.05
    assert (B.points_in_boxes(pts, box[None]) == 0).all()
    assert np.allclose(box[3:6], [4, 1.8, 1.4], atol=0.15)


def test_boxes_from_instances_uses_the_class_map_and_moving_ids():
    rng = np.random.default_rng(3)
    car = rng.uniform(-1, 1, (50, 3)) * [2, 1, 0.7]
    person = rng.uniform(-0.3, 0.3, (30, 3)) + [5, 5, 0]
    tree = rng.uniform(-1, 1, (30, 3)) + [-5, 0, 0]
    pts = np.concatenate([car, person, tree])
    semantic = np.array([252] * 50 + [30] * 30 + [70] * 30)
    instance = np.array([1] * 50 + [2] * 30 + [0] * 30)
    b = B.boxes_from_instances(pts, semantic, instance)
    assert sorted(b["labels"].tolist()) == [B.CAR, B.PEDESTRIAN]
    assert b["moving"][b["labels"] == B.CAR].tolist() == [True]
    assert b["moving"][b["labels"] == B.PEDESTRIAN].tolist() == [False]


def test_bev_iou_of_known_overlaps():
    a = np.array([0, 0, 0, 2, 2, 1, 0])
    assert box_ops.bev_iou(a, a) == pytest.approx(1.0)
    assert box_ops.bev_iou(a, a + [1, 0, 0, 0, 0, 0, 0]) == pytest.approx(2 / 6)
    assert box_ops.bev_iou(a, a + [5, 0, 0, 0, 0, 0, 0]) == 0.0
    rotated = np.array([0, 0, 0, 2, 2, 1, math.pi / 4])
    # an octagon: the square minus four corner triangles with legs 2 - sqrt(2)
    inter = 4 - 2 * (2 - math.sqrt(2)) ** 2
    assert box_ops.bev_iou(a, rotated) == pytest.approx(inter / (8 - inter), rel=1e-9)


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 0, 4, 2, 1, 0], [0.3, 0, 0, 4, 2, 1, 0.1], [10, 0, 0, 4, 2, 1, 0], [10.2, 0.1, 0, 4, 2, 1, 0]])
    scores = np.array([0.5, 0.9, 0.3, 0.3])
    assert box_ops.nms_bev(boxes, scores, 0.01, 500).tolist() == [1, 2]
    assert box_ops.nms_bev(boxes, scores, 0.01, 1).tolist() == [1]
