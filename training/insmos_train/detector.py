"""Instance detection module (DESIGN §3.2): 3D sparse encoder, BEV folding, 2D backbone, CenterHead.

Input: the current scan's points with 7 features [x, y, z, intensity, 3 MotionNet logits].
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from . import box_ops
from .sparse import ConvBNReLU, SparseTensor, mean_of_first, voxelize

NDIM = 3
BN_EPS = 1e-3
POINT_FEATURES = 7
HEATMAP_PRIOR = 0.01  # the heatmap bias starts at -log((1 - p) / p) = -log(99)


def grid_shape(cfg: dict) -> tuple[int, int, int]:
    r, vs = cfg["point_range"], cfg["voxel_size"]
    return tuple(int(round((r[3 + d] - r[d]) / vs)) for d in range(3))


def voxel_indices(xyz: torch.Tensor, cfg: dict):
    """Integer grid cells (N, 3) of float32 points and the mask of points inside the range.

    Computed as floor((p - min) / voxel) in float32, exactly like the C++ core.
    """
    lo = torch.tensor(cfg["point_range"][:3], dtype=torch.float32, device=xyz.device)
    vs = torch.tensor(cfg["voxel_size"], dtype=torch.float32, device=xyz.device)
    cells = torch.floor((xyz.float() - lo) / vs).long()
    inside = ((cells >= 0) & (cells < torch.tensor(grid_shape(cfg), device=xyz.device))).all(dim=1)
    return cells, inside


class EncoderStage(nn.Module):
    """sconv k3 s2 p1 + 2 x subm k3, each + BN + ReLU."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.down = ConvBNReLU(c_in, c_out, 3, NDIM, mode="strided", stride=2, eps=BN_EPS)
        self.subm1 = ConvBNReLU(c_out, c_out, 3, NDIM, eps=BN_EPS)
        self.subm2 = ConvBNReLU(c_out, c_out, 3, NDIM, eps=BN_EPS)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.subm2(self.subm1(self.down(x)))


# conv_out folds z: kernel 3 along z only, stride 2 along z, no padding.
CONV_OUT_KERNEL = (1, 1, 3)
CONV_OUT_STRIDE = (1, 1, 2)
CONV_OUT_PAD = (0, 0, 0)


class SparseEncoder(nn.Module):
    def __init__(self, widths, out_width: int):
        super().__init__()
        w_in, w1, w2, w4, w8 = widths
        self.conv_input = ConvBNReLU(POINT_FEATURES, w_in, 3, NDIM, eps=BN_EPS)
        self.conv1 = ConvBNReLU(w_in, w1, 3, NDIM, eps=BN_EPS)
        self.conv2 = EncoderStage(w1, w2)
        self.conv3 = EncoderStage(w2, w4)
        self.conv4 = EncoderStage(w4, w8)
        self.conv_out = ConvBNReLU(w8, out_width, CONV_OUT_KERNEL, NDIM, mode="strided",
                                   stride=CONV_OUT_STRIDE, pad=CONV_OUT_PAD, eps=BN_EPS)

    def forward(self, x: SparseTensor) -> list[SparseTensor]:
        x1 = self.conv1(self.conv_input(x))
        x2 = self.conv2(x1)
        x4 = self.conv3(x2)
        x8 = self.conv4(x4)
        return [x1, x2, x4, x8, self.conv_out(x8)]


def to_bev(x: SparseTensor, batch_size: int) -> torch.Tensor:
    """Dense (B, C * Z, Y, X) map of the last encoder tensor; channel = c * Z + z."""
    shape = x.cset.shape  # (X, Y, Z) in units of the stride
    stride = torch.tensor(x.stride, device=x.coords.device)
    cells = x.coords[:, 1:] // stride
    channels = x.feats.shape[1]
    dense = x.feats.new_zeros(batch_size, shape[2], shape[1], shape[0], channels)
    dense[x.coords[:, 0], cells[:, 2], cells[:, 1], cells[:, 0]] = x.feats
    # (B, Z, Y, X, C) -> (B, C, Z, Y, X) -> (B, C * Z, Y, X)
    return dense.permute(0, 4, 1, 2, 3).reshape(batch_size, channels * shape[2], shape[1], shape[0])


