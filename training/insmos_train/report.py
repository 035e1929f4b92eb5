"""``train.py report``: the tables and pictures of docs/RESULTS.md, regenerated from models and data.

Every number in the report comes from running the models here: Python predictions
(``predict_sequence``), C++ predictions (``insmos_offline``, when built), and ``evaluate``. The
running and the cache of predictions are report_runs.py; this module writes the page.
"""
from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from .data.boxes import CLASS_NAMES, points_in_boxes, read_boxes
from .data.kitti import Sequence, mos_class, read_label
from .decision import Decision
from .evaluate import evaluate
from .report_real import figures_link, real_section
from .report_runs import baseline_predictions, engine_run, labelled_predictions, predictions
from .scan_window import transform_points

ABLATION_ROWS = [  # (run folder name, description); the paper's Table IV
    ("ablation_motion_only", "MotionNet only"),
    ("ablation_no_instances", "+ detection and fusion, no instances"),
    ("ablation_1_instance", "+ 1 instance layer"),
    ("ablation_4_instances", "+ 4 instance layers (N = 10, Δt = 0.1 s)"),
    ("ablation_n5", "4 instance layers, N = 5"),
    ("ablation_dt02", "4 instance layers, Δt = 0.2 s"),
]


def _fmt(v, digits=3) -> str:
    return "–" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.{digits}f}"


def _merged_iou(results: list[dict]) -> float:
    tp = sum(r["tp"] for r in results)
    fp = sum(r["fp"] for r in results)
    fn = sum(r["fn"] for r in results)
    return tp / max(tp + fp + fn, 1)


def test_table(model, sequences, work, offline, last=None, first=0) -> tuple[str, dict]:
    rows, merged = [], {"python": [], "cpp": [], "python_norefine": [], "baseline": []}
    for seq in sequences:
        py = evaluate(predictions(model, seq, work, last=last), seq, first)
        py_raw = evaluate(predictions(model, seq, work, refine=False, last=last), seq, first)
        base = evaluate(baseline_predictions(seq, work, last=last), seq, first)
        merged["python"].append(py)
        merged["python_norefine"].append(py_raw)
        merged["baseline"].append(base)
        cpp = None
        if offline:
            cpp = evaluate(predictions(sequence=seq, work=work, last=last, **engine_run(model, work, offline)), seq, first)
            merged["cpp"].append(cpp)
        name = Path(seq).name
        rows.append(f"| {name} ({_scenario(seq)}) | {py['scans']} | {_fmt(base['moving_iou'])} | {_fmt(py_raw['moving_iou'])} | "
                    f"{_fmt(py['moving_iou'])} | {_fmt(cpp['moving_iou']) if cpp else '–'} | "
                    f"{_fmt(py['precision'])} | {_fmt(py['recall'])} |")
    total = (f"| **all** | {sum(r['scans'] for r in merged['python'])} | {_fmt(_merged_iou(merged['baseline']))} | "
             f"**{_fmt(_merged_iou(merged['python_norefine']))}** | **{_fmt(_merged_iou(merged['python']))}** | "
             f"**{_fmt(_merged_iou(merged['cpp'])) if merged['cpp'] else '–'}** | | |")
    header = ("| test sequence | scans | IoU, free-space baseline | IoU, network (Python) | IoU, + refinement (Python) | "
              "IoU, + refinement (C++) | precision | recall |\n|---|---|---|---|---|---|---|---|")
    return "\n".join([header, *rows, total]), merged


def warmup_table(model, sequences, work, last, warmup, full_all: list[dict]) -> str:
    """Per test sequence, the moving IoU (Python, + refinement) of the first ``warmup`` scans, whose
    windows are still filling as after every start or reset, against the full-window scans of the
    main table (``full_all``: its Python results, in the order of ``sequences``), and their ratio
    (issue 16 asks for at least 0.9)."""
    lines = [f"| test sequence | scans 0..{warmup - 1} | IoU, first scans | IoU, full windows | ratio |",
             "|---|---|---|---|---|"]
    early_all = []
    for seq, full in zip(sequences, full_all):
        early = evaluate(predictions(model, seq, work, last=last), seq, 0, warmup)
        early_all.append(early)
        ratio = early["moving_iou"] / full["moving_iou"] if full["moving_iou"] else float("nan")
        lines.append(f"| {Path(seq).name} ({_scenario(seq)}) | {early['scans']} | {_fmt(early['moving_iou'])} | "
                     f"{_fmt(full['moving_iou'])} | {_fmt(ratio, 2)} |")
    e, f = _merged_iou(early_all), _merged_iou(full_all)
    lines.append(f"| **all** | {sum(r['scans'] for r in early_all)} | **{_fmt(e)}** | **{_fmt(f)}** | "
                 f"**{_fmt(e / f if f else float('nan'), 2)}** |")
    return "\n".join(lines)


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


