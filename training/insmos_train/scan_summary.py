"""What a model did on a run of scans without (or with few) labels: the summary that ``train.py report
--real`` writes for every real sequence and ``scripts/demo_run.py`` prints for a bag played through
the node, from the same per-scan files (``predictions/*.label``, ``boxes/*.txt``, optionally
``timing.json``), so that the two can be compared line by line.

* moving share per scan, the warm-up scans (the first N - 1, whose window is not full yet: the
  network calls far more moving there) and the full-window scans apart;
* boxes per scan by class (median, p90) and the moving ones;
* latency per scan (median, p90, max) where the run timed every scan, or the node's mean / max;
* scans expected, answered and dropped (by reason, for the node).

:func:`score_scans` scores the same files against a label folder (``labels/`` ground truth or
``silver_labels/``, where 0 = unsure is skipped like every unlabeled point) scan by scan: moving
IoU over the scans taken together, and the false moving points a scan (moving called on points
labelled static) whose median is the figure issue 17 asks to bring down.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .data.boxes import CLASS_NAMES, read_boxes
from .data.kitti import MOS_MOVING, mos_class, read_label
from .metrics import MovingIoU


@dataclass
class ScanRecord:
    """One answered scan, as written to the per-scan files."""

    frame: str
    points: int
    moving: int
    boxes: dict = field(default_factory=dict)  # class name -> boxes of that class
    moving_boxes: int = 0
    ms: float | None = None  # the run's total time for this scan, where it timed every scan

    @property
    def share(self) -> float:
        return self.moving / self.points if self.points else float("nan")


def predicted_moving(run_dir, frame: str) -> np.ndarray:
    """The moving mask a run wrote for a frame (``predictions/NNNNNN.label``)."""
    return mos_class(read_label(Path(run_dir) / "predictions" / f"{frame}.label")[0]) == MOS_MOVING


def read_records(run_dir, frames=None) -> list[ScanRecord]:
    """Records of the scans a run wrote (all of ``predictions/``, or the given frames, in order)."""
    run_dir = Path(run_dir)
    if frames is None:
        frames = sorted(p.stem for p in (run_dir / "predictions").glob("*.label"))
    timing = run_dir / "timing.json"
    ms = {}
    if timing.exists():
        ms = {t["frame"]: float(t["total"]) for t in json.loads(timing.read_text()).get("scans", []) if "total" in t}
    records = []
    for frame in frames:
        moving = predicted_moving(run_dir, frame)
        box_file = run_dir / "boxes" / f"{frame}.txt"
        boxes = read_boxes(box_file) if box_file.exists() else None
        counts = {} if boxes is None else {name: int((boxes["labels"] == c).sum()) for c, name in enumerate(CLASS_NAMES)}
        records.append(ScanRecord(frame, len(moving), int(moving.sum()), counts,
                                  0 if boxes is None else int(boxes["moving"].sum()), ms.get(frame)))
    return records


def window_of(model) -> int:
    """The model's N (scans in its window): its first N - 1 scans are the warm-up."""
    from .export import load_any

    path = Path(model)
    if path.suffix == ".json":
        return int(json.loads(path.read_text())["config"]["window"]["n_scans"])
    return int(load_any(model).cfg["window"]["n_scans"])


def _stats(values) -> dict:
    v = np.asarray(values, np.float64)
    if not v.size:
        return dict(n=0)
    return dict(n=int(v.size), median=float(np.median(v)), p90=float(np.percentile(v, 90)),
                min=float(v.min()), max=float(v.max()))


def summarize(records: list[ScanRecord], window: int, expected: int | None = None, dropped: dict | None = None,
              latency: dict | None = None, positions: list[int] | None = None) -> dict:
    """The summary of answered scans in the order they were answered. ``window``: the model's N;
    ``positions``: each answered scan's index in the input (the bag, the sequence; default: every
    scan answered, 0, 1, 2, ...): those before N - 1 are the warm-up (a node that skips scans it
    cannot keep up with still puts them in the window, so its window is full from the input's scan
    N - 1 on); ``expected``: scans there were; ``dropped``: reason -> count (the node's
    diagnostics); ``latency``: name -> the node's "mean / max" text, for runs that did not time
    every scan."""
    warm = max(int(window) - 1, 0)
    positions = list(range(len(records))) if positions is None else [int(p) for p in positions]
    if len(positions) != len(records):
        raise ValueError(f"summarize: {len(positions)} positions for {len(records)} answered scans")
    warmup = [r for r, p in zip(records, positions) if p < warm]
    full = [r for r, p in zip(records, positions) if p >= warm]
    timed = [r.ms for r in records if r.ms is not None]
    classes = {name: _stats([r.boxes.get(name, 0) for r in records]) for name in CLASS_NAMES}
    return dict(
        scans=len(records), expected=expected, window=int(window), warmup_scans=len(warmup),
        every_scan_answered=positions == list(range(len(records))),
        dropped=dict(dropped or {}),
        points=_stats([r.points for r in records]),
        share_warmup=_stats([r.share for r in warmup]),
        share_full=_stats([r.share for r in full]),
        boxes=classes if any(r.boxes for r in records) else {},
        moving_boxes=_stats([r.moving_boxes for r in records]),
        ms=_stats(timed) if len(timed) == len(records) and timed else None,
        latency=dict(latency or {}),
    )


