"""insmos_offline (the C++ core) against `train.py predict` (the PyTorch reference): the same model,
the same simulated sequence, refinement on and off.

What must agree, and why these tolerances:
* labels: the same on >= 99.9 % of all points. Both sides compute the network in float32, but not
  in the same order of additions, so a logit pair that is within float rounding of a tie, or a
  point within an ulp of a voxel boundary after the float alignment, may come out differently;
  anything systematic (a wrong window, scatter, argmax tie rule, refinement rule) costs far more
  than 0.1 %. (On this data they agree on every point.)
* stream: a tiny-stream model (causal, odometry frame), which the C++ core streams scan by scan
  (motion_stream.hpp) while Python runs the windowed causal pass: the same labels by construction
  on these regularly timed scans.
* boxes: the same number in every scan, the same class, moving state and order; centres and sizes
  within 1e-3 m, headings within 1e-3 rad, scores within 1e-4. The float32 error of a centre 60 m
  out is ~5e-6 m and the files have 6 decimals, so 1e-3 m leaves room for rounding only, while any
  mistake in decoding (a cell off, a swapped axis) moves a box by >= 0.1 m.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from e2e_core_harness import LIVELY_MIN_BOX_SCORE, TRAIN, run_checked

LABEL_AGREEMENT = 0.999
CENTRE_TOL, SIZE_TOL, YAW_TOL, SCORE_TOL = 1e-3, 1e-3, 1e-3, 1e-4


def read_boxes(path: Path) -> list[list[str]]:
    return [line.split() for line in path.read_text().splitlines() if line.strip()]


def compare(cpp: Path, py: Path, scans: list[str]) -> dict:
    total = same = 0
    worst = dict(centre=0.0, size=0.0, yaw=0.0, score=0.0)
    n_boxes = n_moving_boxes = 0
    for frame in scans:
        a = np.fromfile(cpp / "predictions" / f"{frame}.label", np.uint32)
        b = np.fromfile(py / "predictions" / f"{frame}.label", np.uint32)
        assert len(a) == len(b), f"{frame}: {len(a)} C++ labels, {len(b)} PyTorch labels"
        assert set(np.unique(a)) <= {9, 251}, f"{frame}: labels other than 9/251 {np.unique(a)}"
        total += len(a)
        same += int((a == b).sum())
        ba, bb = read_boxes(cpp / "boxes" / f"{frame}.txt"), read_boxes(py / "boxes" / f"{frame}.txt")
        assert len(ba) == len(bb), f"{frame}: {len(ba)} C++ boxes, {len(bb)} PyTorch boxes"
        for k, (x, y) in enumerate(zip(ba, bb)):
            assert x[0] == y[0], f"{frame} box {k}: class {x[0]} vs {y[0]}"
            assert x[2] == y[2], f"{frame} box {k}: moving {x[2]} vs {y[2]}"
            u, v = np.array(x[3:], float), np.array(y[3:], float)
            worst["centre"] = max(worst["centre"], float(np.abs(u[:3] - v[:3]).max()))
            worst["size"] = max(worst["size"], float(np.abs(u[3:6] - v[3:6]).max()))
            worst["yaw"] = max(worst["yaw"], abs(math.remainder(u[6] - v[6], 2 * math.pi)))
            worst["score"] = max(worst["score"], abs(float(x[1]) - float(y[1])))
            n_boxes += 1
            n_moving_boxes += x[2] == "1"
    return dict(agreement=same / total, points=total, boxes=n_boxes, moving_boxes=n_moving_boxes, **worst)


@pytest.mark.slow  # a PyTorch run over 10 scans: 1-3 min on 2 shared cores
@pytest.mark.parametrize("refine,model_key,answer_every",
                         [(True, "lively", 1), (False, "lively", 1), (True, "lively_threshold", 1),
                          (True, "lively_min_box_score", 1), (True, "lively_stream", 1), (True, "lively", 3),
                          (True, "lively_stream", 3)],
                         ids=["refine", "no-refine", "threshold-decision", "min-box-score", "stream",
                              "answer-every-3", "stream-answer-every-3"])
def test_offline_matches_train_py_predict(offline_bin, core_data, tmp_path, refine, model_key, answer_every):
    """answer-every: one scan in 3 answered, the others remembered (Segmenter::remember), as the
    node does when it cannot keep up; the C++ stream computes the remembered scans' slices."""
    seq, model = core_data["sequence"], core_data[model_key]
    flag = ([] if refine else ["--no-refine"]) + ["--answer-every", answer_every]
    run_checked([offline_bin, "--model", model, "--sequence", seq, "--out", tmp_path / "cpp", "--threads", "2",
                 "--quiet", *flag], timeout=900)
    run_checked(TRAIN + ["predict", "--model", model, "--sequence", seq, "--out", tmp_path / "py", "--threads", "2",
                         "--quiet", *flag], timeout=1800)
    scans = sorted(p.stem for p in (seq / "velodyne").glob("*.bin"))[::answer_every]
    assert sorted(p.stem for p in (tmp_path / "cpp" / "predictions").glob("*.label")) == scans
    r = compare(tmp_path / "cpp", tmp_path / "py", scans)
    print(f"\nrefine={refine}: labels agree on {r['agreement']:.6%} of {r['points']} points; {r['boxes']} boxes "
          f"({r['moving_boxes']} moving); worst centre {r['centre']:.2e} m, size {r['size']:.2e} m, "
          f"yaw {r['yaw']:.2e} rad, score {r['score']:.2e}")
    assert r["agreement"] >= LABEL_AGREEMENT
    assert r["boxes"] > 0, "the lively model found no box: the box comparison would be empty"
    if refine:
        assert r["moving_boxes"] > 0, "no moving box: the refinement was not exercised"
    else:
        assert r["moving_boxes"] == 0
    assert r["centre"] <= CENTRE_TOL and r["size"] <= SIZE_TOL
    assert r["yaw"] <= YAW_TOL and r["score"] <= SCORE_TOL


