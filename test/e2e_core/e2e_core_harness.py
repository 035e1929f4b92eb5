"""What the C++-core end-to-end tests share: where the built binaries are, and test data (a
simulated sequence, random-weight models). The fixtures are in conftest.py; this module has its own
name so that it never collides with test/e2e's or training/tests' helpers.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TRAIN = [sys.executable, str(REPO / "training" / "train.py")]

# Where scripts/build.sh puts the ROS-free tools and the gtest binary: core-only (plain CMake),
# colcon's build space, colcon's install space (tools only).
BINARY_DIRS = [REPO / "build-core", REPO / "build" / "insmos" / "devel" / "lib" / "insmos",
               REPO / "install" / "insmos" / "lib" / "insmos"]


def find_binary(name: str) -> Path | None:
    """$INSMOS_CORE_BIN_DIR/name, else the most recently built of BINARY_DIRS/name."""
    env = os.environ.get("INSMOS_CORE_BIN_DIR")
    if env:
        path = Path(env) / name
        return path if path.exists() else None
    found = [d / name for d in BINARY_DIRS if (d / name).is_file() and os.access(d / name, os.X_OK)]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def missing_binary_reason(name: str) -> str:
    where = os.environ.get("INSMOS_CORE_BIN_DIR") or ", ".join(str(d.relative_to(REPO)) for d in BINARY_DIRS)
    return f"{name} is not built (looked in {where}; run scripts/build.sh or scripts/build.sh --core-only)"


def run_checked(cmd, timeout: float, env: dict | None = None) -> subprocess.CompletedProcess:
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, env=env)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, cmd))} exited {proc.returncode}\n--- stdout\n{proc.stdout[-4000:]}"
                             f"\n--- stderr\n{proc.stderr[-4000:]}")
    return proc


# Per class (Car, Pedestrian, Cyclist) a min_box_score that splits the lively model's boxes on
# core_data's scans (their scores run from the detector's 0.1 to ~0.12): some answered, some held
# back, moving car boxes (scores ~0.1007-0.1019) among those answered; each threshold lies >= 1e-4
# (the C++/Python score tolerance) from every score there.
LIVELY_MIN_BOX_SCORE = (0.1005, 0.1, 0.1055)


def make_lively_model(out_json: Path, config: str = "tiny", seed: int = 0) -> Path:
    """A random-weight model whose outputs exercise everything downstream of the network.

    An untrained model's heatmap logits vary by ~1e-4 around the prior -log(99), so it never finds
    a box, and then the refinement and the box files have nothing to compare. Here the heatmap
    weights are scaled by 5000 and the prior raised to 0.08: a few boxes a scan near objects, with
    scores spread around the 0.1 threshold; about a quarter of the points come out moving, so
    boxes with a moving share above alpha0 and moving boxes matched over past scans occur.
    """
    import torch

    sys.path.insert(0, str(REPO / "training"))
    from insmos_train.config import load_config
    from insmos_train.export import export_model
    from insmos_train.network import InsMOS

    torch.manual_seed(seed)
    model = InsMOS(load_config(config)).eval()
    with torch.no_grad():
        model.detector.head.heatmap.weight.mul_(5000.0)
        model.detector.head.heatmap.bias.fill_(math.log(0.08 / 0.92))
        model.fusion.classifier.linear.bias.zero_()
    json_path, _ = export_model(model, out_json, dict(note=f"lively random weights ({config}, seed {seed}) for tests"))
    return json_path


def with_decision(model_json: Path, out_json: Path, decision: dict) -> Path:
    """A copy of an exported model's .json (same folder, same weights) with another decision rule."""
    return with_config(model_json, out_json, "decision", decision)


def with_config(model_json: Path, out_json: Path, section: str, values) -> Path:
    """A copy of an exported model's .json (same folder, same weights) with config[section]
    replaced (a dict section is updated key by key)."""
    header = json.loads(Path(model_json).read_text())
    if isinstance(values, dict) and isinstance(header["config"].get(section), dict) and section != "decision":
        header["config"][section].update(values)
    else:
        header["config"][section] = values
    out_json = Path(model_json).parent / Path(out_json).name
    out_json.write_text(json.dumps(header, indent=1) + "\n")
    return out_json
