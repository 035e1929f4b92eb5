"""scripts/bench_compare.py: the per-stage table of a benchmark run, with the previous release."""
import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_compare.py"


@pytest.fixture(scope="module")
def bench_compare():
    spec = importlib.util.spec_from_file_location("bench_compare", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def timing(tmp_path, name, total, frames=range(12), motion=None):
    scans = [dict(frame=f, points=1000, window=1.0, network=total - 2, refinement=1.0, total=total,
                  **({} if motion is None else dict(motion_net=motion))) for f in frames]
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(dict(scans=scans, n_scans=10, threads=2, refine=True, model="m.json")))
    return path


def test_the_table_compares_with_the_previous_release_and_pytorch(tmp_path, bench_compare, capsys):
    args = ["--cpp", timing(tmp_path, "cpp", 50.0, motion=20.0), "--python", timing(tmp_path, "py", 200.0),
            "--baseline", timing(tmp_path, "prev", 100.0, motion=80.0), "--docs", tmp_path / "B.md", "--key", "k"]
    assert bench_compare.main([str(a) for a in args]) == 0
    out = capsys.readouterr().out
    assert "| stage (median ms a scan) | C++ core | previous C++ | this / previous | PyTorch | C++ / PyTorch |" in out
    assert "| total | 50.0 | 100.0 | 0.500 | 200.0 | 0.250 |" in out
    assert "|   of network: MotionNet | 20.0 | 80.0 | 0.250 | — | — |" in out
    assert "<!-- bench:k -->" in (tmp_path / "B.md").read_text()


def test_runs_over_other_scans_are_refused(tmp_path, bench_compare):
    args = ["--cpp", timing(tmp_path, "cpp", 50.0), "--python", timing(tmp_path, "py", 200.0),
            "--baseline", timing(tmp_path, "prev", 100.0, frames=range(1, 13))]
    with pytest.raises(SystemExit, match="different scans"):
        bench_compare.main([str(a) for a in args])