def test_refinement_changes_labels_on_this_data(offline_bin, core_data, tmp_path):
    """The refinement really changes some labels here (else the refine/no-refine pair above would
    test the same thing twice), and --network-out writes, from the refined pass, exactly the
    labels of a --no-refine run."""
    seq, model = core_data["sequence"], core_data["lively"]
    for name, flag in (("on", ["--network-out", tmp_path / "net"]), ("off", ["--no-refine"])):
        run_checked([offline_bin, "--model", model, "--sequence", seq, "--out", tmp_path / name, "--quiet", *flag],
                    timeout=900)
    refined = sorted((tmp_path / "on" / "predictions").glob("*.label"))
    labels = {name: [np.fromfile(tmp_path / name / "predictions" / p.name, np.uint32) for p in refined]
              for name in ("on", "off", "net")}
    assert sum(int((a != b).sum()) for a, b in zip(labels["on"], labels["off"])) > 0
    assert len(list((tmp_path / "net" / "predictions").iterdir())) == len(refined)
    assert all(np.array_equal(a, b) for a, b in zip(labels["net"], labels["off"]))


def test_min_box_score_holds_back_boxes_not_labels(offline_bin, core_data, tmp_path):
    """The model's detector.min_box_score (or --min-box-score, the same) writes only the boxes at
    or above their class's threshold, in order, and leaves every label as it was; so the
    min-box-score case above compares a filter that really drops boxes."""
    seq = core_data["sequence"]
    runs = {"all": (core_data["lively"], []), "model": (core_data["lively_min_box_score"], []),
            "flag": (core_data["lively"], [f"--min-box-score={c}={t}" for c, t in
                                            zip(("Car", "Pedestrian", "Cyclist"), LIVELY_MIN_BOX_SCORE)])}
    for name, (model, flags) in runs.items():
        args = [offline_bin, "--model", model, "--sequence", seq, "--out", tmp_path / name, "--quiet"]
        run_checked(args + [a for f in flags for a in f.split("=", 1)], timeout=900)
    kept = dropped = 0
    for p in sorted((tmp_path / "all" / "boxes").glob("*.txt")):
        every = read_boxes(p)
        expected = [b for b in every if float(b[1]) >= LIVELY_MIN_BOX_SCORE[("Car", "Pedestrian", "Cyclist").index(b[0])]]
        for name in ("model", "flag"):
            assert read_boxes(tmp_path / name / "boxes" / p.name) == expected, f"{name} {p.name}"
            assert np.array_equal(np.fromfile(tmp_path / name / "predictions" / f"{p.stem}.label", np.uint32),
                                  np.fromfile(tmp_path / "all" / "predictions" / f"{p.stem}.label", np.uint32))
        kept, dropped = kept + len(expected), dropped + len(every) - len(expected)
    assert kept > 0 and dropped > 0, f"{kept} boxes kept, {dropped} held back: LIVELY_MIN_BOX_SCORE splits nothing"


