"""End-to-end test of ~deskew (issue 17 item 3, docs/ROS.md §1 "Per-point time"): clouds with a
Velodyne-style `time` field and the odometry's tf are de-skewed; scans without the field, with
one of another datatype, with no finite time, or before the first tf run as they came, and
every one of them is answered and counted by its reason.
"""
from __future__ import annotations

import json

import pytest

from e2e_harness import HERE, ROS_PYTHON, kitti_to_bag, run_checked
from test_ros_e2e import check_answers, count, play, report, start_insmos

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_deskew_counts_every_scan_by_what_it_could_do(ros, ros_env, sim_data):
    plain = kitti_to_bag(ros_env, sim_data, "plain")
    timed = ros.workdir / "timed.bag"
    summary = ros.workdir / "timed.json"
    # Scan 0: its first point time lies before the first tf. 7: `time` declared int16. 8, 9: no
    # field. 10: every time NaN. 11: every 100th time NaN. The rest: de-skewed.
    run_checked([ROS_PYTHON, str(HERE / "add_point_times.py"), str(plain), str(timed), "--summary", str(summary),
                 "--bad-datatype", "7", "--without-time", "8,9", "--nan-times", "10", "--some-nan", "11"],
                env=ros_env, timeout=300)
    written = json.loads(summary.read_text())["scans"]
    start_insmos(ros, sim_data, standalone=True, deskew=True)
    result = play(ros, timed)
    print(report(result), "; deskew latency (ms, mean/max):", result["diagnostics"].get("latency deskew (ms, mean/max)"))
    check_answers(result)
    assert len(result["scans"]) == 12
    assert all(s["answer"] for s in result["scans"]), "every scan is answered, de-skewed or not"
    assert count(result, "scans answered") == 12
    assert count(result, "scans dropped") == 0
    assert result["diagnostics"]["deskew"] == "True"
    assert count(result, "deskew skipped: tf_unavailable") == 1
    assert count(result, "deskew skipped: bad_time_field") == 1
    assert count(result, "deskew skipped: no_time_field") == 2
    assert count(result, "deskew skipped: no_valid_times") == 1
    assert count(result, "scans deskewed") == 7
    assert count(result, "deskew points without time") == written[11]["nan_times"] > 0
    # ~labeled_points carries the coordinates the core saw: moved where de-skewed, else as sent.
    moved = {s["index"]: s["xyz_moved_max"] for s in result["scans"]}
    print("largest move of a point by the de-skew per scan (m):", {k: round(v, 3) for k, v in moved.items()})
    for k, distance in moved.items():
        if k in (0, 7, 8, 9, 10):
            assert distance == 0.0, f"scan {k} ran un-deskewed, yet its points moved by {distance} m"
        else:
            assert distance > 1e-3, f"scan {k} was de-skewed, yet no point moved"
    assert "not de-skewed (tf_unavailable" in ros.log("launch_insmos")


def test_deskew_off_reads_no_time_field(ros, ros_env, sim_data):
    """Off (the default), a cloud without a time field is not counted as skipped."""
    start_insmos(ros, sim_data, standalone=True)
    result = play(ros, kitti_to_bag(ros_env, sim_data, "first4", "--last", "3"))
    check_answers(result)
    assert all(s["xyz_moved_max"] == 0.0 for s in result["scans"])
    assert count(result, "scans answered") == 4
    assert result["diagnostics"]["deskew"] == "False"
    assert count(result, "deskew skipped: no_time_field") == count(result, "scans deskewed") == 0
