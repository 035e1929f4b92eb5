"""The README demo's ROS part: a private roscore, the nodelet (`roslaunch insmos insmos.launch`), the bag
played with `rosbag play --clock` (what launch/demo.launch does, but the nodelet is kept alive
until it has answered the last scan), a recorder of what it publishes, and a summary: the one
`train.py report --real` writes for a sequence (insmos_train/scan_summary.py: moving share on the
warm-up and full-window scans, boxes a scan by class, latency, drops), scored against the
sequence's labels where the bag was made from one (ground truth `labels/`, `silver_labels/`).

    python scripts/demo_run.py --bag B.bag [--sequence SEQDIR] --model M.json --out DIR [--rate R] [--topic T]

Without --sequence (a bag of your own sensor) the scans are named by their order in the bag.

Run by scripts/demo.sh with the project venv's Python (rospy comes from Debian's packages through
the venv's system site packages) after the install space is sourced. Every process it starts is
stopped by its process group at the end, whatever happens.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "training"))

from insmos_train.data.boxes import write_boxes  # noqa: E402
from insmos_train.data.kitti import Sequence, write_prediction  # noqa: E402
from insmos_train.evaluate import evaluate  # noqa: E402
from insmos_train.scan_summary import format_summary, read_records, score_scans, summarize, window_of  # noqa: E402

POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Processes:
    """Processes started in sessions of their own, stopped by process group."""

    def __init__(self, env: dict, logs: Path):
        self.env, self.logs, self.procs = env, logs, []

    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        out = open(self.logs / f"{name}.log", "wb")
        proc = subprocess.Popen(cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        deadline = time.time() + 15
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def cloud_field(msg, name: str) -> np.ndarray:
    """One field of every point of a PointCloud2 (numpy view through its byte layout)."""
    field = next((f for f in msg.fields if f.name == name), None)
    if field is None:
        raise KeyError(f"cloud has no field {name!r}")
    dtype = np.dtype({"names": [name], "formats": [POINTFIELD_DTYPES[field.datatype]],
                      "offsets": [field.offset], "itemsize": msg.point_step})
    return np.frombuffer(msg.data, dtype=dtype, count=msg.width * msg.height)[name].copy()


class Recorder:
    def __init__(self, node: str):
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from insmos.msg import BoundingBoxArray
        from sensor_msgs.msg import PointCloud2

        self.labels, self.boxes, self.moving_boxes, self.diagnostics = {}, {}, {}, {}
        rospy.Subscriber(f"{node}/labeled_points", PointCloud2, self.on_cloud, queue_size=200)
        rospy.Subscriber(f"{node}/boxes", BoundingBoxArray, self.on_boxes, callback_args=self.boxes, queue_size=200)
        rospy.Subscriber(f"{node}/moving_boxes", BoundingBoxArray, self.on_boxes, callback_args=self.moving_boxes,
                         queue_size=200)
        rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics, queue_size=50)

    def on_cloud(self, msg):
        self.labels[msg.header.stamp.to_nsec()] = cloud_field(msg, "label")

    def on_boxes(self, msg, store):
        store[msg.header.stamp.to_nsec()] = msg.boxes

    def on_diagnostics(self, msg):
        for status in msg.status:
            if "InsMOS" in status.name:
                self.diagnostics = {kv.key: kv.value for kv in status.values}


def subscribed(master_uri: str, topic: str) -> bool:
    import rosgraph

    state = rosgraph.Master("/insmos_demo_probe", master_uri=master_uri).getSystemState()
    return any(t == topic and nodes for t, nodes in state[1])


def settled(rec: "Recorder", n_scans: int) -> bool:
    """Every scan the nodelet received is answered or counted as dropped."""
    d = rec.diagnostics
    try:
        return int(d["scans received"]) >= n_scans and int(d["scans pending"]) == 0
    except (KeyError, ValueError):
        return False


def wait_for(predicate, timeout: float, what: str, node, log: Path, fail: bool = True) -> bool:
    deadline = time.time() + timeout
    while not predicate():
        if node.poll() is not None:
            raise RuntimeError(f"the nodelet stopped while waiting for {what}; its log:\n{log.read_text()[-3000:]}")
        if time.time() > deadline:
            if fail:
                raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")
            return False
        time.sleep(0.3)
    return True


def to_box_array(boxes) -> np.ndarray:
    rows = []
    for b in boxes:
        q = b.pose.orientation
        yaw = np.arctan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))
        rows.append([b.pose.position.x, b.pose.position.y, b.pose.position.z,
                     b.dimensions.x, b.dimensions.y, b.dimensions.z, yaw])
    return np.array(rows, np.float64).reshape(-1, 7)


def bag_stamps(bag: str, topic: str) -> np.ndarray:
    """The header stamps (ns) of the bag's clouds on ``topic``, in the bag's order."""
    import rosbag

    with rosbag.Bag(bag) as b:
        stamps = [m.header.stamp.to_nsec() for _, m, _ in b.read_messages(topics=[topic])]
    if not stamps:
        raise SystemExit(f"demo_run.py: {bag} has no messages on {topic} (choose the cloud topic with --topic)")
    return np.array(stamps, np.int64)


def write_outputs(rec: Recorder, frames: list[str], frame_stamps: np.ndarray, out: Path) -> list[str]:
    """predictions/ and boxes/ per answered scan, matched to the bag's scans by stamp; the frames
    written, in the order of the bag."""
    written = []
    for stamp, labels in rec.labels.items():
        i = int(np.argmin(np.abs(frame_stamps - stamp)))
        if abs(frame_stamps[i] - stamp) > 1e6:  # rospy.Time.from_sec truncates: allow 1 ms
            continue
        frame = frames[i]
        write_prediction(out / "predictions" / f"{frame}.label", labels == 1)
        boxes = rec.boxes.get(stamp, [])
        moving_keys = {(round(b.pose.position.x, 4), round(b.pose.position.y, 4)) for b in rec.moving_boxes.get(stamp, [])}
        moving = [(round(b.pose.position.x, 4), round(b.pose.position.y, 4)) in moving_keys for b in boxes]
        write_boxes(out / "boxes" / f"{frame}.txt", to_box_array(boxes), [b.label for b in boxes],
                    [b.value for b in boxes], moving)
        written.append(frame)
    return sorted(written, key=frames.index)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bag", required=True)
    p.add_argument("--sequence", default=None,
                   help="the sequence the bag was made from (kitti_to_bag): scans named and scored by it")
    p.add_argument("--topic", default="/points", help="the bag's cloud topic (default /points)")
    p.add_argument("--model", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--rate", type=float, default=0.1, help="bag playback rate (slow enough for this machine)")
    p.add_argument("--timeout", type=float, default=900.0)
    args = p.parse_args()

    out = Path(args.out)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    port = free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_HOME=tempfile.mkdtemp(prefix="insmos_demo_"),
               ROS_IP="127.0.0.1")
    os.environ.update(ROS_MASTER_URI=env["ROS_MASTER_URI"], ROS_HOME=env["ROS_HOME"], ROS_IP="127.0.0.1")
    procs = Processes(env, out / "logs")
    stamps = bag_stamps(args.bag, args.topic)
    seq = Sequence(args.sequence) if args.sequence else None
    if seq is not None and len(seq) != len(stamps):
        raise SystemExit(f"demo_run.py: {args.bag} has {len(stamps)} clouds on {args.topic} but {args.sequence} "
                         f"{len(seq)} scans: not the bag of that sequence")
    frames = seq.frames if seq is not None else [f"{i:06d}" for i in range(len(stamps))]
    n_scans = len(frames)
    try:
        procs.start("roscore", ["roscore", "-p", str(port)])
        import rosgraph

        deadline = time.time() + 30
        while not rosgraph.is_master_online(env["ROS_MASTER_URI"]):
            if time.time() > deadline:
                raise RuntimeError(f"roscore did not start (see {out / 'logs' / 'roscore.log'})")
            time.sleep(0.2)
        import rospy

        rospy.init_node("insmos_demo_recorder", anonymous=True, disable_signals=True)
        rospy.set_param("/use_sim_time", True)
        rec = Recorder("/insmos")
        t0 = time.time()
        node = procs.start("insmos", ["roslaunch", "insmos", "insmos.launch", f"points:={args.topic}",
                                      f"model:={Path(args.model).resolve()}"])
        wait_for(lambda: subscribed(env["ROS_MASTER_URI"], args.topic), 120, "the nodelet to load the model", node,
                 out / "logs" / "insmos.log")
        print(f"playing {n_scans} scans at rate {args.rate} through the nodelet (logs: {out / 'logs'})", flush=True)
        # --wait-for-subscribers: the nodelet has subscribed, but rosbag play's publishers are new; without
        # waiting for their connections the first scan is published to nobody (40 in the bag, 39 received).
        player = procs.start("rosbag_play", ["rosbag", "play", "--clock", "--wait-for-subscribers", "-r", str(args.rate),
                                             str(Path(args.bag).resolve()), "--topics", args.topic, "/tf", "/tf_static"])
        wait_for(lambda: player.poll() is not None, args.timeout, "the bag to finish", node, out / "logs" / "insmos.log")
        # the player is done: the last scans are still being computed
        wait_for(lambda: len(rec.labels) >= n_scans or settled(rec, n_scans), 120, "the last answers", node,
                 out / "logs" / "insmos.log", fail=False)
        elapsed = time.time() - t0
        time.sleep(2.5)  # one more /diagnostics period, so the counts below are final
    finally:
        procs.stop_all()
    written = write_outputs(rec, frames, stamps, out)
    diag = rec.diagnostics
    drops = {k[len("dropped: "):]: v for k, v in diag.items() if k.startswith("dropped: ") and v != "0"}
    latency = {"core": diag.get("latency core total since start (ms, mean/max)"),
               "end to end": diag.get("latency end to end since start (ms, mean/max)")}
    positions = [frames.index(f) for f in written]  # in the bag: the node keeps skipped scans in the window
    scan_summary = summarize(read_records(out, written), window_of(args.model), expected=n_scans, dropped=drops,
                             latency={k: v for k, v in latency.items() if v is not None}, positions=positions)
    has_labels = seq is not None and any(seq.has_labels(seq.index(f)) for f in written)
    result = evaluate(out, args.sequence) if has_labels else None
    silver = None
    if seq is not None and (seq.dir / "silver_labels").is_dir():
        full = [f for f, pos in zip(written, positions) if pos >= scan_summary["window"] - 1]
        silver = score_scans(out, seq.dir, "silver_labels", full) if full else None
    summary = dict(scans_in_bag=n_scans, labelled_clouds_received=len(rec.labels),
                   scans_received=diag.get("scans received"), scans_answered=diag.get("scans answered"),
                   scans_dropped=diag.get("scans dropped"), drops=drops,
                   latency_core_ms=latency["core"], latency_end_to_end_ms=latency["end to end"],
                   seconds=round(elapsed, 1), summary=scan_summary,
                   moving_iou=None if result is None else result["moving_iou"],
                   precision=None if result is None else result["precision"],
                   recall=None if result is None else result["recall"],
                   silver=None if silver is None else {k: v for k, v in silver.items() if k != "per_scan"})
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print()
    print(f"scans: {summary['scans_in_bag']} in the bag, {summary['scans_received']} received by the nodelet, "
          f"{summary['scans_answered']} answered, {summary['scans_dropped']} dropped {summary['drops'] or ''}; "
          f"{len(rec.labels)} labelled clouds recorded")
    print(format_summary(scan_summary))
    if result is not None:
        print(f"moving IoU: {result['moving_iou']:.4f}  (precision {result['precision']:.3f}, recall "
              f"{result['recall']:.3f}, {result['scans']} labelled scans)")
    if silver is not None:
        print(f"against silver_labels/ (scans {full[0]}..{full[-1]}): moving IoU {silver['moving_iou']:.4f}, "
              f"false moving points a scan (median) {silver['false_moving_median']:.0f}, missed {silver['missed_median']:.0f}")
    print(f"outputs: {out} (predictions/, boxes/, summary.json, logs/)")
    ok = len(rec.labels) == n_scans
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
