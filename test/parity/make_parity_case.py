"""Makes one C++ parity case: a random-weight model with non-trivial BatchNorm and a head that
actually detects, exported as MODEL.json + .safetensors, and the raw window of one scan.

    python make_parity_case.py --config tiny --sequence SEQ --scan 4 --first 2 --out DIR [--set k=v ...]

Writes DIR/model.json (+ .safetensors) and DIR/window.safetensors (window.points (M, 4) f32,
window.t (M,) i64, window.n_current (1,) i64: the window the Python Segmenter builds for that
scan after running scans first .. scan-1). The fixtures themselves are written afterwards by the
project's own CLI (`train.py export --checkpoint DIR/model.json --fixtures ... --scan S --first F`).

Why the weights are changed: an untrained model has BatchNorm with gamma = 1, beta = 0, mean 0,
var 1 (folding it tests nothing) and a heatmap bias of -log(99) (sigmoid 0.01 < the 0.1 score
threshold: no box, so decoding, NMS and the instance pyramid would not be tested). So:
* BatchNorm: random gamma, beta; running statistics from train-mode forwards on other windows
  (momentum None = the plain average of their batch statistics);
* heatmap bias shifted per class so that about --boxes-per-class cells with above-background
  logits pass the threshold (empty BEV cells share one background logit, which stays below it),
  the threshold placed in the widest gap between those logits;
* box head rescaled so that every box has a plausible size (about 4 x 2 x 1.6 m, within a factor
  1.5) near the ground, heading within +-51 degrees.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "training"))

from insmos_train.config import load_config  # noqa: E402
from insmos_train.data.kitti import Sequence  # noqa: E402
from insmos_train.export import export_model  # noqa: E402
from insmos_train.network import InsMOS  # noqa: E402
from insmos_train.scan_window import ScanWindow, aligned, collate, sample_tensors, stack_window, window_cells  # noqa: E402


def window_of(seq: Sequence, cfg: dict, scan: int, first: int = 0):
    win = cfg["window"]
    window = ScanWindow(win["n_scans"], win["delta_t"], win["max_range"])
    for i in range(first, scan + 1):
        window.push(np.asarray(seq.scan(i), np.float32), seq.pose(i), seq.time(i))
    scans = window.scans()
    points, t = stack_window(aligned(scans))
    return points, t, len(scans[0][1].points), window_cells(points, t, scans, cfg["motion_net"])


def batch_of(points, t, n_current, cells):
    return collate([sample_tensors(points, cells, n_current)])


@torch.no_grad()
def randomize_batch_norm(model: InsMOS, batches, gen: torch.Generator) -> None:
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for bn in bns:
        bn.weight.copy_(0.5 + torch.rand(bn.weight.shape, generator=gen))
        bn.bias.copy_(0.4 * (torch.rand(bn.bias.shape, generator=gen) - 0.5))
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average of the batch statistics
    model.train()
    for batch in batches:
        model(batch)
    model.eval()
    for bn in bns:
        bn.momentum = 0.1


@torch.no_grad()
def tune_head(model: InsMOS, batch, boxes_per_class: int, gen: torch.Generator) -> None:
    det = model.detector
    if det is None:
        return
    out = model(batch)
    heat = out["heatmap"][0]  # (C, H, W) logits
    threshold_logit = math.log(0.1 / 0.9)
    bias = det.head.heatmap.bias
    for c in range(heat.shape[0]):
        values = heat[c].flatten()
        background = torch.mode(values).values
        dev = torch.sort(values - background, descending=True).values
        positive = int((dev > 0).sum())
        if positive < 2:
            continue
        # cut at the widest gap between ranks k/2 and 2k (k = boxes_per_class): no cell lies near
        # the threshold, so float32 rounding differences between C++ and PyTorch cannot flip one
        lo, hi = max(1, boxes_per_class // 2), min(2 * boxes_per_class, positive - 1)
        lo = min(lo, hi)
        gaps = dev[lo - 1:hi] - dev[lo:hi + 1]
        i = lo + int(torch.argmax(gaps))
        cut = 0.5 * float(dev[i - 1] + dev[i])
        bias[c] += threshold_logit - (float(background) + cut)
    # every cell's code within centre +- reach: boxes of about 4 x 2 x 1.6 m near the ground,
    # headings within +-51 degrees with |(sin, cos)| >= 0.8 (atan2 stays well conditioned)
    codes = out["codes"][0].reshape(8, -1)  # (8, H * W)
    median = codes.median(dim=1).values
    spread = (codes - median[:, None]).abs().max(dim=1).values.clamp(min=1e-6)
    centre = torch.tensor([0.5, 0.5, -1.0, math.log(4.0), math.log(2.0), math.log(1.6), 0.0, 1.2])
    reach = torch.tensor([0.5, 0.5, 0.8, 0.4, 0.4, 0.3, 1.0, 0.4])
    scale = reach / spread
    w, b = det.head.box.weight, det.head.box.bias
    w.mul_(scale[:, None, None, None])
    b.copy_((b - median) * scale + centre)


def write_fixtures_like_the_cli(model_json, exported_json, sequence, fixtures, scan: int, first: int) -> None:
    """What `train.py export --checkpoint M --out E --fixtures F` does (cli._export), except that
    the tensors are copied before saving: without the fusion module, export.write_fixtures
    stores out["logits"], which *is* out["motion_logits"], under two names, and safetensors
    refuses tensors that share memory, so the CLI fails for MotionNet-only and no-fusion models."""
    from insmos_train import export

    model = export.load_any(model_json)
    export.export_model(model, exported_json, {})
    save_file = export.save_file
    export.save_file = lambda tensors, path, **kw: save_file({k: v.clone() for k, v in tensors.items()}, path, **kw)
    try:
        export.write_fixtures(model, sequence, fixtures, last_scan=scan, first_scan=first)
    finally:
        export.save_file = save_file


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--config", default="tiny")
    p.add_argument("--set", nargs="*", default=[])
    p.add_argument("--sequence", required=True)
    p.add_argument("--scan", type=int, default=4)
    p.add_argument("--first", type=int, default=None, help="first scan of the history (default scan - 2)")
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--bn-scans", type=int, nargs="*", default=[0], help="one-scan windows for the BN statistics")
    p.add_argument("--boxes-per-class", type=int, default=150)
    p.add_argument("--fixtures", default=None,
                   help="also export DIR/exported/model.json and write the fixtures here, in this process, as "
                        "`train.py export --fixtures` does (for the variants that command cannot write, see below)")
    args = p.parse_args(argv)

    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    cfg = load_config(args.config, args.set)
    model = InsMOS(cfg).eval()
    seq = Sequence(args.sequence)
    first = max(0, args.scan - 2) if args.first is None else args.first
    batches = [batch_of(*window_of(seq, cfg, s, s)) for s in args.bn_scans]
    randomize_batch_norm(model, batches, gen)
    points, t, n_current, cells = window_of(seq, cfg, args.scan, first)
    tune_head(model, batch_of(points, t, n_current, cells), args.boxes_per_class, gen)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    export_model(model, out / "model.json", dict(note=f"parity case: random weights, seed {args.seed}"))
    from safetensors.numpy import save_file

    save_file({"window.points": np.ascontiguousarray(points, np.float32),
               "window.t": np.ascontiguousarray(t, np.int64),
               "window.n_current": np.array([n_current], np.int64)}, str(out / "window.safetensors"))
    if args.fixtures:
        write_fixtures_like_the_cli(out / "model.json", out / "exported" / "model.json", args.sequence,
                                    args.fixtures, args.scan, first)
    print(f"parity case {cfg.get('name')} {' '.join(args.set)}: {len(points)} window points, {n_current} current")
    return 0


if __name__ == "__main__":
    sys.exit(main())
