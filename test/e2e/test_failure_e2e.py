"""End-to-end tests of the node's failure behaviour (issue 18, docs/ROS.md "Failure behaviour"):
hostile clouds are counted drops or answered sanely, bad parameters end one nodelet with a
clear error and never the manager it shares with others.
"""
from __future__ import annotations

import pytest

from e2e_harness import kitti_to_bag
from test_ros_e2e import check_answers, count, play, report, start_insmos

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def test_hostile_clouds_are_counted_or_answered_sanely(ros, ros_env, sim_data):
    """In a manager: a header claiming 2^40 points over 16 bytes is a malformed_cloud drop (it was
    a std::bad_alloc that killed the manager), stamp 0 an invalid_stamp drop (tf would have given
    the latest pose), intensities of 1e6 ... 3e38 are clamped and counted (they made NaN boxes),
    and '/velodyne' frames (tf1 style) are answered in 'velodyne' (every scan was a
    tf_lookup_failed drop)."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    launch = start_insmos(ros, sim_data, standalone=False)
    result = play(ros, bag, "player", "--huge-header", "2", "--zero-stamp", "5", "--huge-intensity", "7,8",
                  "--slash-frame")
    print(report(result))
    check_answers(result, frame="velodyne")  # also: every box finite with a positive size
    answered = [s["index"] for s in result["scans"] if s["answer"]]
    assert answered == [0, 1, 3, 4, 6, 7, 8, 9, 10, 11]
    assert count(result, "scans received") == 12
    assert count(result, "scans answered") == 10
    assert count(result, "dropped: malformed_cloud") == 1
    assert count(result, "dropped: invalid_stamp") == 1
    assert count(result, "dropped: tf_lookup_failed") == 0
    assert count(result, "scans dropped") == 2
    # Two scans, every third point of each.
    huge = sum(s["points"] for s in result["scans"] if s["huge_intensity"])
    assert huge // 3 <= count(result, "intensities clamped") <= huge // 3 + 2
    assert launch.poll() is None, "the manager died"


@pytest.mark.parametrize("period", ["1e10", "1e-7"])
def test_diagnostic_period_out_of_range_is_a_clear_error(ros, sim_data, period):
    """1e10 s made ros::WallDuration throw late in onInit (a segfault while unwinding); 1e-7 s
    spun a core publishing /diagnostics. Both are now refused up front, naming the range."""
    bad = ros.run("bad_period", ["rosrun", "insmos", "insmos_node", "__name:=insmos_bad", f"_model:={sim_data.model}",
                                 f"_diagnostic_period:={period}"], timeout=120)
    assert bad.returncode == 1, bad.stdout
    assert "~diagnostic_period: expected a value in [0.05, 3600]" in bad.stdout
    assert "Segmentation fault" not in bad.stdout and "terminate called" not in bad.stdout


def test_bad_nodelets_do_not_take_the_manager_down(ros, ros_env, sim_data):
    """Nodelets that cannot start (a period beyond ros::WallDuration, a missing model, a bad
    threshold) are loaded into the manager of a good one: each fails with a FATAL naming the
    cause and is unloaded; the manager lives on and the good nodelet answers every scan."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    launch = start_insmos(ros, sim_data, standalone=False)
    bad = {"insmos_bad_period": [f"_model:={sim_data.model}", "_diagnostic_period:=1e10"],
           "insmos_bad_model": ["_model:=/nonexistent/model.json"],
           "insmos_bad_threshold": [f"_model:={sim_data.model}", "_alpha0:=1.5"]}
    for name, params in bad.items():
        loader = ros.run(name, ["rosrun", "nodelet", "nodelet", "load", "insmos/InsMOSNodelet", "insmos_manager",
                                f"__name:={name}", *params], timeout=120)
        assert loader.returncode != 0, f"{name} loaded:\n{loader.stdout}"
        assert launch.poll() is None, f"loading {name} took the manager down:\n{ros.log_tail('launch_insmos')}"
    manager_log = ros.log("launch_insmos")
    assert "not started: bad parameter ~diagnostic_period: expected a value in [0.05, 3600]" in manager_log
    assert "not started: cannot load the model ~model = '/nonexistent/model.json'" in manager_log
    assert "not started: bad parameter ~alpha0: expected a value in [0, 1], got 1.5" in manager_log

    result = play(ros, bag)
    print(report(result))
    check_answers(result)
    assert count(result, "scans received") == count(result, "scans answered") == 12
    assert launch.poll() is None
