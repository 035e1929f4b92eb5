#!/usr/bin/env python3
"""Training cost a step in process CPU time (docs/BENCHMARKS.md "Training"), robust to a shared
machine where wall-clock windows a second (scripts/train_throughput.sh) are not: per variant, the
mean CPU seconds of `collate`, forward, `total_loss`, backward and an Adam step over --steps
batches of 2 random full training windows (after one warm-up step), 1 torch thread, augmentation
on, no partial windows; and labelled MotionNet scans a CPU second (2 a step, or every window scan
with train.motion_loss_scans=window). Prints the machine's load before and after and the command.

    PY scripts/train_step_cpu.py --train /tmp/lead/train_pw --steps 2 lite lite-stream \\
        lite-stream:train.motion_loss_scans=window
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "training"))
from insmos_train.config import load_config  # noqa: E402
from insmos_train.dataset import WindowDataset  # noqa: E402
from insmos_train.losses import motion_loss_scans, total_loss  # noqa: E402
from insmos_train.network import InsMOS  # noqa: E402
from insmos_train.scan_window import collate  # noqa: E402


def load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--train", nargs="+", required=True, help="dataset roots or sequence folders")
    p.add_argument("--steps", type=int, default=2)
    p.add_argument("variants", nargs="+", help="CONFIG or CONFIG:KEY=VALUE[,KEY=VALUE...]")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"command: {' '.join(sys.argv)}\nload before: {load()}; {args.steps} steps + 1 warm-up, batch 2, 1 thread")
    for variant in args.variants:
        name, _, sets = variant.partition(":")
        cfg = load_config(name, [s for s in sets.split(",") if s] + ["train.partial_window_share=0.0"])
        torch.manual_seed(0)
        model = InsMOS(cfg).train()
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
        data = WindowDataset(args.train, cfg, train=True)
        prune = motion_loss_scans(cfg) == "current"
        labelled = 2 if prune else 2 * int(cfg["window"]["n_scans"])
        rng = np.random.default_rng(0)
        cpu = []
        for step in range(args.steps + 1):
            samples = [data[int(k)] for k in rng.choice(len(data), 2, replace=False)]
            c0 = time.process_time()
            batch = collate(samples)
            loss, _ = total_loss(model(batch, prune=prune), batch, cfg)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            if step:
                cpu.append(time.process_time() - c0)
        mean = float(np.mean(cpu))
        print(f"{variant}: {mean:.2f} CPU s a step, {2 / mean:.3f} windows / CPU s, "
              f"{labelled / mean:.3f} labelled MotionNet scans / CPU s", flush=True)
    print(f"load after: {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
