"""``train.py report``: the tables and pictures of docs/RESULTS.md, regenerated from models and data.

Every number in the report comes from running the models here: Python predictions
(``predict_sequence``), C++ predictions (``insmos_offline``, when built), and ``evaluate``.
Predictions are cached under ``--work`` by (model file, sequence, refine, engine), so a rerun
only computes what changed.
"""
from __future__ import annotations

import datetime
import hashlib
import json
import subprocess
from pathlib import Path

import numpy as np

from .data.boxes import CLASS_NAMES, read_boxes
from .data.kitti import Sequence, mos_class, read_label
from .evaluate import evaluate
from .predict import predict_sequence

ABLATION_ROWS = [  # (run folder name, description); the paper's Table IV
    ("ablation_motion_only", "MotionNet only"),
    ("ablation_no_instances", "+ detection and fusion, no instances"),
    ("ablation_1_instance", "+ 1 instance layer"),
    ("ablation_4_instances", "+ 4 instance layers (N = 10, Δt = 0.1 s)"),
    ("ablation_n5", "4 instance layers, N = 5"),
    ("ablation_dt02", "4 instance layers, Δt = 0.2 s"),
]


def _key(*parts) -> str:
    return hashlib.sha256("|".join(str(p) for p in parts).encode()).hexdigest()[:16]


def _model_stamp(model) -> str:
    p = Path(model)
    return f"{p.resolve()}:{p.stat().st_mtime_ns}"


def predictions(model, sequence, work: Path, refine=True, engine="python", offline=None, last=None) -> Path:
    """Folder with predictions/ and boxes/ of a model on a sequence (computed once)."""
    out = work / "predictions" / _key(_model_stamp(model), Path(sequence).resolve(), refine, engine, last)
    if (out / "timing.json").exists():
        return out
    if engine == "python":
        predict_sequence(model, sequence, out, refine=refine, last=last, progress=False)
    else:
        cmd = [str(offline), "--model", str(model), "--sequence", str(sequence), "--out", str(out)]
        if not refine:
            cmd.append("--no-refine")
        if last is not None:
            cmd += ["--last", str(last)]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    return out


def _fmt(v, digits=3) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def _merged_iou(results: list[dict]) -> float:
    tp = sum(r["tp"] for r in results)
    fp = sum(r["fp"] for r in results)
    fn = sum(r["fn"] for r in results)
    return tp / max(tp + fp + fn, 1)


def _timing(folder: Path) -> float:
    return json.loads((folder / "timing.json").read_text()).get("median_total_ms") or float("nan")


def test_table(model, sequences, work, offline) -> tuple[str, dict]:
    rows, merged = [], {"python": [], "cpp": [], "python_norefine": []}
    for seq in sequences:
        py = evaluate(predictions(model, seq, work), seq)
        py_raw = evaluate(predictions(model, seq, work, refine=False), seq)
        merged["python"].append(py)
        merged["python_norefine"].append(py_raw)
        cpp = None
        if offline:
            cpp = evaluate(predictions(model, seq, work, engine="cpp", offline=offline), seq)
            merged["cpp"].append(cpp)
        name = Path(seq).name
        rows.append(f"| {name} ({_scenario(seq)}) | {py['scans']} | {_fmt(py_raw['moving_iou'])} | "
                    f"{_fmt(py['moving_iou'])} | {_fmt(cpp['moving_iou']) if cpp else '–'} | "
                    f"{_fmt(py['precision'])} | {_fmt(py['recall'])} |")
    total = (f"| **all** | {sum(r['scans'] for r in merged['python'])} | "
             f"**{_fmt(_merged_iou(merged['python_norefine']))}** | **{_fmt(_merged_iou(merged['python']))}** | "
             f"**{_fmt(_merged_iou(merged['cpp'])) if merged['cpp'] else '–'}** | | |")
    header = ("| test sequence | scans | IoU, network (Python) | IoU, + refinement (Python) | "
              "IoU, + refinement (C++) | precision | recall |\n|---|---|---|---|---|---|---|")
    return "\n".join([header, *rows, total]), merged


def ap_table(merged_python: list[dict]) -> str:
    """BEV AP per class over all test scans (scan-level results merged by their counts)."""
    lines = ["| class | BEV AP | true boxes | predicted boxes | IoU threshold |", "|---|---|---|---|---|"]
    from .metrics import AP_IOU

    for name in CLASS_NAMES:
        entries = [r["bev_ap"][name] for r in merged_python if "bev_ap" in r]
        truth = sum(e["truth"] for e in entries)
        predicted = sum(e["predicted"] for e in entries)
        # per-sequence APs weighted by their true boxes (the merged curve would need the raw scores)
        weighted = [(e["ap"], e["truth"]) for e in entries if not np.isnan(e["ap"])]
        ap = sum(a * t for a, t in weighted) / max(sum(t for _, t in weighted), 1) if weighted else float("nan")
        lines.append(f"| {name} | {_fmt(ap)} | {truth} | {predicted} | {AP_IOU[name]} |")
    return "\n".join(lines)


def _scenario(seq) -> str:
    marker = Path(seq) / "simulated.json"
    if marker.exists():
        p = json.loads(marker.read_text())["params"]
        return f"{p['sensor']} {p['scenario']}"
    return "real"


def generalization_table(model, sequences, work) -> str:
    lines = ["| test sequence | sensor, scenario | scans | moving IoU (+ refinement) | network only |", "|---|---|---|---|---|"]
    for seq in sequences:
        r = evaluate(predictions(model, seq, work), seq)
        raw = evaluate(predictions(model, seq, work, refine=False), seq)
        lines.append(f"| {Path(seq).name} | {_scenario(seq)} | {r['scans']} | {_fmt(r['moving_iou'])} | {_fmt(raw['moving_iou'])} |")
    return "\n".join(lines)


