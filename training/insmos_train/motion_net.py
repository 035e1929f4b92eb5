"""MotionNet: the 4D sparse U-Net over the aligned scan window (DESIGN §3.1).

Input: 4D voxels (x, y, z, t) of the last N aligned scans, each with the constant feature 0.5.
Output: 3 logits (unlabeled, static, moving) per stride-1 voxel.

Exact pruning. Only the outputs at the newest scans' sites are used (t >= t_min, t = 0 for the
current scan), and a layer's output at time t depends on its input at t - r .. t + r only, where
r = (k_t - 1) / 2 is its temporal reach (0 for the k_t = 1 stem, down and up convs, 1 for 3^4
blocks). Walking back from the output, each layer therefore needs its input only on the sites
with t >= t_min - r; :func:`plan_depths` computes these horizons and the forward computes every
layer on those time slices only (CoordinateManager.time_slice). The values on the sites computed
are exactly those of the full pass; only the sites nobody reads are skipped.
"""
from __future__ import annotations

import torch
from torch import nn

from .scan_window import motion_frame
from .sparse import ConvBNReLU, SparseLinear, SparseTensor

NDIM = 4
BN_EPS = 1e-5
DOWN_KERNEL = (2, 2, 2, 1)
DOWN_STRIDE = (2, 2, 2, 1)
INPUT_FEATURE = 0.5


class BasicBlock(nn.Module):
    """relu(conv2(relu(conv1(x))) + shortcut(x)); the shortcut is a 1x1 conv + BN when widths differ."""

    def __init__(self, c_in: int, c_out: int, kernel, ndim: int, eps: float, causal: bool = False):
        super().__init__()
        pad = kernel_pad(kernel, causal)
        self.conv1 = ConvBNReLU(c_in, c_out, kernel, ndim, pad=pad, eps=eps)
        self.conv2 = ConvBNReLU(c_out, c_out, kernel, ndim, pad=pad, relu=False, eps=eps)
        self.shortcut = ConvBNReLU(c_in, c_out, 1, ndim, relu=False, eps=eps) if c_in != c_out else None
        self.reach = temporal_reach(kernel, causal)

    def forward(self, x: SparseTensor, depth: int | None = None) -> SparseTensor:
        """The outputs on x's sites with t >= -depth (all of them when depth is None)."""
        m = x.manager
        mid = m.time_slice(x.set_id, None if depth is None else -(depth + self.reach))
        out = m.time_slice(x.set_id, None if depth is None else -depth)
        y = self.conv2(self.conv1(x, out_set=mid), out_set=out)
        x_out = x.restrict(out)
        skip = x_out if self.shortcut is None else self.shortcut(x_out)
        return y.replace(torch.relu(y.feats + skip.feats))


class Down(nn.Module):
    """Stride-2 k2 conv (width kept) + BN + ReLU, then a BasicBlock to the next width."""

    def __init__(self, c_in: int, c_out: int, block_kernel, causal: bool = False):
        super().__init__()
        self.conv = ConvBNReLU(c_in, c_in, DOWN_KERNEL, NDIM, mode="strided", stride=DOWN_STRIDE, eps=BN_EPS)
        self.block = BasicBlock(c_in, c_out, block_kernel, NDIM, BN_EPS, causal)

    def forward(self, x: SparseTensor, depth: int | None = None) -> SparseTensor:
        # The k_t = 1 strided conv keeps each site's time, so it needs x only where the block does.
        x_in = x.time_slice(None if depth is None else -(depth + 2 * self.block.reach))
        return self.block(self.conv(x_in), depth)


class Up(nn.Module):
    """Transposed k2 conv onto the skip's sites + BN + ReLU, concat the skip, BasicBlock."""

    def __init__(self, c_in: int, c_skip: int, c_out: int, block_kernel, causal: bool = False):
        super().__init__()
        self.conv = ConvBNReLU(c_in, c_out, DOWN_KERNEL, NDIM, mode="transposed", eps=BN_EPS)
        self.block = BasicBlock(c_out + c_skip, c_out, block_kernel, NDIM, BN_EPS, causal)

    def forward(self, x: SparseTensor, skip: SparseTensor, depth: int | None = None) -> SparseTensor:
        t_in = None if depth is None else -(depth + 2 * self.block.reach)
        skip = skip.time_slice(t_in)
        return self.block(self.conv(x.time_slice(t_in), target=skip).cat(skip), depth)


