"""The decision rule (docs/TRAINING.md, "Calibration") and `train.py calibrate`, which picks it."""
import json

import numpy as np
import pytest
import torch

from insmos_train.calibrate import (ALPHA_STATICS, BETA0S, HEAD_WEIGHTS, THRESHOLDS, TOP_DECISIONS, calibrate, collect,
                                    format_result)
from insmos_train.decision import Decision
from insmos_train.evaluate import evaluate
from insmos_train.export import export_model, load_exported
from insmos_train.network import InsMOS
from insmos_train.predict import predict_sequence
from insmos_train.segmenter import Segmenter, min_box_scores
from insmos_train.data.kitti import MOS_UNLABELED, Sequence


def logits(*rows):
    return torch.tensor(rows, dtype=torch.float32)


def test_argmax_is_the_papers_rule_and_the_default():
    d = Decision.from_cfg(None)
    assert d.rule == "argmax"
    lab = d.label(logits([0, 0, 0], [0, 1, 1], [0, 0, 1], [0, 0, 0.3]), None)
    assert lab.tolist() == [False, False, True, True]  # ties: first class; (.3,.3,.4)-like rows move
    assert d.probability(logits([0, 0, 0.3]), None).item() < 0.5


def test_threshold_and_two_head_mean():
    final, motion = logits([0, 0, 3], [0, 0, 3], [0, 0, 1]), logits([0, 0, 3], [0, 3, 0], [0, 0, 1])
    p_hi = torch.softmax(final[0], 0)[2].item()
    p_lo = torch.softmax(motion[1], 0)[2].item()
    d = Decision("threshold", 0.6, 0.5)
    p = d.probability(final, motion)
    assert p[0].item() == pytest.approx(p_hi, abs=1e-7)
    assert p[1].item() == pytest.approx((p_hi + p_lo) / 2, abs=1e-7)
    assert d.label(final, motion).tolist() == [True, False, False]  # 0.909, 0.477, 0.576
    assert Decision("threshold", 0.5, 0.0).label(final, motion).tolist() == [True, True, True]


@pytest.mark.parametrize("cfg,message", [
    (dict(rule="vote"), "rule must be one of"),
    (dict(rule="threshold", moving_threshold=1.0), "moving_threshold must be in"),
    (dict(rule="threshold", motion_head_weight=1.5), "motion_head_weight must be in"),
    (dict(rule="argmax", motion_head_weight=0.5), "needs rule 'threshold'"),
])
def test_bad_decisions_are_refused(cfg, message):
    with pytest.raises(ValueError, match=message):
        Decision.from_cfg(cfg)


def test_the_segmenter_uses_the_models_decision(sim_vlp16, tiny_cfg):
    torch.manual_seed(1)
    model = InsMOS(dict(tiny_cfg, decision=dict(rule="threshold", moving_threshold=0.0, motion_head_weight=0.5)))
    seq = Sequence(sim_vlp16)
    r = Segmenter(model.eval(), refine=False).process(seq.scan(0), seq.pose(0), seq.time(0))
    assert r.network_moving[r.valid].all()  # every probability > 0
    mean = 0.5 * r.head_probability[r.valid, 0] + 0.5 * r.head_probability[r.valid, 1]
    np.testing.assert_allclose(r.probability[r.valid], mean, atol=1e-7)


def test_calibrate_picks_the_best_candidate_and_predict_reproduces_its_scores(tmp_path, sim_vlp16, tiny_cfg):
    torch.manual_seed(4)
    model_json, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "m.json")
    result = calibrate(model_json, [sim_vlp16], warmup=2, scans=3, write=True, progress=False)
    assert result["scans_counted"] == 3
    assert len(result["decisions"]) == 1 + len(THRESHOLDS) * len(HEAD_WEIGHTS)
    assert result["best_network_iou"] == max(row["iou"] for row in result["decisions"])
    assert result["network_iou"] in [row["iou"] for row in result["decisions"]]
    assert result["refined_iou"] == max(row["iou"] for row in result["refinement"])
    top = sorted(result["decisions"], key=lambda row: -row["iou"])[:TOP_DECISIONS]
    assert {json.dumps(row["decision"], sort_keys=True) for row in result["refinement"]} == {
        json.dumps({k: row[k] for k in ("rule", "moving_threshold", "motion_head_weight")}, sort_keys=True) for row in top}
    assert {(row["beta0"], row["theta1"], row["alpha_static"]) for row in result["refinement"]} == {
        (b, t, a) for b in (1e-5, *BETA0S) for t in range(6) for a in ALPHA_STATICS}  # the model's own values and the grid
    assert len(result["refinement"]) == TOP_DECISIONS * 3 * 6 * len(ALPHA_STATICS)
    chosen = max(result["refinement"], key=lambda row: row["iou"])
    assert result["chosen"] == chosen["decision"] and result["chosen_alpha_static"] == chosen["alpha_static"]
    assert "chosen" in format_result(result)
    header = json.loads(model_json.read_text())
    assert header["config"]["decision"] == result["chosen"]
    assert header["config"]["refinement"]["beta0"] == result["chosen_beta0"]
    assert header["config"]["refinement"]["theta1"] == result["chosen_theta1"]
    assert header["config"]["refinement"]["alpha_static"] == result["chosen_alpha_static"]
    assert header["calibration"]["network_iou"] == result["network_iou"]
    load_exported(model_json)  # still a valid model; the weights are untouched
    # The written model, run by predict and scored by evaluate over the same scans, gives the same IoUs.
    predict_sequence(model_json, sim_vlp16, tmp_path / "p", last=4, progress=False, network_dir=tmp_path / "net")
    assert evaluate(tmp_path / "net", sim_vlp16, first=2)["moving_iou"] == pytest.approx(result["network_iou"], abs=1e-12)
    assert evaluate(tmp_path / "p", sim_vlp16, first=2)["moving_iou"] == pytest.approx(result["refined_iou"], abs=1e-12)


