"""The LiDAR sequence simulator: layout, determinism, point counts, poses, labels and boxes."""
from __future__ import annotations

import filecmp
from pathlib import Path

import numpy as np
import pytest

from insmos_train.data import kitti
from insmos_train.data.boxes import CAR, CLASS_NAMES, points_in_boxes
from insmos_train.sim.simulate import SCENARIOS, SENSORS, SWEEP_SLICES, read_point_times, simulate_sequence

MOVING_IDS = (252, 253, 254)
MOVABLE_STATIC_IDS = (10, 11, 30, 31)
THING_IDS = MOVABLE_STATIC_IDS + MOVING_IDS
KNOWN_IDS = {0, 1, 40, 44, 48, 49, 50, 51, 60, 70, 71, 72, 80, 81} | set(THING_IDS)
# Static world surfaces whose points must line up from scan to scan.
STRUCTURE_IDS = (50, 51, 80)


@pytest.fixture(scope="module")
def urban(tmp_path_factory) -> kitti.Sequence:
    """Ten scans of the default scenario with a small sensor (the ego drives at 8-11 m/s)."""
    out = tmp_path_factory.mktemp("urban")
    return kitti.Sequence(simulate_sequence(out, sequence="03", scans=10, seed=3, sensor="vlp16", progress=False))


def test_exports_names_for_the_cli():
    assert {"hdl64", "vlp32", "os128", "vlp16"} <= set(SENSORS)
    assert {"urban", "highway", "parking"} <= set(SCENARIOS)
    with pytest.raises(ValueError, match="sensor"):
        simulate_sequence("/nonexistent", scans=1, sensor="hdl32")
    with pytest.raises(ValueError, match="scenario"):
        simulate_sequence("/nonexistent", scans=1, scenario="moon")


def test_semantic_kitti_layout(urban):
    seq_dir = urban.dir
    assert seq_dir.name == "03" and seq_dir.parent.name == "sequences"
    names = [f"{i:06d}" for i in range(10)]
    for folder, ext in (("velodyne", "bin"), ("labels", "label"), ("boxes", "txt")):
        assert sorted(p.stem for p in (seq_dir / folder).glob(f"*.{ext}")) == names
    assert len(urban) == 10
    assert len(urban.poses) == 10
    np.testing.assert_allclose(kitti.read_times(seq_dir / "times.txt"), 0.1 * np.arange(10), atol=1e-9)
    np.testing.assert_allclose(kitti.read_calib(seq_dir / "calib.txt")["Tr"], kitti.KITTI_TR)


def test_points_and_labels_agree(urban):
    for i in range(len(urban)):
        points = urban.scan(i)
        semantic, instance = urban.labels(i)
        assert points.dtype == np.float32 and points.shape[1] == 4
        assert len(points) == len(semantic) == len(instance) > 10_000
        assert np.isfinite(points).all()
        assert (points[:, 3] >= 0).all() and (points[:, 3] <= 1).all()
        assert set(np.unique(semantic).tolist()) <= KNOWN_IDS
        ranges = np.linalg.norm(points[:, :3], axis=1)
        assert ranges.max() < 100.5  # vlp16 max range
        thing = np.isin(semantic, THING_IDS)
        assert (instance[thing] > 0).all() and (instance[~thing] == 0).all()
        # The road is 1.73 m below the sensor.
        road = semantic == 40
        assert abs(np.median(points[road, 2]) + 1.73) < 0.03


def test_instance_ids_are_unique_per_object(urban):
    family = {10: "car", 252: "car", 30: "person", 254: "person", 31: "cyclist", 253: "cyclist", 11: "bicycle"}
    seen = {}
    for i in range(len(urban)):
        semantic, instance = urban.labels(i)
        for inst in np.unique(instance[instance > 0]):
            kinds = {family[s] for s in np.unique(semantic[instance == inst]).tolist()}
            assert len(kinds) == 1, f"instance {inst} has points of {kinds}"
            assert seen.setdefault(int(inst), kinds.pop()) == family[int(semantic[instance == inst][0])]


def test_deterministic_by_seed(tmp_path):
    a = simulate_sequence(tmp_path / "a", scans=3, seed=7, sensor="vlp16", scenario="parking", progress=False)
    b = simulate_sequence(tmp_path / "b", scans=3, seed=7, sensor="vlp16", scenario="parking", progress=False)
    files = sorted(str(p.relative_to(a)) for p in a.rglob("*") if p.is_file())
    assert len(files) == 3 * 3 + 3
    match, mismatch, errors = filecmp.cmpfiles(a, b, files, shallow=False)
    assert not mismatch and not errors
    c = simulate_sequence(tmp_path / "c", scans=1, seed=8, sensor="vlp16", scenario="parking", progress=False)
    assert (a / "velodyne" / "000000.bin").read_bytes() != (c / "velodyne" / "000000.bin").read_bytes()


def test_hdl64_scan_has_kitti_like_point_count(tmp_path):
    seq = kitti.Sequence(simulate_sequence(tmp_path, scans=1, seed=1, sensor="hdl64", progress=False))
    points = seq.scan(0)
    assert 100_000 <= len(points) <= 135_000
    # 64 rings from +2 to -24.9 degrees.
    elevation = np.degrees(np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1)))
    assert elevation.max() < 2.3 and elevation.min() > -25.3


