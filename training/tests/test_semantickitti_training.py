"""Training on the real SemanticKITTI layout (docs/TRAINING.md, "Training on SemanticKITTI"): boxes
come from the instance labels, and `fit` runs on real scans. Uses ../shared/data; skips without it."""
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from insmos_train.data import boxes as box_io
from insmos_train.data.kitti import Sequence

TRAIN_PY = Path(__file__).resolve().parents[1] / "train.py"


def test_boxes_from_the_real_instance_labels(kitti_seq00):
    """Scan 0's ground truth: the one mover is the motorcyclist ahead (a moving Cyclist box); the
    parked cars along the street are static Car boxes."""
    boxes = Sequence(kitti_seq00).boxes(0)
    labels, moving = np.asarray(boxes["labels"]), np.asarray(boxes["moving"])
    cyclist = box_io.CLASS_NAMES.index("Cyclist")
    car = box_io.CLASS_NAMES.index("Car")
    assert moving.sum() == 1
    mover = np.asarray(boxes["boxes"])[moving][0]
    assert labels[moving][0] == cyclist
    assert 15.0 < np.hypot(mover[0], mover[1]) < 40.0  # ~25 m ahead along the road
    assert (labels[~moving] == car).sum() >= 8


def _semantickitti_copy(src: Path, dst: Path, scans: int) -> Path:
    """A SemanticKITTI sequence folder of the first `scans` real scans, labelled with the silver labels
    (the only labels this sample has for full windows)."""
    seq = dst / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (seq / "labels").mkdir()
    for i in range(scans):
        name = f"{i:06d}"
        os.symlink(src / "velodyne" / f"{name}.bin", seq / "velodyne" / f"{name}.bin")
        os.symlink(src / "silver_labels" / f"{name}.label", seq / "labels" / f"{name}.label")
    for text in ("poses.txt", "times.txt"):
        lines = (src / text).read_text().splitlines()[:scans]
        (seq / text).write_text("\n".join(lines) + "\n")
    os.symlink(src / "calib.txt", seq / "calib.txt")
    return dst


@pytest.mark.slow
def test_fit_runs_on_the_real_semantickitti_layout(tmp_path, kitti_seq00):
    if not (kitti_seq00 / "silver_labels").is_dir():
        pytest.skip("no silver_labels/ in the real sample")
    root = _semantickitti_copy(kitti_seq00, tmp_path / "kitti", scans=4)  # one full window of tiny (N = 4): scan 3
    out = tmp_path / "run"
    cmd = [sys.executable, str(TRAIN_PY), "fit", "--config", "tiny", "--train", str(root), "--val", str(root),
           "--out", str(out), "--quiet", "--max-steps", "1", "--threads", "2", "--device", "cpu",
           "--set", "train.epochs=1", "train.val_stride=1"]
    run = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="2"), timeout=900)
    assert run.returncode == 0, run.stdout + run.stderr
    assert (out / "best.pt").exists() and (out / "last.pt").exists()
    log = (out / "log.csv").read_text().splitlines()
    assert len(log) == 2, log  # header + epoch 0
    row = dict(zip(log[0].split(","), log[1].split(",")))
    assert int(row["steps"]) == 1
    assert np.isfinite(float(row["train_loss"])) and float(row["train_loss"]) > 0
    assert "val_moving_iou" in row
