"""The "Real scans" section of docs/RESULTS.md (``train.py report --real SEQDIR``, repeatable): what
a model does on real, mostly unlabelled sequences, next to the training-free baseline.

Per real sequence: the summary of scan_summary.py (the one the node's demo prints), the moving IoU
on the scans with ground truth (``labels/``), and, where ``silver_labels/`` exist (offline
automatic labels, 0 = unsure), moving IoU and false moving points a scan on the full-window scans,
for the model and for ``train.py baseline``; a BEV picture every 10 scans.

The section sits between two marker comments, so that it can be regenerated on its own (without
a simulated dataset: ``report --only-real``, or no ``--data``) inside a page written by the full
report, everything else left as it is.
"""
from __future__ import annotations

import datetime
import json
import re
from pathlib import Path

import numpy as np

from .data.boxes import read_boxes
from .data.kitti import Sequence, mos_class, read_label
from .report_runs import baseline_predictions, engine_run, predictions, run_info
from .scan_summary import format_summary, predicted_moving, read_records, score_scans, summarize, window_of

BEGIN = "<!-- real-scans:begin (written by `train.py report --real`; regenerate it alone with --only-real) -->"
END = "<!-- real-scans:end -->"
PICTURE_EVERY = 10  # scans between two BEV pictures of a real sequence
SILVER = "silver_labels"


def slug(seq_dir) -> str:
    """A file-name-safe name of a sequence: DATASET_XX for DATASET/sequences/XX."""
    seq_dir = Path(seq_dir).resolve()
    parts = [seq_dir.parent.parent.name, seq_dir.name] if seq_dir.parent.name == "sequences" else [seq_dir.name]
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", "_".join(parts))


def _fmt(v, digits=3) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def _range(frames) -> str:
    return f"{frames[0]}–{frames[-1]}" if len(frames) > 1 else frames[0]


def _score_row(what, scored_on, score) -> str:
    return (f"| {what} | {scored_on} | {score['scans']} | {_fmt(score['moving_iou'])} | {_fmt(score['precision'])} | "
            f"{_fmt(score['recall'])} | {_fmt(score['false_moving_median'], 0)} | {_fmt(score['missed_median'], 0)} |")


def sequence_section(model, seq_dir, work: Path, figures: Path, offline=None, figures_link="figures") -> str:
    """The subsection of one real sequence."""
    seq = Sequence(seq_dir)
    run = engine_run(model, work, offline)
    out = predictions(sequence=seq_dir, work=work, **run)
    window = window_of(model)
    records = read_records(out, seq.frames)
    text = format_summary(summarize(records, window, expected=len(seq)))
    info = run_info(out)
    engine = "the C++ core (`insmos_offline`)" if run["engine"] == "cpp" else "the Python reference (`train.py predict`)"
    timing = (f"Timing from the run that made these predictions: {engine}, {info['date']}, {info['cpus']} CPUs, load "
              f"average {info['load_before']:g} before and {info['load_after']:g} after it (other work shared the "
              "machine)." if info else f"Timing: {engine} (the run's load was not recorded).")
    lines = [f"### {slug(seq_dir)} ({len(seq)} scans, `{seq_dir}`)\n", "```text", text, "```\n", timing + "\n"]

    full = [f for i, f in enumerate(seq.frames) if i >= window - 1]
    truth_frames = [f for i, f in enumerate(seq.frames) if seq.has_labels(i)]
    has_silver = (Path(seq_dir) / SILVER).is_dir()
    scorings = ([("labels", truth_frames, "ground truth `labels/`")] if truth_frames else []) + \
        ([(SILVER, full, f"`{SILVER}/`")] if has_silver and full else [])
    rows = []
    if scorings:
        baseline = baseline_predictions(seq_dir, work)
        for label_dir, frames, name in scorings:
            scored_on = f"{name}, scans {_range(frames)}"
            rows.append(_score_row("model", scored_on, score_scans(out, seq_dir, label_dir, frames)))
            rows.append(_score_row("free-space baseline", scored_on, score_scans(baseline, seq_dir, label_dir, frames)))
    if rows:
        lines += ["| predictions | scored on | scans | moving IoU | precision | recall | false moving points a scan "
                  "(median) | missed moving points a scan (median) |", "|---|---|---|---|---|---|---|---|", *rows, ""]
    if truth_frames:
        per = score_scans(out, seq_dir, "labels", truth_frames)["per_scan"]
        lines += ["Per scan with ground truth (model): " + "; ".join(
            f"{s['frame']} IoU {_fmt(s['iou'])} ({s['true_moving']} moving points, {s['false_moving']} false moving)"
            for s in per) + ".\n"]

    made = []
    for i in range(0, len(seq), PICTURE_EVERY):
        frame = seq.frames[i]
        truth_name = "labels" if seq.has_labels(i) else SILVER if (Path(seq_dir) / SILVER / f"{frame}.label").exists() else None
        truth = None if truth_name is None else mos_class(read_label(Path(seq_dir) / truth_name / f"{frame}.label")[0])
        name = f"real_{slug(seq_dir)}_{frame}.png"
        from .pictures import bev_picture

        bev_picture(figures / name, seq.scan(i)[:, :3], predicted_moving(out, frame), read_boxes(out / "boxes" / f"{frame}.txt"),
                    title=f"real {slug(seq_dir)}/{frame}: {Path(model).name}"
                          + (f", scored against {truth_name}/" if truth_name else ", no labels")
                          + (" (warm-up)" if i < window - 1 else ""),
                    truth=truth, dpi=70)
        made.append(name)
    lines += [" ".join(f"![{m}]({figures_link}/{m})" for m in made), ""]
    return "\n".join(lines)