def _bev_cells(xy: np.ndarray, cell: float) -> set:
    return set(map(tuple, np.floor(xy / cell).astype(np.int64).tolist()))


def _overlap(reference_xy: np.ndarray, query_xy: np.ndarray, cell: float = 0.25) -> float:
    """Share of query points whose BEV cell, or a neighbour of it, holds a reference point."""
    occupied = _bev_cells(reference_xy, cell)
    keys = np.floor(query_xy / cell).astype(np.int64)
    hits = np.zeros(len(keys), bool)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            hits |= np.array([(kx + dx, ky + dy) in occupied for kx, ky in keys.tolist()])
    return float(hits.mean())


def test_poses_align_static_structure(urban):
    poses = urban.poses
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    i, j = 0, 2
    assert np.linalg.norm(poses[j][:3, 3] - poses[i][:3, 3]) > 1.0, "the ego should drive at the start"

    def structure(k):
        points = urban.scan(k)[:, :3].astype(np.float64)
        keep = np.isin(urban.labels(k)[0], STRUCTURE_IDS) & (np.linalg.norm(points, axis=1) < 40)
        return points[keep]

    ref, query = structure(i), structure(j)
    relative = np.linalg.inv(poses[i]) @ poses[j]
    aligned = query @ relative[:3, :3].T + relative[:3, 3]
    assert _overlap(ref[:, :2], aligned[:, :2]) > 0.9
    # A pose off by a metre across the street, or by three degrees, would not line up.
    assert _overlap(ref[:, :2], aligned[:, :2] + [0.0, 1.0]) < 0.5
    yaw = np.radians(3.0)
    turned = aligned[:, :2] @ np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    assert _overlap(ref[:, :2], turned) < 0.7
    # The road stays at the same height in the frame of scan 0.
    for k in (0, 5, 9):
        points = urban.scan(k)[:, :3].astype(np.float64)
        road = points[urban.labels(k)[0] == 40] @ poses[k][:3, :3].T + poses[k][:3, 3]
        assert abs(np.median(road[:, 2]) + 1.73) < 0.03


def _instance_boxes(seq, i):
    """{instance: (box index, moving by its labels, share of its points in boxes)} for scan i."""
    points = seq.scan(i)[:, :3]
    semantic, instance = seq.labels(i)
    boxes = seq.boxes(i)
    owner = points_in_boxes(points, boxes["boxes"])
    result = {}
    for inst in np.unique(instance[np.isin(semantic, (10, 30, 31) + MOVING_IDS) & (instance > 0)]):
        members = instance == inst
        inside = owner[members]
        best = np.bincount(inside[inside >= 0]).argmax() if (inside >= 0).any() else -1
        result[int(inst)] = (int(best), bool(np.isin(semantic[members], MOVING_IDS).any()),
                             float((inside >= 0).mean()))
    return boxes, result


def test_boxes_contain_their_objects(urban):
    inside, total = 0.0, 0
    for i in range(len(urban)):
        boxes, objects = _instance_boxes(urban, i)
        assert len(boxes["boxes"]) == len(objects), "one box per visible car, person and cyclist"
        assert set(b for b, _, _ in objects.values()) == set(range(len(boxes["boxes"])))
        for box_index, moving, share in objects.values():
            assert boxes["moving"][box_index] == moving
            assert boxes["scores"][box_index] == 1.0
            inside += share
            total += 1
        assert np.all(np.abs(boxes["boxes"][:, 6]) <= np.pi / 2 + 1e-6)
    assert total > 50 and inside / total >= 0.98


def test_moving_labels_only_on_objects_that_move(urban):
    poses = urban.poses
    checked_moving = checked_static = 0
    previous = None
    for i in range(len(urban)):
        boxes, objects = _instance_boxes(urban, i)
        centres = {inst: poses[i][:3, :3] @ boxes["boxes"][b, :3] + poses[i][:3, 3]
                   for inst, (b, _, _) in objects.items()}
        if previous is not None:
            for inst, (_, moving, _) in objects.items():
                if inst not in previous[0]:
                    continue
                was_moving = previous[1][inst][1]
                shift = np.linalg.norm(centres[inst] - previous[0][inst])
                if moving and was_moving:
                    assert shift > 0.003, f"instance {inst} carries moving labels but stands still"
                    checked_moving += 1
                elif not moving and not was_moving:
                    assert shift < 1e-3, f"instance {inst} moved {shift:.3f} m with static labels"
                    checked_static += 1
        previous = (centres, objects)
    assert checked_moving > 20 and checked_static > 20


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_scenarios_have_moving_and_movable_static_objects(tmp_path, scenario):
    seq = kitti.Sequence(simulate_sequence(tmp_path, scans=4, seed=2, sensor="vlp16", scenario=scenario,
                                           progress=False))
    moving_cars = []
    semantic = np.concatenate([seq.labels(i)[0] for i in range(len(seq))])
    assert np.isin(semantic, MOVING_IDS).any(), "something moves"
    assert np.isin(semantic, MOVABLE_STATIC_IDS).any(), "something movable stands still"
    for i in range(len(seq)):
        boxes = seq.boxes(i)
        moving_cars.append(int(((boxes["labels"] == CAR) & boxes["moving"]).sum()))
        assert set(CLASS_NAMES[k] for k in boxes["labels"]) <= set(CLASS_NAMES)
    if scenario == "highway":
        assert max(moving_cars) > 5, "a highly dynamic scene"


