"""``train.py predict``: run a model scan by scan over a sequence and write labels, boxes and timings.

Outputs (the same as ``insmos_offline``)::

    OUT/predictions/NNNNNN.label   9 static, 251 moving (every input point, in input order)
    OUT/boxes/NNNNNN.txt           boxes with their moving state (data/boxes.py format)
    OUT/timing.json                per-stage milliseconds per scan
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .data.boxes import write_boxes
from .data.kitti import Sequence, write_prediction
from .export import load_any
from .segmenter import Segmenter


def predict_sequence(model_path, sequence_dir, out_dir, refine=True, first=0, last=None, device="cpu",
                     threads=None, progress=True, network_dir=None, min_box_score: dict | None = None,
                     answer_every: int = 1) -> dict:
    """Writes OUT/predictions/*.label, OUT/boxes/*.txt and OUT/timing.json; with ``network_dir``
    also the labels before refinement (NETWORK_DIR/predictions/*.label) from the same pass, which
    is what --no-refine would give at half the cost of a second run. ``min_box_score`` ({class:
    score}) overrides the model's per-class minimum score of the boxes written. ``answer_every``
    = K answers scans first, first + K, ... only; the others join the window unanswered
    (Segmenter.remember), as in the node when it cannot keep up; only answered scans are written."""
    if int(answer_every) < 1:
        raise ValueError(f"answer_every must be >= 1, got {answer_every}")
    if threads:
        torch.set_num_threads(int(threads))
    model = load_any(model_path)
    seq = Sequence(sequence_dir)
    out_dir = Path(out_dir)
    (out_dir / "predictions").mkdir(parents=True, exist_ok=True)
    (out_dir / "boxes").mkdir(parents=True, exist_ok=True)
    if network_dir is not None:
        network_dir = Path(network_dir)
        (network_dir / "predictions").mkdir(parents=True, exist_ok=True)
    segmenter = Segmenter(model, refine=refine, device=device, min_box_score=min_box_score)
    last = len(seq) - 1 if last is None else min(last, len(seq) - 1)
    timings = []
    for i in tqdm(range(first, last + 1), desc=f"predict {seq.name}", disable=not progress, unit="scan"):
        if (i - first) % int(answer_every):
            segmenter.remember(seq.scan(i), seq.pose(i), seq.time(i))
            continue
        result = segmenter.process(seq.scan(i), seq.pose(i), seq.time(i))
        frame = seq.frames[i]
        write_prediction(out_dir / "predictions" / f"{frame}.label", result.moving)
        if network_dir is not None:
            write_prediction(network_dir / "predictions" / f"{frame}.label", result.network_moving)
        b = result.boxes
        write_boxes(out_dir / "boxes" / f"{frame}.txt", b["boxes"], b["labels"], b["scores"], b["moving"])
        timings.append(dict(frame=frame, points=int(len(result.moving)), dropped_points=int((~result.valid).sum()),
                            **{k: round(v, 3) for k, v in result.timings.items()}))
    summary = dict(model=str(model_path), sequence=str(sequence_dir), refine=refine, answer_every=int(answer_every),
                   scans=timings,
                   median_total_ms=float(np.median([t["total"] for t in timings])) if timings else None)
    (out_dir / "timing.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
