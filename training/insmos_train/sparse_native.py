"""Loads the native CPU kernels of sparse_native.cpp (compiled once with g++ -fopenmp, cached).

They are an accelerator only: the plain-PyTorch code of sparse.py and box_ops.py is the
reference, used on CUDA, when no compiler is present, or with ``INSMOS_NATIVE=0``;
tests/test_sparse.py and tests/test_boxes.py check that both give the same kernel maps, strided
sites, convolutions and voxel-in-box one-hots.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import sys
import warnings
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("sparse_native.cpp")
_lib = None
_tried = False


def _cache_dir() -> Path:
    return Path(os.environ.get("INSMOS_CACHE", Path.home() / ".cache" / "insmos")) / "native"


def _cpu_flags() -> bytes:
    """The CPU's feature flags: the library is built for this CPU (-march=native) and keyed by them."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.encode()
    except OSError:
        pass
    return b""


# -ffp-contract=off: every product is rounded before it is added, in every loop, whatever the
# compiler would otherwise fuse into FMAs (GCC's default for C++ fuses some loops and not others).
FLAGS = ["-O3", "-march=native", "-std=c++17", "-ffp-contract=off", "-fopenmp", "-shared", "-fPIC"]


def _compile() -> Path:
    source = SOURCE.read_bytes()
    tag = hashlib.sha256(source + " ".join(FLAGS).encode() + sys.platform.encode() + _cpu_flags()).hexdigest()[:12]
    target = _cache_dir() / f"insmos_sparse_{tag}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_suffix(f".{os.getpid()}.tmp")
        cmd = ["g++", *FLAGS, str(SOURCE), "-o", str(tmp)]
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        tmp.replace(target)
    return target


def library():
    """The loaded library, or None when native kernels are disabled or cannot be built."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("INSMOS_NATIVE", "1") == "0":
        return None
    try:
        lib = ctypes.CDLL(str(_compile()))
    except (OSError, subprocess.CalledProcessError, FileNotFoundError) as error:
        detail = getattr(error, "stderr", "") or str(error)
        warnings.warn(f"native sparse kernels unavailable, using plain PyTorch: {detail}")
        return None
    i64, ptr = ctypes.c_int64, ctypes.c_void_p
    lib.insmos_pairs_by_row.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, ptr]
    lib.insmos_conv_rows.argtypes = [ptr, i64, ptr, i64, ptr, ptr, ptr, i64, ptr]
    lib.insmos_conv_weight_grad.argtypes = [ptr, i64, ptr, i64, ptr, ptr, ptr, i64, ptr]
    lib.insmos_merge_pairs.restype = i64
    lib.insmos_merge_pairs.argtypes = [ptr, ptr, i64, ptr, ptr, i64, i64, ptr, ptr, ptr]
    lib.insmos_strided_sites.restype = i64
    lib.insmos_strided_sites.argtypes = [ptr, i64, i64, ptr, i64, ptr, ptr, ptr, ptr, ptr]
    lib.insmos_voxels_in_boxes.argtypes = [ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, i64, i64, ptr]
    _lib = lib
    return _lib


def usable(*tensors: torch.Tensor) -> bool:
    return library() is not None and all(t.device.type == "cpu" for t in tensors)


def _p(t: torch.Tensor):
    return ctypes.c_void_p(t.data_ptr()) if t is not None else None


def pairs_by_row(rows: torch.Tensor, other: torch.Tensor, offsets: torch.Tensor, n_rows: int):
    """A tap-major pair list regrouped by ``rows``: (begin (n_rows + 1,) int64, other rows (P,) int32,
    taps (P,) int32), each row's pairs in tap order."""
    n = len(rows)
    if n > 2**31 - 1 or n_rows > 2**31 - 1:
        raise ValueError("the native kernels hold at most 2^31 - 1 pairs and rows")
    begin = torch.empty(n_rows + 1, dtype=torch.long)
    other_out = torch.empty(n, dtype=torch.int32)
    taps = torch.empty(n, dtype=torch.int32)
    library().insmos_pairs_by_row(_p(rows), _p(other), _p(offsets), len(offsets) - 1, n_rows, _p(begin),
                                  _p(other_out), _p(taps))
    return begin, other_out, taps