def _nearest(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    return np.array([np.linalg.norm(reference - q, axis=1).min() for q in query])


def test_sweep_casts_columns_over_the_revolution(tmp_path):
    """simulate --sweep: the ego drives ~23 m/s on the highway; poles and signs seen late in the sweep
    sit v * t closer in the sensor frame than in the scan without sweep, and moving each point with
    the ego's motion up to its time (the per-point times file) puts them back."""
    off = simulate_sequence(tmp_path / "off", scans=2, seed=5, sensor="vlp32", scenario="highway", progress=False)
    on = simulate_sequence(tmp_path / "on", scans=2, seed=5, sensor="vlp32", scenario="highway", progress=False,
                           sweep=True)
    plain = simulate_sequence(tmp_path / "plain", scans=2, seed=5, sensor="vlp32", scenario="highway",
                              progress=False)
    assert not (off / "times").exists()
    for name in ("velodyne/000000.bin", "labels/000000.label", "boxes/000000.txt"):
        assert (off / name).read_bytes() == (plain / name).read_bytes(), "sweep off changes nothing"
    seq_on, seq_off = kitti.Sequence(on), kitti.Sequence(off)
    np.testing.assert_allclose(seq_on.poses, seq_off.poses)  # the scan's pose is its stamp's
    points = seq_on.scan(0)[:, :3].astype(np.float64)
    times = read_point_times(on / "times" / "000000.bin", len(points))
    # Times follow the columns (counter-clockwise from behind), in 1/64 slices of the 0.1 s sweep.
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    expected = (np.floor((azimuth + np.pi) / (2 * np.pi) * SWEEP_SLICES) + 0.5) / SWEEP_SLICES * 0.1
    assert np.abs(times - expected).max() < 0.1 / SWEEP_SLICES + 1e-6
    assert times.min() >= 0.0 and times.max() < 0.1

    relative = np.linalg.inv(seq_on.poses[0]) @ seq_on.poses[1]
    speed = np.linalg.norm(relative[:2, 3]) / 0.1
    assert speed > 15.0
    compact = np.isin(seq_on.labels(0)[0], (80, 81)) & (np.linalg.norm(points, axis=1) < 50)
    reference = seq_off.scan(0)[np.isin(seq_off.labels(0)[0], (80, 81)), :3].astype(np.float64)
    late = compact & (times > 0.07)
    assert late.sum() > 30
    shift = _nearest(points[late], reference)
    assert np.median(shift) == pytest.approx(speed * np.median(times[late]), rel=0.15)
    # De-skew: the pose at a point's time is linear between the scans' poses (position and yaw).
    f = times[compact] / 0.1
    yaw = f * np.arctan2(relative[1, 0], relative[0, 0])
    p = points[compact]
    moved = np.column_stack([np.cos(yaw) * p[:, 0] - np.sin(yaw) * p[:, 1],
                             np.sin(yaw) * p[:, 0] + np.cos(yaw) * p[:, 1], p[:, 2]]) + f[:, None] * relative[:3, 3]
    assert np.median(_nearest(moved, reference)) < 0.1


def test_a_dataset_simulated_with_an_older_sensor_look_is_simulated_again(tmp_path, monkeypatch):
    """recipes.py keeps a complete sequence only if its sensor profile still looks the same."""
    import json

    from insmos_train import recipes
    from insmos_train.sim import simulate
    from insmos_train.sim.sensors import get_profile

    assert get_profile("hdl64").fingerprint() == get_profile("hdl64e").fingerprint()  # an alias
    assert get_profile("hdl64").fingerprint() != get_profile("hdl64-v1").fingerprint()
    calls = []
    monkeypatch.setattr(simulate, "simulate_sequence", lambda *a, **k: calls.append(k))
    entry = ("08", "urban", 3, 20, "hdl64")
    marker = tmp_path / "val" / "sequences" / "08" / "simulated.json"
    marker.parent.mkdir(parents=True)
    old = dict(sequence="08", scenario="urban", seed=3, scans=20, sensor="hdl64")  # before fingerprints
    marker.write_text(json.dumps(dict(params=old)))
    line = recipes._make((str(tmp_path), "val", entry))
    assert len(calls) == 1 and "older look of hdl64" in line
    assert json.loads(marker.read_text())["params"]["sensor_look"] == get_profile("hdl64").fingerprint()
    assert recipes._make((str(tmp_path), "val", entry)) == "val/08: kept"
    assert len(calls) == 1
    other = ("08", "urban", 4, 20, "hdl64")  # another seed: simulated, but not "again"
    assert "older look" not in recipes._make((str(tmp_path), "val", other)) and len(calls) == 2
