"""scripts/bag_to_kitti, the inverse of scripts/kitti_to_bag: a round trip gives back the same points
(float32, bit for bit), poses (1e-6) and times, and bad bags are refused naming the message."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from insmos_train.data.kitti import KITTI_TR, read_poses, read_scan, read_times, write_calib, write_poses, \
    write_scan, write_times

rosbag = pytest.importorskip("rosbag", reason="Debian's python3-rosbag is not installed")
pytest.importorskip("tf2_py", reason="Debian's python3-tf2 is not installed")

REPO = Path(__file__).resolve().parents[2]
# Debian's python3 first (it owns rosbag), as scripts/demo.sh runs the tools
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {"PATH": "/usr/sbin:/usr/bin:/sbin:/bin"}


def kitti_to_bag(seq, bag, *options):
    subprocess.run(["/usr/bin/python3", str(REPO / "scripts" / "kitti_to_bag"), str(seq), str(bag), *options],
                   env=ENV, check=True, capture_output=True, text=True, timeout=300)
    return bag


def bag_to_kitti(bag, out, *options):
    return subprocess.run([sys.executable, str(REPO / "scripts" / "bag_to_kitti"), str(bag), str(out), "--quiet",
                           *options], env=ENV, capture_output=True, text=True, timeout=300)


def rotation(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


@pytest.fixture(scope="module")
def tilted(tmp_path_factory):
    """Three scans of random points whose sensor rolls, pitches and yaws (KITTI's Tr as calibration):
    what a simulated sequence's yaw-only poses would not check."""
    seq = tmp_path_factory.mktemp("tilted") / "00"
    rng = np.random.default_rng(3)
    poses = []
    for i in range(3):
        pose = np.eye(4)
        pose[:3, :3] = rotation(0.02 * i, -0.03 * i, 0.4 * i)
        pose[:3, 3] = [1.5 * i, 0.3 * i, 0.05 * i]
        poses.append(pose)
        write_scan(seq / "velodyne" / f"{i:06d}.bin", rng.normal(0, 20, (500 + i, 4)).astype(np.float32))
    write_poses(seq / "poses.txt", np.array(poses))
    write_calib(seq / "calib.txt", KITTI_TR)
    write_times(seq / "times.txt", [0.0, 0.1036, 0.2071])
    return seq


def assert_same_sequence(a, b, frames):
    for i in range(frames):
        assert read_scan(a / "velodyne" / f"{i:06d}.bin").tobytes() == read_scan(b / "velodyne" / f"{i:06d}.bin").tobytes()
    assert np.abs(read_poses(a)[:frames] - read_poses(b)).max() < 1e-6
    assert np.abs(read_times(a / "times.txt")[:frames] - read_times(b / "times.txt")).max() < 1e-6


def test_round_trip_of_a_simulated_sequence(tmp_path, sim_vlp16):
    bag = kitti_to_bag(sim_vlp16, tmp_path / "sim.bag")
    result = bag_to_kitti(bag, tmp_path / "back", "--calib", str(sim_vlp16 / "calib.txt"))
    assert result.returncode == 0, result.stderr
    assert "wrote 16 scans" in result.stdout
    assert_same_sequence(sim_vlp16, tmp_path / "back", 16)


@pytest.mark.parametrize("calib", [True, False], ids=["kitti-calib", "identity-calib"])
def test_round_trip_of_rotated_poses(tmp_path, tilted, calib):
    bag = kitti_to_bag(tilted, tmp_path / "t.bag", "--frame", "lidar", "--odom-frame", "map")
    options = ["--odom-frame", "map"] + (["--calib", str(tilted / "calib.txt")] if calib else [])
    result = bag_to_kitti(bag, tmp_path / "back", *options)
    assert result.returncode == 0, result.stderr
    assert_same_sequence(tilted, tmp_path / "back", 3)
    if not calib:  # Tr = I: poses.txt holds the LiDAR poses themselves
        rows = np.loadtxt(tmp_path / "back" / "poses.txt").reshape(-1, 3, 4)
        assert np.abs(rows - read_poses(tilted)[:, :3, :4]).max() < 1e-6


def copy_bag(src, dst, keep):
    """A copy of a bag with only the messages keep(topic, msg) accepts."""
    with rosbag.Bag(str(src)) as inp, rosbag.Bag(str(dst), "w") as out:
        for topic, msg, t in inp.read_messages():
            if keep(topic, msg):
                out.write(topic, msg, t)
    return dst


def failure(bag, out, *options):
    result = bag_to_kitti(bag, out, *options)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    return result.stderr


def test_a_cloud_without_tf_at_its_stamp_is_named_or_skipped(tmp_path, tilted):
    bag = kitti_to_bag(tilted, tmp_path / "t.bag")
    last = read_times(tilted / "times.txt")[-1] + 1000.0  # kitti_to_bag's --start-time
    no_last_tf = copy_bag(bag, tmp_path / "no_tf.bag",
                          lambda topic, msg: topic != "/tf" or abs(msg.transforms[0].header.stamp.to_sec() - last) > 1e-3)
    assert "cloud 2 on /points (stamp 1000.207" in failure(no_last_tf, tmp_path / "out")
    assert "no tf odom -> velodyne at its stamp" in failure(no_last_tf, tmp_path / "out")
    result = bag_to_kitti(no_last_tf, tmp_path / "skipped", "--skip-missing-tf", "--calib", str(tilted / "calib.txt"))
    assert result.returncode == 0, result.stderr
    assert "wrote 2 scans" in result.stdout and "1 clouds without tf left out (cloud 2)" in result.stdout
    assert_same_sequence(tilted, tmp_path / "skipped", 2)
    no_tf = copy_bag(bag, tmp_path / "none.bag", lambda topic, msg: topic != "/tf")
    assert "no /tf or /tf_static messages" in failure(no_tf, tmp_path / "out")


def test_bad_bags_are_refused_naming_the_message(tmp_path, tilted):
    looped = kitti_to_bag(tilted, tmp_path / "loop.bag", "--loop", "1")
    error = failure(looped, tmp_path / "out")
    assert "cloud 3 on /points" in error and "stamps must increase, but cloud 2 has stamp 1000.207" in error
    assert "no field 'intensity'" in failure(kitti_to_bag(tilted, tmp_path / "xyz.bag", "--no-intensity"), tmp_path / "out")
    result = bag_to_kitti(tmp_path / "xyz.bag", tmp_path / "zeros", "--no-intensity")
    assert result.returncode == 0 and not read_scan(tmp_path / "zeros" / "velodyne" / "000001.bin")[:, 3].any()
    other = kitti_to_bag(tilted, tmp_path / "other.bag", "--topic", "/velodyne_points")
    assert "no messages on /points; the bag's PointCloud2 topics: /velodyne_points" in failure(other, tmp_path / "out")
    with rosbag.Bag(str(tmp_path / "empty.bag"), "w"):
        pass
    assert "the bag is empty" in failure(tmp_path / "empty.bag", tmp_path / "out")
    # an existing sequence is not overwritten by accident
    assert bag_to_kitti(other, tmp_path / "seq", "--topic", "/velodyne_points").returncode == 0
    assert "already holds 3 scans" in failure(other, tmp_path / "seq", "--topic", "/velodyne_points")
    assert bag_to_kitti(other, tmp_path / "seq", "--topic", "/velodyne_points", "--overwrite").returncode == 0


def test_round_trip_of_real_scans(tmp_path, kitti_seq00):
    """Three real KITTI scans: the same bytes; poses to 1e-6 although KITTI's rotations are not
    exactly orthonormal (tf carries unit quaternions: 5e-7 apart on the 40 scans)."""
    bag = kitti_to_bag(kitti_seq00, tmp_path / "real.bag", "--last", "2")
    result = bag_to_kitti(bag, tmp_path / "back", "--calib", str(kitti_seq00 / "calib.txt"))
    assert result.returncode == 0, result.stderr
    assert_same_sequence(kitti_seq00, tmp_path / "back", 3)