def _pct(s: dict) -> str:
    if not s.get("n"):
        return "none"
    return (f"median {100 * s['median']:.2f} %, p90 {100 * s['p90']:.2f} %, "
            f"{100 * s['min']:.2f}–{100 * s['max']:.2f} % ({s['n']} scans)")


def _count(s: dict) -> str:
    return f"{s['median']:g} / {s['p90']:.0f}" if s.get("n") else "–"


def format_summary(summary: dict) -> str:
    """The summary as the lines demo_run.py prints and the report quotes."""
    n, warm = summary["scans"], summary["warmup_scans"]
    expected = summary["expected"]
    dropped = sum(int(v) for v in summary["dropped"].values())
    reasons = ", ".join(f"{k} {v}" for k, v in summary["dropped"].items() if int(v))
    lines = [f"scans: {expected if expected is not None else '?'} expected, {n} answered, {dropped} dropped"
             + (f" ({reasons})" if reasons else "")
             + (f"; points a scan: median {summary['points']['median']:.0f}" if summary["points"].get("n") else "")]
    if summary.get("every_scan_answered", True):
        warm_text, full_text = f"first {warm} answered scans", f"scans {warm}..{n - 1}"
    else:  # the node skipped scans: the window is full from the input's scan N - 1 on
        first = max(summary["window"] - 1, 0)
        warm_text = f"{warm} answered of the input's first {first} scans"
        full_text = f"{n - warm} answered from the input's scan {first} on"
    lines.append(f"moving share, warm-up ({warm_text}, window not yet full of N = "
                 f"{summary['window']}): {_pct(summary['share_warmup'])}")
    lines.append(f"moving share, full window ({full_text}): {_pct(summary['share_full'])}")
    if summary["boxes"]:
        lines.append("boxes a scan (median / p90): " + ", ".join(f"{name} {_count(s)}" for name, s in summary["boxes"].items())
                     + f"; moving {_count(summary['moving_boxes'])}")
    ms = summary["ms"]
    if ms:
        lines.append(f"latency a scan (ms): median {ms['median']:.0f}, p90 {ms['p90']:.0f}, max {ms['max']:.0f}")
    for name, text in summary["latency"].items():
        lines.append(f"latency a scan, {name} (ms, mean / max): {text}")
    return "\n".join(lines)


def score_scans(run_dir, seq_dir, label_dir: str, frames) -> dict:
    """A run's moving labels against ``SEQ/label_dir/NNNNNN.label`` on the given frames (those
    without a label file are left out): moving IoU, precision and recall of the scans taken
    together, and per scan the false moving points (called moving, labelled static) and the
    missed ones (labelled moving, not called moving). Unlabeled points (0: unsure) count nowhere."""
    total, per_scan = MovingIoU(), []
    for frame in frames:
        path = Path(seq_dir) / label_dir / f"{frame}.label"
        if not path.exists():
            continue
        truth = mos_class(read_label(path)[0])
        moving = predicted_moving(run_dir, frame)
        scan = MovingIoU()
        scan.add(moving, truth)
        total.merge(scan)
        per_scan.append(dict(frame=frame, iou=scan.iou, false_moving=scan.fp,
                             missed=scan.fn, true_moving=scan.tp + scan.fn))
    fp = [s["false_moving"] for s in per_scan]
    fn = [s["missed"] for s in per_scan]
    return dict(total.as_dict(), scans=len(per_scan), per_scan=per_scan,
                false_moving_median=float(np.median(fp)) if fp else float("nan"),
                missed_median=float(np.median(fn)) if fn else float("nan"))
