"""C++ network == Python reference, tensor by tensor (docs/NETWORK_CPP.md).

For each model variant: a random-weight model with non-trivial BatchNorm and a detecting head
(make_parity_case.py), its fixtures written by the project's CLI (`train.py export --fixtures`),
then the C++ binary `insmos_parity` runs the network on the same window and compares every
intermediate tensor row by row: coordinates identical, floats within 1e-4 of the tensor's scale
(max |c - p| <= 1e-4 * max(1, max |p|)), the decoded boxes equal (count, labels; values within
1e-4 * max(1, |p|)), the final logits likewise.

The binary is looked for in build-core/ (scripts/build.sh --core-only), then in the colcon
build (build/insmos/devel/lib/insmos/) and install space (install/insmos/lib/insmos/), or at $INSMOS_PARITY_BIN; the tests
skip, saying so, when none is built.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
TRAIN = REPO / "training" / "train.py"
CANDIDATES = [
    REPO / "build-core" / "insmos_parity",
    REPO / "build" / "insmos" / "devel" / "lib" / "insmos" / "insmos_parity",
    REPO / "install" / "insmos" / "lib" / "insmos" / "insmos_parity",
    REPO / "install" / "lib" / "insmos" / "insmos_parity",
]


def parity_binary() -> Path | None:
    env = os.environ.get("INSMOS_PARITY_BIN")
    if env:
        return Path(env) if Path(env).is_file() else None
    found = [p for p in CANDIDATES if p.is_file() and os.access(p, os.X_OK)]
    # the most recently built one (both builds may exist)
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


@pytest.fixture(scope="module")
def binary() -> Path:
    b = parity_binary()
    if b is None:
        where = os.environ.get("INSMOS_PARITY_BIN") or ", ".join(str(p.relative_to(REPO)) for p in CANDIDATES)
        pytest.skip(f"insmos_parity is not built (looked for {where}); run scripts/build.sh --core-only or scripts/build.sh")
    return b


def run(cmd, **kw) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, **kw)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def simulate(root: Path, sensor: str, scans: int, seed: int) -> Path:
    run([sys.executable, TRAIN, "simulate", "--out", root, "--scans", scans, "--sensor", sensor, "--seed", seed, "--quiet"])
    return root / "sequences" / "00"


@pytest.fixture(scope="module")
def vlp16_sequence(tmp_path_factory) -> Path:
    return simulate(tmp_path_factory.mktemp("parity_vlp16"), "vlp16", 12, 2)


def make_case(tmp: Path, sequence: Path, config: str, overrides=(), scan: int = 4, first: int = 2,
              cli: bool = True) -> dict:
    """Model (random weights, BN statistics, detecting head) + window, then the fixtures: by the
    CLI (`train.py export --fixtures`), or, with cli=False (models without the fusion module,
    which that command cannot write: make_parity_case.write_fixtures_like_the_cli), by the helper.

    The window of `scan` after the history first .. scan-1 (3 scans: the Python reference is slow)."""
    case = tmp / "case"
    cmd = [sys.executable, HERE / "make_parity_case.py", "--config", config, "--sequence", sequence,
           "--scan", scan, "--first", first, "--out", case]
    if overrides:
        cmd += ["--set", *overrides]
    if not cli:
        cmd += ["--fixtures", tmp / "fixtures"]
    run(cmd)
    exported = case / "exported" / "model.json"
    if cli:
        run([sys.executable, TRAIN, "export", "--checkpoint", case / "model.json", "--out", exported,
             "--fixtures", tmp / "fixtures", "--sequence", sequence, "--scan", scan, "--first", first])
    return dict(model=exported, fixtures=tmp / "fixtures" / "fixtures.safetensors",
                window=case / "window.safetensors", tmp=tmp)


def check(binary: Path, case: dict, threads: int = 1, use_window: bool = True) -> dict:
    report = case["tmp"] / f"report_{threads}_{int(use_window)}.json"
    cmd = [binary, "--model", case["model"], "--fixtures", case["fixtures"], "--threads", threads, "--json", report]
    if use_window:
        cmd += ["--window", case["window"]]
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    print(proc.stdout)
    assert proc.returncode == 0, f"C++ and Python differ (exit {proc.returncode}):\n{proc.stdout}\n{proc.stderr}"
    result = json.loads(report.read_text())
    assert result["pass"]
    return result


def assert_stages(result: dict, names) -> None:
    tensors = result["tensors"]
    for name in names:
        assert name in tensors, f"{name} was not compared"
        assert tensors[name]["pass"], tensors[name]


MOTION = ["input.coords4d", "input.point_site4d", "motion_net.stem", "motion_net.down.0", "motion_net.down.1",
          "motion_net.down.2", "motion_net.up.0", "motion_net.up.1", "motion_net.up.2", "motion_net.out",
          "motion.point_logits", "output.logits"]
DETECTOR = ["detector.input", "detector.point_voxel", "detector.encoder.conv_input", "detector.encoder.conv1",
            "detector.encoder.conv2", "detector.encoder.conv3", "detector.encoder.conv4", "detector.encoder.conv_out",
            "detector.bev", "detector.backbone", "detector.head.0", "detector.head.1", "detector.boxes"]
FUSION = ["fusion.inv_out", "fusion.fuse8", "fusion.fuse4", "fusion.fuse2", "fusion.fuse1", "fusion.up1",
          "fusion.refine", "fusion.final", "fusion.classifier"]


def expand(names):
    """Sparse module names -> their .coords and .feats entries."""
    out = []
    for n in names:
        if n.startswith(("motion_net.", "fusion.", "detector.encoder.")) or n == "detector.input":
            out += [n + ".coords", n + ".feats"]
        else:
            out.append(n)
    return out


# tiny-stream: causal 3x3x3x2 blocks on odometry-frame cells (issue 15, lever 4); C++ runs its
# windowed pass on the fixture's input (the streamed one equals it bit for bit:
# test/core/test_motion_stream.cpp; test/e2e_core compares the streamed pipeline with Python's).
@pytest.fixture(scope="module", params=["tiny", "tiny-stream"])
def tiny_case(request, tmp_path_factory, vlp16_sequence) -> dict:
    case = make_case(tmp_path_factory.mktemp(request.param), vlp16_sequence, request.param)
    case["odometry"] = json.loads(case["model"].read_text())["config"]["motion_net"].get("frame") == "odometry"
    return case


def test_tiny_from_the_window(binary, tiny_case):
    if tiny_case["odometry"]:
        pytest.skip("window.safetensors holds the aligned window; an odometry-frame model reads each scan's own "
                    "cells, which only the fixture input carries (the next test)")
    result = check(binary, tiny_case)
    assert_stages(result, expand(MOTION + DETECTOR + FUSION))
    assert result["boxes"] > 5, "the parity case should detect boxes (make_parity_case.tune_head)"


def test_tiny_from_the_fixture_input_with_two_threads(binary, tiny_case):
    result = check(binary, tiny_case, threads=2, use_window=False)
    assert_stages(result, expand(MOTION + DETECTOR + FUSION))


def test_lite(binary, tmp_path, vlp16_sequence):
    result = check(binary, make_case(tmp_path, vlp16_sequence, "lite"))
    assert_stages(result, expand(MOTION + DETECTOR + FUSION))


def test_motion_net_only(binary, tmp_path, vlp16_sequence):
    case = make_case(tmp_path, vlp16_sequence, "tiny", ["detector.enabled=false", "fusion.enabled=false"], cli=False)
    result = check(binary, case)
    assert_stages(result, expand(MOTION))
    assert result["boxes"] == 0
    assert not any(n.startswith(("detector.", "fusion.")) and n != "detector.boxes" for n in result["tensors"])


@pytest.mark.slow
def test_detector_without_fusion_and_partial_pyramid(binary, tmp_path, vlp16_sequence):
    case = make_case(tmp_path / "nofusion", vlp16_sequence, "tiny", ["fusion.enabled=false"], cli=False)
    result = check(binary, case)
    assert_stages(result, expand(MOTION + DETECTOR))
    assert not any(n.startswith("fusion.") for n in result["tensors"])
    case = make_case(tmp_path / "levels", vlp16_sequence, "tiny", ["fusion.instance_levels=[8,1]", "detector.peak_kernel=0"])
    assert_stages(check(binary, case), expand(MOTION + DETECTOR + FUSION))


@pytest.mark.slow
def test_lite_on_an_hdl64_window(binary, tmp_path_factory):
    sequence = simulate(tmp_path_factory.mktemp("parity_hdl64"), "hdl64", 8, 4)
    case = make_case(tmp_path_factory.mktemp("lite_hdl64"), sequence, "lite", scan=7, first=5)
    result = check(binary, case, threads=2)
    assert_stages(result, expand(MOTION + DETECTOR + FUSION))
