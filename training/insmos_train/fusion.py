"""Upsample fusion module with the instance pyramid (DESIGN §3.3).

The decoder climbs from the encoder's stride-8 level back to stride 1 with UR blocks. At the
levels listed in ``instance_levels`` (strides 8, 4, 2, 1) every voxel gets the one-hot class of the
predicted box containing it, concatenated to its features.
"""
from __future__ import annotations

import torch
from torch import nn

from . import box_ops
from .detector import BN_EPS, CONV_OUT_KERNEL, CONV_OUT_PAD, NDIM
from .sparse import ConvBNReLU, SparseLinear, SparseTensor

LEVEL_STRIDES = (8, 4, 2, 1)


class SparseBasicBlock(nn.Module):
    """relu(BN(subm(relu(BN(subm(x))))) + x)."""

    def __init__(self, c: int):
        super().__init__()
        self.conv1 = ConvBNReLU(c, c, 3, NDIM, eps=BN_EPS)
        self.conv2 = ConvBNReLU(c, c, 3, NDIM, relu=False, eps=BN_EPS)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = self.conv2(self.conv1(x))
        return y.replace(torch.relu(y.feats + x.feats))


class URBlock(nn.Module):
    """T = BasicBlock(lateral); X = [bottom, T]; M = subm(2C -> C); R[c] = X[2c] + X[2c+1];
    out = inverse conv (k3, onto the finer encoder level) of M + R, or M + R itself at stride 1."""

    def __init__(self, c: int, c_out: int | None):
        super().__init__()
        self.transform = SparseBasicBlock(c)
        self.merge = ConvBNReLU(2 * c, c, 3, NDIM, eps=BN_EPS)
        self.inverse = None if c_out is None else ConvBNReLU(c, c_out, 3, NDIM, mode="transposed", eps=BN_EPS)

    def forward(self, lateral: SparseTensor, bottom: SparseTensor, target: SparseTensor | None = None) -> SparseTensor:
        t = self.transform(lateral)
        x = bottom.cat(t)
        m = self.merge(x)
        reduced = x.feats.view(len(x), m.feats.shape[1], 2).sum(dim=2)
        y = m.replace(m.feats + reduced)
        return y if self.inverse is None else self.inverse(y, target=target)


class Fusion(nn.Module):
    def __init__(self, cfg: dict, det_cfg: dict):
        super().__init__()
        self.levels = tuple(int(s) for s in cfg["instance_levels"])
        unknown = set(self.levels) - set(LEVEL_STRIDES)
        if unknown:
            raise ValueError(f"instance_levels may only hold strides {LEVEL_STRIDES}, got {sorted(unknown)}")
        self.det_cfg = det_cfg
        self.n_classes = len(det_cfg["classes"])
        w_in, w1, w2, w4, w8 = det_cfg["widths"]
        w_out = det_cfg["out_width"]
        extra = {s: self.n_classes if s in self.levels else 0 for s in LEVEL_STRIDES}
        # step 1: back from conv_out onto the stride-8 sites, one-hot, subm
        self.inv_out = ConvBNReLU(w_out, w8, CONV_OUT_KERNEL, NDIM, mode="transposed", pad=CONV_OUT_PAD, eps=BN_EPS)
        self.fuse8 = ConvBNReLU(w8 + extra[8], w8, 3, NDIM, eps=BN_EPS)
        # steps 3-5: UR blocks down to stride 1, each followed by one-hot + subm
        self.up8 = URBlock(w8, w4)
        self.fuse4 = ConvBNReLU(w4 + extra[4], w4, 3, NDIM, eps=BN_EPS)
        self.up4 = URBlock(w4, w2)
        self.fuse2 = ConvBNReLU(w2 + extra[2], w2, 3, NDIM, eps=BN_EPS)
        self.up2 = URBlock(w2, w1)
        self.fuse1 = ConvBNReLU(w1 + extra[1], w1, 3, NDIM, eps=BN_EPS)
        # step 6: last UR block without inverse, subm, one-hot again, subm, linear
        self.up1 = URBlock(w1, None)
        self.refine = ConvBNReLU(w1, w1, 3, NDIM, eps=BN_EPS)
        self.final = ConvBNReLU(w1 + extra[1], w1, 3, NDIM, eps=BN_EPS)
        self.classifier = SparseLinear(w1, 3)

    def instance_onehot(self, x: SparseTensor, detections: list[dict]) -> torch.Tensor:
        """(N, n_classes) one-hot of the class of the box containing each voxel of x."""
        stride = x.stride[0]
        cells = x.coords[:, 1:] // torch.tensor(x.stride, device=x.coords.device)
        # at stride 8 after conv_out the z stride differs; the pyramid levels all have cubic strides
        onehot = torch.zeros(len(x), self.n_classes, device=x.feats.device)
        for b, det in enumerate(detections):
            rows = torch.nonzero(x.coords[:, 0] == b).flatten()
            if len(rows) and len(det["boxes"]):
                onehot[rows] = box_ops.voxels_in_boxes(
                    cells[rows], det["boxes"], det["labels"], self.n_classes,
                    self.det_cfg["point_range"][:3], self.det_cfg["voxel_size"], stride)
        return onehot.to(x.feats.dtype)

    def _with_instances(self, x: SparseTensor, stride: int, detections) -> SparseTensor:
        if stride not in self.levels:
            return x
        return x.replace(torch.cat([x.feats, self.instance_onehot(x, detections)], dim=1))

    def forward(self, levels: list[SparseTensor], detections: list[dict]) -> dict:
        x1, x2, x4, x8, x_out = levels
        y8 = self.inv_out(x_out, target=x8)
        y8 = self.fuse8(self._with_instances(y8, 8, detections))
        y4 = self.fuse4(self._with_instances(self.up8(y8, y8, target=x4), 4, detections))
        y2 = self.fuse2(self._with_instances(self.up4(x4, y4, target=x2), 2, detections))
        y1 = self.fuse1(self._with_instances(self.up2(x2, y2, target=x1), 1, detections))
        z = self.refine(self.up1(x1, y1))
        z = self.final(self._with_instances(z, 1, detections))
        logits = self.classifier(z)
        return dict(fused=[y8, y4, y2, y1, z], logits=logits)
