"""``train.py calibrate``: choose an exported model's decision rule and refinement ``beta0``,
``theta1`` and ``alpha_static`` on validation sequences, and write them into its ``NAME.json``
(docs/TRAINING.md, "Calibration").

The model runs once over every validation scan (network only); each candidate is then scored
from the stored probabilities, so the whole grid costs one pass of the network:

* decision: the paper's ``argmax``, and ``threshold`` rules for every moving threshold of
  ``THRESHOLDS`` with the final head alone or averaged with MotionNet's (``HEAD_WEIGHTS``);
* refinement, with each of the ``TOP_DECISIONS`` best decisions (by their network IoU), every
  combination of: ``beta0`` (the moving probability a car's points need in a highly dynamic
  scene) from the model's own value and ``BETA0S``; ``theta1`` (a box matched to a moving box in
  more than theta1 of the last theta0 scans moves) from 0 to ``theta0``, where theta0 switches
  rule 3 off (a box cannot match in more than theta0 scans); ``alpha_static`` (a box no rule moves
  with a smaller moving share is static) from the model's own value and ``ALPHA_STATICS``. The
  decision and refinement are chosen together: the refinement changes which threshold is best.

* boxes (independent of the above: the detector's boxes and scores do not depend on the decision
  or the refinement): per class the ``detector.min_box_score`` a box needs to be answered, from
  ``BOX_SCORES``, the one with the best F1 of the boxes it keeps (a kept box is a true positive
  when it matches a true box at the AP's BEV IoU, ``metrics.AP_IOU``, greedily best score first as
  the AP matches them); of equal F1s the higher threshold (fewer boxes shown); a class with no
  true or no predicted box keeps its value. ``--boxes-only``
  chooses these alone and leaves the decision and the refinement as they are.

Moving-label scores are the moving IoU over the counted scans (labelled, from ``--warmup`` on), as
``evaluate`` and ``report`` count them. Weights are never touched: only ``config.decision``,
``config.refinement`` (``beta0``, ``theta1``, ``alpha_static``) and a ``calibration`` record change.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from .data.boxes import read_boxes
from .data.kitti import MOS_MOVING, Sequence
from .decision import Decision
from .export import load_exported, portable_path
from .metrics import AP_IOU, BevAP, MovingIoU
from .refinement import Refiner, box_point_sets
from .segmenter import Segmenter, min_box_scores

THRESHOLDS = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))  # 0.5 ... 0.95
HEAD_WEIGHTS = (0.0, 0.5)
BETA0S = (0.5, 0.9)
ALPHA_STATICS = (0.0, 0.3, 0.5, 0.6)  # up to alpha0: 0.6 leaves no box undecided
TOP_DECISIONS = 5
BOX_SCORES = tuple(round(0.1 + 0.05 * i, 2) for i in range(17))  # 0.1 (the detector's score_threshold) ... 0.9


@dataclass
class ScanRecord:
    """What scoring a candidate needs of one scan (network outputs for the points it used)."""

    xyz: np.ndarray  # (M, 3) used points
    heads: torch.Tensor  # (M, 2) moving probability of the final and MotionNet heads
    argmax: np.ndarray  # (M,) the paper's argmax labels
    truth: np.ndarray  # (M,) MOS classes of the used points
    missed_moving: int  # moving points the window did not use (always static: false negatives)
    boxes: dict
    pose: np.ndarray
    counted: bool
    full_window: bool  # the network saw all N scans: the refinement's history may keep it
    truth_boxes: dict | None = None  # ground-truth boxes of a counted scan
    members: dict = field(default_factory=dict)  # z_lift -> box_point_sets, shared by the candidates

    def box_members(self, z_lift: float) -> list:
        if z_lift not in self.members:
            self.members[z_lift] = box_point_sets(self.xyz, self.boxes["boxes"], z_lift)
        return self.members[z_lift]


def collect(model, sequences, warmup: int, scans: int | None, progress: bool = True,
            min_confidence: float = 0.0) -> list[list[ScanRecord]]:
    """One network pass over scans 0 .. warmup + scans - 1 of every sequence. The true boxes of
    a sequence whose boxes are incomplete (autolabelled: the moving tracks only) are not kept:
    every parked car would count as a false box."""
    records = []
    for seq_dir in sequences:
        seq = Sequence(seq_dir)
        # every detected box (a min_box_score of 0): the refinement sees them all, and the box
        # thresholds are chosen on them
        segmenter = Segmenter(model, refine=False, min_box_score={c: 0.0 for c in model.cfg["detector"]["classes"]})
        segmenter.decision = Decision()  # network_moving = the argmax labels
        last = len(seq) if scans is None else min(len(seq), warmup + scans)
        rows = []
        for i in tqdm(range(last), desc=f"calibrate {seq.name}", disable=not progress, unit="scan"):
            points = seq.scan(i)
            r = segmenter.process(points, seq.pose(i), seq.time(i))
            labelled = seq.has_labels(i)
            counted = labelled and i >= warmup
            truth = seq.counted_mos_labels(i, len(points), min_confidence)  # uncertain autolabels: not counted
            v = r.valid
            rows.append(ScanRecord(
                xyz=points[v, :3], heads=torch.from_numpy(r.head_probability[v]), argmax=r.network_moving[v],
                truth=truth[v], missed_moving=int((truth[~v] == MOS_MOVING).sum()), boxes=r.boxes, pose=seq.pose(i),
                counted=counted, full_window=r.window_scans == segmenter.window.n_scans,
                truth_boxes=seq.boxes(i) if counted and seq.boxes_complete else None))
        records.append(rows)
    return records


def decide(decision: Decision, r: ScanRecord) -> tuple[np.ndarray, np.ndarray]:
    """Labels and probabilities of a decision from the stored head probabilities (what the
    segmenter computes from the logits)."""
    p = decision.mix(r.heads[:, 0], r.heads[:, 1])
    moving = r.argmax if decision.rule == "argmax" else (p > decision.moving_threshold).numpy()
    return moving, p.numpy()


def score(records: list[list[ScanRecord]], decision: Decision, refinement: dict | None) -> MovingIoU:
    """Moving IoU of a candidate over the counted scans; ``refinement`` None = network only."""
    iou = MovingIoU()
    for rows in records:
        refiner = Refiner(refinement) if refinement is not None else None
        for r in rows:
            moving, prob = decide(decision, r)
            if refiner is not None:
                moving, _ = refiner(r.xyz, moving, prob, r.boxes["boxes"], r.boxes["labels"], r.pose,
                                    r.box_members(refiner.cfg["z_lift"]), remember=r.full_window)
            if r.counted:
                iou.add(moving, r.truth)
                iou.fn += r.missed_moving
    return iou


def refinement_candidates(refinement: dict) -> list[dict]:
    """{beta0, theta1, alpha_static} combinations, the model's own values first."""
    def own_first(own, grid):
        return [own] + [v for v in grid if v != own]
    beta0s = own_first(refinement["beta0"], BETA0S)
    theta1s = own_first(int(refinement["theta1"]), range(int(refinement["theta0"]) + 1))
    statics = own_first(refinement.get("alpha_static", 0.0), ALPHA_STATICS)
    return [dict(beta0=b, theta1=t, alpha_static=a) for a in statics for t in theta1s for b in beta0s]


