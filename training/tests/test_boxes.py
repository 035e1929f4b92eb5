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


def _voxels_in_boxes_brute_force(cells, boxes, labels, n_classes, origin, voxel_size, stride):
    """Every voxel against every box, the test of voxels_in_boxes without its pre-check."""
    import torch
    onehot = torch.zeros(len(cells), n_classes)
    scale = voxel_size * stride
    b = torch.as_tensor(boxes, dtype=torch.float64)
    centre = (b[:, :3] - torch.tensor(origin, dtype=torch.float64)) / scale
    half = b[:, 3:6] / scale / 2
    c, s = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    d = cells.double()[:, None, :] - centre[None]
    u = c[None] * d[..., 0] + s[None] * d[..., 1]
    w = -s[None] * d[..., 0] + c[None] * d[..., 1]
    inside = (u.abs() <= half[None, :, 0]) & (w.abs() <= half[None, :, 1]) & (d[..., 2].abs() <= half[None, :, 2])
    for k in range(n_classes):
        of_class = torch.as_tensor(labels) == k
        if bool(of_class.any()):
            onehot[:, k] = inside[:, of_class].any(dim=1).float()
    return onehot


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("stride", [1, 2, 8])
def test_voxels_in_boxes_equals_testing_every_voxel_against_every_box(monkeypatch, native, stride):
    import torch

    from insmos_train import sparse_native
    if native and sparse_native.library() is None:
        pytest.skip("no native kernels")
    if not native:
        monkeypatch.setattr(sparse_native, "usable", lambda *t: False)
    rng = np.random.default_rng(stride)
    # voxels of a 24 x 20 x 2 m block at 0.1 m (in units of the level's stride), boxes of every
    # heading and size, some sharing voxels, one far outside, one of no class, one with an edge
    # on a voxel row (axis aligned, half-length an integer number of voxels)
    extent = np.array([240, 200, 20]) // stride
    cells = torch.as_tensor(rng.integers(0, extent, size=(6000, 3)), dtype=torch.long)
    n = 40
    boxes = np.column_stack([rng.uniform(-2, 26, n), rng.uniform(-2, 22, n), rng.uniform(0, 2, n),
                             rng.uniform(0.3, 6, n), rng.uniform(0.3, 3, n), rng.uniform(0.5, 2, n),
                             rng.uniform(-math.pi, math.pi, n)])
    boxes[0] = [500, 500, 1, 4, 2, 1.5, 0.1]
    boxes[1, 6] = 0.0
    boxes[1, :2] = [10 * stride * 0.1, 8 * stride * 0.1]
    boxes[1, 3:5] = [4 * stride * 0.1, 2 * stride * 0.1]
    labels = rng.integers(0, 3, n)
    labels[2] = 5
    args = (3, (0.0, 0.0, 0.0), 0.1, stride)
    got = box_ops.voxels_in_boxes(cells, boxes, labels, *args)
    want = _voxels_in_boxes_brute_force(cells, boxes, labels, *args)
    assert want.sum() > 100 and torch.equal(got, want)
