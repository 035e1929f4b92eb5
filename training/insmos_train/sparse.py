"""Sparse tensors and sparse convolutions in plain PyTorch: the reference semantics of the project.

The C++ core (``src/core/nn/sparse_conv.cpp``) reproduces exactly what is written here; the rules are
restated in ``docs/SPARSE_CONV.md``. In short:

* A sparse tensor is a set of integer sites ``coords`` (N, 1 + D) — batch index, then D spatial (and
  time) coordinates in units of the finest grid — with features (N, C), a *tensor stride* per
  dimension (every coordinate is a multiple of it) and, optionally, a bounded *spatial shape* (the
  grid size in units of the tensor stride; coordinates / stride must lie in [0, shape)).
* A kernel is described per dimension by its size k and pad p: tap j (0 <= j < k) has offset
  ``(j - p) * dilation``. Odd kernels are centred (p = (k - 1) / 2), the k = 2 downsampling kernels
  have p = 0, so their taps are {0, 1} x stride. The dilation is the input tensor stride for a
  convolution and the output (finer) tensor stride for a transposed convolution.
* Taps are numbered with x fastest, then y, z, t; weights are ``[kernel_volume, C_in, C_out]``.
* Convolution: ``out[o] = sum_k in[o + off_k] @ W[k]`` over the taps whose input site exists.
  Submanifold: the output sites are the input sites. Strided (stride factor S): the output sites
  are all multiples O of ``stride_out = stride_in * S`` (inside the spatial shape, if bounded) for
  which some ``O + off_k`` is an input site. For k = 2, p = 0, S = 2 that is
  ``floor(I / stride_out) * stride_out``; for k = 3, p = 1, S = 2 it is spconv's rule
  (``i = 2 o - 1 + k``).
* Transposed convolution onto an existing finer set F: ``out[f] = sum_k in[f - off_k] @ W[k]``,
  i.e. the exact transpose of the strided convolution from F with the same kernel.

Kernel maps (pairs of input/output row indices per tap) are built once per (input set, output set,
kernel) by a :class:`CoordinateManager` and reused by every layer that needs them.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch
from torch import nn

from . import sparse_native

# ---------------------------------------------------------------- coordinate packing
# Coordinates are packed into one int64 key, batch in the top bits, each coordinate a fixed-width
# unsigned digit (value + half). Values must stay MARGIN cells inside the digit's range, so adding a
# kernel offset never carries into the next digit: key(c + off) == key(c) + key_delta(off).
COORD_BITS = {3: 16, 4: 14}
TIME_BITS = 8
MARGIN = 64


def _bit_widths(ndim: int) -> list[int]:
    if ndim == 4:
        return [COORD_BITS[4]] * 3 + [TIME_BITS]
    return [COORD_BITS.get(ndim, 16)] * ndim


def pack(coords: torch.Tensor) -> torch.Tensor:
    """(N, 1 + D) int64 coordinates -> (N,) int64 keys that preserve equality."""
    ndim = coords.shape[1] - 1
    key = coords[:, 0].clone()
    for d, bits in enumerate(_bit_widths(ndim)):
        half = 1 << (bits - 1)
        limit = half - MARGIN
        value = coords[:, 1 + d]
        if value.numel() and (int(value.min()) < -limit or int(value.max()) >= limit):
            raise ValueError(f"coordinate {d} outside +-{limit} grid cells: cannot pack it")
        key = (key << bits) | (value + half)
    return key


def key_delta(offset: torch.Tensor) -> int:
    """The key difference of a coordinate offset (D,), valid for sites packed by :func:`pack`."""
    delta, shift = 0, 0
    widths = _bit_widths(len(offset))
    for d in reversed(range(len(offset))):
        delta += int(offset[d]) << shift
        shift += widths[d]
    return delta


class SiteIndex:
    """Coordinates -> row index of one coordinate set: its packed keys, sorted, searched with
    torch.searchsorted (CPU and CUDA alike)."""

    def __init__(self, coords: torch.Tensor):
        self.keys = pack(coords)
        self.size = len(self.keys)
        self.sorted_keys, self.order = torch.sort(self.keys)

    def find_keys(self, keys: torch.Tensor) -> torch.Tensor:
        """Row of each key in the set, -1 where absent."""
        if self.size == 0 or len(keys) == 0:
            return torch.full((len(keys),), -1, dtype=torch.long, device=keys.device)
        pos = torch.searchsorted(self.sorted_keys, keys).clamp_(max=self.size - 1)
        found = self.sorted_keys[pos] == keys
        return torch.where(found, self.order[pos], torch.full_like(pos, -1))

    def find(self, queries: torch.Tensor) -> torch.Tensor:
        """Row of each query coordinate (N, 1 + D), -1 where absent."""
        return self.find_keys(pack(queries))


# ---------------------------------------------------------------- kernels
@dataclass(frozen=True)
class Kernel:
    """Kernel size and pad per dimension (x, y, z[, t])."""

    size: tuple[int, ...]
    pad: tuple[int, ...]

    @staticmethod
    def make(size, ndim: int, pad=None) -> "Kernel":
        size = _per_dim(size, ndim)
        pad = tuple((k - 1) // 2 if k % 2 else 0 for k in size) if pad is None else _per_dim(pad, ndim)
        return Kernel(size, pad)

    @property
    def volume(self) -> int:
        v = 1
        for k in self.size:
            v *= k
        return v

    def taps(self) -> torch.Tensor:
        """(volume, D) tap offsets in units of the dilation, x fastest."""
        ranges = [range(-p, k - p) for k, p in zip(self.size, self.pad)]
        # itertools.product varies the last factor fastest, so build it reversed (t, z, y, x).
        rows = [tuple(reversed(t)) for t in itertools.product(*reversed(ranges))]
        return torch.tensor(rows, dtype=torch.long).reshape(-1, len(self.size))


def _per_dim(value, ndim: int) -> tuple[int, ...]:
    if isinstance(value, int):
        return (value,) * ndim
    value = tuple(int(v) for v in value)
    if len(value) != ndim:
        raise ValueError(f"expected {ndim} values, got {value}")
    return value


# ---------------------------------------------------------------- coordinate sets and maps
@dataclass
class CoordinateSet:
    coords: torch.Tensor  # (N, 1 + D) int64
    stride: tuple[int, ...]
    shape: tuple[int, ...] | None  # bounded grid size in units of the stride, or None
    # A time slice (CoordinateManager.time_slice) is the rows of `root` whose time is >= t_min;
    # a set that is no slice is its own root (t_min None).
    root: int = -1
    t_min: int | None = None
    _index: SiteIndex | None = field(default=None, repr=False)

    @property
    def index(self) -> SiteIndex:
        if self._index is None:
            self._index = SiteIndex(self.coords)
        return self._index

    def __len__(self) -> int:
        return len(self.coords)


@dataclass
class KernelMap:
    """The pairs of every tap, concatenated: tap k owns in_rows / out_rows[offsets[k]:offsets[k+1]]."""

    in_rows: torch.Tensor  # (P,) int64
    out_rows: torch.Tensor  # (P,) int64
    offsets: torch.Tensor  # (K + 1,) int64, on the CPU
    _grouped: dict = field(default_factory=dict, repr=False)

    @staticmethod
    def from_taps(taps: list) -> "KernelMap":
        """From [(in rows, out rows)] per tap."""
        sizes = [len(t[0]) for t in taps]
        offsets = torch.tensor([0] + sizes).cumsum(0)
        return KernelMap(torch.cat([t[0] for t in taps]), torch.cat([t[1] for t in taps]), offsets)

    @property
    def volume(self) -> int:
        return len(self.offsets) - 1

    @property
    def pairs(self) -> int:
        return int(self.offsets[-1])

    def tap(self, k: int):
        a, b = int(self.offsets[k]), int(self.offsets[k + 1])
        return self.in_rows[a:b], self.out_rows[a:b]

    def grouped(self, side: str, n_rows: int):
        """The pairs regrouped by their ``side`` ("out" or "in") row for the native kernels
        (sparse_native.pairs_by_row), made once per map and side: a map serves the forward and
        backward passes of every layer that shares it."""
        if side not in self._grouped:
            rows, other = (self.out_rows, self.in_rows) if side == "out" else (self.in_rows, self.out_rows)
            self._grouped[side] = sparse_native.pairs_by_row(rows.contiguous(), other.contiguous(), self.offsets,
                                                             n_rows)
        return self._grouped[side]


class CoordinateManager:
    """Owns the coordinate sets of one forward pass and caches their kernel maps.

    Sets are identified by an integer id; every layer that convolves the same set with the same
    kernel reuses the map.
    """

    def __init__(self):
        self.sets: list[CoordinateSet] = []
        self._maps: dict = {}
        self._strided: dict = {}
        self._slices: dict = {}

    def add(self, coords: torch.Tensor, stride, shape=None) -> int:
        self.sets.append(CoordinateSet(coords, tuple(stride), None if shape is None else tuple(shape)))
        self.sets[-1].root = len(self.sets) - 1
        return len(self.sets) - 1

    def time_slice(self, set_id: int, t_min: int | None) -> int:
        """The sites of a 4D set whose time (last coordinate) is >= t_min, in the set's row order.

        Slices are canonical: a slice of a slice is a slice of their root, and a slice that keeps
        every site is the set itself, so equal site sets share one id (and their kernel maps).
        ``t_min`` None keeps everything.
        """
        cset = self.sets[set_id]
        if t_min is None or (cset.t_min is not None and t_min <= cset.t_min):
            return set_id
        root = self.sets[cset.root]
        times = root.coords[:, -1]
        if len(times) == 0 or int(times.min()) >= t_min:
            return cset.root
        key = (cset.root, t_min)
        if key not in self._slices:
            keep = times >= t_min
            self.sets.append(CoordinateSet(root.coords[keep], root.stride, root.shape, root=cset.root, t_min=t_min))
            self._slices[key] = len(self.sets) - 1
        return self._slices[key]

    def rows_within(self, sub_id: int, set_id: int) -> torch.Tensor | None:
        """The rows of ``set_id`` that hold the sites of ``sub_id``, a time slice of it (None when
        they are the same set)."""
        if sub_id == set_id:
            return None
        sub, cset = self.sets[sub_id], self.sets[set_id]
        if sub.root != cset.root or sub.t_min is None or (cset.t_min is not None and sub.t_min < cset.t_min):
            raise ValueError("rows_within needs a time slice of the set")
        return torch.nonzero(cset.coords[:, -1] >= sub.t_min, as_tuple=True)[0]

    def strided_set(self, in_id: int, kernel: Kernel, factor: tuple[int, ...]) -> int:
        """The output set of a strided conv (see module doc), created once per (input, kernel, S)."""
        key = (in_id, kernel, factor)
        if key not in self._strided:
            src = self.sets[in_id]
            out_stride = tuple(s * f for s, f in zip(src.stride, factor))
            out_shape = None
            if src.shape is not None:
                out_shape = tuple(
                    (n + 2 * p - k) // f + 1 for n, k, p, f in zip(src.shape, kernel.size, kernel.pad, factor)
                )
            coords = _strided_sites(src.coords, src.stride, kernel, out_stride, out_shape)
            self._strided[key] = self.add(coords, out_stride, out_shape)
        return self._strided[key]

    def kernel_map(self, in_id: int, out_id: int, kernel: Kernel, dilation: tuple[int, ...]) -> KernelMap:
        """Pairs for ``out[o] += in[o + off_k] @ W[k]`` with off_k = tap_k * dilation."""
        key = (in_id, out_id, kernel, dilation)
        if key not in self._maps:
            self._maps[key] = _build_map(self.sets[in_id], self.sets[out_id], kernel, dilation, sign=+1)
        return self._maps[key]

    def transposed_map(self, in_id: int, out_id: int, kernel: Kernel) -> KernelMap:
        """Pairs for ``out[f] += in[f - off_k] @ W[k]``, off_k = tap_k * (output stride)."""
        key = ("T", in_id, out_id, kernel)
        if key not in self._maps:
            dilation = self.sets[out_id].stride
            self._maps[key] = _build_map(self.sets[in_id], self.sets[out_id], kernel, dilation, sign=-1)
        return self._maps[key]


def _strided_sites(coords, in_stride, kernel: Kernel, out_stride, out_shape) -> torch.Tensor:
    """Every multiple O of out_stride (inside out_shape) with some O + tap * in_stride an input site.

    The sites are ordered by first appearance when the input rows are visited in order and, for
    each row, its taps in order (what a hash-map insertion loop in C++ produces).
    """
    device = coords.device
    taps = kernel.taps().to(device) * torch.tensor(in_stride, device=device)
    if sparse_native.usable(coords) and len(coords):
        widths = _bit_widths(coords.shape[1] - 1)
        limits = [(1 << (b - 1)) - MARGIN for b in widths]
        sites = sparse_native.strided_sites(coords, taps, out_stride, out_shape, widths, limits)
        if sites is not None:
            return sites
    step = torch.tensor(out_stride, device=device)
    # candidate (row, tap) -> O = I - off
    cand = coords[:, None, 1:] - taps[None, :, :]
    if all(s & (s - 1) == 0 for s in out_stride):
        # power-of-two strides (every model's): floor mod and floor division are a mask and an
        # arithmetic shift on two's complement integers, the same values at a fraction of the cost
        ok = ((cand & (step - 1)) == 0).all(dim=2)
        if out_shape is not None:
            shift = torch.tensor([s.bit_length() - 1 for s in out_stride], device=device)
            cell = cand >> shift
    else:
        ok = (torch.remainder(cand, step) == 0).all(dim=2)
        if out_shape is not None:
            cell = torch.div(cand, step, rounding_mode="floor")
    if out_shape is not None:
        ok &= ((cell >= 0) & (cell < torch.tensor(out_shape, device=device))).all(dim=2)
    rows, tap_ids = torch.nonzero(ok, as_tuple=True)  # row-major: already in visiting order
    sites = torch.cat([coords[rows, :1], cand[rows, tap_ids]], dim=1)
    return voxelize(sites)[0]


def _build_map(src: CoordinateSet, dst: CoordinateSet, kernel: Kernel, dilation, sign: int) -> KernelMap:
    taps = kernel.taps() * torch.tensor(dilation)
    device = dst.coords.device
    out_rows_all = torch.arange(len(dst), device=device)
    dst_keys = dst.index.keys
    volume = len(taps)
    # A centred odd kernel on one set is symmetric: tap K-1-k is tap k with the pairs swapped.
    symmetric = src is dst and all(k % 2 == 1 and p == (k - 1) // 2 for k, p in zip(kernel.size, kernel.pad))
    native = sparse_native.usable(dst_keys)
    found = torch.empty(len(dst), dtype=torch.long) if native else None
    pairs: list = [None] * volume
    for k in range(volume):
        if symmetric and k > volume // 2:
            rows_in, rows_out = pairs[volume - 1 - k]
            pairs[k] = (rows_out, rows_in)
        elif symmetric and k == volume // 2:
            pairs[k] = (out_rows_all, out_rows_all)
        elif native:
            pairs[k] = sparse_native.merge_pairs(src.index, dst.index, sign * key_delta(taps[k]), found)
        else:
            rows = src.index.find_keys(dst_keys + sign * key_delta(taps[k]))
            hit = rows >= 0
            pairs[k] = (rows[hit], out_rows_all[hit])
    return KernelMap.from_taps(pairs)


# ---------------------------------------------------------------- the sparse tensor
class SparseTensor:
    """Features on the sites of a coordinate set owned by a CoordinateManager."""

    def __init__(self, feats: torch.Tensor, manager: CoordinateManager, set_id: int):
        self.feats = feats
        self.manager = manager
        self.set_id = set_id

    @staticmethod
    def from_coords(coords: torch.Tensor, feats: torch.Tensor, stride=1, shape=None, manager=None) -> "SparseTensor":
        ndim = coords.shape[1] - 1
        manager = CoordinateManager() if manager is None else manager
        set_id = manager.add(coords.long(), _per_dim(stride, ndim), shape)
        return SparseTensor(feats, manager, set_id)

    @property
    def cset(self) -> CoordinateSet:
        return self.manager.sets[self.set_id]

    @property
    def coords(self) -> torch.Tensor:
        return self.cset.coords

    @property
    def stride(self) -> tuple[int, ...]:
        return self.cset.stride

    @property
    def ndim(self) -> int:
        return self.coords.shape[1] - 1

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """Same sites, new features."""
        return SparseTensor(feats, self.manager, self.set_id)

    def time_slice(self, t_min: int | None) -> "SparseTensor":
        """The sites whose time is >= t_min, with their features (itself when it keeps all)."""
        return self.restrict(self.manager.time_slice(self.set_id, t_min))

    def restrict(self, set_id: int) -> "SparseTensor":
        """The features on ``set_id``, a time slice of this tensor's set."""
        rows = self.manager.rows_within(set_id, self.set_id)
        return self if rows is None else SparseTensor(self.feats[rows], self.manager, set_id)

    def cat(self, *others: "SparseTensor") -> "SparseTensor":
        for o in others:
            if o.manager is not self.manager or o.set_id != self.set_id:
                raise ValueError("concatenated sparse tensors must share their sites")
        return self.replace(torch.cat([self.feats] + [o.feats for o in others], dim=1))

    def __len__(self) -> int:
        return len(self.feats)