def decision_candidates() -> list[Decision]:
    return [Decision()] + [Decision("threshold", t, w) for w in HEAD_WEIGHTS for t in THRESHOLDS]


def describe(d: Decision) -> str:
    if d.rule == "argmax":
        return "argmax (paper)"
    heads = "final head" if d.motion_head_weight == 0 else f"final + MotionNet heads (weight {d.motion_head_weight:g})"
    return f"p > {d.moving_threshold:.2f}, {heads}"


def box_table(matches: list[tuple[float, bool]], n_truth: int, thresholds=BOX_SCORES) -> list[dict]:
    """Per threshold: the boxes at or above it, their true positives, precision, recall and F1."""
    scores = np.array([m[0] for m in matches], np.float64)
    tp = np.array([m[1] for m in matches], bool)
    rows = []
    for t in thresholds:
        kept = scores >= t  # publication_mask's comparison
        published, hits = int(kept.sum()), int((kept & tp).sum())
        rows.append(dict(threshold=t, published=published, tp=hits, truth=n_truth,
                         precision=hits / published if published else 0.0,
                         recall=hits / n_truth if n_truth else 0.0,
                         f1=2 * hits / (published + n_truth) if published + n_truth else 0.0))
    return rows


def choose_box_scores(pairs, classes, current) -> dict:
    """Per class the threshold of best F1 (ties: the higher), from (predicted boxes, true boxes)
    of the counted scans. A class without a true box or without a predicted box in them keeps
    ``current``: every threshold scores the same, there is nothing to choose on."""
    ap = BevAP()
    for predicted, truth in pairs:
        ap.add(predicted, truth)
    chosen, tables = [], {}
    for k, name in enumerate(classes):
        table = box_table(ap.matches(name), ap.truth(name))
        tables[name] = table
        if ap.truth(name) == 0 or not ap.matches(name):
            chosen.append(float(current[k]))
            continue
        best = max(reversed(table), key=lambda row: row["f1"])  # reversed: of equals, the higher threshold
        chosen.append(best["threshold"])
    return dict(min_box_score=chosen, box_tables=tables,
                box_criterion=f"F1 of the boxes at or above the threshold, true positive at BEV IoU "
                              f"{', '.join(f'{n} {AP_IOU[n]:g}' for n in classes)}; of equal F1s the higher threshold")


