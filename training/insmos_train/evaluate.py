"""``train.py evaluate``: moving IoU (LiDAR-MOS semantics) and box AP of predictions against a sequence."""
from __future__ import annotations

import json
from pathlib import Path

from .data.boxes import read_boxes
from .data.kitti import Sequence, mos_class, read_label
from .metrics import BevAP, MovingIoU


def label_folder(predictions_dir) -> Path:
    """Where the .label files of a prediction folder (or of a sequence folder itself) are."""
    predictions_dir = Path(predictions_dir)
    for sub in ("predictions", "labels"):
        if (predictions_dir / sub).is_dir():
            return predictions_dir / sub
    return predictions_dir


def counted_scans(label_dir, seq: Sequence, first: int = 0, end: int | None = None) -> list[tuple[str, int]]:
    """(frame, scan index) of the predictions that count: labelled scans from index ``first`` on
    (the scans before are a warm-up whose windows are still short), before index ``end`` when
    given. A prediction for a scan the sequence does not have is an error."""
    label_dir = Path(label_dir)
    predicted = sorted(p.stem for p in label_dir.glob("*.label"))
    if not predicted:
        raise FileNotFoundError(f"{label_dir}: no .label predictions")
    counted = []
    for frame in predicted:
        if frame not in seq.frames:
            raise ValueError(f"{label_dir / (frame + '.label')}: no scan {frame} in {seq.dir}")
        i = seq.index(frame)
        if i >= first and (end is None or i < end) and seq.has_labels(i):
            counted.append((frame, i))
    return counted


def evaluate(predictions_dir, sequence_dir, first: int = 0, end: int | None = None) -> dict:
    """``predictions_dir`` holds ``predictions/*.label`` (or ``labels/*.label``, or the .label files
    directly) and, optionally, ``boxes/*.txt``; the scans of :func:`counted_scans` count."""
    label_dir = label_folder(predictions_dir)
    box_dir = Path(predictions_dir) / "boxes"
    seq = Sequence(sequence_dir)
    iou, ap = MovingIoU(), BevAP()
    scans = with_boxes = 0
    for frame, i in counted_scans(label_dir, seq, first, end):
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
        lines.append(f"BEV AP {name}: {entry['ap']:.4f}  ({entry['truth']} true, {entry['predicted']} predicted; "
                     f"{entry['tp']} true positives: precision {entry['precision']:.4f}, recall {entry['recall']:.4f})")
    return "\n".join(lines)


def dump_json(result: dict) -> str:
    return json.dumps(result, indent=1, default=float)