# ---------------------------------------------------------------- the convolution itself
class _GatherGemmScatter(torch.autograd.Function):
    """out[o] += in[i] @ W[k] for each tap's pairs; the backward recomputes the gathers instead of
    keeping them, so a layer stores only its input. fp32 CPU tensors use the native kernels."""

    @staticmethod
    def forward(ctx, feats, weight, kmap: KernelMap, n_out):
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        ctx.native = feats.dtype == torch.float32 and weight.dtype == torch.float32 and sparse_native.usable(feats, weight)
        if ctx.native:
            return sparse_native.conv_forward(feats, weight, kmap, n_out)
        out = feats.new_zeros(n_out, weight.shape[2])
        for k in range(kmap.volume):
            rows_in, rows_out = kmap.tap(k)
            if len(rows_in):
                out.index_add_(0, rows_out, feats.index_select(0, rows_in) @ weight[k])
        return out

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        kmap = ctx.kmap
        need_in, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if ctx.native:
            grad_feats, grad_weight = sparse_native.conv_backward(feats, weight, kmap, grad_out, need_in, need_w)
            return grad_feats, grad_weight, None, None
        grad_feats = torch.zeros_like(feats) if need_in else None
        grad_weight = torch.zeros_like(weight) if need_w else None
        for k in range(kmap.volume):
            rows_in, rows_out = kmap.tap(k)
            if len(rows_in) == 0:
                continue
            g = grad_out.index_select(0, rows_out)
            if grad_feats is not None:
                grad_feats.index_add_(0, rows_in, g @ weight[k].t())
            if grad_weight is not None:
                grad_weight[k] = feats.index_select(0, rows_in).t() @ g
        return grad_feats, grad_weight, None, None