def copy_as_autolabelled(src, dst, low_confidence_share=0.3, seed=0):
    """``src``'s scans and labels as ``train.py autolabel`` lays them out (``autolabel.json``, a
    ``confidence/`` file a scan, a random share of the points below 0.5), and a labelled twin
    whose low-confidence points are unlabeled instead (no marker, no confidences)."""
    import shutil

    rng = np.random.default_rng(seed)
    auto, twin = dst / "auto" / "sequences" / "00", dst / "twin" / "sequences" / "00"
    for d in (auto, twin):
        shutil.copytree(src, d)
    (auto / "autolabel.json").write_text("{}\n")
    (auto / "confidence").mkdir()
    seq = Sequence(src)
    for i in range(len(seq)):
        n = len(seq.scan(i))
        confidence = np.where(rng.random(n) < low_confidence_share, 0.2, 0.9).astype(np.float32)
        confidence.tofile(auto / "confidence" / f"{seq.frames[i]}.bin")
        label_path = twin / "labels" / f"{seq.frames[i]}.label"
        raw = np.fromfile(label_path, np.uint32)
        np.where(confidence < 0.5, raw & ~np.uint32(0xFFFF), raw).astype(np.uint32).tofile(label_path)  # semantic 0
    return auto, twin


def test_calibrate_on_an_autolabelled_sequence_counts_its_confident_labels_and_keeps_the_boxes(
        tmp_path, sim_vlp16, tiny_cfg):
    """Calibration without labels: on an autolabelled sequence the points below
    --min-label-confidence count as unlabeled, and the boxes (moving tracks only) choose nothing."""
    torch.manual_seed(4)
    model_json, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "m.json")
    auto, twin = copy_as_autolabelled(sim_vlp16, tmp_path)
    before = min_box_scores(load_exported(model_json).cfg).tolist()
    model = load_exported(model_json)
    masked, = collect(model, [auto], warmup=2, scans=3, progress=False, min_confidence=0.5)
    unmasked, = collect(model, [auto], warmup=2, scans=3, progress=False)  # 0: confidences ignored
    twins, = collect(model, [twin], warmup=2, scans=3, progress=False)
    originals, = collect(model, [sim_vlp16], warmup=2, scans=3, progress=False)
    for m, u, t, o in zip(masked, unmasked, twins, originals):
        np.testing.assert_array_equal(m.truth, t.truth)
        np.testing.assert_array_equal(u.truth, o.truth)
        assert (m.truth == MOS_UNLABELED).sum() > (u.truth == MOS_UNLABELED).sum()
        assert m.truth_boxes is None and (t.truth_boxes is not None) == t.counted
    on_twin = calibrate(model_json, [twin], warmup=2, scans=3, progress=False)
    on_auto = calibrate(model_json, [auto], warmup=2, scans=3, progress=False, min_confidence=0.5, write=True)
    assert [row["iou"] for row in on_auto["decisions"]] == [row["iou"] for row in on_twin["decisions"]]
    assert on_auto["chosen"] == on_twin["chosen"] and on_auto["refined_iou"] == on_twin["refined_iou"]
    # boxes: the twin (complete boxes) has counted scans to choose on; the autolabelled one keeps the model's
    assert on_twin["boxes"]["scans_counted"] == 3
    assert on_auto["boxes"]["scans_counted"] == 0 and on_auto["boxes"]["min_box_score"] == before
    assert on_auto["autolabelled"] and not on_twin["autolabelled"]
    assert "autolabelled" in format_result(on_auto) and "min_box_score kept" in format_result(on_auto)
    header = json.loads(model_json.read_text())
    assert header["config"]["detector"]["min_box_score"] == before
    assert header["config"]["decision"] == on_auto["chosen"]
    assert header["calibration"]["min_label_confidence"] == 0.5
    with pytest.raises(ValueError, match="complete boxes"):
        calibrate(model_json, [auto], warmup=2, scans=3, progress=False, boxes_only=True, predictions=[tmp_path / "p"])
