"""train.py report on a tiny dataset: every section is written from real predictions, and the
labels before refinement written in the same pass equal a --no-refine run."""
import re
from pathlib import Path

import numpy as np
import torch

from insmos_train.baseline import baseline_sequence
from insmos_train.data.kitti import Sequence, mos_class, read_label
from insmos_train.evaluate import evaluate
from insmos_train.metrics import MovingIoU
from insmos_train.export import export_model
from insmos_train.fit import fit
from insmos_train.network import InsMOS
from insmos_train.predict import predict_sequence
from insmos_train.data.boxes import CAR, PEDESTRIAN, write_boxes
from insmos_train.report import moving_box_speeds, write_report
from insmos_train.report_runs import predictions


def test_network_labels_of_the_refined_pass_equal_a_no_refine_run(tmp_path, sim_vlp16, tiny_cfg):
    torch.manual_seed(3)
    model, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "m.json")
    predict_sequence(model, sim_vlp16, tmp_path / "both", last=7, progress=False, network_dir=tmp_path / "net")
    predict_sequence(model, sim_vlp16, tmp_path / "raw", refine=False, last=7, progress=False)
    frames = sorted(p.name for p in (tmp_path / "raw" / "predictions").iterdir())
    assert len(frames) == 8
    for f in frames:
        assert np.array_equal(read_label(tmp_path / "net" / "predictions" / f)[0],
                              read_label(tmp_path / "raw" / "predictions" / f)[0]), f


def test_report_writes_every_section(tmp_path, sim_vlp16, tiny_cfg):
    data = tmp_path / "data"
    for split, name in [("test", "10"), ("generalization", "20"), ("test2", "30")]:
        (data / split / "sequences").mkdir(parents=True)
        (data / split / "sequences" / name).symlink_to(sim_vlp16)
    torch.manual_seed(4)
    model, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "m.json")
    cfg = dict(tiny_cfg, train=dict(tiny_cfg["train"], epochs=1))
    fit(cfg, [sim_vlp16], [sim_vlp16], tmp_path / "ablation" / "ablation_no_instances", progress=False, max_steps=1)
    md = write_report(model, data, tmp_path / "RESULTS.md", tmp_path / "work", tmp_path / "figures",
                      ablation_runs=tmp_path / "ablation", scans=4, ablation_scans=4, training_notes="NOTES\n",
                      training_run=tmp_path / "ablation" / "ablation_no_instances", warmup=2)
    text = md.read_text()
    for heading in ["## Moving IoU on the simulated test sequences", "## Box detection", "## Ablation",
                    "## Generalisation", "## Pictures", "NOTES", "## Training", "## What is called moving",
                    "## A second test split, untouched"]:
        assert heading in text, heading
    assert re.search(r"^\| \*\*all\*\* \| \| 4 \| \*\*\d\.\d{3}\*\* \| \*\*\d\.\d{3}\*\* \| \d\.\d{3} \|", text, re.M)  # test2 pooled
    # 4 scans counted after a warm-up of 2: the free-space baseline's IoU on them first; no C++ column here
    base = evaluate(baseline_sequence(sim_vlp16, tmp_path / "base", last=5, progress=False), sim_vlp16, 2)
    assert re.search(rf"^\| 10 \(.*\) \| 4 \| {base['moving_iou']:.3f} \| \d\.\d{{3}} \| \d\.\d{{3}} \| – \|", text, re.M)
    assert "4 scans from scan 2 on" in text
    # the first scans: scans 0 and 1 of the same predictions, against the full windows
    assert "## The first scans after a start" in text
    early = re.search(r"^\| 10 \(.*\) \| 2 \| (\d\.\d{3}) \| (\d\.\d{3}) \| ([\d.–]+) \|", text, re.M)
    iou, seq = MovingIoU(), Sequence(sim_vlp16)
    cached = predictions(model, sim_vlp16, tmp_path / "work", last=5)  # the report's own run, not recomputed
    for i in (0, 1):
        iou.add(mos_class(read_label(cached / "predictions" / f"{seq.frames[i]}.label")[0]) == 2, seq.mos_labels(i))
    assert early and early.group(1) == f"{iou.as_dict()['moving_iou']:.3f}"
    # the "what is called moving" table counts every point of the 4 counted scans, once
    seq = Sequence(sim_vlp16)
    counted = sum(len(seq.labels(i)[0]) for i in range(2, 6))
    rows = re.findall(r"^\| (?:parked|moving|standing|walking|everything)[^|]*\| (\d+) \| ([\d.–]+) \| ([\d.–]+) \|", text, re.M)
    assert len(rows) == 7 and sum(int(n) for n, _, _ in rows) == counted
    # the speed table counts every moving point of those scans once, the distance table every one too
    moving = sum(int((seq.mos_labels(i) == 2).sum()) for i in range(2, 6))
    speed_rows = re.findall(r"^\| (?:[\d.]+–[\d.]+ m/s|over \d+ m/s|no box or no speed) \| (\d+) \|", text, re.M)
    assert len(speed_rows) == 7 and sum(int(n) for n in speed_rows) == moving
    distance_rows = re.findall(r"^\| (?:[\d.]+–[\d.]+ m|over \d+ m) \| \d+ \| [^|]+ \| (\d+) \|", text, re.M)
    assert len(distance_rows) == 4 and sum(int(n) for n in distance_rows) == moving
    assert "| + detection and fusion, no instances | 1 |" in text  # trained: 1 step, evaluated
    assert "| MotionNet only | not trained |" in text
    assert re.search(r"^\| 0 \| 1 \| \d+\.\d{3} \|", text, re.M)  # the training run's epoch 0
    pictures = list((tmp_path / "figures").glob("*.png"))
    assert pictures and all(p.stat().st_size > 1000 for p in pictures)
    assert f"figures/{pictures[0].name}" in text