# Ground-truth groups of the "what is called moving" table: (name, SemanticKITTI ids); the rest
# of the ids (ground, buildings, vegetation, poles, ...) make the last row.
POINT_GROUPS = [
    ("parked car", (10, 13, 18)), ("moving car", (252, 257, 258)),
    ("standing person", (30,)), ("walking person", (254,)),
    ("parked bicycle, standing cyclist", (11, 31, 32)), ("moving cyclist", (253, 255)),
]


def _share(part, n) -> str:
    return _fmt(part / n if n else float("nan"), 2)


def _share_rows(names, counts) -> list[str]:
    """Table rows: name, points, and the share of them called moving by the network / refined."""
    return [f"| {name} | {n} | {_share(net, n)} | {_share(ref, n)} |" for name, (n, net, ref) in zip(names, counts)]


def moving_share_table(model, sequences, work, last=None, first=0) -> str:
    """Share of the points of each ground-truth group that the model calls moving, before and
    after refinement: where the false positives (and the misses) are."""
    groups = POINT_GROUPS + [("everything else", ())]
    counts = np.zeros((len(groups), 3), np.int64)  # points, moving (network), moving (+ refinement)
    lookup = np.full(1 << 16, len(groups) - 1, np.int64)
    for g, (_, ids) in enumerate(POINT_GROUPS):
        lookup[list(ids)] = g
    for seq, i, network, refined in labelled_predictions(model, sequences, work, last, first):
        group = lookup[seq.labels(i)[0]]  # predictions cover every point of the scan
        for column, moving in ((1, network), (2, refined)):
            counts[:, column] += np.bincount(group[moving], minlength=len(groups))
        counts[:, 0] += np.bincount(group, minlength=len(groups))
    lines = ["| ground truth | points | called moving, network | called moving, + refinement |", "|---|---|---|---|"]
    return "\n".join(lines + _share_rows([name for name, _ in groups], counts))


# Upper edges (m/s) of the speed bands of the "moving points by speed" table.
SPEED_BANDS = (0.5, 1.0, 2.0, 4.0, 8.0, float("inf"))