def _conv_rows(feats, weight, grouped) -> torch.Tensor:
    """out[r] = sum over row r's pairs (tap order) of feats[other] @ weight[tap]."""
    begin, other, taps = grouped
    out = torch.empty(len(begin) - 1, weight.shape[2])
    library().insmos_conv_rows(_p(feats), feats.shape[1], _p(weight), weight.shape[2], _p(begin), _p(other),
                               _p(taps), len(begin) - 1, _p(out))
    return out


def conv_forward(feats, weight, kmap, n_out):
    """out[o] = sum over the taps k (in order) of feats[i] @ W[k] for the pairs (i, o) of tap k."""
    feats, weight = feats.contiguous().float(), weight.contiguous().float()
    return _conv_rows(feats, weight, kmap.grouped("out", n_out))


def conv_backward(feats, weight, kmap, grad_out, need_in: bool, need_weight: bool):
    feats, weight, grad_out = feats.contiguous().float(), weight.contiguous().float(), grad_out.contiguous().float()
    grad_in = grad_w = None
    if need_in:  # the transposed product: the pairs by input row, W[k]^T
        grad_in = _conv_rows(grad_out, weight.transpose(1, 2).contiguous(), kmap.grouped("in", len(feats)))
    if need_weight:
        grad_w = torch.zeros_like(weight)
        library().insmos_conv_weight_grad(_p(feats), feats.shape[1], _p(grad_out), weight.shape[2],
                                          _p(kmap.in_rows), _p(kmap.out_rows), _p(kmap.offsets),
                                          len(kmap.offsets) - 1, _p(grad_w))
    return grad_in, grad_w


def strided_sites(coords: torch.Tensor, offsets: torch.Tensor, step, shape, bits, limit):
    """The distinct candidates O = I - offset (sparse._strided_sites) in order of first appearance, or
    None when one lies outside the packable range (the torch path raises pack's error)."""
    coords = coords.contiguous()
    n, dim = len(coords), coords.shape[1] - 1
    offsets = offsets.to(torch.long).contiguous()
    out = torch.empty(n * len(offsets), 1 + dim, dtype=torch.long)
    vec = lambda v: torch.tensor(list(v), dtype=torch.long)  # noqa: E731
    step_t, bits_t, limit_t = vec(step), vec(bits), vec(limit)
    shape_t = vec(shape) if shape is not None else None
    count = library().insmos_strided_sites(_p(coords), n, dim, _p(offsets), len(offsets), _p(step_t), _p(shape_t),
                                           _p(bits_t), _p(limit_t), _p(out))
    return None if count < 0 else out[:count].clone()


def voxels_in_boxes(v, x_order, x_lo, x_hi, centre, half, c, s, reach, labels, onehot):
    """box_ops.voxels_in_boxes's test on its x-sorted candidates, written into ``onehot`` (float32)."""
    f64 = [t.to(torch.float64).contiguous() for t in (v, centre, half, c, s, reach)]
    i64 = [t.to(torch.long).contiguous() for t in (x_order, x_lo, x_hi, labels)]
    if not onehot.is_contiguous() or onehot.dtype != torch.float32:
        raise ValueError("voxels_in_boxes writes into a contiguous float32 one-hot")
    library().insmos_voxels_in_boxes(_p(f64[0]), _p(i64[0]), _p(i64[1]), _p(i64[2]), _p(f64[1]), _p(f64[2]),
                                     _p(f64[3]), _p(f64[4]), _p(f64[5]), _p(i64[3]), len(i64[1]), onehot.shape[1],
                                     _p(onehot))


def merge_pairs(src_index, dst_index, delta: int, found: torch.Tensor):
    """(source rows, destination rows) where destination key + delta is a source key, in
    destination row order, by a merge of the two sets' sorted keys (sparse.SiteIndex);
    ``found`` is scratch of one int64 per destination site."""
    n = dst_index.size
    rows_in = torch.empty(n, dtype=torch.long)
    rows_out = torch.empty(n, dtype=torch.long)
    count = library().insmos_merge_pairs(_p(src_index.sorted_keys), _p(src_index.order), src_index.size,
                                         _p(dst_index.sorted_keys), _p(dst_index.order), n, int(delta), _p(found),
                                         _p(rows_in), _p(rows_out))
    return rows_in[:count], rows_out[:count]
