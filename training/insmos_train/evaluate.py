"""``train.py evaluate``: moving IoU (LiDAR-MOS semantics) and box AP of predictions against a sequence."""
from __future__ import annotations

import json
from pathlib import Path

from .data.boxes import read_boxes
from .data.kitti import Sequence, mos_class, read_label
from .metrics import BevAP, MovingIoU


def evaluate(predictions_dir, sequence_dir, first: int = 0) -> dict:
    """``predictions_dir`` holds ``predictions/*.label`` (or ``labels/*.label``, or the .label files
    directly) and, optionally, ``boxes/*.txt``. Every labelled scan with a prediction counts, except
    those before scan index ``first`` (a warm-up whose windows are still short); a prediction for a
    scan the sequence does not have is an error."""
    predictions_dir = Path(predictions_dir)
    label_dir = predictions_dir
    for sub in ("predictions", "labels"):  # a prediction folder, or a sequence folder itself
        if (predictions_dir / sub).is_dir():
            label_dir = predictions_dir / sub
            break
    box_dir = predictions_dir / "boxes"
    seq = Sequence(sequence_dir)
    iou, ap = MovingIoU(), BevAP()
    scans = with_boxes = 0
    predicted = sorted(p.stem for p in label_dir.glob("*.label"))
    if not predicted:
        raise FileNotFoundError(f"{label_dir}: no .label predictions")
    for frame in predicted:
        if frame not in seq.frames:
            raise ValueError(f"{label_dir / (frame + '.label')}: no scan {frame} in {seq.dir}")
        i = seq.index(frame)
        if i < first or not seq.has_labels(i):
            continue
        semantic, _ = read_label(label_dir / f"{frame}.label")
        iou.add(mos_class(semantic) == 2, seq.mos_labels(i))
        scans += 1
        if (box_dir / f"{frame}.txt").exists():
            ap.add(read_boxes(box_dir / f"{frame}.txt"), seq.boxes(i))
            with_boxes += 1
    result = dict(iou.as_dict(), scans=scans, sequence=str(sequence_dir))
    if with_boxes:
        result["bev_ap"] = ap.as_dict()
    return result


def format_report(result: dict) -> str:
    lines = [f"moving IoU: {result['moving_iou']:.4f}",
             f"precision: {result['precision']:.4f}  recall: {result['recall']:.4f}  "
             f"(TP {result['tp']}, FP {result['fp']}, FN {result['fn']}, {result['scans']} scans)"]
    for name, entry in result.get("bev_ap", {}).items():
        lines.append(f"BEV AP {name}: {entry['ap']:.4f}  ({entry['truth']} true, {entry['predicted']} predicted)")
    return "\n".join(lines)


def dump_json(result: dict) -> str:
    return json.dumps(result, indent=1, default=float)
