"""What the end-to-end ROS tests share: where the install space is, a private roscore with the
processes started against it (RosSession), and the test data helpers. The fixtures are in
conftest.py; this module has its own name so that it never collides with another conftest.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time
import xmlrpc.client
from pathlib import Path


REPO = Path(__file__).resolve().parents[2]
INSTALL = Path(os.environ.get("INSMOS_INSTALL", REPO / "install"))
SYSTEM_PATH = "/usr/sbin:/usr/bin:/sbin:/bin"  # Debian's python3 first: it owns rospy, rosbag
ROS_PYTHON = "/usr/bin/python3"
HERE = Path(__file__).resolve().parent


def install_problem() -> str | None:
    """Why the install space cannot run the ROS tests, or None."""
    needed = [INSTALL / "setup.sh", INSTALL / "insmos" / "lib" / "libinsmos_nodelet.so",
              INSTALL / "insmos" / "lib" / "insmos" / "insmos_node",
              INSTALL / "insmos" / "share" / "insmos" / "nodelet_plugins.xml"]
    missing = [str(p) for p in needed if not p.exists()]
    if missing:
        return f"no insmos install space with the nodelet (run scripts/build.sh): missing {', '.join(missing)}"
    if not Path("/usr/bin/roscore").exists():
        return "roscore is not installed (scripts/setup.sh installs ROS)"
    return None


# ---------------------------------------------------------------- processes
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except (ProcessLookupError, PermissionError):
        return False


class RosSession:
    """A roscore of its own and the processes started against it."""

    def __init__(self, env: dict, workdir: Path):
        self.workdir = workdir
        self.port = free_port()
        self.ros_home = tempfile.mkdtemp(prefix="insmos_ros_home_")
        self.env = dict(env, ROS_MASTER_URI=f"http://127.0.0.1:{self.port}", ROS_HOME=self.ros_home,
                        ROS_IP="127.0.0.1")
        self.env.pop("ROS_HOSTNAME", None)
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []
        self.master = xmlrpc.client.ServerProxy(self.env["ROS_MASTER_URI"])

    # -- processes
    def start(self, name: str, cmd: list[str]) -> subprocess.Popen:
        log = self.workdir / f"{name}.log"
        with open(log, "wb") as out:
            proc = subprocess.Popen(cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True, cwd=self.workdir)
        self.procs.append((name, proc, log))
        return proc

    def run(self, name: str, cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
        """Runs to completion (stopped with its group after `timeout`); output in the log."""
        proc = self.start(name, cmd)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop(proc)
            raise AssertionError(f"{name} did not finish in {timeout} s:\n{self.log_tail(name)}")
        return subprocess.CompletedProcess(cmd, proc.returncode, self.log(name), "")

    def stop(self, proc: subprocess.Popen, grace: float = 10.0) -> None:
        pgid = proc.pid  # a session leader: its process group id is its pid
        for sig, wait_s in ((signal.SIGINT, grace), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            if proc.poll() is not None and not group_alive(pgid):
                return
            try:
                os.killpg(pgid, sig)
            except ProcessLookupError:
                return
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline:
                if proc.poll() is not None and not group_alive(pgid):
                    return
                time.sleep(0.05)

    def stop_all(self) -> None:
        for _, proc, _ in reversed(self.procs):
            self.stop(proc)

    def log(self, name: str) -> str:
        for n, _, path in self.procs:
            if n == name:
                return path.read_text(errors="replace")
        raise KeyError(name)

    def log_tail(self, name: str, chars: int = 6000) -> str:
        return self.log(name)[-chars:]

    # -- master
    def wait_for_master(self, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                code, _, _ = self.master.getPid("/insmos_e2e")
                if code == 1:
                    return
            except OSError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"roscore on port {self.port} did not come up:\n{self.log_tail('roscore')}")

    def set_param(self, name: str, value) -> None:
        code, message, _ = self.master.setParam("/insmos_e2e", name, value)
        assert code == 1, message

    def get_param(self, name: str):
        code, message, value = self.master.getParam("/insmos_e2e", name)
        assert code == 1, message
        return value

    def published_topics(self) -> set[str]:
        code, message, topics = self.master.getPublishedTopics("/insmos_e2e", "")
        assert code == 1, message
        return {name for name, _ in topics}

    def wait_for_topic(self, topic: str, proc: subprocess.Popen | None, name: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if topic in self.published_topics():
                return
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"{name} exited ({proc.returncode}) before {topic} appeared:\n"
                                     f"{self.log_tail(name)}")
            time.sleep(0.1)
        raise AssertionError(f"{topic} did not appear in {timeout} s:\n{self.log_tail(name)}")



# ---------------------------------------------------------------- data
def run_checked(cmd, **kwargs) -> str:
    result = subprocess.run(cmd, capture_output=True, text=True, **kwargs)
    if result.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}")
    return result.stdout


def kitti_to_bag(ros_env, sim_data, name: str, *options: str) -> Path:
    """A bag of the simulated sequence, made once per option set with the installed script."""
    if options in sim_data.bags:
        return sim_data.bags[options]
    bag = sim_data.root / f"{name}.bag"
    run_checked(["rosrun", "insmos", "kitti_to_bag", str(sim_data.sequence), str(bag), *options],
                env=dict(ros_env, ROS_HOME=str(sim_data.root / "ros_home")), timeout=300)
    sim_data.bags[options] = bag
    return bag