def counted_box_pairs(records: list[list[ScanRecord]]) -> list[tuple[dict, dict]]:
    return [(r.boxes, r.truth_boxes) for rows in records for r in rows if r.counted and r.truth_boxes is not None]


def predicted_box_pairs(sequences, predictions, warmup: int, scans: int | None) -> list[tuple[dict, dict]]:
    """(boxes of an earlier run, true boxes) of the counted scans: PRED/boxes/NNNNNN.txt as
    ``train.py predict`` and ``insmos_offline`` write them, run with every class's
    ``--min-box-score CLASS=0`` (a run that held boxes back would bias the choice upwards). The
    same scans count as in a network pass (labelled, from ``warmup`` on, ``scans`` of them)."""
    if len(predictions) != len(sequences):
        raise ValueError(f"calibrate: {len(predictions)} prediction folders for {len(sequences)} sequences")
    pairs = []
    for seq_dir, pred in zip(sequences, predictions):
        seq = Sequence(seq_dir)
        if not seq.boxes_complete:
            continue
        last = len(seq) if scans is None else min(len(seq), warmup + scans)
        for i in range(warmup, last):
            if not seq.has_labels(i):
                continue
            path = Path(pred) / "boxes" / f"{seq.frames[i]}.txt"
            if not path.exists():
                raise FileNotFoundError(f"calibrate: {path}: no boxes for scan {seq.frames[i]} of {seq_dir}")
            pairs.append((read_boxes(path), seq.boxes(i)))
    return pairs


def provenance(val_sequences) -> dict:
    """The validation sequences relative to the data root (the folder above the splits:
    ROOT/SPLIT/sequences/XX), named by its folder name, never one machine's absolute paths."""
    resolved = [Path(s).resolve() for s in val_sequences]
    data_root = Path(os.path.commonpath([p.parents[2] if len(p.parents) > 2 else p.parent for p in resolved]))
    return dict(data_root=data_root.name, validation=[portable_path(p, data_root) for p in resolved])


def box_choice(model, val_sequences, pairs, warmup: int, scans: int | None, boxes_from: str) -> dict:
    """The per-class min_box_score chosen on ``pairs``; none (every validation sequence
    autolabelled, whose boxes are the moving tracks only): the model's values are kept."""
    classes = model.cfg["detector"]["classes"]
    current = min_box_scores(model.cfg)
    if not pairs:
        return dict(provenance(val_sequences), warmup=warmup, scans=scans, scans_counted=0,
                    boxes_from="kept: no validation sequence with complete boxes (autolabelled ones box the "
                               "moving tracks only)",
                    min_box_score=[float(v) for v in current],
                    box_tables={name: [] for name in classes}, box_criterion="none")
    return dict(provenance(val_sequences), warmup=warmup, scans=scans, scans_counted=len(pairs),
                boxes_from=boxes_from, **choose_box_scores(pairs, classes, current))