def apply_kernel_map(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, n_out: int) -> torch.Tensor:
    return _GatherGemmScatter.apply(feats, weight, kmap, n_out)


class SparseConv(nn.Module):
    """Sparse convolution in 3D or 4D.

    ``mode``: "subm" (output sites = input sites), "strided" (new coarser sites, factor ``stride``),
    or "transposed" (onto the sites of a given finer tensor, see :meth:`forward`).
    """

    def __init__(self, c_in, c_out, kernel, ndim, mode="subm", stride=1, pad=None, bias=False):
        super().__init__()
        if mode not in ("subm", "strided", "transposed"):
            raise ValueError(f"unknown sparse conv mode {mode!r}")
        self.kernel = Kernel.make(kernel, ndim, pad)
        self.factor = _per_dim(stride, ndim)
        self.mode = mode
        self.weight = nn.Parameter(torch.empty(self.kernel.volume, c_in, c_out))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        # Kaiming-uniform over the fan-in of all taps, like a dense conv.
        bound = (6.0 / (c_in * self.kernel.volume)) ** 0.5 / 2 ** 0.5
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: SparseTensor, target: SparseTensor | None = None, out_set: int | None = None) -> SparseTensor:
        """``out_set`` (subm only): compute the outputs on this subset of x's sites (a time slice
        of x's set), exactly the rows of the full output that it holds."""
        m = x.manager
        if self.mode == "subm":
            out_id = x.set_id if out_set is None else out_set
            kmap = m.kernel_map(x.set_id, out_id, self.kernel, x.stride)
        elif self.mode == "strided":
            out_id = m.strided_set(x.set_id, self.kernel, self.factor)
            kmap = m.kernel_map(x.set_id, out_id, self.kernel, x.stride)
        else:
            if target is None:
                raise ValueError("a transposed conv needs the finer target tensor")
            out_id = target.set_id
            kmap = m.transposed_map(x.set_id, out_id, self.kernel)
        # kept for the multiply-add counter (macs.py)
        self.last_pairs = kmap.pairs
        feats = apply_kernel_map(x.feats, self.weight, kmap, len(m.sets[out_id]))
        if self.bias is not None:
            feats = feats + self.bias
        return SparseTensor(feats, m, out_id)