def ablation_table(runs_root: Path, sequences, work, last) -> str:
    lines = ["| variant | moving IoU, network | moving IoU, + refinement |", "|---|---|---|"]
    for folder, description in ABLATION_ROWS:
        ckpt = runs_root / folder / "best.pt"
        if not ckpt.exists():
            lines.append(f"| {description} | not trained | |")
            continue
        raw = [evaluate(predictions(ckpt, s, work, refine=False, last=last), s) for s in sequences]
        ref = [evaluate(predictions(ckpt, s, work, refine=True, last=last), s) for s in sequences]
        lines.append(f"| {description} | {_fmt(_merged_iou(raw))} | {_fmt(_merged_iou(ref))} |")
    return "\n".join(lines)


def real_kitti_section(model, seq_dir, work, figures: Path) -> str:
    """What the model predicts on the real scans: IoU on the labelled ones, boxes found."""
    if not Path(seq_dir).is_dir():
        return "The real scans (`../shared/data`) were not found; nothing to report."
    out = predictions(model, seq_dir, work)
    seq = Sequence(seq_dir)
    lines = ["| scan | points | predicted moving | true moving | TP | moving IoU | boxes (Car / Ped / Cyc; moving) |",
             "|---|---|---|---|---|---|---|"]
    for i in range(len(seq)):
        frame = seq.frames[i]
        pred = mos_class(read_label(out / "predictions" / f"{frame}.label")[0]) == 2
        boxes = read_boxes(out / "boxes" / f"{frame}.txt")
        counts = " / ".join(str(int((boxes["labels"] == c).sum())) for c in range(3))
        counts += f"; {int(boxes['moving'].sum())}"
        if seq.has_labels(i):
            truth = seq.mos_labels(i) == 2
            tp = int((pred & truth).sum())
            denom = int((pred | truth).sum())
            lines.append(f"| {frame} | {len(pred)} | {int(pred.sum())} | {int(truth.sum())} | {tp} | "
                         f"{_fmt(tp / denom if denom else float('nan'))} | {counts} |")
        elif i % 10 == 9:
            lines.append(f"| {frame} | {len(pred)} | {int(pred.sum())} | (no labels) | | | {counts} |")
    from .pictures import bev_picture

    frame = seq.frames[min(19, len(seq) - 1)]
    pred = mos_class(read_label(out / "predictions" / f"{frame}.label")[0]) == 2
    bev_picture(figures / "real_kitti_00_000019.png", seq.scan(seq.index(frame))[:, :3], pred,
                read_boxes(out / "boxes" / f"{frame}.txt"), title=f"real SemanticKITTI 00/{frame}: default model")
    return "\n".join(lines) + f"\n\n![real scan](figures/real_kitti_00_000019.png)"


def pictures(model, sequences, work, figures: Path, scans=(60,)) -> list[str]:
    from .pictures import bev_picture

    made = []
    for seq in sequences:
        out = predictions(model, seq, work)
        s = Sequence(seq)
        for i in scans:
            if i >= len(s):
                continue
            frame = s.frames[i]
            pred = mos_class(read_label(out / "predictions" / f"{frame}.label")[0]) == 2
            name = f"sim_{Path(seq).name}_{frame}.png"
            bev_picture(figures / name, s.scan(i)[:, :3], pred, read_boxes(out / "boxes" / f"{frame}.txt"),
                        title=f"simulated {_scenario(seq)} {Path(seq).name}/{frame}: prediction (red moving)",
                        truth=s.mos_labels(i))
            made.append(name)
    return made


def write_report(model, data_root, out_md, work, figures, offline=None, ablation_runs=None, real_kitti=None,
                 ablation_scans=80, training_notes="") -> Path:
    data_root, work, figures = Path(data_root), Path(work), Path(figures)
    test = sorted(str(p) for p in (data_root / "test" / "sequences").iterdir())
    general = sorted(str(p) for p in (data_root / "generalization" / "sequences").iterdir()) \
        if (data_root / "generalization").is_dir() else []
    table, merged = test_table(model, test, work, offline)
    parts = [f"# Results\n\nGenerated by `train.py report` on {datetime.date.today().isoformat()} "
             f"for `{Path(model).name}`; every number below was computed by that command.\n",
             training_notes,
             "## Moving IoU on the simulated test sequences\n", table, "",
             "## Box detection (BEV AP on the test sequences)\n", ap_table(merged["python"]), ""]
    if ablation_runs:
        parts += ["## Ablation (the shape of the paper's Table IV)\n",
                  f"Each variant trained with the same budget (see below), evaluated on the first "
                  f"{ablation_scans} scans of every test sequence.\n",
                  ablation_table(Path(ablation_runs), test, work, ablation_scans - 1), ""]
    if general:
        parts += ["## Generalisation to other sensors (trained on hdl64 only, no fine-tuning)\n",
                  generalization_table(model, general, work), ""]
    if real_kitti:
        parts += ["## The real SemanticKITTI scans in ../shared/data\n", real_kitti_section(model, real_kitti, work, figures), ""]
    made = pictures(model, test, work, figures)
    parts += ["## Pictures\n", "Bird's-eye views (±40 m): red = moving points correctly found, orange = moving "
              "points missed, purple = static points called moving, grey = static; boxes red = moving, "
              "cyan = static.\n"] + [f"![{m}](figures/{m})" for m in made]
    out_md = Path(out_md)
    out_md.write_text("\n".join(parts) + "\n")
    return out_md
