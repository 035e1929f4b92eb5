"""Which boxes are answered (issue 16): a per-class ``detector.min_box_score``, applied after the
refinement (segmenter.publication_mask; the C++ core's box_filter.hpp), and how ``calibrate``
chooses it on validation data."""
import json

import numpy as np
import pytest
import torch

from insmos_train.calibrate import (BOX_SCORES, ScanRecord, box_table, calibrate, choose_box_scores, counted_box_pairs,
                                    format_result)
from insmos_train.data.boxes import make_boxes, points_in_boxes
from insmos_train.data.kitti import Sequence
from insmos_train.export import export_model, load_exported
from insmos_train.network import InsMOS
from insmos_train.predict import predict_sequence
from insmos_train.segmenter import Segmenter, min_box_scores, publication_mask


def test_a_box_at_its_class_minimum_is_answered_below_it_is_not():
    thresholds = np.array([0.3, 0.5, 0.7])
    labels = [0, 0, 0, 1, 2, 2, 1]
    scores = [0.3, np.nextafter(0.3, 0), 0.9, 0.6, 0.6, 0.7, 0.49]
    assert publication_mask(labels, scores, thresholds).tolist() == [True, False, True, True, False, True, False]
    # a float32 score is compared in float64: float32(0.3) = 0.30000001 passes 0.3, and
    # 0.29999998 (the float32 just below) does not, whatever numpy's scalar promotion
    f32 = np.array([0.3, np.nextafter(np.float32(0.3), np.float32(0))], np.float32)
    assert publication_mask([0, 0], f32, thresholds).tolist() == [True, False]
    assert publication_mask([2], [0.0], np.zeros(3)).tolist() == [True]  # 0: every box


def test_min_box_scores_come_from_the_model_and_are_checked(tiny_cfg):
    assert min_box_scores(tiny_cfg).tolist() == [0.0, 0.0, 0.0]  # a model without the field: every box
    cfg = dict(tiny_cfg, detector=dict(tiny_cfg["detector"], min_box_score=[0.2, 0.3, 0.4]))
    assert min_box_scores(cfg).tolist() == [0.2, 0.3, 0.4]
    assert min_box_scores(cfg, {"Pedestrian": 0.5}).tolist() == [0.2, 0.5, 0.4]
    with pytest.raises(ValueError, match="unknown class 'Truck'"):
        min_box_scores(cfg, {"Truck": 0.5})
    with pytest.raises(ValueError, match=r"min_box_score_cyclist: expected a value in \[0, 1\], got 1.5"):
        min_box_scores(cfg, {"Cyclist": 1.5})
    with pytest.raises(ValueError, match="expected 3 numbers"):
        min_box_scores(dict(tiny_cfg, detector=dict(tiny_cfg["detector"], min_box_score=[0.2])))


def with_boxes(segmenter: Segmenter, seq: Sequence) -> Segmenter:
    """The segmenter with its detector's boxes replaced by fixed ones around points of each scan:
    three of each class, scores 0.2 to 0.8 (an untrained tiny model finds no box on vlp16 scans)."""
    forward = segmenter.model.forward

    def forward_with_boxes(batch):
        out = forward(batch)
        xyz = batch["points"][:, :3].double().numpy()  # the current scan's points
        centres = xyz[np.linspace(0, len(xyz) - 1, 9).astype(int)]
        boxes = np.array([[*c, 3.0, 2.5, 2.0, 0.3] for c in centres])
        out["detections"] = [dict(boxes=boxes, labels=np.arange(9) % 3, scores=np.round(np.linspace(0.2, 0.8, 9), 3))]
        return out

    segmenter.model.forward = forward_with_boxes
    return segmenter


def test_the_segmenter_filters_the_answered_boxes_not_the_labels(sim_vlp16, tiny_cfg):
    torch.manual_seed(0)
    model = InsMOS(tiny_cfg).eval()
    seq = Sequence(sim_vlp16)
    every = with_boxes(Segmenter(model, min_box_score={c: 0.0 for c in tiny_cfg["detector"]["classes"]}), seq)
    thresholds = np.array([0.35, 0.5, 0.8])  # scores: Car 0.2 0.425 0.65, Pedestrian 0.275 0.5 0.725, Cyclist 0.35 0.575 0.8
    filtered = with_boxes(Segmenter(model, min_box_score=dict(zip(tiny_cfg["detector"]["classes"], thresholds))), seq)
    for i in range(3):
        b = every.process(seq.scan(i), seq.pose(i), seq.time(i))
        r = filtered.process(seq.scan(i), seq.pose(i), seq.time(i))
        assert len(b.boxes["scores"]) == 9 and b.boxes_below_min_score == 0
        np.testing.assert_array_equal(r.moving, b.moving)  # the refinement saw every box
        np.testing.assert_array_equal(r.network_moving, b.network_moving)
        # per class: at the threshold answered (Pedestrian 0.5, Cyclist 0.8), below not
        assert r.boxes["scores"].tolist() == [0.425, 0.5, 0.65, 0.725, 0.8]
        assert r.boxes["labels"].tolist() == [0, 1, 0, 1, 2]
        keep = b.boxes["scores"] >= thresholds[b.boxes["labels"]]
        np.testing.assert_array_equal(r.boxes["moving"], b.boxes["moving"][keep])
        np.testing.assert_array_equal(r.boxes["boxes"], b.boxes["boxes"][keep])
        assert r.boxes_below_min_score == 4
        # instances refer to the answered boxes only
        xyz = seq.scan(i)[r.valid, :3]
        z_lift = filtered.refiner.cfg["z_lift"]
        np.testing.assert_array_equal(r.instance[r.valid], points_in_boxes(xyz, r.boxes["boxes"], z_lift) + 1)
        assert (r.instance > 0).any() and (b.instance > 0).sum() > (r.instance > 0).sum()


