"""End-to-end tests of the insmos nodelet with a real roscore (docs/ROS.md).

Each test starts its own master (conftest.ros), the nodelet (in a manager through
launch/insmos.launch, or standalone as insmos_node), plays a bag made from a simulated sequence
with scripts/kitti_to_bag (bag_player.py, in lock step) and checks what came back. The model is
an untrained tiny one: its labels are arbitrary but deterministic, which is all the comparisons
need.
"""
from __future__ import annotations

import array
import base64
import hashlib
import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from e2e_harness import HERE, INSTALL, REPO, ROS_PYTHON, kitti_to_bag

pytestmark = [pytest.mark.ros, pytest.mark.slow]

MD5_BOUNDING_BOX_ARRAY = "c8f4a8bb1acd18ce778d183912bb472d"
OFFLINE = INSTALL / "insmos" / "lib" / "insmos" / "insmos_offline"


# ---------------------------------------------------------------- helpers
def write_params(path: Path, **params) -> Path:
    path.write_text("".join(f"{k}: {json.dumps(v)}\n" for k, v in params.items()))
    return path


TEST_PARAMS = dict(tf_timeout=0.3, diagnostic_period=0.2, queue_size=20, num_threads=2)


def start_insmos(ros, sim_data, *, standalone: bool, name="insmos", **params):
    """insmos.launch (manager + nodelet, or insmos_node); returns once its outputs are advertised."""
    ros.set_param("/use_sim_time", True)
    yaml = write_params(ros.workdir / f"{name}.yaml", **dict(TEST_PARAMS, **params))
    launch = ros.start(f"launch_{name}", [
        "roslaunch", "--wait", "insmos", "insmos.launch", f"name:={name}", "points:=/points",
        f"model:={sim_data.model}", f"params:={yaml}", f"standalone:={'true' if standalone else 'false'}"])
    ros.wait_for_topic(f"/{name}/labeled_points", launch, f"launch_{name}", timeout=120)
    return launch


def play(ros, bag: Path, name="player", *options: str) -> dict:
    out = ros.workdir / f"{name}.json"
    result = ros.run(name, [ROS_PYTHON, str(HERE / "bag_player.py"), "--bag", str(bag), "--out", str(out),
                            *options], timeout=900)
    assert result.returncode == 0, f"{name} failed:\n{ros.log_tail(name)}"
    return json.loads(out.read_text())


def labels_of(scan: dict) -> list[int]:
    return list(base64.b64decode(scan["answer"]["labeled_points"]["labels"]))


def count(result: dict, key: str) -> int:
    return int(result["diagnostics"][key])


