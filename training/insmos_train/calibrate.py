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

Scores are the moving IoU over the counted scans (labelled, from ``--warmup`` on), as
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

from .data.kitti import Sequence
from .decision import Decision
from .export import load_exported, portable_path
from .metrics import MovingIoU
from .refinement import Refiner, box_point_sets
from .segmenter import Segmenter

THRESHOLDS = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))  # 0.5 ... 0.95
HEAD_WEIGHTS = (0.0, 0.5)
BETA0S = (0.5, 0.9)
ALPHA_STATICS = (0.0, 0.3, 0.5, 0.6)  # up to alpha0: 0.6 leaves no box undecided
TOP_DECISIONS = 5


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
    members: dict = field(default_factory=dict)  # z_lift -> box_point_sets, shared by the candidates

    def box_members(self, z_lift: float) -> list:
        if z_lift not in self.members:
            self.members[z_lift] = box_point_sets(self.xyz, self.boxes["boxes"], z_lift)
        return self.members[z_lift]


def collect(model, sequences, warmup: int, scans: int | None, progress: bool = True) -> list[list[ScanRecord]]:
    """One network pass over scans 0 .. warmup + scans - 1 of every sequence."""
    records = []
    for seq_dir in sequences:
        seq = Sequence(seq_dir)
        segmenter = Segmenter(model, refine=False)
        segmenter.decision = Decision()  # network_moving = the argmax labels
        last = len(seq) if scans is None else min(len(seq), warmup + scans)
        rows = []
        for i in tqdm(range(last), desc=f"calibrate {seq.name}", disable=not progress, unit="scan"):
            points = seq.scan(i)
            r = segmenter.process(points, seq.pose(i), seq.time(i))
            labelled = seq.has_labels(i)
            truth = seq.mos_labels(i) if labelled else np.zeros(len(points), np.int64)
            v = r.valid
            rows.append(ScanRecord(
                xyz=points[v, :3], heads=torch.from_numpy(r.head_probability[v]), argmax=r.network_moving[v],
                truth=truth[v], missed_moving=int((truth[~v] == 2).sum()), boxes=r.boxes, pose=seq.pose(i),
                counted=labelled and i >= warmup, full_window=r.window_scans == segmenter.window.n_scans))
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


def calibrate(model_json, val_sequences, warmup: int = 9, scans: int | None = 40, write: bool = False,
              progress: bool = True) -> dict:
    """Scores every candidate, returns the table and the choice; ``write`` stores the choice."""
    model_json = Path(model_json)
    model = load_exported(model_json)
    records = collect(model, val_sequences, warmup, scans, progress)
    if not any(r.counted for rows in records for r in rows):
        raise ValueError("calibrate: no labelled scan from --warmup on in the validation sequences")
    table = [dict(decision=d, iou=score(records, d, None).iou) for d in decision_candidates()]
    top = sorted(range(len(table)), key=lambda i: -table[i]["iou"])[:TOP_DECISIONS]  # stable: argmax, then lower thresholds
    refinement = dict(model.cfg["refinement"])
    refined = [dict(decision=i, **c, iou=score(records, table[i]["decision"], dict(refinement, **c)).iou)
               for i in top for c in refinement_candidates(refinement)]
    best = max(refined, key=lambda row: row["iou"])  # first of equals: the better decision, the model's own values
    chosen = table[best["decision"]]
    # Provenance relative to the data root (the folder above the splits: ROOT/SPLIT/sequences/XX),
    # named by its folder name, never one machine's absolute paths.
    resolved = [Path(s).resolve() for s in val_sequences]
    data_root = Path(os.path.commonpath([p.parents[2] if len(p.parents) > 2 else p.parent for p in resolved]))
    result = dict(
        data_root=data_root.name, validation=[portable_path(p, data_root) for p in resolved], warmup=warmup,
        scans=scans,
        scans_counted=sum(r.counted for rows in records for r in rows),
        decisions=[dict(describe=describe(row["decision"]), **row["decision"].to_cfg(), iou=row["iou"]) for row in table],
        chosen=chosen["decision"].to_cfg(), network_iou=chosen["iou"], argmax_iou=table[0]["iou"],
        best_network_iou=table[top[0]]["iou"],
        refinement=[dict(row, decision=table[row["decision"]]["decision"].to_cfg()) for row in refined],
        chosen_beta0=best["beta0"], chosen_theta1=best["theta1"], chosen_alpha_static=best["alpha_static"],
        refined_iou=best["iou"])
    if write:
        write_choice(model_json, result)
    return result


def write_choice(model_json: Path, result: dict) -> None:
    header = json.loads(model_json.read_text())
    header["config"]["decision"] = result["chosen"]
    header["config"]["refinement"]["beta0"] = result["chosen_beta0"]
    header["config"]["refinement"]["theta1"] = result["chosen_theta1"]
    header["config"]["refinement"]["alpha_static"] = result["chosen_alpha_static"]
    # The candidate tables are printed, not stored: the record says what was chosen, on what, how well.
    header["calibration"] = {k: v for k, v in result.items() if k not in ("decisions", "refinement")}
    model_json.write_text(json.dumps(header, indent=1) + "\n")


def format_result(result: dict) -> str:
    lines = [f"validation: {', '.join(result['validation'])}; {result['scans_counted']} counted scans "
             f"(from scan {result['warmup']} on)", "", "| decision | moving IoU, network |", "|---|---|"]
    lines += [f"| {row['describe']} | {row['iou']:.3f} |" for row in result["decisions"]]
    lines += ["", f"the {TOP_DECISIONS} best decisions are scored with every refinement candidate", "",
              "| decision | refinement beta0 | theta1 | alpha_static | moving IoU, + refinement |", "|---|---|---|---|---|"]
    lines += [f"| {describe(Decision(**row['decision']))} | {row['beta0']:g} | {row['theta1']} | {row['alpha_static']:g} "
              f"| {row['iou']:.3f} |" for row in result["refinement"]]
    lines += ["", f"chosen: {describe(Decision(**result['chosen']))} (network IoU {result['network_iou']:.3f}; best "
              f"network-only {result['best_network_iou']:.3f}; argmax {result['argmax_iou']:.3f}), beta0 "
              f"{result['chosen_beta0']:g}, theta1 {result['chosen_theta1']}, alpha_static "
              f"{result['chosen_alpha_static']:g} (IoU {result['refined_iou']:.3f})"]
    return "\n".join(lines)
