"""Plays a bag to the insmos node in lock step and records what it answers (end-to-end tests).

    python bag_player.py --bag B --out RESULT.json [--node /insmos] [--withhold-tf 4,5,6] ...

Run by test_ros_e2e.py in its own process (rospy allows one init_node per process and every test
has its own master). It publishes the bag's /clock, /tf and cloud messages in order, and after
each cloud waits until the node has answered it on every output topic, or, for a scan that is
meant to be dropped, until /diagnostics counts the drop. Waiting for the answer rather than
replaying at the bag's rate keeps the tests deterministic on a loaded 2-core machine (nothing
is dropped because the machine was busy) and as fast as the node allows; `rosbag play` itself
is exercised by the demo.launch test.

Each answered scan records `xyz_moved_max`: how far ~labeled_points moved any input point
(non-zero only under ~deskew). Options change the stream to provoke each kind of failure: --withhold-tf (the scan's /tf is not
sent), --malformed (the cloud claims to be big-endian), --huge-header (the header claims 2^40
points over 16 bytes of data), --zero-stamp (header.stamp 0), --huge-intensity (every third point
gets an intensity of 1e6 ... 3e38), --slash-frame (every frame_id gets a leading slash, tf1
style), --empty (the cloud has no points), --burst (scans faster than the node answers them: only
the accounting is deterministic).
"""
import argparse
import base64
import json
import struct
import sys
import time

import rosbag
import rospy
from diagnostic_msgs.msg import DiagnosticArray
from insmos.msg import BoundingBoxArray
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2
from tf2_msgs.msg import TFMessage
from visualization_msgs.msg import MarkerArray

BOX_TOPICS = ("boxes", "moving_boxes", "static_boxes")
CLOUD_TOPICS = ("labeled_points", "moving_points", "static_points")


def indices(text):
    return {int(v) for v in text.split(",") if v.strip()} if text else set()


class Recorder:
    """What the node published, by stamp, and the latest diagnostics of the node."""

    def __init__(self, node):
        self.node = node.rstrip("/")
        self.answers = {}  # stamp (ns) -> {topic: summary}
        self.box_md5 = {}
        self.box_types = {}
        self.diagnostics = {}
        self.diagnostics_level = None
        self.subscribers = []
        for topic in CLOUD_TOPICS:
            self.subscribers.append(rospy.Subscriber(f"{self.node}/{topic}", PointCloud2, self.on_cloud,
                                                     callback_args=topic, queue_size=100))
        for topic in BOX_TOPICS:
            # AnyMsg: the connection header tells which type and md5sum the node publishes.
            self.subscribers.append(rospy.Subscriber(f"{self.node}/{topic}", rospy.AnyMsg, self.on_boxes,
                                                     callback_args=topic, queue_size=100))
        self.subscribers.append(rospy.Subscriber(f"{self.node}/markers", MarkerArray, self.on_markers,
                                                 queue_size=100))
        self.subscribers.append(rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics,
                                                 queue_size=100))

    def connected(self):
        return all(s.get_num_connections() > 0 for s in self.subscribers[:-1])

    def _store(self, stamp, topic, summary):
        self.answers.setdefault(stamp.to_nsec(), {})[topic] = summary

    def on_cloud(self, msg, topic):
        summary = {"frame": msg.header.frame_id, "width": msg.width, "height": msg.height,
                   "fields": [f.name for f in msg.fields], "points": msg.width * msg.height}
        if topic == "labeled_points":
            offsets = {f.name: f.offset for f in msg.fields}
            data = bytes(msg.data)
            step = msg.point_step
            summary["labels"] = base64.b64encode(data[offsets["label"]::step]).decode()
            intensity = [data[offsets["intensity"] + k * step: offsets["intensity"] + k * step + 4]
                         for k in range(min(msg.width * msg.height, 2000))]
            summary["intensity_all_zero"] = all(v == b"\0\0\0\0" for v in intensity)
            # The coordinates the core saw (x, y, z float32 at 0, 4, 8): compared with the input's
            # by xyz_moved_max, then dropped (bytes are not JSON).
            summary["_xyz"] = b"".join(data[k * step: k * step + 12] for k in range(msg.width * msg.height))
        self._store(msg.header.stamp, topic, summary)

    def on_boxes(self, raw, topic):
        header = raw._connection_header
        self.box_md5[topic] = header["md5sum"]
        self.box_types[topic] = header["type"]
        msg = BoundingBoxArray().deserialize(raw._buff)
        boxes = [{"frame": b.header.frame_id, "stamp": b.header.stamp.to_nsec(),
                  "size": [b.dimensions.x, b.dimensions.y, b.dimensions.z], "label": b.label, "value": b.value,
                  "pose": [b.pose.position.x, b.pose.position.y, b.pose.position.z, b.pose.orientation.x,
                           b.pose.orientation.y, b.pose.orientation.z, b.pose.orientation.w]}
                 for b in msg.boxes]
        self._store(msg.header.stamp, topic, {"frame": msg.header.frame_id, "boxes": boxes})

    def on_markers(self, msg):
        if not msg.markers:
            return
        first = msg.markers[0]
        self._store(first.header.stamp, "markers", {
            "first_action": first.action, "count": len(msg.markers),
            "namespaces": {ns: sum(m.ns == ns for m in msg.markers) for ns in {m.ns for m in msg.markers[1:]}},
            "frames": sorted({m.header.frame_id for m in msg.markers}),
            "texts": [m.text for m in msg.markers if m.text]})

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name == f"{self.node.lstrip('/')}: InsMOS" or status.name == f"{self.node}: InsMOS":
                self.diagnostics = {kv.key: kv.value for kv in status.values}
                self.diagnostics_level = ord(status.level) if isinstance(status.level, bytes) else status.level

    def answered(self, stamp_ns, topics):
        return all(t in self.answers.get(stamp_ns, {}) for t in topics)

    def count(self, key):
        return int(self.diagnostics.get(key, -1))