def calibrate(model_json, val_sequences, warmup: int = 9, scans: int | None = 40, write: bool = False,
              progress: bool = True, boxes_only: bool = False, predictions=None, min_confidence: float = 0.0) -> dict:
    """Scores every candidate, returns the table and the choice; ``write`` stores the choice.
    ``boxes_only``: only the per-class min_box_score (the decision and refinement stay);
    with ``predictions`` (a folder per sequence, predicted_box_pairs) it reads their boxes
    instead of running the network. Validation sequences may be autolabelled (``train.py
    autolabel``: no labels needed): their moving labels count, their points below
    ``min_confidence`` do not, and their boxes (the moving tracks only) take no part in the box
    choice."""
    model_json = Path(model_json)
    model = load_exported(model_json)
    if predictions is not None and not boxes_only:
        raise ValueError("calibrate: --predictions choose the boxes only (add --boxes-only)")
    if not model.cfg["detector"]["enabled"]:
        raise ValueError(f"calibrate: {model_json} has no detector (detector.enabled false): no boxes to choose on")
    if predictions is None:
        records = collect(model, val_sequences, warmup, scans, progress, min_confidence)
        if not any(r.counted for rows in records for r in rows):
            raise ValueError("calibrate: no labelled scan from --warmup on in the validation sequences")
        pairs = counted_box_pairs(records)
    else:
        pairs = predicted_box_pairs(val_sequences, predictions, warmup, scans)
        if not pairs:
            raise ValueError("calibrate: no labelled scan with complete boxes from --warmup on in the validation "
                             "sequences (autolabelled ones box the moving tracks only)")
    boxes = box_choice(model, val_sequences, pairs, warmup, scans,
                       "network pass" if predictions is None else "predictions")
    if boxes_only:
        result = dict(boxes=boxes, boxes_only=True)
        if write:
            write_choice(model_json, result)
        return result
    table = [dict(decision=d, iou=score(records, d, None).iou) for d in decision_candidates()]
    top = sorted(range(len(table)), key=lambda i: -table[i]["iou"])[:TOP_DECISIONS]  # stable: argmax, then lower thresholds
    refinement = dict(model.cfg["refinement"])
    refined = [dict(decision=i, **c, iou=score(records, table[i]["decision"], dict(refinement, **c)).iou)
               for i in top for c in refinement_candidates(refinement)]
    best = max(refined, key=lambda row: row["iou"])  # first of equals: the better decision, the model's own values
    chosen = table[best["decision"]]
    origin = provenance(val_sequences)
    result = dict(
        **origin, warmup=warmup, scans=scans, min_label_confidence=min_confidence,
        autolabelled=[name for name, d in zip(origin["validation"], val_sequences) if not Sequence(d).boxes_complete],
        scans_counted=sum(r.counted for rows in records for r in rows),
        decisions=[dict(describe=describe(row["decision"]), **row["decision"].to_cfg(), iou=row["iou"]) for row in table],
        chosen=chosen["decision"].to_cfg(), network_iou=chosen["iou"], argmax_iou=table[0]["iou"],
        best_network_iou=table[top[0]]["iou"],
        refinement=[dict(row, decision=table[row["decision"]]["decision"].to_cfg()) for row in refined],
        chosen_beta0=best["beta0"], chosen_theta1=best["theta1"], chosen_alpha_static=best["alpha_static"],
        refined_iou=best["iou"], boxes=boxes)
    if write:
        write_choice(model_json, result)
    return result


