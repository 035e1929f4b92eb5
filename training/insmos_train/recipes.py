"""Data recipes: the simulated sequences the default model is trained, validated and tested on.

``train.py dataset --out ROOT --recipe default`` writes ROOT/<split>/sequences/<XX> for every entry;
sequences already complete (same parameters, and the same sensor look: the profile's fingerprint)
are kept, so the command is idempotent and resumable. A sequence simulated with an older look of
its sensor (a profile whose noise, dropout, intensity, ... changed since) is simulated again, and
said so: training on a look the profile no longer has is never silent.
"""
from __future__ import annotations

import json
import multiprocessing
import time
from pathlib import Path

# split -> [(sequence, scenario, seed, scans, sensor)]
RECIPES = {
    "default": {
        "train": [("00", "urban", 11, 250, "hdl64"), ("01", "urban", 12, 250, "hdl64"),
                  ("02", "urban", 13, 250, "hdl64"), ("03", "highway", 14, 250, "hdl64"),
                  ("04", "highway", 15, 250, "hdl64"), ("05", "parking", 16, 250, "hdl64"),
                  ("06", "parking", 17, 250, "hdl64"), ("07", "intersection", 18, 250, "hdl64")],
        "val": [("08", "urban", 21, 150, "hdl64"), ("09", "intersection", 22, 150, "hdl64")],
        # with val, what `train.py calibrate` chooses the decision rule and refinement settings on;
        # kept out of val so that fit's checkpoint choice stays as it was (docs/TRAINING.md)
        "calibration": [("14", "urban", 23, 150, "hdl64"), ("15", "highway", 24, 150, "hdl64"),
                        ("16", "parking", 25, 150, "hdl64"), ("17", "intersection", 26, 150, "hdl64")],
        "test": [("10", "urban", 31, 150, "hdl64"), ("11", "highway", 32, 150, "hdl64"),
                 ("12", "parking", 33, 150, "hdl64"), ("13", "intersection", 34, 150, "hdl64")],
        # a second hdl64 test split, added (2026-12-14) after every choice of the shipped model and
        # its calibration, some of which had looked at "test": the report's untouched estimate
        "test2": [("30", "urban", 51, 150, "hdl64"), ("31", "highway", 52, 150, "hdl64"),
                  ("32", "parking", 53, 150, "hdl64"), ("33", "intersection", 54, 150, "hdl64")],
        "generalization": [("20", "urban", 41, 100, "vlp32"), ("21", "highway", 42, 100, "vlp32"),
                           ("22", "urban", 43, 100, "os128"), ("23", "highway", 44, 100, "os128")],
    },
    # a few short sequences for tests and demos
    "smoke": {
        "train": [("00", "urban", 1, 30, "vlp16"), ("01", "highway", 2, 30, "vlp16")],
        "val": [("08", "urban", 3, 20, "vlp16")],
        "test": [("10", "parking", 4, 20, "vlp16")],
    },
}


def _make(job) -> str:
    from .sim.sensors import get_profile
    from .sim.simulate import simulate_sequence

    root, split, (seq, scenario, seed, scans, sensor) = job
    params = dict(sequence=seq, scenario=scenario, seed=seed, scans=scans, sensor=sensor,
                  sensor_look=get_profile(sensor).fingerprint())
    seq_dir = Path(root) / split / "sequences" / seq
    marker = seq_dir / "simulated.json"
    why = ""
    if marker.exists():
        made = json.loads(marker.read_text()).get("params", {})
        if made == params:
            return f"{split}/{seq}: kept"
        if {k: v for k, v in made.items() if k != "sensor_look"} == {k: v for k, v in params.items() if k != "sensor_look"}:
            why = f" (again: it was simulated with an older look of {sensor})"
    t0 = time.perf_counter()
    simulate_sequence(Path(root) / split, sequence=seq, scans=scans, seed=seed, sensor=sensor, scenario=scenario,
                      progress=False)
    marker.write_text(json.dumps(dict(params=params, seconds=round(time.perf_counter() - t0, 1))) + "\n")
    return (f"{split}/{seq}: {scans} {sensor} {scenario} scans (seed {seed}) in {time.perf_counter() - t0:.0f} s"
            f"{why}")


def make_dataset(root, recipe: str = "default", jobs: int = 1, splits=None) -> list[str]:
    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r} (known: {', '.join(RECIPES)})")
    work = [(str(root), split, entry) for split, entries in RECIPES[recipe].items()
            if splits is None or split in splits for entry in entries]
    if jobs > 1:
        with multiprocessing.get_context("fork").Pool(jobs) as pool:
            done = []
            for line in pool.imap_unordered(_make, work):
                print(line, flush=True)
                done.append(line)
            return done
    done = []
    for job in work:
        done.append(_make(job))
        print(done[-1], flush=True)
    return done
