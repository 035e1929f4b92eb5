"""SemanticKITTI readers and writers: round trips, the MOS mapping, and poses that align real scans."""
import numpy as np
import pytest

from insmos_train.data import kitti
from insmos_train.data.boxes import read_authors_npy


def random_pose(rng):
    angle = rng.uniform(-np.pi, np.pi)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    pose[:3, 3] = rng.uniform(-50, 50, 3)
    return pose


def test_scan_and_label_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(1000, 4)).astype(np.float32)
    kitti.write_scan(tmp_path / "velodyne" / "000000.bin", points)
    assert np.array_equal(kitti.read_scan(tmp_path / "velodyne" / "000000.bin"), points)
    semantic = rng.integers(0, 260, 1000).astype(np.uint16)
    instance = rng.integers(0, 65535, 1000).astype(np.uint16)
    kitti.write_label(tmp_path / "labels" / "000000.label", semantic, instance)
    s, i = kitti.read_label(tmp_path / "labels" / "000000.label")
    assert np.array_equal(s, semantic) and np.array_equal(i, instance)
    raw = np.fromfile(tmp_path / "labels" / "000000.label", dtype=np.uint32)
    assert np.array_equal(raw & 0xFFFF, semantic) and np.array_equal(raw >> 16, instance)


def test_truncated_scan_is_an_error(tmp_path):
    (tmp_path / "bad.bin").write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match="multiple of 16"):
        kitti.read_scan(tmp_path / "bad.bin")


def test_poses_round_trip_through_camera_frame(tmp_path):
    rng = np.random.default_rng(1)
    lidar = [np.eye(4)] + [random_pose(rng) for _ in range(5)]
    kitti.write_calib(tmp_path / "calib.txt")
    kitti.write_poses(tmp_path / "poses.txt", np.array(lidar), kitti.KITTI_TR)
    back = kitti.read_poses(tmp_path)
    assert np.allclose(back, lidar, atol=1e-9)
    # relative to the first scan when it is not the identity
    kitti.write_poses(tmp_path / "poses.txt", np.array(lidar[1:]), kitti.KITTI_TR)
    assert np.allclose(kitti.read_poses(tmp_path), np.linalg.inv(lidar[1]) @ np.array(lidar[1:]), atol=1e-9)


def test_mos_mapping_follows_the_benchmark():
    semantic = np.array([0, 1, 9, 10, 40, 99, 250, 251, 252, 259, 260])
    assert kitti.mos_class(semantic).tolist() == [0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 1]


def test_prediction_files_use_9_and_251(tmp_path):
    kitti.write_prediction(tmp_path / "p.label", np.array([True, False, True]))
    assert np.fromfile(tmp_path / "p.label", dtype=np.uint32).tolist() == [251, 9, 251]


def test_authors_npy_boxes_are_read(tmp_path):
    rows = np.array([["car", 1, 1, [1.0, 2.0, -1.0, 4.0, 1.8, 1.5, 0.3]],
                     ["tree", 12, 0, [0, 0, 0, 1, 1, 1, 0]],
                     ["person", 8, 0, [5.0, 0.0, -1.0, 0.6, 0.6, 1.7, 90.0]]], dtype=object)
    np.save(tmp_path / "000000.npy", rows, allow_pickle=True)
    boxes = read_authors_npy(tmp_path / "000000.npy")
    assert boxes["labels"].tolist() == [0, 1]
    assert boxes["moving"].tolist() == [True, False]
    assert np.isclose(boxes["boxes"][1, 6], np.pi / 2)  # the file's headings were degrees


def test_real_scans_and_poses(kitti_seq00):
    seq = kitti.Sequence(kitti_seq00)
    assert len(seq) == 40
    assert np.allclose(seq.pose(0), np.eye(4), atol=1e-9)
    for i in range(3):
        assert seq.has_labels(i) and len(seq.labels(i)[0]) == len(seq.scan(i))
    assert 113_000 <= len(seq.scan(10)) <= 125_000


def _overlap(a: np.ndarray, b: np.ndarray, voxel: float = 0.2) -> float:
    """Share of b's voxels that a also occupies (a voxel hash, no scipy)."""
    va = {tuple(v) for v in np.floor(a / voxel).astype(np.int64)}
    vb = np.unique(np.floor(b / voxel).astype(np.int64), axis=0)
    return sum(tuple(v) in va for v in vb) / len(vb)


def test_real_poses_align_consecutive_scans(kitti_seq00):
    """With the poses, the static world of scan 9 lands on scan 10; without them it does not."""
    seq = kitti.Sequence(kitti_seq00)
    a, b = seq.scan(9)[:, :3], seq.scan(10)[:, :3]
    near = lambda p: p[np.linalg.norm(p, axis=1) < 30]  # noqa: E731
    T = np.linalg.inv(seq.pose(10)) @ seq.pose(9)
    aligned = a @ T[:3, :3].T + T[:3, 3]
    with_poses, without = _overlap(near(aligned), near(b)), _overlap(near(a), near(b))
    assert with_poses > 0.6
    assert with_poses > without + 0.15