def report(result: dict) -> str:
    d = result["diagnostics"]
    waits = sorted(s["wait_s"] for s in result["scans"] if not s["expect_drop"])
    median = waits[len(waits) // 2] if waits else float("nan")
    return (f"{len(result['scans'])} scans in {result['elapsed_s']:.1f} s, median answer {median * 1000:.0f} ms; "
            f"node: core {d.get('latency core total since start (ms, mean/max)')} ms, "
            f"end to end {d.get('latency end to end since start (ms, mean/max)')} ms (mean / max)")


def check_answers(result: dict, frame="velodyne") -> None:
    """Every answered scan: the clouds split the input, boxes are well formed, markers clear first."""
    assert not result["unexpected_answers"], "outputs for scans that were dropped"
    for scan in result["scans"]:
        if scan["expect_drop"]:
            assert scan["answer"] is None, f"dropped scan {scan['index']} was answered"
            continue
        answer = scan["answer"]
        labeled = answer["labeled_points"]
        assert labeled["frame"] == frame
        assert labeled["points"] == scan["points"], "labeled_points must hold every input point"
        assert labeled["fields"] == ["x", "y", "z", "intensity", "moving_prob", "instance", "label"]
        labels = labels_of(scan)
        assert set(labels) <= {0, 1}
        assert answer["moving_points"]["points"] == sum(labels)
        assert answer["moving_points"]["points"] + answer["static_points"]["points"] == scan["points"]
        for topic in ("boxes", "moving_boxes", "static_boxes"):
            assert answer[topic]["frame"] == frame
            for box in answer[topic]["boxes"]:
                assert box["frame"] == frame and box["stamp"] == scan["stamp"]
                assert all(math.isfinite(v) for v in box["size"] + box["pose"] + [box["value"]]), box
                assert all(size > 0 for size in box["size"]), box
                assert box["label"] in (0, 1, 2)
        assert len(answer["boxes"]["boxes"]) == len(answer["moving_boxes"]["boxes"]) + len(answer["static_boxes"]["boxes"])
        markers = answer["markers"]
        assert markers["first_action"] == 3, "the marker array must start with DELETEALL"
        n_boxes = len(answer["boxes"]["boxes"])
        assert markers["count"] == 1 + 2 * n_boxes + markers["namespaces"].get("legend", 0)
        assert markers["namespaces"].get("boxes", 0) == markers["namespaces"].get("labels", 0) == n_boxes
        assert markers["namespaces"]["legend"] == 7, "the legend's lines (box_outputs.hpp, kLegendLines)"
        assert markers["frames"] == [frame]
    for topic in ("boxes", "moving_boxes", "static_boxes"):
        assert result["box_md5"][topic] == MD5_BOUNDING_BOX_ARRAY
        assert result["box_types"][topic] in ("insmos/BoundingBoxArray", "jsk_recognition_msgs/BoundingBoxArray")


def offline_labels(ros, sim_data) -> list[list[int]]:
    out = ros.workdir / "offline"
    result = ros.run("insmos_offline", [str(OFFLINE), "--model", str(sim_data.model), "--sequence",
                                        str(sim_data.sequence), "--out", str(out)], timeout=900)
    assert result.returncode == 0, ros.log_tail("insmos_offline")
    frames = sorted(p.stem for p in (sim_data.sequence / "velodyne").glob("*.bin"))
    labels = []
    for frame in frames:
        raw = array.array("I")
        raw.frombytes((out / "predictions" / f"{frame}.label").read_bytes())
        labels.append([1 if (v & 0xFFFF) == 251 else 0 for v in raw])
    return labels


# ---------------------------------------------------------------- tests
def test_manager_answers_every_scan(ros, ros_env, sim_data):
    """In a shared manager (a second instance beside it): every scan answered, well-formed
    clouds and boxes with jsk's md5sum, the model's thresholds, dynamic_reconfigure in effect."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    launch = start_insmos(ros, sim_data, standalone=False)
    # A second nodelet in the same manager, on another topic.
    second = ros.start("second_nodelet", ["rosrun", "nodelet", "nodelet", "load", "insmos/InsMOSNodelet",
                                          "insmos_manager", "__name:=insmos_b", "points:=/other_points",
                                          f"_model:={sim_data.model}"])
    ros.wait_for_topic("/insmos_b/labeled_points", second, "second_nodelet", timeout=120)
    assert launch.poll() is None

    result = play(ros, bag)
    print(report(result))
    scans = result["scans"]
    assert len(scans) == 12
    assert all(s["answer"] for s in scans), "one labelled cloud per input scan"
    check_answers(result)
    assert count(result, "scans received") == 12
    assert count(result, "scans answered") == 12
    assert count(result, "scans dropped") == 0
    # The thresholds in effect are the model's (tiny.json: 0.6 0.3 1e-05 5 5 3).
    assert result["diagnostics"]["refinement alpha0 alpha1 beta0 beta1 theta0 theta1"] == "0.6 0.3 1e-05 5 5 3"
    assert result["diagnostics"]["refinement alpha_static"] == "0"  # tiny.json (the paper's config): off
    assert ros.get_param("/insmos/alpha0") == pytest.approx(0.6)

    # dynamic_reconfigure reaches the nodelet.
    reconf = ros.run("dynparam", ["rosrun", "dynamic_reconfigure", "dynparam", "set", "/insmos", "alpha0", "0.45"],
                     timeout=60)
    assert reconf.returncode == 0, ros.log_tail("dynparam")
    assert ros.get_param("/insmos/alpha0") == pytest.approx(0.45)
    reconf = ros.run("dynparam_boxes", ["rosrun", "dynamic_reconfigure", "dynparam", "set", "/insmos",
                                        "min_box_score_car", "0.7"], timeout=60)
    assert reconf.returncode == 0, ros.log_tail("dynparam_boxes")
    assert ros.get_param("/insmos/min_box_score_car") == pytest.approx(0.7)



@pytest.mark.skipif(not OFFLINE.exists(), reason=f"{OFFLINE} is not built yet (the core's offline runner)")
def test_labels_match_the_offline_runner(ros, ros_env, sim_data):
    """The node's labels, scan by scan, are insmos_offline's on the same scans."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    start_insmos(ros, sim_data, standalone=True)
    result = play(ros, bag)
    print(report(result))
    offline = offline_labels(ros, sim_data)
    assert len(offline) == len(result["scans"]) == 12
    for scan, expected in zip(result["scans"], offline):
        assert labels_of(scan) == expected, f"scan {scan['index']}: node and insmos_offline disagree"


def test_standalone_tf_gaps_and_malformed_clouds_are_counted(ros, ros_env, sim_data):
    """insmos_node: scans whose tf never comes are dropped as tf_timeout, a big-endian cloud as
    malformed_cloud; processing resumes when tf returns; nothing is lost uncounted."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    start_insmos(ros, sim_data, standalone=True)
    result = play(ros, bag, "player", "--withhold-tf", "4,5,6", "--malformed", "9")
    print(report(result))
    check_answers(result)
    answered = [s["index"] for s in result["scans"] if s["answer"]]
    assert answered == [0, 1, 2, 3, 7, 8, 10, 11]
    assert count(result, "scans received") == 12
    assert count(result, "scans answered") == 8
    assert count(result, "dropped: tf_timeout") == 3
    assert count(result, "dropped: malformed_cloud") == 1
    assert count(result, "scans dropped") == 4
    assert count(result, "scans pending") == 0


def test_burst_faster_than_the_node_is_accounted_for(ros, ros_env, sim_data):
    """Scans every 20 ms with room for one waiting scan: whatever the core's speed, every scan is
    answered or dropped as overloaded, and nothing is left pending; the overloaded scans still join
    the window (Segmenter::remember), as many as the window can use."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    start_insmos(ros, sim_data, standalone=True, queue_size=1)
    result = play(ros, bag, "player", "--burst", "0.02")
    answered = sum(1 for s in result["scans"] if s["answer"])
    print(f"burst: {answered} of 12 answered, {count(result, 'dropped: overloaded')} dropped as overloaded")
    assert not result["unexpected_answers"]
    assert count(result, "scans received") == 12
    assert count(result, "scans answered") == answered >= 1
    assert count(result, "dropped: overloaded") == count(result, "scans dropped") == 12 - answered
    assert result["scans"][-1]["answer"], "the newest scan is never the one dropped"
    kept = count(result, "overloaded scans kept in the window")
    print(f"burst: {kept} overloaded scans kept in the window")
    assert (kept > 0) == (answered < 12) and kept <= 12 - answered


def test_looped_bag_restarts_the_history(ros, ros_env, sim_data):
    """Stamps jumping back (a looped bag) reset the window and history, no crash, and the second
    lap is answered exactly like the first."""
    bag = kitti_to_bag(ros_env, sim_data, "looped", "--loop", "1")
    start_insmos(ros, sim_data, standalone=True)
    result = play(ros, bag)
    print(report(result))
    scans = result["scans"]
    assert len(scans) == 24
    check_answers(result)
    assert count(result, "scans answered") == 24
    assert count(result, "history resets") >= 1
    # After the reset the node starts from scratch, so the second lap repeats the first.
    for first, second in zip(scans[:12], scans[12:]):
        assert labels_of(first) == labels_of(second), f"scan {first['index']} differs between the laps"


def test_cloud_without_intensity_and_empty_cloud(ros, ros_env, sim_data):
    """A cloud with only x, y, z is answered with intensity 0; an empty cloud is answered empty."""
    bag = kitti_to_bag(ros_env, sim_data, "no_intensity", "--no-intensity", "--last", "5")
    start_insmos(ros, sim_data, standalone=True)
    result = play(ros, bag, "player", "--empty", "3")
    print(report(result))
    check_answers(result)
    assert count(result, "scans answered") == 6
    for scan in result["scans"]:
        answer = scan["answer"]["labeled_points"]
        if scan["empty"]:
            assert answer["points"] == 0
        else:
            assert answer["intensity_all_zero"]
            assert answer["points"] > 1000


def test_bad_parameter_and_bad_model_are_fatal(ros, sim_data):
    """A bad value names the parameter; an unloadable model names the file; both end the node."""
    bad = ros.run("bad_param", ["rosrun", "insmos", "insmos_node", "__name:=insmos_bad",
                                f"_model:={sim_data.model}", "_alpha0:=1.5"], timeout=120)
    assert bad.returncode != 0
    assert "~alpha0: expected a value in [0, 1], got 1.5" in bad.stdout
    missing = ros.run("bad_model", ["rosrun", "insmos", "insmos_node", "__name:=insmos_missing",
                                    "_model:=/nonexistent/model.json"], timeout=120)
    assert missing.returncode != 0
    assert "cannot load the model" in missing.stdout and "/nonexistent/model.json" in missing.stdout


def test_demo_launch_plays_the_bag(ros, ros_env, sim_data):
    """demo.launch: rosbag play --clock at half the bag's rate; every scan is answered or counted."""
    bag = kitti_to_bag(ros_env, sim_data, "plain")
    yaml = write_params(ros.workdir / "demo.yaml", **TEST_PARAMS)
    watch_out = ros.workdir / "watch.json"
    watcher = ros.start("watcher", [ROS_PYTHON, str(HERE / "bag_player.py"), "--watch", "12", "--out", str(watch_out)])
    demo = ros.start("demo", ["roslaunch", "--wait", "insmos", "demo.launch", f"bag:={bag}",
                              f"model:={sim_data.model}", f"params:={yaml}", "rate:=0.5"])
    try:
        watcher.wait(timeout=300)  # until the diagnostics account for the 12 scans
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the demo did not account for 12 scans in 300 s:\n{ros.log_tail('demo')}")
    assert watcher.returncode == 0, ros.log_tail("watcher")
    assert demo.poll() is None, f"demo.launch ended early:\n{ros.log_tail('demo')}"
    d = json.loads(watch_out.read_text())["diagnostics"]
    print(f"demo: {d['scans answered']} of 12 answered, {d['scans dropped']} dropped "
          f"(overloaded {d['dropped: overloaded']}), core {d['latency core total since start (ms, mean/max)']} ms")
    assert int(d["scans received"]) == 12
    assert int(d["scans answered"]) + int(d["scans dropped"]) == 12
    assert int(d["scans answered"]) >= 1


def test_launch_and_rviz_files_are_valid(ros_env, tmp_path):
    """The launch files parse and name existing args; the rviz config is YAML with our topics."""
    import yaml

    share = INSTALL / "insmos" / "share" / "insmos"
    for launch in ("insmos.launch", "demo.launch"):
        ET.parse(share / "launch" / launch)
    # roslaunch resolves the args and evals without starting anything.
    expected = {("insmos.launch",): {"/insmos_manager", "/insmos"},
                ("insmos.launch", "standalone:=true"): {"/insmos"},
                ("insmos.launch", "external_manager:=true"): {"/insmos"},
                ("demo.launch", "bag:=/x.bag", "rviz:=true"): {"/insmos_manager", "/insmos", "/player", "/rviz"}}
    env = dict(ros_env, ROS_HOME=str(tmp_path))  # roslaunch and rospack write there
    for args, nodes in expected.items():
        out = subprocess.run(["roslaunch", "--nodes", "insmos", *args], env=env, capture_output=True, text=True)
        assert out.returncode == 0, f"roslaunch {' '.join(args)}: {out.stderr}"
        assert set(out.stdout.split()) == nodes, (args, out.stdout)
    node_type = subprocess.run(["roslaunch", "--find-node=/insmos", "insmos", "insmos.launch", "standalone:=true"],
                               env=env, capture_output=True, text=True)
    assert node_type.returncode == 0, node_type.stderr
    rviz = yaml.safe_load((REPO / "config" / "insmos.rviz").read_text())
    topics = {d.get("Topic") or d.get("Marker Topic") for d in rviz["Visualization Manager"]["Displays"]}
    assert {"/insmos/labeled_points", "/insmos/markers"} <= topics
    params = yaml.safe_load((REPO / "config" / "insmos.yaml").read_text())
    assert isinstance(params, dict) and "odom_frame" in params


REAL_SEQUENCE = Path(os.environ.get("INSMOS_SHARED_DATA", REPO.parent / "shared" / "data")) / \
    "semantickitti_seq00_0-39" / "sequences" / "00"


@pytest.mark.skipif(not REAL_SEQUENCE.is_dir(), reason=f"no real SemanticKITTI scans at {REAL_SEQUENCE}")
def test_kitti_to_bag_on_real_scans(ros_env, tmp_path):
    """rosrun insmos kitti_to_bag on real KITTI scans: clouds byte for byte, the LiDAR poses of
    training/insmos_train/data/kitti.py on /tf, stamps from times.txt."""
    np = pytest.importorskip("numpy")
    sys.path.insert(0, str(REPO / "training"))
    from insmos_train.data import kitti

    bag = tmp_path / "real.bag"
    env = dict(ros_env, ROS_HOME=str(tmp_path))
    subprocess.run(["rosrun", "insmos", "kitti_to_bag", str(REAL_SEQUENCE), str(bag), "--first", "2", "--last", "4",
                    "--frame", "velo", "--topic", "/kitti/points", "--start-time", "50"], env=env, check=True,
                   capture_output=True)
    dump = subprocess.run([ROS_PYTHON, "-c", BAG_DUMP, str(bag)], env=env, check=True, capture_output=True,
                          text=True).stdout
    messages = json.loads(dump)
    seq = kitti.Sequence(REAL_SEQUENCE)
    assert [m["topic"] for m in messages] == ["/clock", "/tf", "/kitti/points"] * 3
    for k, scan in enumerate(range(2, 5)):
        clock, tf, cloud = messages[3 * k: 3 * k + 3]
        assert clock["stamp"] == tf["stamp"] == cloud["stamp"] == pytest.approx(50 + seq.time(scan), abs=1e-6)
        assert tf["frames"] == ["odom", "velo"] and cloud["frame"] == "velo"
        pose = np.array(tf["matrix"])
        np.testing.assert_allclose(pose, seq.pose(scan), atol=1e-6)
        assert cloud["fields"] == ["x", "y", "z", "intensity"] and cloud["point_step"] == 16
        assert cloud["sha1"] == hashlib.sha1(seq.scan(scan).tobytes()).hexdigest()


# Run by Debian's python3 (rosbag): one JSON line per message of the bag.
BAG_DUMP = r"""
import hashlib, json, sys
import rosbag
out = []
for topic, msg, _ in rosbag.Bag(sys.argv[1]).read_messages():
    if topic == "/clock":
        out.append({"topic": topic, "stamp": msg.clock.to_sec()})
    elif topic == "/tf":
        t = msg.transforms[0]
        q, p = t.transform.rotation, t.transform.translation
        x, y, z, w = q.x, q.y, q.z, q.w
        rot = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
               [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
               [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
        matrix = [rot[0] + [p.x], rot[1] + [p.y], rot[2] + [p.z], [0, 0, 0, 1]]
        out.append({"topic": topic, "stamp": t.header.stamp.to_sec(),
                    "frames": [t.header.frame_id, t.child_frame_id], "matrix": matrix})
    else:
        out.append({"topic": topic, "stamp": msg.header.stamp.to_sec(), "frame": msg.header.frame_id,
                    "fields": [f.name for f in msg.fields], "point_step": msg.point_step,
                    "sha1": hashlib.sha1(bytes(msg.data)).hexdigest()})
print(json.dumps(out))
"""