class MotionNet(nn.Module):
    def __init__(self, cfg: dict):
        super().__init__()
        enc, dec = list(cfg["enc_widths"]), list(cfg["dec_widths"])
        if len(enc) != 4 or len(dec) != 3:
            raise ValueError("motion_net needs 4 encoder widths (stem, b1, b2, b3) and 3 decoder widths (u2, u1, u0)")
        block_kernel, stem_kernel = tuple(cfg["block_kernel"]), tuple(cfg["stem_kernel"])
        causal = is_causal(cfg)
        motion_frame(cfg)  # a model with an unknown input frame fails when it is built, not at its first scan
        self.stem = ConvBNReLU(1, enc[0], stem_kernel, NDIM, pad=kernel_pad(stem_kernel, causal), eps=BN_EPS)
        self.down = nn.ModuleList(Down(enc[i], enc[i + 1], block_kernel, causal) for i in range(3))
        ups, c_in = [], enc[3]
        for c_skip, c_out in zip(reversed(enc[:3]), dec):
            ups.append(Up(c_in, c_skip, c_out, block_kernel, causal))
            c_in = c_out
        self.up = nn.ModuleList(ups)
        self.out = SparseLinear(dec[-1], 3)
        self.stem_reach = temporal_reach(stem_kernel, causal)

    def forward(self, x: SparseTensor, depth: int | None = None) -> SparseTensor:
        """Logits on x's sites with t >= -depth (every site when depth is None): depth 0 gives
        the current scan's sites only, computing no more than they need (module doc)."""
        plan = plan_depths(depth, self.down[0].block.reach)
        x = x.time_slice(None if depth is None else -(plan["level"][0] + self.stem_reach))
        levels = [self.stem(x, out_set=x.manager.time_slice(x.set_id, _t_min(plan["level"][0])))]
        for i, down in enumerate(self.down):
            levels.append(down(levels[-1], plan["level"][i + 1]))
        y = levels[-1]
        for i, (up, skip) in enumerate(zip(self.up, reversed(levels[:-1]))):
            y = up(y, skip, plan["up"][i])
        return self.out(y)


def is_causal(motion_cfg: dict) -> bool:
    """``motion_net.causal``: every temporal kernel reads the current and earlier scans only."""
    return bool(motion_cfg.get("causal", False))


def kernel_pad(kernel, causal: bool) -> tuple[int, ...]:
    """Pads of a MotionNet submanifold kernel: centred in x, y, z; in t centred, or, causal,
    k_t - 1, so that its taps reach t - (k_t - 1) .. t (a conv reads in[o + tap], sparse.py)."""
    size = [int(k) for k in kernel]
    if not causal and size[3] % 2 == 0:
        raise ValueError(f"motion_net kernel {size}: an even temporal size needs motion_net.causal")
    pad = [(k - 1) // 2 for k in size]
    if causal:
        pad[3] = size[3] - 1
    return tuple(pad)


def temporal_reach(kernel, causal: bool = False) -> int:
    """How many scans before a site a submanifold conv of this kernel reads (its t pad); a centred
    kernel reads as many after it, a causal one none."""
    return kernel_pad(kernel, causal)[3]


def past_reach(motion_cfg: dict) -> int:
    """How many scans before the current one the current scan's logits can depend on: the window
    needs n_scans >= past_reach + 1 for a causal MotionNet to be computable scan by scan (its
    logits are then those of a stream of every earlier scan, docs/DESIGN.md "Streaming")."""
    causal = is_causal(motion_cfg)
    plan = plan_depths(0, temporal_reach(tuple(motion_cfg["block_kernel"]), causal))
    return plan["level"][0] + temporal_reach(tuple(motion_cfg["stem_kernel"]), causal)


def check_window(cfg: dict) -> None:
    """A causal MotionNet must see every scan its current logits depend on (past_reach)."""
    motion = cfg["motion_net"]
    if is_causal(motion) and int(cfg["window"]["n_scans"]) < past_reach(motion) + 1:
        raise ValueError(f"a causal motion_net reaches {past_reach(motion)} scans back: window.n_scans must be "
                         f">= {past_reach(motion) + 1} (it is {cfg['window']['n_scans']})")


def _t_min(depth: int | None) -> int | None:
    return None if depth is None else -depth


def plan_depths(depth: int | None, block_reach: int) -> dict:
    """How many past scans each tensor of the U-Net must cover for the output to cover ``depth``
    (None throughout when depth is None: the unpruned network).

    ``level[i]``: the encoder level i output (stem, down.0-2); ``up[i]``: up.i's block output;
    ``up_in[i]``: up.i's input (its transposed conv and the skip it concatenates). A BasicBlock
    (two convs of reach r) widens by 2r, the k_t = 1 down/up convs by nothing, and a level that
    feeds both a skip and the next down conv needs the larger of the two.
    """
    if depth is None:
        return dict(level=[None] * 4, up=[None] * 3, up_in=[None] * 3)
    grow = 2 * block_reach
    up = [0, 0, depth]
    for i in (1, 0):
        up[i] = up[i + 1] + grow
    up_in = [d + grow for d in up]
    level = [0, 0, 0, up_in[0]]
    for i in (2, 1, 0):
        level[i] = max(up_in[2 - i], level[i + 1] + grow)
    return dict(level=level, up=up, up_in=up_in)


def window_tensor(coords4d: torch.Tensor) -> SparseTensor:
    """The MotionNet input: unique 4D sites (rows [batch, x, y, z, t]) with the constant feature."""
    feats = torch.full((len(coords4d), 1), INPUT_FEATURE, device=coords4d.device)
    return SparseTensor.from_coords(coords4d, feats)
