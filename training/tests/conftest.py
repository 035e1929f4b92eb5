"""Shared fixtures: the real scans in ../shared/data (tests skip without them) and small simulated
sequences made once per test session."""
import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def shared_data_dir() -> Path:
    return Path(os.environ.get("INSMOS_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def kitti_seq00():
    seq = shared_data_dir() / "semantickitti_seq00_0-39" / "sequences" / "00"
    if not (seq / "velodyne").is_dir():
        pytest.skip(f"real SemanticKITTI scans not found at {seq}")
    return seq


@pytest.fixture(scope="session")
def kitti_single_frame():
    root = shared_data_dir() / "semantickitti_single_frame"
    if not (root / "velodyne").is_dir():
        pytest.skip(f"real SemanticKITTI single frame not found at {root}")
    return root


@pytest.fixture(scope="session")
def sim_vlp16(tmp_path_factory):
    """A 16-scan urban vlp16 sequence (fast to make and to run a network on)."""
    from insmos_train.sim.simulate import simulate_sequence

    root = tmp_path_factory.mktemp("sim_vlp16")
    return Path(simulate_sequence(root, sequence="00", scans=16, seed=5, sensor="vlp16", scenario="urban", progress=False))


@pytest.fixture(scope="session")
def tiny_cfg():
    from insmos_train.config import load_config

    return load_config("tiny")


def randomise_batch_norm(module, seed=0):
    """Non-trivial eval-mode BatchNorm statistics, so that passes that should agree (pruned and
    full, offline and online, streamed and windowed) could differ if they did not."""
    import torch

    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