def wait(predicate, timeout, what, alive=None):
    """Polls `predicate` until `timeout`; fails at once when `alive()` turns false (the node died)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if rospy.is_shutdown():
            raise SystemExit("bag_player: ROS shut down")
        if alive is not None and not alive():
            raise RuntimeError(f"bag_player: the node went away while waiting for {what} (crashed?)")
        if time.monotonic() > deadline:
            raise TimeoutError(f"bag_player: timed out after {timeout} s waiting for {what}")
        time.sleep(0.01)  # wall time: under use_sim_time rospy.sleep would wait for /clock


def watch(recorder, args):
    """Only records the diagnostics until they account for `--watch` scans (demo.launch test)."""
    wait(lambda: recorder.count("scans received") >= args.watch and recorder.count("scans pending") == 0,
         args.scan_timeout, f"the diagnostics to account for {args.watch} scans")
    with open(args.out, "w") as f:
        json.dump({"diagnostics": recorder.diagnostics}, f)
    rospy.signal_shutdown("done")
    return 0


HUGE_INTENSITIES = (1e6, 1e12, 1e20, 3e38)


def with_huge_intensities(msg):
    """Every third point's intensity (float32 at its field's offset) becomes 1e6 ... 3e38."""
    offset = next(f.offset for f in msg.fields if f.name == "intensity")
    data = bytearray(msg.data)
    for k in range(0, msg.width * msg.height, 3):
        struct.pack_into("<f", data, k * msg.point_step + offset, HUGE_INTENSITIES[(k // 3) % 4])
    msg.data = bytes(data)


def xyz_moved_max(cloud, answer):
    """How far (m, largest coordinate difference) the node moved any point of `cloud` in its
    ~labeled_points (non-zero only where ~deskew moved points); None without an answer."""
    xyz = answer.get("labeled_points", {}).pop("_xyz", None) if answer else None
    if xyz is None:
        return None
    offsets = {f.name: f.offset for f in cloud.fields}
    data, step = bytes(cloud.data), cloud.point_step
    worst = 0.0
    for k in range(len(xyz) // 12):
        seen = struct.unpack_from("<fff", xyz, 12 * k)
        sent = [struct.unpack_from("<f", data, k * step + offsets[c])[0] for c in "xyz"]
        for a, b in zip(seen, sent):
            if a == a and b == b:  # NaN points are answered as they came
                worst = max(worst, abs(a - b))
    return worst


def without_bytes(answers):
    for answer in answers:
        if answer:
            answer.get("labeled_points", {}).pop("_xyz", None)


def expected_drop(scan, args_sets):
    """The drop reason a provoked scan must be counted under, or None (it is to be answered)."""
    withhold, malformed, huge_header, zero_stamp = args_sets
    if scan in withhold:
        return "dropped: tf_timeout"
    if scan in malformed or scan in huge_header:
        return "dropped: malformed_cloud"
    if scan in zero_stamp:
        return "dropped: invalid_stamp"
    return None


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--bag", help="bag to play (not with --watch)")
    parser.add_argument("--out", required=True)
    parser.add_argument("--node", default="/insmos")
    parser.add_argument("--points", default="/points", help="cloud topic of the bag")
    parser.add_argument("--withhold-tf", default="", help="scan indices whose /tf is not sent")
    parser.add_argument("--malformed", default="", help="scan indices sent as big-endian clouds")
    parser.add_argument("--empty", default="", help="scan indices sent without points")
    parser.add_argument("--huge-header", default="", help="scan indices whose header claims 2^40 points")
    parser.add_argument("--zero-stamp", default="", help="scan indices sent with header.stamp 0")
    parser.add_argument("--huge-intensity", default="", help="scan indices with intensities of 1e6 ... 3e38")
    parser.add_argument("--slash-frame", action="store_true", help="frame_id '/velodyne' for 'velodyne'")
    parser.add_argument("--scan-timeout", type=float, default=120.0)
    parser.add_argument("--connect-timeout", type=float, default=60.0)
    parser.add_argument("--burst", type=float, default=None, metavar="SECONDS",
                        help="publish a scan every SECONDS without waiting for the answers")
    parser.add_argument("--watch", type=int, default=None, metavar="N",
                        help="publish nothing; wait until the diagnostics account for N scans")
    args = parser.parse_args()
    withhold, malformed, empty = indices(args.withhold_tf), indices(args.malformed), indices(args.empty)
    huge_header, zero_stamp = indices(args.huge_header), indices(args.zero_stamp)
    huge_intensity = indices(args.huge_intensity)
    drop_sets = (withhold, malformed, huge_header, zero_stamp)

    rospy.init_node("insmos_e2e_player", disable_signals=True)
    recorder = Recorder(args.node)
    if args.watch is not None:
        wait(lambda: recorder.diagnostics, args.scan_timeout, "the first /diagnostics of the node")
        return watch(recorder, args)
    clock_pub = rospy.Publisher("/clock", Clock, queue_size=100)
    tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=100)
    cloud_pub = rospy.Publisher(args.points, PointCloud2, queue_size=100)
    wait(lambda: cloud_pub.get_num_connections() > 0 and tf_pub.get_num_connections() > 0 and recorder.connected(),
         args.connect_timeout, f"the node {args.node} to connect (is it running, is the model loading?)")
    wait(lambda: recorder.diagnostics, args.connect_timeout, "the first /diagnostics of the node")
    time.sleep(0.3)  # let the last connections settle before the first message

    scans = []
    scan = -1
    started = time.monotonic()
    for topic, msg, _ in rosbag.Bag(args.bag).read_messages():
        if topic == "/clock":
            clock_pub.publish(msg)
        elif topic == "/tf":
            if scan + 1 not in withhold:
                tf_pub.publish(msg)
        elif topic == args.points:
            scan += 1
            stamp = msg.header.stamp
            if scan in malformed:
                msg.is_bigendian = True
            if scan in empty:
                msg.width, msg.row_step, msg.data = 0, 0, b""
            points = msg.width * msg.height
            if scan in huge_header:
                msg.width, msg.height, msg.row_step, msg.data = 1 << 20, 1 << 20, msg.point_step << 20, msg.data[:16]
            if scan in zero_stamp:
                msg.header.stamp = type(stamp)(0, 0)
                stamp = msg.header.stamp
            if scan in huge_intensity:
                with_huge_intensities(msg)
            if args.slash_frame:
                msg.header.frame_id = "/" + msg.header.frame_id.lstrip("/")
            key = expected_drop(scan, drop_sets)
            record = {"index": scan, "stamp": stamp.to_nsec(), "points": points,
                      "withheld_tf": scan in withhold, "malformed": scan in malformed, "empty": scan in empty,
                      "expect_drop": key, "huge_intensity": scan in huge_intensity}
            t0 = time.monotonic()
            if args.burst is not None:
                cloud_pub.publish(msg)  # no waiting: the node's queues decide
                time.sleep(args.burst)
            elif key is not None:
                before = recorder.count(key)
                cloud_pub.publish(msg)
                wait(lambda: recorder.count(key) > before, args.scan_timeout, f"scan {scan} to be counted as {key}",
                     recorder.connected)
            else:
                cloud_pub.publish(msg)
                topics = CLOUD_TOPICS + BOX_TOPICS + ("markers",)
                wait(lambda: recorder.answered(stamp.to_nsec(), topics), args.scan_timeout,
                     f"the answer to scan {scan} (stamp {stamp.to_sec():.3f})", recorder.connected)
            record["wait_s"] = time.monotonic() - t0
            # By scan, not by stamp: a looped bag repeats the stamps.
            if args.burst is None:
                record["answer"] = recorder.answers.pop(stamp.to_nsec(), None)
                record["xyz_moved_max"] = xyz_moved_max(msg, record["answer"])
            scans.append(record)
    elapsed = time.monotonic() - started
    # The counters settle: every scan answered or dropped, nothing pending.
    wait(lambda: recorder.count("scans received") == len(scans) and recorder.count("scans pending") == 0,
         args.scan_timeout, "the diagnostics to account for every scan", recorder.connected)

    time.sleep(0.5)  # anything published late (for a dropped scan, say) shows up as unexpected
    if args.burst is not None:
        for record in scans:
            record["answer"] = recorder.answers.pop(record["stamp"], None)
    without_bytes([r["answer"] for r in scans] + list(recorder.answers.values()))
    result = {"scans": scans, "unexpected_answers": {str(k): v for k, v in recorder.answers.items()},
              "box_md5": recorder.box_md5, "box_types": recorder.box_types,
              "diagnostics": recorder.diagnostics, "diagnostics_level": recorder.diagnostics_level,
              "elapsed_s": elapsed}
    with open(args.out, "w") as f:
        json.dump(result, f)
    print(f"bag_player: {len(scans)} scans in {elapsed:.1f} s")
    rospy.signal_shutdown("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
