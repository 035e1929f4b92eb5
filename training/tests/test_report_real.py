"""train.py report --real: the real-scans section, regenerated alone between its markers, and the
scan summary it shares with scripts/demo_run.py."""
import re
import shutil

import numpy as np
import torch

from insmos_train.cli import main
from insmos_train.data.boxes import write_boxes
from insmos_train.data.kitti import Sequence, mos_class, read_label, write_label, write_prediction
from insmos_train.export import export_model
from insmos_train.network import InsMOS
from insmos_train.report_real import BEGIN, END, replace_section
from insmos_train.scan_summary import ScanRecord, format_summary, read_records, score_scans, summarize


def test_summary_splits_warmup_and_full_windows():
    shares = [0.10, 0.08, 0.06, 0.01, 0.02, 0.03]  # window 3: scans 0, 1 are the warm-up
    records = [ScanRecord(f"{i:06d}", 1000, int(s * 1000), {"Car": i, "Pedestrian": 2 * i, "Cyclist": 0}, i % 2,
                          ms=100.0 + i) for i, s in enumerate(shares)]
    s = summarize(records, window=3, expected=7, dropped={"overloaded": 1})
    assert s["share_warmup"]["n"] == 2 and abs(s["share_warmup"]["median"] - 0.09) < 1e-12
    assert s["share_full"]["n"] == 4 and abs(s["share_full"]["median"] - 0.025) < 1e-12
    assert s["boxes"]["Pedestrian"]["median"] == 5.0 and s["ms"]["max"] == 105.0
    text = format_summary(s)
    assert "7 expected, 6 answered, 1 dropped (overloaded 1)" in text
    assert "warm-up (first 2 answered scans" in text and "median 9.00 %" in text
    assert "full window (scans 2..5): median 2.50 %" in text
    assert "Car 2.5 / 4" in text and "latency a scan (ms): median 102" in text
    # a run that did not time every scan quotes the node's figures instead
    records[0].ms = None
    assert "latency a scan (ms)" not in format_summary(summarize(records, 3, latency={"core": "5.0 / 9.0"}))
    assert "latency a scan, core (ms, mean / max): 5.0 / 9.0" in format_summary(summarize(records, 3, latency={"core": "5.0 / 9.0"}))
    # a node that skipped scans 1 and 3 (kept in its window): the split is by position in the input
    skipped = summarize(records[:4], window=3, expected=6, dropped={"overloaded": 2}, positions=[0, 2, 4, 5])
    assert skipped["share_warmup"]["n"] == 1 and skipped["share_full"]["n"] == 3
    text = format_summary(skipped)
    assert "warm-up (1 answered of the input's first 2 scans" in text
    assert "full window (3 answered from the input's scan 2 on)" in text


def test_score_scans_skips_unsure_points_and_counts_false_moving(tmp_path):
    seq, run = tmp_path / "seq", tmp_path / "run"
    truth = np.array([251, 251, 9, 9, 9, 0, 0])  # moving, static, unsure
    for frame, called in (("000000", [1, 0, 1, 1, 0, 1, 0]), ("000001", [1, 1, 0, 0, 0, 1, 1])):
        write_label(seq / "silver_labels" / f"{frame}.label", truth)
        write_prediction(run / "predictions" / f"{frame}.label", np.array(called, bool))
    write_prediction(run / "predictions" / "000002.label", np.ones(7, bool))  # no labels: left out
    score = score_scans(run, seq, "silver_labels", ["000000", "000001", "000002"])
    assert score["scans"] == 2 and [s["false_moving"] for s in score["per_scan"]] == [2, 0]
    assert (score["tp"], score["fp"], score["fn"]) == (3, 2, 1) and score["false_moving_median"] == 1.0
    assert abs(score["moving_iou"] - 3 / 6) < 1e-12


def test_read_records_counts_boxes_by_class_and_reads_timing(tmp_path):
    write_prediction(tmp_path / "predictions" / "000003.label", np.array([1, 0, 0, 1], bool))
    write_boxes(tmp_path / "boxes" / "000003.txt", np.zeros((3, 7)), [0, 1, 1], moving=[True, False, False])
    (tmp_path / "timing.json").write_text('{"scans": [{"frame": "000003", "total": 12.5}]}')
    (r,) = read_records(tmp_path)
    assert (r.frame, r.points, r.moving, r.moving_boxes, r.ms) == ("000003", 4, 2, 1, 12.5)
    assert r.boxes == {"Car": 1, "Pedestrian": 2, "Cyclist": 0}