def real_section(model, real_dirs, work: Path, figures: Path, offline=None, figures_link="figures") -> str:
    """The whole section, markers included."""
    figures.mkdir(parents=True, exist_ok=True)
    window = window_of(model)
    parts = [BEGIN, "## Real scans\n",
             f"Generated by `train.py report --real` on {datetime.date.today().isoformat()} for `{Path(model).name}` "
             f"(its window N = {window}). Every scan of each real sequence is run in order, as the node would; the "
             f"first {window - 1} are its warm-up (the window is not full yet) and are summarised apart. The summary "
             "is the one `scripts/demo_run.py` prints for a bag played through the node (insmos_train/scan_summary.py). "
             "Scores: moving IoU of the scans taken together (LiDAR-MOS semantics: unlabeled points, and the silver "
             "labels' 0 = unsure, are skipped), and per scan the points called moving on things labelled static "
             "(false moving) and the moving points missed, as medians over the scans. `labels/` is ground truth; "
             f"`{SILVER}/` are automatic offline labels (past and future scans; see the data's README), scored on "
             f"the full-window scans only (from scan {window - 1} on). The free-space baseline is `train.py baseline` "
             "(training-free, insmos_train/baseline.py, default settings) on the same scans. Pictures, every "
             f"{PICTURE_EVERY} scans, ±40 m: red = moving found, orange = moving missed, purple = called moving on a "
             "point labelled static or unsure, grey = static; boxes red = moving, cyan = static, letter = class.\n"]
    for seq_dir in real_dirs:
        if not (Path(seq_dir) / "velodyne").is_dir():
            raise FileNotFoundError(f"--real {seq_dir}: no velodyne/ folder (not a KITTI-layout sequence)")
        parts.append(sequence_section(model, seq_dir, work, figures, offline, figures_link))
    parts.append(END)
    return "\n".join(parts)


def replace_section(page: str, section: str) -> str:
    """The page with its real-scans section (between the markers) replaced; appended when it has none."""
    begin, end = page.find(BEGIN), page.find(END)
    if begin < 0 and end < 0:
        return page.rstrip("\n") + "\n\n" + section + "\n"
    if begin < 0 or end < begin:
        raise ValueError(f"the page has a broken real-scans section: one of {BEGIN!r} / {END!r} is missing or out of order")
    return page[:begin] + section + page[end + len(END):]


def update_real_section(out_md, model, real_dirs, work, figures, offline=None) -> Path:
    """Regenerates only the real-scans section of an existing page (or writes a page of it alone)."""
    out_md = Path(out_md)
    section = real_section(model, real_dirs, Path(work), Path(figures), offline,
                           figures_link=figures_link(out_md, Path(figures)))
    page = out_md.read_text() if out_md.exists() else "# Results\n"
    out_md.write_text(replace_section(page, section))
    return out_md


def figures_link(out_md: Path, figures: Path) -> str:
    """The figures folder as the page links it (relative to the page where it can be)."""
    import os

    return os.path.relpath(figures.resolve(), out_md.resolve().parent)
