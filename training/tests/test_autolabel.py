"""train.py autolabel: evidence from both sides, whole movers labelled, input errors that name the scan."""
import numpy as np
import pytest

from insmos_train.autolabel import (AutolabelConfig, Candidate, Track, autolabel_sequence, checked_sequence,
                                    collect_evidence, connected_components, voxel_cells)
from insmos_train.baseline import FreeSpaceConfig, baseline_sequence
from insmos_train.data.kitti import read_label, write_poses, write_scan, write_times
from insmos_train.evaluate import evaluate
from test_baseline import pose_at, scene

SCANS, EGO_SPEED, PANEL_SPEED = 8, 0.5, 5.0


def panel_sequence(root, scans=SCANS):
    """A 2 m panel (a car's side) driving at 5 m/s in front of a wall, seen by an ego driving at
    0.5 m/s: a sequence folder, and per scan the panel's mask."""
    seq = root / "sequences" / "00"
    masks = []
    for k in range(scans):
        ego_x = EGO_SPEED * k
        points, is_panel = scene(-4.0 + 0.1 * PANEL_SPEED * k, ego_x)
        points[:, 0] -= ego_x
        write_scan(seq / "velodyne" / f"{k:06d}.bin", points)
        masks.append(is_panel)
    write_poses(seq / "poses.txt", np.stack([pose_at(EGO_SPEED * k) for k in range(scans)]), np.eye(4))
    write_times(seq / "times.txt", 0.1 * np.arange(scans))
    return seq, masks


# The synthetic scene has no ground: nothing is ground below the panel's lowest points.
PANEL_CFG = AutolabelConfig(window=4, ground_height=-1.0, box_floor=0.0)


def test_evidence_comes_from_later_scans_at_the_start_and_from_earlier_ones_at_the_end(tmp_path):
    seq, masks = panel_sequence(tmp_path)
    evidence = collect_evidence(checked_sequence(seq), PANEL_CFG)
    first, last = evidence[0], evidence[-1]
    assert not first.through_past.any() and not last.through_future.any()  # no scans on that side
    assert (first.through_future[masks[0]] >= 2).mean() > 0.3  # the part the panel leaves
    assert (last.through_past[masks[-1]] >= 2).mean() > 0.3  # the part it drives into
    # the wall is never seen through
    assert not (first.through[~masks[0]] >= 2).any() and not (last.through[~masks[-1]] >= 2).any()


def test_the_whole_panel_is_labelled_moving_in_every_scan(tmp_path):
    seq, masks = panel_sequence(tmp_path)
    out = tmp_path / "auto"
    summary = autolabel_sequence(seq, out, PANEL_CFG, progress=False)
    assert summary["moving_tracks"] == 1
    for k, is_panel in enumerate(masks):
        semantic, instance = read_label(out / "labels" / f"{k:06d}.label")
        moving = semantic >= 251
        assert moving[is_panel].mean() > 0.9, k  # first and last scans included
        assert not moving[~is_panel].any(), k
        assert len(set(instance[moving])) == 1
        conf = np.fromfile(out / "confidence" / f"{k:06d}.bin", np.float32)
        assert conf.shape == semantic.shape and conf[moving].min() >= 0.5
        assert len((out / "boxes" / f"{k:06d}.txt").read_text().splitlines()) == 1
    # the output is a sequence folder: evaluate reads its labels against the truth-less input
    assert (out / "velodyne").is_dir() and (out / "poses.txt").exists()


def test_a_static_scene_has_no_movers(tmp_path):
    seq = tmp_path / "static"
    for k in range(SCANS):
        points, _ = scene(-4.0, EGO_SPEED * k)
        points[:, 0] -= EGO_SPEED * k
        write_scan(seq / "velodyne" / f"{k:06d}.bin", points)
    write_poses(seq / "poses.txt", np.stack([pose_at(EGO_SPEED * k) for k in range(SCANS)]), np.eye(4))
    summary = autolabel_sequence(seq, tmp_path / "auto", PANEL_CFG, progress=False)
    assert summary["moving_points"] == 0 and summary["boxes"] == 0


def test_connected_components_link_neighbouring_voxels_only():
    cfg = AutolabelConfig(voxel=0.5, voxel_z=0.5)
    xyz = np.array([[0.1, 0.1, 0.1], [0.6, 0.1, 0.1], [1.1, 0.6, 0.6], [3.0, 0.0, 0.0], [3.2, 0.1, 0.0]])
    labels = connected_components(voxel_cells(xyz, cfg))
    assert labels[0] == labels[1] == labels[2] and labels[3] == labels[4] and labels[0] != labels[3]