def test_replace_section_keeps_the_rest_of_the_page():
    page = f"# Results\nBEFORE\n{BEGIN}\nold\n{END}\nAFTER\n"
    assert replace_section(page, f"{BEGIN}\nnew\n{END}") == f"# Results\nBEFORE\n{BEGIN}\nnew\n{END}\nAFTER\n"
    assert replace_section("# R\n", f"{BEGIN}\nx\n{END}").endswith(f"{END}\n")  # appended
    try:
        replace_section(f"{END}\n{BEGIN}", "x")
        raise AssertionError("a broken section must be refused")
    except ValueError as error:
        assert "real-scans" in str(error)


def test_report_only_real_writes_its_section_alone(tmp_path, sim_vlp16, tiny_cfg):
    """A "real" sequence (a simulated one with its labels as silver labels, with unsure points, and
    ground truth on its first three scans only): the section is written between the markers,
    from real predictions, with the baseline scored the same way and a picture every 10 scans."""
    seq_dir = tmp_path / "real" / "sequences" / "05"
    shutil.copytree(sim_vlp16, seq_dir)
    for i in range(11, 16):  # 11 scans: pictures at 0 and 10, and a quicker test
        for sub, ext in (("velodyne", "bin"), ("labels", "label"), ("boxes", "txt")):
            (seq_dir / sub / f"{i:06d}.{ext}").unlink()
    (seq_dir / "labels").rename(seq_dir / "silver_labels")
    seq = Sequence(seq_dir)
    for i, frame in enumerate(seq.frames):
        semantic, instance = read_label(seq_dir / "silver_labels" / f"{frame}.label")
        if i < 3:
            write_label(seq_dir / "labels" / f"{frame}.label", semantic, instance)
        semantic[::7] = 0  # unsure
        write_label(seq_dir / "silver_labels" / f"{frame}.label", semantic, instance)
    torch.manual_seed(5)
    model, _ = export_model(InsMOS(tiny_cfg).eval(), tmp_path / "m.json")
    page = tmp_path / "docs" / "RESULTS.md"
    page.parent.mkdir()
    page.write_text(f"# Results\nBEFORE\n{BEGIN}\nstale\n{END}\nAFTER\n")
    assert main(["report", "--model", str(model), "--real", str(seq_dir), "--out", str(page),
                 "--work", str(tmp_path / "work"), "--figures", str(tmp_path / "docs" / "figures")]) == 0
    text = page.read_text()
    assert text.startswith("# Results\nBEFORE\n") and text.endswith(f"{END}\nAFTER\n") and "stale" not in text
    assert "### real_05 (11 scans" in text
    assert "11 expected, 11 answered, 0 dropped" in text and "warm-up (first 3 answered scans" in text
    rows = re.findall(r"^\| (model|free-space baseline) \| ([^|]+) \| (\d+) \| ([\d.–]+) \|.*\| ([\d–]+) \| ([\d–]+) \|$",
                      text, re.M)
    assert [(r[0], r[2]) for r in rows] == [("model", "3"), ("free-space baseline", "3"),
                                            ("model", "8"), ("free-space baseline", "8")]
    assert "scans 000000–000002" in rows[0][1] and "scans 000003–000010" in rows[2][1]
    # the baseline's median false moving points on the silver scans, counted here directly
    baseline = next((tmp_path / "work" / "baseline").iterdir())
    false_moving = []
    for frame in seq.frames[3:]:
        called = mos_class(read_label(baseline / "predictions" / f"{frame}.label")[0]) == 2
        silver = mos_class(read_label(seq_dir / "silver_labels" / f"{frame}.label")[0])
        false_moving.append(int((called & (silver == 1)).sum()))
    assert rows[3][4] == f"{np.median(false_moving):.0f}"
    pictures = sorted(p.name for p in (tmp_path / "docs" / "figures").glob("*.png"))
    assert pictures == ["real_real_05_000000.png", "real_real_05_000010.png"]
    assert all((tmp_path / "docs" / "figures" / p).stat().st_size > 1000 for p in pictures)
    assert "](figures/real_real_05_000010.png)" in text
