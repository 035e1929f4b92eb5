#!/usr/bin/python3
"""The soak test's ROS part (scripts/soak.sh): a private roscore, the nodelet in a manager
(`roslaunch insmos insmos.launch`), and a player that sends the scans of a bag round and round
at the sensor rate, each with a fresh wall-clock stamp and its tf, for --scans scans. It then
waits until the node's diagnostics account for every scan and prints scans sent / received /
answered / dropped by reason, the manager's RSS at start, after the warm-up and at the end, and
the latency percentiles (stamp -> ~labeled_points received, wall clock).

    /usr/bin/python3 scripts/soak_run.py --bag B.bag --model M.json --out DIR [--scans 10000] [--rate 10]

Run with Debian's python3 (rospy, rosbag) after the install space is sourced. Exit status 1
when a scan is unaccounted for or the RSS grew by 5 % or more after the warm-up.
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
import threading
import time
import xmlrpc.client
from pathlib import Path

RSS_LIMIT = 0.05  # growth after the warm-up


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return float("nan")
    k = min(len(sorted_values) - 1, max(0, round(q / 100.0 * (len(sorted_values) - 1))))
    return sorted_values[k]


class Soak:
    def __init__(self, args):
        import rosbag
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import PointCloud2
        from tf2_msgs.msg import TFMessage

        self.args, self.rospy = args, rospy
        self.scans = []  # (tf transform, cloud) of the bag, in order
        pending_tf = None
        for topic, msg, _ in rosbag.Bag(args.bag).read_messages(topics=[args.points, "/tf"]):
            if topic == "/tf":
                pending_tf = msg.transforms[0]
            elif pending_tf is not None:
                self.scans.append((pending_tf, msg))
        if not self.scans:
            raise SystemExit(f"soak: no cloud with a /tf before it on {args.points} in {args.bag}")
        self.sent_at: dict[int, float] = {}  # stamp (ns) -> wall time sent
        self.latency_ms: list[float] = []
        self.diagnostics: dict[str, str] = {}
        self.lock = threading.Lock()
        self.tf_pub = rospy.Publisher("/tf", TFMessage, queue_size=100)
        self.cloud_pub = rospy.Publisher(args.points, PointCloud2, queue_size=100)
        rospy.Subscriber(f"{args.node}/labeled_points", PointCloud2, self.on_answer, queue_size=100,
                         buff_size=1 << 26)
        rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics, queue_size=100)

    def on_answer(self, msg):
        now = time.time()
        with self.lock:
            sent = self.sent_at.pop(msg.header.stamp.to_nsec(), None)
            if sent is not None:
                self.latency_ms.append((now - sent) * 1000.0)

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.endswith(": InsMOS") and status.name.lstrip("/").startswith(self.args.node.lstrip("/")):
                with self.lock:
                    self.diagnostics = {kv.key: kv.value for kv in status.values}

    def count(self, key: str) -> int:
        with self.lock:
            return int(self.diagnostics.get(key, -1))

    def wait(self, predicate, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                raise RuntimeError(f"soak: timed out after {timeout:.0f} s waiting for {what}")
            time.sleep(0.05)

    def connected(self) -> bool:
        return self.cloud_pub.get_num_connections() > 0 and self.tf_pub.get_num_connections() > 0

    def send(self, k: int) -> None:
        transform, cloud = self.scans[k % len(self.scans)]
        stamp = self.rospy.Time.from_sec(time.time())
        transform.header.stamp = stamp
        cloud.header.stamp = stamp
        from tf2_msgs.msg import TFMessage
        with self.lock:
            self.sent_at[stamp.to_nsec()] = time.time()
        self.tf_pub.publish(TFMessage([transform]))
        self.cloud_pub.publish(cloud)


def manager_pid(master_uri: str, node: str) -> int:
    master = xmlrpc.client.ServerProxy(master_uri)
    code, _, uri = master.lookupNode("/soak", node)
    if code != 1:
        raise RuntimeError(f"soak: no node {node}")
    code, _, pid = xmlrpc.client.ServerProxy(uri).getPid("/soak")
    return int(pid)


def run(args, env, procs) -> dict:
    import rospy

    rospy.init_node("insmos_soak_player", disable_signals=True)
    soak = Soak(args)
    launch = ["roslaunch", "--wait", "insmos", "insmos.launch", "points:=/points", f"model:={args.model}"]
    if args.params:
        launch.append(f"params:={args.params}")
    procs.append(subprocess.Popen(launch, env=env, stdout=open(Path(args.out) / "insmos.log", "wb"),
                                  stderr=subprocess.STDOUT, start_new_session=True))
    soak.wait(lambda: soak.connected() and soak.diagnostics, 300, "the nodelet to load and connect")
    time.sleep(0.5)  # the last connections settle before the first scan
    pid = manager_pid(env["ROS_MASTER_URI"], "/insmos_manager")
    rss = {"start": rss_mb(pid)}
    samples = []
    warmup = min(args.warmup, args.scans)
    period = 1.0 / args.rate
    started = time.monotonic()
    print(f"soak: {args.scans} scans at {args.rate} Hz ({len(soak.scans)} distinct, looped) through the "
          f"nodelet in /insmos_manager (pid {pid}); RSS at start {rss['start']:.1f} MB", flush=True)
    for k in range(args.scans):
        target = started + k * period
        delay = target - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        soak.send(k)
        if k + 1 == warmup:
            rss["warm"] = rss_mb(pid)
        if (k + 1) % args.report_every == 0:
            samples.append((k + 1, rss_mb(pid)))
            print(f"soak: {k + 1} sent, {soak.count('scans answered')} answered, RSS {samples[-1][1]:.1f} MB",
                  flush=True)
    sending_s = time.monotonic() - started
    soak.wait(lambda: soak.count("scans received") >= args.scans and soak.count("scans pending") == 0, 300,
              "the diagnostics to account for every scan")
    time.sleep(2 * args.diagnostic_period + 0.5)  # one more report: the counters are final
    rss["end"] = rss_mb(pid)
    rss.setdefault("warm", rss["start"])
    with soak.lock:
        d = dict(soak.diagnostics)
        lat = sorted(soak.latency_ms)
    drops = {k[len("dropped: "):]: int(v) for k, v in d.items() if k.startswith("dropped: ")}
    received, answered, dropped = int(d["scans received"]), int(d["scans answered"]), int(d["scans dropped"])
    return {"scans_sent": args.scans, "scans_received": received, "scans_answered": answered,
            "scans_dropped": dropped, "drops": {k: v for k, v in drops.items() if v},
            "unaccounted": args.scans - answered - dropped, "answers_recorded": len(lat),
            "rss_mb": rss, "rss_samples": samples,
            "rss_growth_after_warmup": (rss["end"] - rss["warm"]) / rss["warm"],
            "latency_ms": {f"p{q}": percentile(lat, q) for q in (50, 90, 99)} | {"max": lat[-1] if lat else None},
            "node_core_ms_mean_max": d.get("latency core total since start (ms, mean/max)"),
            "node_end_to_end_ms_mean_max": d.get("latency end to end since start (ms, mean/max)"),
            "intensities_clamped": d.get("intensities clamped"), "sending_s": round(sending_s, 1),
            "rate_hz": args.rate, "model": args.model, "bag": args.bag, "warmup_scans": warmup}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--bag", required=True)
    p.add_argument("--model", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--params", default="", help="parameter file (default: the package's config/insmos.yaml)")
    p.add_argument("--scans", type=int, default=10000)
    p.add_argument("--rate", type=float, default=10.0, help="scans per second (the sensor rate)")
    p.add_argument("--warmup", type=int, default=200, help="scans before the RSS baseline")
    p.add_argument("--points", default="/points")
    p.add_argument("--node", default="/insmos")
    p.add_argument("--report-every", type=int, default=1000)
    p.add_argument("--diagnostic-period", type=float, default=1.0)
    args = p.parse_args()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    port = free_port()
    env = dict(os.environ, ROS_MASTER_URI=f"http://127.0.0.1:{port}", ROS_IP="127.0.0.1",
               ROS_HOME=tempfile.mkdtemp(prefix="insmos_soak_"))
    os.environ.update(ROS_MASTER_URI=env["ROS_MASTER_URI"], ROS_IP="127.0.0.1", ROS_HOME=env["ROS_HOME"])
    procs = [subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=open(Path(args.out) / "roscore.log", "wb"),
                              stderr=subprocess.STDOUT, start_new_session=True)]
    try:
        import rosgraph

        deadline = time.time() + 30
        while not rosgraph.is_master_online(env["ROS_MASTER_URI"]):
            if time.time() > deadline:
                raise RuntimeError("soak: roscore did not start")
            time.sleep(0.2)
        result = run(args, env, procs)
    finally:
        for proc in reversed(procs):  # by process group, each started in its own session
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        for proc in reversed(procs):
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    (Path(args.out) / "soak.json").write_text(json.dumps(result, indent=1) + "\n")
    r, lat = result, result["latency_ms"]
    print(f"scans: {r['scans_sent']} sent, {r['scans_received']} received, {r['scans_answered']} answered, "
          f"{r['scans_dropped']} dropped {r['drops'] or ''}, {r['unaccounted']} unaccounted")
    print(f"RSS (MB): start {r['rss_mb']['start']:.1f}, after {r['warmup_scans']} scans {r['rss_mb']['warm']:.1f}, "
          f"end {r['rss_mb']['end']:.1f} ({100 * r['rss_growth_after_warmup']:+.2f} % after the warm-up)")
    print(f"latency stamp -> labeled_points (ms): p50 {lat['p50']:.1f}, p90 {lat['p90']:.1f}, p99 {lat['p99']:.1f}, "
          f"max {lat['max']:.1f} ({r['answers_recorded']} answers); node core mean/max {r['node_core_ms_mean_max']}")
    ok = r["unaccounted"] == 0 and r["scans_received"] == r["scans_sent"] and r["rss_growth_after_warmup"] < RSS_LIMIT
    print(f"soak: {'OK' if ok else 'FAILED'} ({args.out}/soak.json)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
