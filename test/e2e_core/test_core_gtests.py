"""Runs the Segmenter gtests of insmos_core_tests (test/core/test_segmenter.cpp) with a model: they
need INSMOS_TEST_MODEL and skip without it, so `colcon test` / ctest alone skip them; this is
where scripts/test.sh runs them, once with an untrained tiny model (no boxes) and once with a
'lively' one (boxes, refinement at work)."""
from __future__ import annotations

import os
import re

import pytest

from e2e_core_harness import run_checked


@pytest.mark.parametrize("model", ["tiny", "lively"])
def test_segmenter_gtests_with_a_model(core_tests_bin, core_data, model):
    env = dict(os.environ, INSMOS_TEST_MODEL=str(core_data[model]))
    proc = run_checked([core_tests_bin, "--gtest_filter=Segmenter.*", "--gtest_color=no"], timeout=900, env=env)
    out = proc.stdout
    ran = re.search(r"\[==========\] (\d+) tests? from", out)
    assert ran and int(ran.group(1)) >= 8, out[-3000:]
    assert "[  SKIPPED ]" not in out, out[-3000:]
    assert re.search(r"\[  PASSED  \] \d+ tests?\.", out), out[-3000:]