def moving_box_speeds(seq: Sequence, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The moving ground-truth boxes of scan i (sensor frame) and each one's speed (m/s): how far
    its centre moved in the world since scan i-1, to the nearest box of the same class there
    (within 3 m); NaN for a box without one."""
    now = seq.boxes(i)
    moving = now["moving"]
    speeds = np.full(int(moving.sum()), np.nan)
    if i == 0 or not speeds.size:
        return now["boxes"][moving], speeds
    before = seq.boxes(i - 1)
    dt = seq.time(i) - seq.time(i - 1)

    def world(boxes, pose):
        return transform_points(boxes, pose)

    here, there = world(now["boxes"][moving], seq.pose(i)), world(before["boxes"], seq.pose(i - 1))
    for k, (centre, label) in enumerate(zip(here, now["labels"][moving])):
        same = np.flatnonzero(before["labels"] == label)
        if same.size and dt > 0:
            distance = np.linalg.norm(there[same] - centre, axis=1).min()
            speeds[k] = distance / dt if distance <= 3.0 else np.nan
    return now["boxes"][moving], speeds


def speed_table(model, sequences, work, last=None, first=0) -> str:
    """Share of the moving points that the model finds, by how fast their object moves (from the
    ground-truth boxes of consecutive scans): slow objects are where the misses are."""
    names = [f"{lo:g}–{hi:g} m/s" if np.isfinite(hi) else f"over {lo:g} m/s"
             for lo, hi in zip((0.0,) + SPEED_BANDS[:-1], SPEED_BANDS)] + ["no box or no speed"]
    counts = np.zeros((len(names), 3), np.int64)
    for seq, i, network, refined in labelled_predictions(model, sequences, work, last, first):
        truth = seq.mos_labels(i) == 2
        boxes, speeds = moving_box_speeds(seq, i)
        owner = points_in_boxes(seq.scan(i)[truth, :3], boxes, 0.03)
        band = np.full(len(owner), len(names) - 1)
        inside = owner >= 0
        band[inside] = np.searchsorted(SPEED_BANDS, speeds[owner[inside]], side="right")  # NaN: the last row
        counts[:, 0] += np.bincount(band, minlength=len(names))
        for column, moving in ((1, network), (2, refined)):
            counts[:, column] += np.bincount(band[moving[truth]], minlength=len(names))
    lines = ["| object speed | moving points | found, network | found, + refinement |", "|---|---|---|---|"]
    return "\n".join(lines + _share_rows(names, counts))


# Upper edges (m) of the distance bands of the "by distance" table.
DISTANCE_BANDS = (10.0, 20.0, 40.0, float("inf"))


def distance_table(model, sequences, work, last=None, first=0) -> str:
    """By distance from the sensor: the share of parked-car points called moving (the false
    positives) and of moving points found (the recall), network / + refinement."""
    names = [f"{lo:g}–{hi:g} m" if np.isfinite(hi) else f"over {lo:g} m"
             for lo, hi in zip((0.0,) + DISTANCE_BANDS[:-1], DISTANCE_BANDS)]
    parked_ids = np.array(POINT_GROUPS[0][1])
    counts = np.zeros((2, len(names), 3), np.int64)  # (parked car, moving) x band x (points, network, refined)
    for seq, i, network, refined in labelled_predictions(model, sequences, work, last, first):
        band = np.searchsorted(DISTANCE_BANDS, np.linalg.norm(seq.scan(i)[:, :2], axis=1), side="right")
        for row, members in enumerate((np.isin(seq.labels(i)[0], parked_ids), seq.mos_labels(i) == 2)):
            for column, chosen in enumerate((members, members & network, members & refined)):
                counts[row, :, column] += np.bincount(band[chosen], minlength=len(names))
    lines = ["| distance | parked-car points | called moving, network / + refinement | moving points "
             "| found, network / + refinement |", "|---|---|---|---|---|"]
    for k, name in enumerate(names):
        cells = [f"{n} | {_share(net, n)} / {_share(ref, n)}" for n, net, ref in counts[:, k]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _scenario(seq) -> str:
    marker = Path(seq) / "simulated.json"
    if marker.exists():
        p = json.loads(marker.read_text())["params"]
        return f"{p['sensor']} {p['scenario']}"
    return "real"


def sequences_table(model, sequences, work, offline=None, last=None, first=0, pooled=False) -> str:
    """Per sequence (and with ``pooled`` over all of them) the moving IoU, on the C++ core where built,
    beside the free-space baseline's: the other sensors' sequences and the test2 split."""
    lines = ["| test sequence | sensor, scenario | scans | moving IoU (+ refinement) | network only | free-space baseline |",
             "|---|---|---|---|---|---|"]
    run = engine_run(model, work, offline)
    refined, network, baseline = [], [], []
    for seq in sequences:
        r = evaluate(predictions(sequence=seq, work=work, last=last, **run), seq, first)
        raw = evaluate(predictions(sequence=seq, work=work, refine=False, last=last, **run), seq, first)
        base = evaluate(baseline_predictions(seq, work, last=last), seq, first)
        refined.append(r)
        network.append(raw)
        baseline.append(base)
        lines.append(f"| {Path(seq).name} | {_scenario(seq)} | {r['scans']} | {_fmt(r['moving_iou'])} | {_fmt(raw['moving_iou'])} "
                     f"| {_fmt(base['moving_iou'])} |")
    if pooled and sequences:
        lines.append(f"| **all** | | {sum(r['scans'] for r in refined)} | **{_fmt(_merged_iou(refined))}** "
                     f"| **{_fmt(_merged_iou(network))}** | {_fmt(_merged_iou(baseline))} |")
    return "\n".join(lines)


def _budget(run_dir: Path) -> str:
    """Steps and validation IoU of a fit run (log.csv), for the ablation table."""
    log = run_dir / "log.csv"
    if not log.exists():
        return "– | –"
    import csv

    rows = list(csv.DictReader(log.open()))
    steps = sum(int(r["steps"]) for r in rows)
    return f"{steps} | {_fmt(max(float(r.get('val_moving_iou') or 'nan') for r in rows))}"


def ablation_table(runs_root: Path, sequences, work, last, offline=None, first=0) -> str:
    lines = ["| variant | steps | val IoU | moving IoU, network | moving IoU, + refinement |", "|---|---|---|---|---|"]
    for folder, description in ABLATION_ROWS:
        ckpt = runs_root / folder / "best.pt"
        if not ckpt.exists():
            lines.append(f"| {description} | not trained | | | |")
            continue
        run = engine_run(ckpt, work, offline)
        raw = [evaluate(predictions(sequence=s, work=work, refine=False, last=last, **run), s, first) for s in sequences]
        ref = [evaluate(predictions(sequence=s, work=work, refine=True, last=last, **run), s, first) for s in sequences]
        lines.append(f"| {description} | {_budget(runs_root / folder)} | {_fmt(_merged_iou(raw))} | {_fmt(_merged_iou(ref))} |")
    return "\n".join(lines)


def pictures(model, sequences, work, figures: Path, scans=(60,), last=None) -> list[str]:
    """BEV pictures of the given scans (of the reported ones: at most ``last``)."""
    from .pictures import bev_picture

    made = []
    for seq in sequences:
        out = predictions(model, seq, work, last=last)
        s = Sequence(seq)
        for i in sorted({i if last is None else min(i, last) for i in scans}):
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


def training_section(run_dirs) -> str:
    """The default model's training, epoch by epoch, from the log.csv of each run folder: one
    run, or stages run one after the other (a fine-tune started from the previous stage with
    ``fit --init``); docs/TRAINING.md has the commands."""
    import csv

    run_dirs = [Path(run_dirs)] if isinstance(run_dirs, (str, Path)) else [Path(d) for d in run_dirs]
    lines, hours = [], 0.0
    for stage, run_dir in enumerate(run_dirs, 1):
        cfg = json.loads((run_dir / "config.json").read_text())
        rows = list(csv.DictReader((run_dir / "log.csv").open()))
        tcfg = cfg["train"]
        title = f"Stage {stage}: config" if len(run_dirs) > 1 else "Config"
        lines += [f"{title} `{cfg.get('name')}`, seed {tcfg['seed']}, batch {tcfg['batch_size']}, epochs of "
                  f"{tcfg['epoch_windows']} random windows, Adam {tcfg['lr']} × {tcfg['lr_decay']} an epoch "
                  f"(run folder `{run_dir.name}`; commands in docs/TRAINING.md).\n",
                  "| epoch | steps | training scans/s | training loss | val moving IoU | val MotionNet IoU |",
                  "|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['epoch']} | {r['steps']} | {float(r['train_scans_per_s']):.3f} | "
                         f"{float(r['train_loss']):.3f} | {_fmt(float(r.get('val_moving_iou') or 'nan'))} | "
                         f"{_fmt(float(r.get('val_motion_iou') or 'nan'))} |")
        lines.append("")
        hours += sum(int(r["steps"]) * int(tcfg["batch_size"]) / max(float(r["train_scans_per_s"]), 1e-9)
                     for r in rows) / 3600
    lines.append(f"Training time: {hours:.1f} h of training steps (validation not included).")
    return "\n".join(lines)


def _which(scans, warmup) -> str:
    """The scans a table counts, in words."""
    if not warmup:
        return ("every scan" if scans is None else f"the first {scans} scans") + \
            " (the first N - 1 scans of a sequence have shorter windows, as at the start of any run)"
    counted = "every scan" if scans is None else f"{scans} scans"
    return (f"{counted} from scan {warmup} on (scans 0..{warmup - 1} are predicted too, to fill the window, "
            "but not counted: every counted scan has a full window)")


def decision_section(model) -> str:
    """How the reported model turns logits into labels, and the validation scores that chose it."""
    path = Path(model)
    header = json.loads(path.read_text()) if path.suffix == ".json" else {}
    decision = Decision.from_cfg(header.get("config", {}).get("decision"))
    cal = header.get("calibration")
    if decision.rule == "argmax":
        text = "The model labels a point moving where its moving logit is the largest (the paper's argmax)"
    else:
        heads = ("the final head's moving probability" if decision.motion_head_weight == 0 else
                 f"the mean of the final and MotionNet heads' moving probabilities (MotionNet weight "
                 f"{decision.motion_head_weight:g})")
        text = f"The model labels a point moving where {heads} exceeds {decision.moving_threshold:g}"
    if not cal:
        return text + "; it was not calibrated.\n"
    seqs = ", ".join(Path(s).name for s in cal["validation"])
    r = header["config"]["refinement"]
    return (f"{text}, and its refinement uses beta0 = {r['beta0']:g}, theta1 = {r['theta1']}"
            f"{' (rule 3 off)' if r['theta1'] >= r['theta0'] else ''} and alpha_static = "
            f"{r.get('alpha_static', 0.0):g}{' (off)' if not r.get('alpha_static', 0.0) else ''}: all chosen by "
            f"`train.py calibrate` on the validation sequences {seqs} ({cal['scans_counted']} scans from scan "
            f"{cal['warmup']} on). Validation moving IoU: argmax {cal['argmax_iou']:.3f}, chosen rule "
            f"{cal['network_iou']:.3f}, + refinement {cal['refined_iou']:.3f}. No test sequence took part in this choice.\n")


def write_report(model, data_root, out_md, work, figures, offline=None, ablation_runs=None, real=(),
                 scans=None, ablation_scans=80, training_notes="", training_run=None, warmup=0) -> Path:
    """``scans``: the scans counted in every simulated sequence, after ``warmup`` scans that are
    predicted (they fill the window) but not counted; ``real``: real sequence folders, each with a
    subsection of "Real scans" (report_real.py; every one of their scans counts)."""
    data_root, work, figures = Path(data_root), Path(work), Path(figures)
    figures.mkdir(parents=True, exist_ok=True)
    test = sorted(str(p) for p in (data_root / "test" / "sequences").iterdir())
    general, second_test = ([] if not (data_root / split).is_dir() else
                            sorted(str(p) for p in (data_root / split / "sequences").iterdir())
                            for split in ("generalization", "test2"))
    last = None if scans is None else warmup + scans - 1
    which = _which(scans, warmup)
    table, merged = test_table(model, test, work, offline, last, warmup)
    engine = "the C++ core (`insmos_offline`, exported models)" if offline else "the Python reference"
    parts = [f"# Results\n\nGenerated by `train.py report` on {datetime.date.today().isoformat()} "
             f"for `{Path(model).name}`; every number below was computed by that command.\n",
             training_notes,
             *(["## Training\n", training_section(training_run), ""] if training_run else []),
             "## Moving IoU on the simulated test sequences\n",
             f"{which[:1].upper() + which[1:]} of every test sequence, the Python reference and the C++ core on the same "
             "scans. IoU is over all points of those scans. The free-space baseline is `train.py baseline` (training-free, "
             "past scans only, its default settings; insmos_train/baseline.py) on the same scans: the yardstick the "
             "learned model must not fall below.\n", decision_section(model), table, "",
             "## What is called moving\n",
             "The share of the points of each ground-truth group that the default model calls moving (Python, the "
             "scans of the table above). Ideally 0 for the parked and standing groups and 1 for the moving ones.\n",
             moving_share_table(model, test, work, last, warmup), "",
             "Of the moving points, the share found, by the speed of their object (the distance its ground-truth "
             "box moved since the previous scan). A point that is in no moving box counts in the last row.\n",
             speed_table(model, test, work, last, warmup), "",
             "By distance from the sensor (the horizontal distance of the point):\n",
             distance_table(model, test, work, last, warmup), "",
             "## Box detection (BEV AP on the test sequences)\n", ap_table(merged["python"]), ""]
    if warmup:
        parts += ["## The first scans after a start\n",
                  f"Scans 0..{warmup - 1} of every test sequence, which the tables above leave out: their windows are "
                  "still filling, as after every start or reset of the node. The same Python predictions (+ refinement) "
                  "as the main table; the ratio is the first scans' IoU over the full windows'.\n",
                  warmup_table(model, test, work, last, warmup, merged["python"]), ""]
    if second_test:
        parts += ["## A second test split, untouched\n",
                  f"The `test2` split of the recipe (the same four hdl64 scenes, new seeds) was simulated after "
                  f"every choice of the shipped model and its calibration: nothing was chosen, or looked at, on "
                  f"it. {which[:1].upper() + which[1:]} of every sequence, by {engine}.\n",
                  sequences_table(model, second_test, work, offline, last, warmup, pooled=True), ""]
    if ablation_runs:
        parts += ["## Ablation (the shape of the paper's Table IV)\n",
                  f"Every variant trained with the same budget (steps; see the training notes), evaluated by "
                  f"{engine} on {_which(ablation_scans, warmup)} of every test sequence; "
                  "\"val IoU\" is the validation moving IoU at the end of its training. The variants are not calibrated: "
                  "every row uses the paper's argmax rule.\n",
                  ablation_table(Path(ablation_runs), test, work, warmup + ablation_scans - 1, offline, warmup), ""]
    if general:
        parts += ["## Generalisation to other sensors (trained on hdl64 only, no fine-tuning)\n",
                  f"{which[:1].upper() + which[1:]} of every sequence, by {engine}.\n",
                  sequences_table(model, general, work, offline, last, warmup), ""]
    out_md = Path(out_md)
    if real:
        parts += [real_section(model, real, work, figures, offline, figures_link=figures_link(out_md, figures)), ""]
    made = pictures(model, test, work, figures, last=last)
    parts += ["## Pictures\n", "Bird's-eye views (±40 m): red = moving points correctly found, orange = moving "
              "points missed, purple = static points called moving, grey = static; boxes red = moving, "
              "cyan = static.\n"] + [f"![{m}](figures/{m})" for m in made]
    out_md = Path(out_md)
    out_md.write_text("\n".join(parts) + "\n")
    return out_md
