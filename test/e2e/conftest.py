"""Fixtures of the end-to-end ROS tests: the install space's environment, a private roscore per
test, and the test data (a simulated sequence, an untrained tiny model, bags made from them).

The tests use the install space of `scripts/build.sh` (`install/`, or $INSMOS_INSTALL) and
skip, saying why, where it is missing. Every test gets its own master on a free port with its
own ROS_HOME; every process a test starts is a process-group leader and is stopped by its id
(SIGINT, then SIGTERM, then SIGKILL to its group) when the test ends, failed or not.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from types import SimpleNamespace

import pytest

from e2e_harness import INSTALL, REPO, SYSTEM_PATH, RosSession, group_alive, install_problem, run_checked


@pytest.fixture(scope="session")
def ros_env() -> dict:
    """The environment of `. install/setup.sh` on a clean PATH (no pyenv, no PYTHONPATH)."""
    problem = install_problem()
    if problem:
        pytest.skip(problem)
    base = {"PATH": SYSTEM_PATH, "HOME": os.environ.get("HOME", "/root"), "LANG": "C.UTF-8"}
    out = subprocess.run(["bash", "-c", f'. "{INSTALL}/setup.sh" && env -0'], env=base,
                         capture_output=True, check=True).stdout
    env = dict(item.split("=", 1) for item in out.decode().split("\0") if "=" in item)
    for name in ("PYENV_VERSION", "ROS_MASTER_URI", "ROS_HOME", "ROS_LOG_DIR"):
        env.pop(name, None)
    # scripts/test.sh --sanitize: the ROS processes (not this one, which runs torch) get the ASan
    # runtime preloaded, since /usr/lib/nodelet/nodelet itself is not instrumented.
    for name in ("ASAN_OPTIONS", "UBSAN_OPTIONS", "LSAN_OPTIONS"):
        if name in os.environ:
            env[name] = os.environ[name]
    if os.environ.get("INSMOS_E2E_LD_PRELOAD"):
        env["LD_PRELOAD"] = os.environ["INSMOS_E2E_LD_PRELOAD"]
    return env


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)


@pytest.fixture
def ros(request, ros_env, tmp_path):
    """A running roscore of this test's own; everything started through it is stopped after."""
    session = RosSession(ros_env, tmp_path)
    try:
        session.start("roscore", ["roscore", "-p", str(session.port)])
        session.wait_for_master()
        yield session
    finally:
        session.stop_all()
        shutil.rmtree(session.ros_home, ignore_errors=True)
        failed = getattr(request.node, "rep_call", None)
        if failed is not None and failed.failed:
            for name, _, _ in session.procs:
                sys.stderr.write(f"\n----- {name} log (tail) -----\n{session.log_tail(name)}\n")
        leftovers = [name for name, proc, _ in session.procs if proc.poll() is None or group_alive(proc.pid)]
        assert not leftovers, f"processes still running after the test: {leftovers}"


# ---------------------------------------------------------------- data
@pytest.fixture(scope="session")
def sim_data(tmp_path_factory, ros_env):
    """12 simulated VLP-16 scans and an untrained tiny model (arbitrary but deterministic labels)."""
    root = tmp_path_factory.mktemp("insmos_e2e_data")
    train = [sys.executable, str(REPO / "training" / "train.py")]
    run_checked(train + ["simulate", "--out", str(root / "sim"), "--scans", "12", "--sensor", "vlp16",
                         "--seed", "3", "--quiet"], timeout=600)
    run_checked(train + ["init", "--config", "tiny", "--out", str(root / "model" / "tiny.json")], timeout=600)
    return SimpleNamespace(root=root, sequence=root / "sim" / "sequences" / "00",
                           model=root / "model" / "tiny.json", bags={})
