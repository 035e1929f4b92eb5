"""Multiply-adds per module of a configuration on a real window (``train.py macs``).

Sparse convs count their actual pairs (sum over taps of pairs x C_in x C_out), dense convs their
full output grids. This sizes the ``lite`` configuration for the C++ core (DESIGN §10).
"""
from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn

from .config import load_config
from .dataset import WindowDataset
from .network import InsMOS, count_parameters
from .scan_window import collate
from .sparse import SparseConv, SparseLinear


def _layer_macs(module, inputs, output) -> int:
    if isinstance(module, SparseConv):
        return module.last_pairs * module.weight.shape[1] * module.weight.shape[2]
    if isinstance(module, SparseLinear):
        return len(output.feats) * module.linear.in_features * module.linear.out_features
    if isinstance(module, nn.Conv2d):
        k = module.kernel_size[0] * module.kernel_size[1]
        return output.numel() // output.shape[0] * module.in_channels * k // module.groups
    if isinstance(module, nn.ConvTranspose2d):
        k = module.kernel_size[0] * module.kernel_size[1]
        return inputs[0].numel() // inputs[0].shape[0] * module.out_channels * k
    return 0


GROUPS = [("motion_net", "MotionNet"), ("detector.encoder", "3D encoder"), ("detector.backbone", "BEV backbone"),
          ("detector.head", "CenterHead"), ("fusion", "fusion decoder")]


@torch.no_grad()
def count_macs(config, sequence, scan: int, overrides=()) -> dict:
    cfg = load_config(config, overrides)
    model = InsMOS(cfg).eval()
    dataset = WindowDataset([sequence], cfg, train=False, full_windows_only=False, require_labels=False)
    index = next(k for k, (_, i) in enumerate(dataset.items) if i == scan)
    sample = dataset[index]
    per_layer: OrderedDict[str, int] = OrderedDict()
    handles = []
    for name, module in model.named_modules():
        if isinstance(module, (SparseConv, SparseLinear, nn.Conv2d, nn.ConvTranspose2d)):
            handles.append(module.register_forward_hook(
                lambda m, i, o, name=name: per_layer.__setitem__(name, per_layer.get(name, 0) + _layer_macs(m, i, o))))
    batch = collate([sample])
    out = model(batch)
    for h in handles:
        h.remove()
    groups = OrderedDict((label, 0) for _, label in GROUPS)
    for name, macs in per_layer.items():
        for prefix, label in GROUPS:
            if name.startswith(prefix):
                groups[label] += macs
                break
    sites = dict(window_points=int(len(sample["coords4d"])), current_points=int(sample["n_current"]),
                 voxels_4d=int(len(batch["coords4d"])))
    if "levels" in out:
        sites["voxels_3d"] = [int(len(level)) for level in out["levels"]]
    return dict(config=cfg.get("name"), parameters=count_parameters(model), total=sum(per_layer.values()),
                groups=groups, layers=per_layer, sites=sites)


def format_macs(report: dict) -> str:
    lines = [f"config {report['config']}: {report['parameters'] / 1e6:.2f} M parameters, "
             f"{report['total'] / 1e9:.2f} G multiply-adds per scan", f"sites: {report['sites']}"]
    for label, macs in report["groups"].items():
        lines.append(f"  {label:16s} {macs / 1e9:8.3f} G")
    lines.append("per layer:")
    for name, macs in report["layers"].items():
        lines.append(f"  {name:48s} {macs / 1e6:10.1f} M")
    return "\n".join(lines)