def conv2d_bn_relu(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
                         nn.BatchNorm2d(c_out, eps=BN_EPS), nn.ReLU())


class BevBackbone(nn.Module):
    """conv 3x3 to bev_width, bev_layers more 3x3 convs, then a 2x2 stride-2 transposed conv."""

    def __init__(self, c_in: int, width: int, layers: int, up_width: int):
        super().__init__()
        self.convs = nn.Sequential(conv2d_bn_relu(c_in, width), *[conv2d_bn_relu(width, width) for _ in range(layers)])
        self.up = nn.Sequential(nn.ConvTranspose2d(width, up_width, 2, stride=2, bias=False),
                                nn.BatchNorm2d(up_width, eps=BN_EPS), nn.ReLU())

    def forward(self, bev: torch.Tensor) -> torch.Tensor:
        return self.up(self.convs(bev))


class CenterHead(nn.Module):
    """1x1 convs: class heatmaps and the box code [dx, dy, z, log l, log w, log h, sin, cos]."""

    def __init__(self, c_in: int, n_classes: int):
        super().__init__()
        self.heatmap = nn.Conv2d(c_in, n_classes, 1)
        self.box = nn.Conv2d(c_in, 8, 1)
        nn.init.constant_(self.heatmap.bias, -math.log((1 - HEATMAP_PRIOR) / HEATMAP_PRIOR))

    def forward(self, x: torch.Tensor):
        return self.heatmap(x), self.box(x)


class Detector(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        if int(cfg["peak_kernel"]) > 1 and int(cfg["peak_kernel"]) % 2 == 0:
            raise ValueError(f"detector.peak_kernel must be odd (a centred neighbourhood), got {cfg['peak_kernel']}")
        self.cfg = cfg
        self.encoder = SparseEncoder(cfg["widths"], cfg["out_width"])
        z_out = self.bev_height()
        self.backbone = BevBackbone(cfg["out_width"] * z_out, cfg["bev_width"], cfg["bev_layers"], cfg["up_width"])
        self.head = CenterHead(cfg["up_width"], len(cfg["classes"]))

    def bev_height(self) -> int:
        z = grid_shape(self.cfg)[2]
        for _ in range(3):  # three k3 s2 p1 stages
            z = (z + 2 - 3) // 2 + 1
        return (z - 3) // 2 + 1  # conv_out: k3, s2, p0

    def voxelize(self, points7: torch.Tensor, batch: torch.Tensor):
        """Bounded 3D input tensor of the current scans and each point's voxel row (-1 out of range)."""
        cells, inside = voxel_indices(points7[:, :3], self.cfg)
        rows = torch.nonzero(inside).flatten()
        coords = torch.cat([batch[rows, None], cells[rows]], dim=1)
        sites, point_to_site = voxelize(coords)
        feats = mean_of_first(points7[rows], point_to_site, len(sites), self.cfg["max_points_per_voxel"])
        x = SparseTensor.from_coords(sites, feats, stride=1, shape=grid_shape(self.cfg))
        point_voxel = torch.full((len(points7),), -1, dtype=torch.long, device=points7.device)
        point_voxel[rows] = point_to_site
        return x, point_voxel

    def forward(self, x: SparseTensor, batch_size: int) -> dict:
        levels = self.encoder(x)
        bev = to_bev(levels[-1], batch_size)
        features = self.backbone(bev)
        heatmap, codes = self.head(features)
        return dict(levels=levels, bev=bev, heatmap=heatmap, codes=codes)

    @torch.no_grad()
    def decode(self, heatmap: torch.Tensor, codes: torch.Tensor) -> list[dict]:
        return [box_ops.decode_heads(heatmap[b], codes[b], self.cfg) for b in range(len(heatmap))]


def empty_detections() -> dict:
    return dict(boxes=np.zeros((0, 7)), labels=np.zeros(0, np.int64), scores=np.zeros(0))
