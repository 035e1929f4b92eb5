"""The runner and cache of ``train.py report`` (report.py writes the page from what it returns).

Predictions are run here, Python (``predict_sequence``) or C++ (``insmos_offline``), and cached
under ``--work`` by (model file, sequence, engine, the code that ran it: the ``insmos_train``
sources or the ``insmos_offline`` binary), so a rerun only computes what changed, and a change of
the code (the refinement, say) is never answered from an older run.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import json
import os
import subprocess
import time
from pathlib import Path

from .data.kitti import Sequence, mos_class, read_label
from .evaluate import counted_scans, label_folder
from .export import export_model, load_any
from .predict import predict_sequence


def key(*parts) -> str:
    return hashlib.sha256("|".join(str(p) for p in parts).encode()).hexdigest()[:16]


def model_stamp(model) -> str:
    p = Path(model)
    return f"{p.resolve()}:{p.stat().st_mtime_ns}"


def inference_sources(entry: str = "predict.py") -> list[Path]:
    """predict.py (or another entry module: baseline.py) and every insmos_train module it imports,
    directly or not (the relative imports of the package, read with ast), and the native kernel's
    source: what a prediction runs."""
    package = Path(__file__).resolve().parent
    seen, todo = set(), [package / entry]
    while todo:
        f = todo.pop()
        if f in seen or not f.exists():
            continue
        seen.add(f)
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level:
                base = f.parent
                for _ in range(node.level - 1):
                    base = base.parent
                stem = base.joinpath(*node.module.split(".")) if node.module else base
                todo += [stem.with_suffix(".py"), stem / "__init__.py"]
                todo += [stem / f"{a.name}.py" for a in node.names]  # `from . import x`
    return sorted(seen) + sorted(package.glob("*.cpp"))


@functools.lru_cache(maxsize=None)
def python_code_stamp(entry: str = "predict.py") -> str:
    """A hash of the sources a Python prediction runs (edits elsewhere, report.py say, keep the cache)."""
    h = hashlib.sha256()
    for f in inference_sources(entry):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:16]


def code_stamp(engine: str, offline) -> str:
    if engine == "python":
        return python_code_stamp()
    st = Path(offline).resolve().stat()
    return f"{Path(offline).resolve()}:{st.st_mtime_ns}:{st.st_size}"


def predictions(model, sequence, work: Path, refine=True, engine="python", offline=None, last=None) -> Path:
    """Folder with predictions/ (and boxes/) of a model on a sequence (computed once).

    Both engines write the labels before refinement in the same pass (``network/``), so asking
    for refine=False after refine=True (or the other way round) costs nothing more.
    """
    out = work / "predictions" / key(model_stamp(model), Path(sequence).resolve(), engine + "+network", last,
                                     code_stamp(engine, offline))
    if not (out / "timing.json").exists():
        with recorded_run(out, engine):
            if engine == "python":
                predict_sequence(model, sequence, out, refine=True, last=last, progress=False, network_dir=out / "network")
            else:
                cmd = [str(offline), "--model", str(model), "--sequence", str(sequence), "--out", str(out),
                       "--network-out", str(out / "network"), "--quiet"]
                if last is not None:
                    cmd += ["--last", str(last)]
                subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out if refine else out / "network"


class recorded_run:
    """Writes OUT/run.json around a computation: the engine, the machine's CPUs and load average
    before and after, the seconds it took. The report quotes it beside the timings, which are
    those of that run (a cached one may be days old, or have shared the CPU with other work)."""

    def __init__(self, out: Path, engine: str):
        self.out, self.engine = Path(out), engine

    def __enter__(self):
        self.start, self.load = time.time(), os.getloadavg()[0]
        return self

    def __exit__(self, kind, value, tb):
        if kind is None and self.out.is_dir():  # a run that wrote nothing has nothing to describe
            info = dict(engine=self.engine, cpus=os.cpu_count(), load_before=round(self.load, 2),
                        load_after=round(os.getloadavg()[0], 2), seconds=round(time.time() - self.start, 1),
                        date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(self.start)))
            (self.out / "run.json").write_text(json.dumps(info) + "\n")
        return False


def run_info(out: Path) -> dict | None:
    path = Path(out) / "run.json"
    return json.loads(path.read_text()) if path.exists() else None


def baseline_predictions(sequence, work: Path, last=None) -> Path:
    """Folder with predictions/ of the training-free free-space baseline (``train.py baseline``,
    its default settings) on a sequence, computed once per baseline code."""
    from .baseline import baseline_sequence

    out = work / "baseline" / key(Path(sequence).resolve(), last, python_code_stamp("baseline.py"))
    if not (out / "run.json").exists():
        with recorded_run(out, "python baseline"):
            baseline_sequence(sequence, out, last=last, progress=False)
    return out


def exported(checkpoint, work: Path) -> Path:
    """The C++ core loads exported models only: checkpoint -> WORK/models/<key>.json (once)."""
    out = work / "models" / f"{key(model_stamp(checkpoint))}.json"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        export_model(load_any(checkpoint), out)
    return out


def engine_run(model, work, offline) -> dict:
    """Where the C++ core is built, the long evaluations run on it (it gives the Python labels,
    test/e2e_core), on an exported copy of the model."""
    if offline:
        return dict(model=exported(model, work) if str(model).endswith(".pt") else model, engine="cpp", offline=offline)
    return dict(model=model, engine="python")


def labelled_predictions(model, sequences, work, last=None, first=0):
    """Yields (sequence, scan index, network moving mask, refined moving mask) for every counted
    scan of the cached Python predictions."""
    for seq_dir in sequences:
        seq = Sequence(seq_dir)
        refined, network = predictions(model, seq_dir, work, last=last), predictions(model, seq_dir, work, refine=False, last=last)
        for frame, i in counted_scans(label_folder(refined), seq, first):
            yield seq, i, *(mos_class(read_label(folder / "predictions" / f"{frame}.label")[0]) == 2
                            for folder in (network, refined))
