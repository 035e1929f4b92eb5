"""Fixtures of the C++-core end-to-end tests (insmos_offline against train.py predict, the Segmenter
gtests with a model): the built binaries and the test data, made once per session."""
from __future__ import annotations

import pytest

from e2e_core_harness import (LIVELY_MIN_BOX_SCORE, TRAIN, find_binary, make_lively_model, missing_binary_reason,
                              run_checked, with_config, with_decision)


def built_binary(name: str):
    """The built tool, or a skip that says where it was looked for."""
    path = find_binary(name)
    if path is None:
        pytest.skip(missing_binary_reason(name))
    return path


@pytest.fixture(scope="session")
def offline_bin():
    return built_binary("insmos_offline")


@pytest.fixture(scope="session")
def core_tests_bin():
    return built_binary("insmos_core_tests")


@pytest.fixture(scope="session")
def core_data(tmp_path_factory):
    """10 simulated 32-beam scans (~46k points each), an untrained tiny model and 'lively' ones (tiny and
    tiny-stream)."""
    root = tmp_path_factory.mktemp("insmos_e2e_core")
    run_checked(TRAIN + ["simulate", "--out", root / "sim", "--scans", "10", "--sensor", "vlp32", "--seed", "3",
                         "--quiet"], timeout=900)
    run_checked(TRAIN + ["init", "--config", "tiny", "--out", root / "model" / "tiny.json"], timeout=600)
    lively = make_lively_model(root / "model" / "lively.json")
    # The same weights under a calibrated-style rule: two-head mean against a threshold (docs/TRAINING.md, "Calibration").
    lively_threshold = with_decision(lively, root / "model" / "lively_threshold.json",
                                     dict(rule="threshold", moving_threshold=0.3, motion_head_weight=0.5))
    # The same weights answering only boxes from a score on (the lively scores lie around 0.1).
    lively_min_box_score = with_config(lively, root / "model" / "lively_min_box_score.json", "detector",
                                       dict(min_box_score=list(LIVELY_MIN_BOX_SCORE)))
    # Streaming MotionNet (causal, odometry frame): the C++ core streams it, Python runs its windowed pass.
    lively_stream = make_lively_model(root / "model" / "lively_stream.json", config="tiny-stream")
    return dict(root=root, sequence=root / "sim" / "sequences" / "00", tiny=root / "model" / "tiny.json",
                lively=lively, lively_threshold=lively_threshold, lively_min_box_score=lively_min_box_score,
                lively_stream=lively_stream)