def test_threshold_decision_changes_labels_on_this_data(offline_bin, core_data, tmp_path):
    """The threshold rule (two-head mean > 0.3) labels points differently from argmax here, so the
    threshold-decision case above compares something argmax does not."""
    seq = core_data["sequence"]
    for key in ("lively", "lively_threshold"):
        run_checked([offline_bin, "--model", core_data[key], "--sequence", seq, "--out", tmp_path / key, "--quiet",
                     "--no-refine"], timeout=900)
    frames = sorted((tmp_path / "lively" / "predictions").glob("*.label"))
    differ = sum(int((np.fromfile(p, np.uint32) != np.fromfile(tmp_path / "lively_threshold" / "predictions" / p.name,
                                                               np.uint32)).sum()) for p in frames)
    assert differ > 0


def test_offline_errors_exit_2(offline_bin, core_data, tmp_path):
    import subprocess

    seq, model = core_data["sequence"], core_data["tiny"]
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{}")
    cases = {
        "missing model": ["--model", tmp_path / "none.json", "--sequence", seq, "--out", tmp_path / "o"],
        "bad model": ["--model", bad_json, "--sequence", seq, "--out", tmp_path / "o"],
        "bad sequence": ["--model", model, "--sequence", tmp_path / "nothing", "--out", tmp_path / "o"],
        "no --out": ["--model", model, "--sequence", seq],
        "unknown flag": ["--model", model, "--sequence", seq, "--out", tmp_path / "o", "--frobnicate"],
        "first out of range": ["--model", model, "--sequence", seq, "--out", tmp_path / "o", "--first", "99"],
    }
    for name, args in cases.items():
        proc = subprocess.run([str(offline_bin), *map(str, args)], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, f"{name}: exit {proc.returncode}\n{proc.stderr}"
        assert "insmos_offline:" in proc.stderr, f"{name}: {proc.stderr}"


def test_offline_timing_json(offline_bin, core_data, tmp_path):
    import json

    seq, model = core_data["sequence"], core_data["tiny"]
    run_checked([offline_bin, "--model", model, "--sequence", seq, "--out", tmp_path / "o", "--first", "2",
                 "--last", "5", "--quiet"], timeout=600)
    t = json.loads((tmp_path / "o" / "timing.json").read_text())
    assert [s["frame"] for s in t["scans"]] == ["000002", "000003", "000004", "000005"]
    assert [s["window_scans"] for s in t["scans"]] == [1, 2, 3, 4]  # tiny: N = 4, the run starts at scan 2
    for s in t["scans"]:
        for key in ("window", "motion_net", "detector", "fusion", "network", "refinement", "total"):
            assert s[key] >= 0
        assert s["points"] > 40000
    assert set(t["median_ms"]) >= {"window", "network", "refinement", "total"}
    assert sorted(p.name for p in (tmp_path / "o" / "predictions").iterdir()) == [f"00000{i}.label" for i in range(2, 6)]