class SparseBatchNorm(nn.BatchNorm1d):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.replace(super().forward(x.feats))


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(torch.relu(x.feats))


class ConvBNReLU(nn.Module):
    """conv -> BN -> ReLU (ReLU optional): the unit that the export folds into one biased conv."""

    def __init__(self, c_in, c_out, kernel, ndim, mode="subm", stride=1, pad=None, relu=True, eps=1e-5):
        super().__init__()
        self.conv = SparseConv(c_in, c_out, kernel, ndim, mode, stride, pad)
        self.bn = SparseBatchNorm(c_out, eps=eps)
        self.relu = relu

    def forward(self, x: SparseTensor, target: SparseTensor | None = None, out_set: int | None = None) -> SparseTensor:
        y = self.bn(self.conv(x, target, out_set))
        return y.replace(torch.relu(y.feats)) if self.relu else y


class SparseLinear(nn.Module):
    """Per-site linear layer (a 1x1 conv with bias)."""

    def __init__(self, c_in, c_out, bias=True):
        super().__init__()
        self.linear = nn.Linear(c_in, c_out, bias=bias)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.linear(x.feats))


# ---------------------------------------------------------------- points <-> voxels
def voxelize(coords: torch.Tensor):
    """Unique sites of integer point coordinates (N, 1 + D).

    Returns (sites, point_to_site): the sites in order of first appearance among the points, and
    the site row of every point.
    """
    keys = pack(coords)
    unique_keys, inverse = torch.unique(keys, return_inverse=True)
    first = torch.full((len(unique_keys),), len(keys), dtype=torch.long, device=keys.device)
    first.scatter_reduce_(0, inverse, torch.arange(len(keys), device=keys.device), reduce="amin")
    order = torch.argsort(first)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(len(order), device=order.device)
    return coords[first[order]], rank[inverse]


def mean_of_first(feats: torch.Tensor, point_to_site: torch.Tensor, n_sites: int, max_points: int) -> torch.Tensor:
    """Per-site mean of the features of its first ``max_points`` points (in point order)."""
    order = torch.argsort(point_to_site, stable=True)
    sorted_sites = point_to_site[order]
    counts = torch.bincount(point_to_site, minlength=n_sites)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(len(order), device=feats.device) - starts[sorted_sites]
    keep = order[rank < max_points]
    sums = feats.new_zeros(n_sites, feats.shape[1]).index_add_(0, point_to_site[keep], feats[keep])
    used = counts.clamp(max=max_points).clamp(min=1).to(feats.dtype)
    return sums / used[:, None]
