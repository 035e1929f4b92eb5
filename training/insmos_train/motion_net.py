"""MotionNet: the 4D sparse U-Net over the aligned scan window (DESIGN §3.1).

Input: 4D voxels (x, y, z, t) of the last N aligned scans, each with the constant feature 0.5.
Output: 3 logits (unlabeled, static, moving) per stride-1 voxel.
"""
from __future__ import annotations

import torch
from torch import nn

from .sparse import ConvBNReLU, SparseLinear, SparseTensor

NDIM = 4
BN_EPS = 1e-5
DOWN_KERNEL = (2, 2, 2, 1)
DOWN_STRIDE = (2, 2, 2, 1)
INPUT_FEATURE = 0.5


class BasicBlock(nn.Module):
    """relu(conv2(relu(conv1(x))) + shortcut(x)); the shortcut is a 1x1 conv + BN when widths differ."""

    def __init__(self, c_in: int, c_out: int, kernel, ndim: int, eps: float):
        super().__init__()
        self.conv1 = ConvBNReLU(c_in, c_out, kernel, ndim, eps=eps)
        self.conv2 = ConvBNReLU(c_out, c_out, kernel, ndim, relu=False, eps=eps)
        self.shortcut = ConvBNReLU(c_in, c_out, 1, ndim, relu=False, eps=eps) if c_in != c_out else None

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv2(self.conv1(x))
        skip = x if self.shortcut is None else self.shortcut(x)
        return y.replace(torch.relu(y.feats + skip.feats))


class Down(nn.Module):
    """Stride-2 k2 conv (width kept) + BN + ReLU, then a BasicBlock to the next width."""

    def __init__(self, c_in: int, c_out: int, block_kernel):
        super().__init__()
        self.conv = ConvBNReLU(c_in, c_in, DOWN_KERNEL, NDIM, mode="strided", stride=DOWN_STRIDE, eps=BN_EPS)
        self.block = BasicBlock(c_in, c_out, block_kernel, NDIM, BN_EPS)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.block(self.conv(x))


class Up(nn.Module):
    """Transposed k2 conv onto the skip's sites + BN + ReLU, concat the skip, BasicBlock."""

    def __init__(self, c_in: int, c_skip: int, c_out: int, block_kernel):
        super().__init__()
        self.conv = ConvBNReLU(c_in, c_out, DOWN_KERNEL, NDIM, mode="transposed", eps=BN_EPS)
        self.block = BasicBlock(c_out + c_skip, c_out, block_kernel, NDIM, BN_EPS)

    def forward(self, x: SparseTensor, skip: SparseTensor) -> SparseTensor:
        return self.block(self.conv(x, target=skip).cat(skip))


class MotionNet(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        enc, dec = list(cfg["enc_widths"]), list(cfg["dec_widths"])
        if len(enc) != 4 or len(dec) != 3:
            raise ValueError("motion_net needs 4 encoder widths (stem, b1, b2, b3) and 3 decoder widths (u2, u1, u0)")
        block_kernel = tuple(cfg["block_kernel"])
        self.stem = ConvBNReLU(1, enc[0], tuple(cfg["stem_kernel"]), NDIM, eps=BN_EPS)
        self.down = nn.ModuleList(Down(enc[i], enc[i + 1], block_kernel) for i in range(3))
        ups, c_in = [], enc[3]
        for c_skip, c_out in zip(reversed(enc[:3]), dec):
            ups.append(Up(c_in, c_skip, c_out, block_kernel))
            c_in = c_out
        self.up = nn.ModuleList(ups)
        self.out = SparseLinear(dec[-1], 3)

    def forward(self, x: SparseTensor) -> SparseTensor:
        levels = [self.stem(x)]
        for down in self.down:
            levels.append(down(levels[-1]))
        y = levels[-1]
        for up, skip in zip(self.up, reversed(levels[:-1])):
            y = up(y, skip)
        return self.out(y)


def window_tensor(coords4d: torch.Tensor) -> SparseTensor:
    """The MotionNet input: unique 4D sites (rows [batch, x, y, z, t]) with the constant feature."""
    feats = torch.full((len(coords4d), 1), INPUT_FEATURE, device=coords4d.device)
    return SparseTensor.from_coords(coords4d, feats)