def record(pred: dict, truth: dict, counted=True) -> ScanRecord:
    return ScanRecord(xyz=np.zeros((0, 3)), heads=torch.zeros(0, 2), argmax=np.zeros(0, bool), truth=np.zeros(0, np.int64),
                      missed_moving=0, boxes=pred, pose=np.eye(4), counted=counted, full_window=True,
                      truth_boxes=truth if counted else None)


def car(x, y=0.0):
    return [x, y, 0.0, 4.0, 1.8, 1.5, 0.0]


def test_calibrate_chooses_the_threshold_of_best_f1_per_class():
    # Cars: two true ones, found at scores 0.8 and 0.6; false boxes at 0.7, 0.3, 0.2. F1 by
    # threshold: <= 0.2: 4/7; 0.25-0.3: 4/6; 0.35-0.6: 4/5 (best); 0.65-0.7: 2/4; 0.75-0.8: 2/3.
    # Of the equal best, the highest: 0.6, where the 0.6 box is at the threshold and kept.
    # Cyclists: one true, never found: F1 0 everywhere, so the highest (show the fewest false ones).
    # Pedestrians: no true box: nothing to choose on, the current value stays (as for a class
    # the model never predicts, below).
    pred = make_boxes([car(0), car(20), car(40), car(60), car(80), car(0, 30)], [0, 0, 0, 0, 0, 2],
                      [0.8, 0.6, 0.7, 0.3, 0.2, 0.5])
    truth = make_boxes([car(0), car(20), car(0, 60)], [0, 0, 2])
    records = [[record(pred, truth), record(pred, None, counted=False)]]  # an uncounted scan does not count
    assert len(counted_box_pairs(records)) == 1
    chosen = choose_box_scores(counted_box_pairs(records), ["Car", "Pedestrian", "Cyclist"], [0.0, 0.45, 0.0])
    assert chosen["min_box_score"] == [0.6, 0.45, BOX_SCORES[-1]]
    cars = {row["threshold"]: row for row in chosen["box_tables"]["Car"]}
    assert cars[0.6]["f1"] == pytest.approx(0.8) and cars[0.6]["published"] == 3 and cars[0.6]["tp"] == 2
    assert cars[0.1]["f1"] == pytest.approx(4 / 7) and cars[0.7]["f1"] == pytest.approx(0.5)
    assert cars[0.6]["precision"] == pytest.approx(2 / 3) and cars[0.6]["recall"] == 1.0
    never = choose_box_scores([(make_boxes(pred["boxes"][:1], [0], [0.8]), truth)], ["Car", "Pedestrian", "Cyclist"],
                              [0.0, 0.45, 0.2])
    assert never["min_box_score"] == [0.8, 0.45, 0.2]  # no cyclist box predicted: its value stays
    # the table's counts by hand
    rows = box_table([(0.5, True), (0.4, False)], 2, thresholds=(0.4, 0.45, 0.55))
    assert [(r["published"], r["tp"]) for r in rows] == [(2, 1), (1, 1), (0, 0)]
    assert rows[2]["precision"] == 0.0 and rows[1]["f1"] == pytest.approx(2 / 3)


def test_calibrate_boxes_only_writes_only_min_box_score(tmp_path, sim_vlp16, tiny_cfg):
    torch.manual_seed(0)
    model = InsMOS(tiny_cfg).eval()
    with torch.no_grad():  # as test/e2e_core's lively model: boxes from random weights
        model.detector.head.heatmap.weight.mul_(5000.0)
        model.detector.head.heatmap.bias.fill_(np.log(0.08 / 0.92))
    model_json, _ = export_model(model, tmp_path / "m.json")
    before = json.loads(model_json.read_text())
    result = calibrate(model_json, [sim_vlp16], warmup=2, scans=4, write=True, progress=False, boxes_only=True)
    boxes = result["boxes"]
    assert boxes["scans_counted"] == 4
    assert all(t in BOX_SCORES or t == 0.0 for t in boxes["min_box_score"])
    header = json.loads(model_json.read_text())
    assert header["config"]["detector"]["min_box_score"] == boxes["min_box_score"]
    assert header["config"].get("decision") == before["config"].get("decision")  # untouched
    assert header["config"]["refinement"] == before["config"]["refinement"]
    assert header.get("calibration", {}).keys() == {"boxes"}  # no decision/refinement record made up
    assert set(header["calibration"]["boxes"]["chosen"]) == {"Car", "Pedestrian", "Cyclist"}
    assert "chosen min_box_score" in format_result(result)
    model = load_exported(model_json)
    assert min_box_scores(model.cfg).tolist() == boxes["min_box_score"]
    # From the box files of a predict run with every box: the same choice, no network pass.
    predict_sequence(model_json, sim_vlp16, tmp_path / "p", last=5, progress=False,
                     min_box_score={"Car": 0, "Pedestrian": 0, "Cyclist": 0})
    again = calibrate(model_json, [sim_vlp16], warmup=2, scans=4, progress=False, boxes_only=True,
                      predictions=[tmp_path / "p"])
    assert again["boxes"]["min_box_score"] == boxes["min_box_score"]
    assert again["boxes"]["box_tables"] == boxes["box_tables"]
    with pytest.raises(ValueError, match="add --boxes-only"):
        calibrate(model_json, [sim_vlp16], predictions=[tmp_path / "p"], progress=False)