def write_choice(model_json: Path, result: dict) -> None:
    header = json.loads(model_json.read_text())
    boxes = result["boxes"]
    header["config"]["detector"]["min_box_score"] = boxes["min_box_score"]
    box_record = {k: v for k, v in boxes.items() if k != "box_tables"}
    # per class the chosen row of its table; a class kept at its value (nothing to choose on): kept
    box_record["chosen"] = {name: next((row for row in table if row["threshold"] == t), dict(threshold=t, kept=True))
                            for (name, table), t in zip(boxes["box_tables"].items(), boxes["min_box_score"])}
    if result.get("boxes_only"):
        header.setdefault("calibration", {})["boxes"] = box_record
        model_json.write_text(json.dumps(header, indent=1) + "\n")
        return
    header["config"]["decision"] = result["chosen"]
    header["config"]["refinement"]["beta0"] = result["chosen_beta0"]
    header["config"]["refinement"]["theta1"] = result["chosen_theta1"]
    header["config"]["refinement"]["alpha_static"] = result["chosen_alpha_static"]
    # The candidate tables are printed, not stored: the record says what was chosen, on what, how well.
    header["calibration"] = {k: v for k, v in result.items() if k not in ("decisions", "refinement", "boxes")}
    header["calibration"]["boxes"] = box_record
    model_json.write_text(json.dumps(header, indent=1) + "\n")


def format_boxes(boxes: dict) -> list[str]:
    if not boxes["scans_counted"]:
        return [f"boxes: {boxes['boxes_from']}; min_box_score kept: " + ", ".join(
            f"{n} {t:g}" for n, t in zip(boxes["box_tables"], boxes["min_box_score"]))]
    lines = [f"boxes: {boxes['scans_counted']} counted scans of {', '.join(boxes['validation'])}; "
             f"{boxes['box_criterion']}", "",
             "| class | min_box_score | boxes | true | precision | recall | F1 |", "|---|---|---|---|---|---|---|"]
    for (name, table), chosen in zip(boxes["box_tables"].items(), boxes["min_box_score"]):
        for row in table:
            mark = " **chosen**" if row["threshold"] == chosen else ""
            lines.append(f"| {name} | {row['threshold']:.2f}{mark} | {row['published']} | {row['tp']} / {row['truth']} "
                         f"| {row['precision']:.3f} | {row['recall']:.3f} | {row['f1']:.3f} |")
    lines += ["", "chosen min_box_score: " + ", ".join(
        f"{n} {t:g}" + ("" if any(row["threshold"] == t for row in boxes["box_tables"][n]) else " (kept: no true or no "
                                                                                                "predicted box)")
        for n, t in zip(boxes["box_tables"], boxes["min_box_score"]))]
    return lines


def format_result(result: dict) -> str:
    if result.get("boxes_only"):
        return "\n".join(format_boxes(result["boxes"]))
    autolabelled = (f"; autolabelled: {', '.join(result['autolabelled'])} (points of label confidence below "
                    f"{result['min_label_confidence']:g} not counted)" if result.get("autolabelled") else "")
    lines = [f"validation: {', '.join(result['validation'])}; {result['scans_counted']} counted scans "
             f"(from scan {result['warmup']} on){autolabelled}", "", "| decision | moving IoU, network |", "|---|---|"]
    lines += [f"| {row['describe']} | {row['iou']:.3f} |" for row in result["decisions"]]
    lines += ["", f"the {TOP_DECISIONS} best decisions are scored with every refinement candidate", "",
              "| decision | refinement beta0 | theta1 | alpha_static | moving IoU, + refinement |", "|---|---|---|---|---|"]
    lines += [f"| {describe(Decision(**row['decision']))} | {row['beta0']:g} | {row['theta1']} | {row['alpha_static']:g} "
              f"| {row['iou']:.3f} |" for row in result["refinement"]]
    lines += ["", f"chosen: {describe(Decision(**result['chosen']))} (network IoU {result['network_iou']:.3f}; best "
              f"network-only {result['best_network_iou']:.3f}; argmax {result['argmax_iou']:.3f}), beta0 "
              f"{result['chosen_beta0']:g}, theta1 {result['chosen_theta1']}, alpha_static "
              f"{result['chosen_alpha_static']:g} (IoU {result['refined_iou']:.3f})", ""]
    lines += format_boxes(result["boxes"])
    return "\n".join(lines)
