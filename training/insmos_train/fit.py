"""``train.py fit``: training on CPU, one GPU, or several processes through ``torchrun`` (DDP).

``torchrun --nproc_per_node K training/train.py fit ...`` uses gloo on CPU and NCCL on GPUs; each
process trains on its shard of the samples and the validation counts are summed over processes.
Writes ``OUT/last.pt`` (every epoch, for --resume), ``OUT/best.pt`` (best validation moving IoU),
``OUT/log.csv`` and ``OUT/config.json``.
"""
from __future__ import annotations

import copy
import csv
import json
import os
import random
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from .dataset import WindowDataset
from .export import _unwrap, exported_tensors, load_any, load_checkpoint, save_checkpoint
from .losses import motion_loss_scans, total_loss
from .metrics import MovingIoU
from .network import InsMOS, count_parameters, moving_label
from .scan_window import collate
from .sparse import Kernel, SparseConv


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


class Distributed:
    """The process group when launched by torchrun (WORLD_SIZE > 1), else a single process."""

    def __init__(self, device_request: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        use_cuda = device_request != "cpu" and torch.cuda.is_available()
        if device_request == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("--device cuda was asked for, but no CUDA device is available")
        self.device = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
        if use_cuda:
            torch.cuda.set_device(self.device)
        if self.world > 1:
            dist.init_process_group("nccl" if use_cuda else "gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def sum(self, values: list[float]) -> list[float]:
        if self.world == 1:
            return values
        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return t.tolist()

    def close(self) -> None:
        if self.world > 1:
            dist.destroy_process_group()


class EpochSampler(torch.utils.data.Sampler):
    """This process's share of an epoch: all samples, or a fresh random subset of ``per_epoch`` of
    them every epoch (shuffled by (seed, epoch)); process r of W takes every W-th of them."""

    def __init__(self, n: int, shuffle: bool, seed: int, rank: int = 0, world: int = 1, per_epoch: int = 0):
        self.n, self.shuffle, self.seed, self.rank, self.world = n, shuffle, seed, rank, world
        self.per_epoch = min(per_epoch, n) if per_epoch > 0 else n
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _order(self) -> list[int]:
        if not self.shuffle:
            return list(range(self.per_epoch))
        g = torch.Generator().manual_seed(self.seed * 100003 + self.epoch)
        return torch.randperm(self.n, generator=g)[: self.per_epoch].tolist()

    def __iter__(self):
        return iter(self._order()[self.rank::self.world])

    def __len__(self) -> int:
        return len(range(self.rank, self.per_epoch, self.world))


def _loader(dataset, batch_size, shuffle, ctx: Distributed, workers: int, seed: int, per_epoch: int = 0):
    sampler = EpochSampler(len(dataset), shuffle, seed, ctx.rank, ctx.world, per_epoch)
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, sampler=sampler,
        collate_fn=lambda samples: samples, num_workers=workers, worker_init_fn=dataset.worker_init,
        persistent_workers=workers > 0)


@torch.no_grad()
def validate(model, loader, ctx: Distributed, progress: bool) -> dict:
    model.eval()
    iou_final, iou_motion = MovingIoU(), MovingIoU()
    for samples in tqdm(loader, desc="validate", disable=not (progress and ctx.main), unit="batch", leave=False):
        batch = collate(samples, ctx.device)
        out = model(batch)
        mos = torch.cat(batch["mos"]).numpy()
        iou_final.add(moving_label(out["logits"]).cpu().numpy(), mos)
        iou_motion.add(moving_label(out["motion_logits"]).cpu().numpy(), mos)
    model.train()
    tp, fp, fn, mtp, mfp, mfn = ctx.sum([iou_final.tp, iou_final.fp, iou_final.fn,
                                         iou_motion.tp, iou_motion.fp, iou_motion.fn])
    return dict(val_moving_iou=tp / max(tp + fp + fn, 1), val_motion_iou=mtp / max(mtp + mfp + mfn, 1))


def warm_start(model: torch.nn.Module, checkpoint) -> dict:
    """Copies into ``model`` every tensor of ``checkpoint`` (.pt, or an exported .json) whose name
    and shape match, and converts the sparse conv weights whose kernel taps are a subset of the
    checkpoint's (:func:`convert_taps`); the rest keeps its fresh initialisation. Returns
    {"copied", "converted", "total"} (tensors copied as they are, converted, of the model).

    This lets variants of one architecture (the ablations: fewer instance layers, no detector,
    another window; the streaming MotionNet's causal 3x3x3x2 blocks from the centred 3x3x3x3 ones)
    start from one trained model, so that a short, equal fine-tuning budget compares the variants
    instead of their luck in the first steps.

    ``checkpoint`` is a training checkpoint (.pt) or an exported model (.json + .safetensors, e.g.
    models/default.json): adapting the shipped model to a new sensor starts from what users have.
    """
    source_model = load_any(checkpoint)
    if Path(checkpoint).suffix == ".json":
        source = exported_tensors(source_model)
    else:
        source = load_checkpoint(checkpoint, map_location="cpu")["model"]
    target = model.state_dict()
    matched = {k: v for k, v in source.items() if k in target and target[k].shape == v.shape}
    converted = {}
    source_convs = dict(_unwrap(source_model).named_modules())
    for name, conv in _unwrap(model).named_modules():
        key = f"{name}.weight"
        src = source_convs.get(name)
        if (isinstance(conv, SparseConv) and isinstance(src, SparseConv) and key not in matched
                and key in source and conv.weight.shape[1:] == source[key].shape[1:]):
            weight = convert_taps(source[key], src.kernel, conv.kernel)
            if weight is not None:
                converted[key] = weight
    target.update(matched)
    target.update(converted)
    model.load_state_dict(target)
    return dict(copied=len(matched), converted=len(converted), total=len(target))


def convert_taps(weight: torch.Tensor, source: Kernel, target: Kernel) -> torch.Tensor | None:
    """A (volume, c_in, c_out) conv weight of kernel ``source`` as one of kernel ``target``: each
    target tap takes the source tap of the same offset (so a causal 3x3x3x2 kernel, t offsets -1
    and 0, keeps those of a centred 3x3x3x3 one and drops its +1, which never had input at the
    current scan); None when a target tap has no source tap of its offset."""
    if len(source.size) != len(target.size):
        return None
    index = {tuple(o): k for k, o in enumerate(source.taps().tolist())}
    rows = [index.get(tuple(o)) for o in target.taps().tolist()]
    if any(r is None for r in rows):
        return None
    return weight[torch.tensor(rows, dtype=torch.long)].clone()


# What `train.py calibrate` chooses (config paths); a fine-tune starts with its init's values.
CALIBRATED_KEYS = ("decision", "refinement.beta0", "refinement.theta1", "refinement.alpha_static",
                   "detector.min_box_score")


def inherit_calibration(cfg: dict, init, explicit=()) -> str | None:
    """A fine-tune of an exported model (``--init M.json``) starts with M's calibration: its
    decision rule, refinement beta0 / theta1 / alpha_static and per-class min_box_score, except the
    keys in ``explicit`` (given with --set). Without it the exported fine-tune would label by
    argmax, which with the 5x moving weight calls far too much moving (docs/TRAINING.md,
    "Calibration"), until it is calibrated; M's values are the better guess where no labelled
    data of the new sensor is at hand. Returns M's name when anything was taken, else None."""
    if init is None or Path(init).suffix != ".json":
        return None
    source = json.loads(Path(init).read_text()).get("config", {})
    taken = False
    for key in CALIBRATED_KEYS:
        if any(e == key or e.startswith(key + ".") for e in explicit):
            continue
        section, _, leaf = key.partition(".")
        src = source.get(section)
        if src is None or (leaf and (leaf not in src or section not in cfg)):
            continue
        if section == "detector" and src.get("classes") != cfg[section].get("classes"):
            continue
        if leaf:
            cfg[section][leaf] = copy.deepcopy(src[leaf])
        else:
            cfg[section] = copy.deepcopy(src)
        taken = True
    return Path(init).name if taken else None


FREEZABLE = ("motion_net", "detector", "fusion")


def frozen_modules(tcfg: dict) -> list[str]:
    """``train.freeze``: the top-level modules whose weights and BatchNorm statistics a run keeps
    (a list, or one name or "a,b" from ``--set train.freeze=detector``). Fine-tuning on autolabels,
    whose boxes hold the moving objects only, keeps the shipped detector's boxes this way."""
    names = tcfg.get("freeze", [])
    if isinstance(names, str):
        names = [n for n in names.split(",") if n]
    unknown = [n for n in names if n not in FREEZABLE]
    if unknown:
        raise ValueError(f"train.freeze: {unknown} are not modules of the network (freezable: {', '.join(FREEZABLE)})")
    return list(names)


def fit(cfg: dict, train_roots, val_roots, out_dir, device="auto", resume=False, progress=True,
        max_steps: int | None = None, init: str | None = None, explicit=()) -> dict:
    """``explicit``: the config keys given on the command line (--set), which an exported
    ``init``'s calibration does not replace (inherit_calibration)."""
    ctx = Distributed(device)
    inherited = inherit_calibration(cfg, init, explicit)
    tcfg = cfg["train"]
    seed_everything(int(tcfg["seed"]) + ctx.rank)
    out_dir = Path(out_dir)
    if ctx.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")
    model = InsMOS(cfg).to(ctx.device)
    frozen = frozen_modules(tcfg)
    for name in frozen:
        if getattr(model, name, None) is None:
            raise ValueError(f"train.freeze: this config has no {name!r}")
        getattr(model, name).requires_grad_(False)
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=tcfg["lr"],
                                 weight_decay=tcfg["weight_decay"])
    scheduler = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=tcfg["lr_decay"])
    start_epoch, best, history = 0, -1.0, []
    resuming = resume and (out_dir / "last.pt").exists()
    if init and not resuming:  # a resumed run has its own tensors
        counts = warm_start(model, init)
        if ctx.main:
            print(f"initialised {counts['copied'] + counts['converted']} of {counts['total']} tensors from {init} "
                  f"({counts['copied']} copied, {counts['converted']} conv weights converted tap by tap offset)")
    if resuming:
        state = load_checkpoint(out_dir / "last.pt", map_location=ctx.device)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = state["info"]["epoch"] + 1
        best = state["info"].get("best_val_moving_iou", -1.0)
        if ctx.main:
            print(f"resumed from {out_dir / 'last.pt'} at epoch {start_epoch}")
    train_model = model
    if ctx.world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    train_set = WindowDataset(train_roots, cfg, train=True, stride=int(tcfg["train_stride"]))
    val_set = WindowDataset(val_roots, cfg, train=False, stride=int(tcfg["val_stride"])) if val_roots else None
    workers = int(tcfg["workers"])
    train_loader = _loader(train_set, int(tcfg["batch_size"]), True, ctx, workers, int(tcfg["seed"]),
                           int(tcfg["epoch_windows"]))
    val_loader = _loader(val_set, 1, False, ctx, workers, int(tcfg["seed"])) if val_set else None
    if ctx.main:
        print(f"model {cfg.get('name', '?')}: {count_parameters(model) / 1e6:.2f} M parameters; "
              f"{len(train_set)} training windows, {len(val_set) if val_set else 0} validation windows; "
              f"device {ctx.device}, {ctx.world} process(es)")
    log_path = out_dir / "log.csv"
    # the loss on every window scan's MotionNet logits needs the unpruned pass
    prune = motion_loss_scans(cfg) == "current"
    step = 0
    for epoch in range(start_epoch, int(tcfg["epochs"])):
        train_loader.sampler.set_epoch(epoch)
        train_model.train()
        for name in frozen:  # frozen BatchNorm keeps its statistics too
            getattr(model, name).eval()
        sums, count, scans, t0 = {}, 0, 0, time.perf_counter()
        bar = tqdm(train_loader, desc=f"epoch {epoch}", disable=not (progress and ctx.main), unit="batch")
        for samples in bar:
            batch = collate(samples, ctx.device)
            out = train_model(batch, prune=prune)
            loss, parts = total_loss(out, batch, cfg)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            for k, v in dict(parts, loss=float(loss.detach())).items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            scans += len(samples)
            step += 1
            bar.set_postfix(loss=f"{sums['loss'] / count:.3f}")
            if max_steps is not None and step >= max_steps:
                break
        scheduler.step()
        elapsed = time.perf_counter() - t0
        totals = ctx.sum([scans, elapsed])
        row = dict(epoch=epoch, steps=count, train_scans_per_s=totals[0] / max(totals[1] / ctx.world, 1e-9),
                   lr=optimizer.param_groups[0]["lr"], **{f"train_{k}": v / max(count, 1) for k, v in sums.items()})
        if val_loader is not None:
            row.update(validate(model, val_loader, ctx, progress))
        history.append(row)
        if ctx.main:
            improved = row.get("val_moving_iou", -1.0) > best
            best = max(best, row.get("val_moving_iou", -1.0))
            info = dict(epoch=epoch, best_val_moving_iou=best, **{k: v for k, v in row.items() if k != "epoch"})
            if inherited:
                info["calibration_inherited_from"] = inherited
            save_checkpoint(out_dir / "last.pt", model, optimizer, scheduler, **info)
            if improved or val_loader is None:
                save_checkpoint(out_dir / "best.pt", model, **info)
            _append_csv(log_path, row)
            print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()), flush=True)
        if max_steps is not None and step >= max_steps:
            break
    ctx.close()
    return dict(history=history, best_val_moving_iou=best, out_dir=str(out_dir))


def _append_csv(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)