def test_a_track_that_is_mostly_clearly_static_is_not_moving():
    """A parked car that a sparse sensor's rings see through here and there travels (its partial
    views shift) and has evident points, but most of its points are a surface for other scans:
    above max_track_static_share on average it is not a mover."""
    cfg = AutolabelConfig()

    def track(static_share):
        cands = [Candidate(t, np.arange(50), np.array([0.5 * t, 0.0, 0.0]), share=0.4, static_share=static_share)
                 for t in range(6)]
        k = Track([cands[0]], [0.0])
        for t, c in enumerate(cands[1:], 1):
            k.add(c, 0.1 * t)
        return k

    assert track(0.0).moving(cfg)
    assert track(cfg.max_track_static_share).moving(cfg)
    assert not track(cfg.max_track_static_share + 0.05).moving(cfg)
    assert track(0.9).moving(cfg.with_values(max_track_static_share=1.0))  # the rule switched off


def test_it_finds_the_simulated_movers_better_than_the_past_only_baseline(tmp_path, sim_vlp16):
    cfg = AutolabelConfig(window=5)
    out = tmp_path / "auto"
    autolabel_sequence(sim_vlp16, out, cfg, progress=False)
    result = evaluate(out, sim_vlp16)
    baseline_sequence(sim_vlp16, tmp_path / "baseline", n_scans=10, cfg=FreeSpaceConfig(), progress=False)
    past_only = evaluate(tmp_path / "baseline", sim_vlp16)
    # measured 2026-12-17: 0.435 (precision 0.65, recall 0.57) against the baseline's 0.321 on
    # these 16 scans; the first and last scans have evidence from one side only
    assert result["moving_iou"] > 0.38, result
    assert result["moving_iou"] > past_only["moving_iou"] + 0.08, (result, past_only)


def test_low_confidence_points_are_ignored_by_the_training_loss(tmp_path, tiny_cfg):
    import copy

    from insmos_train.data.kitti import MOS_UNLABELED
    from insmos_train.dataset import WindowDataset

    seq, _ = panel_sequence(tmp_path)
    out = tmp_path / "auto"
    autolabel_sequence(seq, out, PANEL_CFG, progress=False)
    truth = np.fromfile(out / "confidence" / "000003.bin", np.float32)
    doubtful = np.arange(len(truth)) % 3 == 0  # a known pattern of uncertain points
    np.where(doubtful, 0.2, truth).astype(np.float32).tofile(out / "confidence" / "000003.bin")
    unlabeled = {}
    for threshold in (0.0, 0.5):
        cfg = copy.deepcopy(tiny_cfg)
        cfg["train"]["min_label_confidence"] = threshold
        data = WindowDataset(out, cfg, train=False, full_windows_only=False)
        _, mos, _ = data.load(0, 3)
        unlabeled[threshold] = mos == MOS_UNLABELED
    assert not unlabeled[0.0].any()  # every point of the panel scene is in range
    assert np.array_equal(unlabeled[0.5], doubtful | (truth < 0.5))
    (out / "confidence" / "000003.bin").write_bytes(b"\0" * 8)
    with pytest.raises(ValueError, match="2 confidences for the .* points of scan 000003"):
        data.load(0, 3)


# ---------------------------------------------------------------- bad input
def test_a_missing_pose_line_names_the_scan(tmp_path):
    seq, _ = panel_sequence(tmp_path)
    lines = (seq / "poses.txt").read_text().splitlines()
    (seq / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ValueError, match="scan 000007 has no pose"):
        checked_sequence(seq)


def test_a_short_pose_line_names_the_scan(tmp_path):
    seq, _ = panel_sequence(tmp_path)
    lines = (seq / "poses.txt").read_text().splitlines()
    lines[2] = " ".join(lines[2].split()[:11])
    (seq / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="scan 000002 has 11 numbers"):
        checked_sequence(seq)


def test_a_missing_scan_is_named(tmp_path):
    seq, _ = panel_sequence(tmp_path)
    (seq / "velodyne" / "000003.bin").unlink()
    with pytest.raises(ValueError, match="scan 000003 is missing"):
        checked_sequence(seq)


def test_scans_out_of_order_are_named(tmp_path):
    seq, _ = panel_sequence(tmp_path)
    times = 0.1 * np.arange(SCANS)
    times[5], times[4] = times[4], times[5]
    write_times(seq / "times.txt", times)
    with pytest.raises(ValueError, match="scan 000005 .* is not after scan 000004"):
        checked_sequence(seq)


def test_an_empty_scan_is_named_and_the_command_says_so(tmp_path, capsys):
    from insmos_train.cli import main

    seq, _ = panel_sequence(tmp_path)
    (seq / "velodyne" / "000002.bin").write_bytes(b"")
    with pytest.raises(ValueError, match="scan 000002 is empty"):
        autolabel_sequence(seq, tmp_path / "auto", PANEL_CFG, progress=False)
    assert main(["autolabel", str(seq), "--out", str(tmp_path / "auto"), "--quiet"]) == 2
    assert "scan 000002 is empty" in capsys.readouterr().err