def test_moving_box_speeds_are_world_displacements_over_time(tmp_path, sim_vlp16):
    """A moving car 1.5 m further in the world after one scan moves at 1.5 m / dt, whatever the
    ego did; a moving pedestrian with no pedestrian in the previous scan has no speed."""
    import shutil

    seq_dir = tmp_path / "seq"
    shutil.copytree(sim_vlp16, seq_dir)
    seq = Sequence(seq_dir)

    def in_sensor(i, world_xyz):
        pose = seq.pose(i)
        return (np.asarray(world_xyz) - pose[:3, 3]) @ pose[:3, :3]

    car0, car1 = np.array([20.0, 3.0, 0.5]), np.array([21.2, 3.9, 0.5])  # 1.5 m apart
    size = [4.0, 1.8, 1.5, 0.0]
    write_boxes(seq_dir / "boxes" / f"{seq.frames[0]}.txt", [[*in_sensor(0, car0), *size]], [CAR], moving=[True])
    write_boxes(seq_dir / "boxes" / f"{seq.frames[1]}.txt",
                [[*in_sensor(1, car1), *size], [*in_sensor(1, car1 + [0, 6, 0]), 0.6, 0.6, 1.7, 0.0],
                 [*in_sensor(1, car0 + [0, -6, 0]), *size]], [CAR, PEDESTRIAN, CAR], moving=[True, True, False])
    boxes, speeds = moving_box_speeds(Sequence(seq_dir), 1)
    assert len(boxes) == 2  # the parked car is left out
    dt = seq.time(1) - seq.time(0)
    assert abs(speeds[0] - 1.5 / dt) < 1e-3 * speeds[0]
    assert np.isnan(speeds[1])


def test_the_prediction_cache_is_keyed_by_the_code_that_ran(tmp_path, monkeypatch):
    """A rebuilt insmos_offline or edited insmos_train sources never answer from an older run."""
    from insmos_train import report_runs as report

    binary = tmp_path / "insmos_offline"
    binary.write_bytes(b"one")
    before = report.code_stamp("cpp", binary)
    binary.write_bytes(b"rebuilt")
    assert report.code_stamp("cpp", binary) != before
    assert report.code_stamp("python", None) == report.python_code_stamp()
    sources = {p.name for p in report.inference_sources()}
    assert {"predict.py", "segmenter.py", "refinement.py", "decision.py", "sparse.py", "kitti.py"} <= sources
    assert not {"report.py", "recipes.py", "calibrate.py", "fit.py"} & sources  # editing these keeps the cache
    # predictions() is asked for a folder that exists only under the other code stamp: it must run.
    calls = []
    monkeypatch.setattr(report, "predict_sequence", lambda *a, **k: calls.append(a))
    model = tmp_path / "m.json"
    model.write_text("{}")
    monkeypatch.setattr(report, "python_code_stamp", lambda: "old")
    old = report.predictions(model, tmp_path, tmp_path / "work")
    old.mkdir(parents=True)
    (old / "timing.json").write_text("{}")
    assert report.predictions(model, tmp_path, tmp_path / "work") == old and len(calls) == 1  # cached
    monkeypatch.setattr(report, "python_code_stamp", lambda: "new")
    assert report.predictions(model, tmp_path, tmp_path / "work") != old and len(calls) == 2


def test_evaluate_counts_the_scans_from_first_to_before_end(tmp_path, sim_vlp16):
    """The warm-up table scores scans 0..warmup-1 with ``end``: perfect labels on scans 0-1 and
    none on the rest must give IoU 1 there and 0 after."""
    seq = Sequence(sim_vlp16)
    (tmp_path / "predictions").mkdir()
    for i in range(6):
        moving = (seq.mos_labels(i) == 2) if i < 2 else np.zeros(len(seq.scan(i)), bool)
        np.where(moving, 251, 9).astype(np.uint32).tofile(tmp_path / "predictions" / f"{seq.frames[i]}.label")
    early, late = evaluate(tmp_path, sim_vlp16, 0, 2), evaluate(tmp_path, sim_vlp16, 2)
    assert early["scans"] == 2 and early["moving_iou"] == 1.0 and early["tp"] > 0
    assert late["scans"] == 4 and late["tp"] == 0 and late["fn"] > 0
