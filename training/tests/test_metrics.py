"""Moving IoU with the benchmark's semantics, the evaluate command, and BEV AP."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from insmos_train.data import kitti
from insmos_train.data.boxes import write_boxes
from insmos_train.evaluate import evaluate
from insmos_train.metrics import BevAP, MovingIoU

TRAIN_PY = Path(__file__).resolve().parents[1] / "train.py"


def test_hand_computed_confusion():
    truth = np.array([2, 2, 2, 1, 1, 1, 0, 0])  # moving x3, static x3, unlabeled x2
    pred = np.array([1, 1, 0, 1, 0, 0, 1, 0], bool)
    m = MovingIoU()
    m.add(pred, truth)
    # TP 2, FN 1, FP 1; unlabeled points are ignored whatever they are predicted
    assert (m.tp, m.fp, m.fn, m.tn) == (2, 1, 1, 2)
    assert m.iou == pytest.approx(2 / 4)
    assert m.precision == pytest.approx(2 / 3) and m.recall == pytest.approx(2 / 3)


def test_counts_accumulate_over_scans():
    m = MovingIoU()
    m.add(np.array([True]), np.array([2]))
    m.add(np.array([True, False]), np.array([1, 2]))
    assert m.iou == pytest.approx(1 / 3)


def test_bev_ap_perfect_and_missed():
    truth = dict(boxes=np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]]), labels=np.array([0, 0]))
    ap = BevAP()
    ap.add(dict(boxes=truth["boxes"][:1], labels=np.array([0]), scores=np.array([0.9])), truth)
    assert ap.ap("Car") == pytest.approx(0.5)
    assert np.isnan(ap.ap("Cyclist"))
    # a false box too: the answered boxes' precision and recall at the AP's IoU
    ap.add(dict(boxes=np.array([[30, 0, 0, 4, 2, 1.5, 0]]), labels=np.array([0]), scores=np.array([0.5])), truth)
    car = ap.as_dict()["Car"]
    assert (car["predicted"], car["tp"], car["truth"]) == (2, 1, 4)
    assert car["precision"] == pytest.approx(0.5) and car["recall"] == pytest.approx(0.25)
    assert np.isnan(ap.as_dict()["Cyclist"]["precision"])


def make_sequence(root: Path):
    seq = root / "sequences" / "00"
    rng = np.random.default_rng(0)
    for i in range(3):
        kitti.write_scan(seq / "velodyne" / f"{i:06d}.bin", rng.normal(size=(50, 4)).astype(np.float32))
        sem = np.where(rng.random(50) < 0.3, 252, 40)
        kitti.write_label(seq / "labels" / f"{i:06d}.label", sem, np.where(sem == 252, 1, 0))
        write_boxes(seq / "boxes" / f"{i:06d}.txt", [[1, 1, 0, 4, 2, 1.5, 0]], [0], [1.0], [True])
    return seq


def test_evaluate_ground_truth_against_itself_prints_iou_1(tmp_path):
    seq = make_sequence(tmp_path)
    out = subprocess.run([sys.executable, str(TRAIN_PY), "evaluate", "--predictions", str(seq), "--sequence", str(seq)],
                         capture_output=True, text=True, check=True).stdout
    assert "moving IoU: 1.0000" in out
    assert "BEV AP Car: 1.0000" in out


def test_evaluate_reports_missing_scans_clearly(tmp_path):
    seq = make_sequence(tmp_path)
    pred = tmp_path / "pred" / "predictions"
    kitti.write_prediction(pred / "000007.label", np.zeros(50, bool))
    run = subprocess.run([sys.executable, str(TRAIN_PY), "evaluate", "--predictions", str(pred.parent),
                          "--sequence", str(seq)], capture_output=True, text=True)
    assert run.returncode == 2 and "no scan 000007" in run.stderr


def test_evaluate_first_skips_the_warm_up_scans(tmp_path):
    """--first: the scans before it are not counted (their windows are still short)."""
    seq = make_sequence(tmp_path)
    sequence = kitti.Sequence(seq)
    n = len(sequence)
    pred = tmp_path / "pred" / "predictions"
    for i, frame in enumerate(sequence.frames):
        truth = sequence.mos_labels(i) == 2
        kitti.write_prediction(pred / f"{frame}.label", ~truth if i == 0 else truth)  # scan 0 all wrong
    everything = evaluate(pred.parent, seq)
    warm = evaluate(pred.parent, seq, first=1)
    assert everything["scans"] == n and warm["scans"] == n - 1
    assert everything["moving_iou"] < 1.0 and warm["moving_iou"] == 1.0
