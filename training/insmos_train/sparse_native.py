"""Loads the native CPU kernels of sparse_native.cpp (compiled once with g++ -fopenmp, cached).

They are an accelerator only: sparse.py's plain-PyTorch code is the reference, used on CUDA,
when no compiler is present, or with ``INSMOS_NATIVE=0``; tests/test_sparse.py checks that both
give the same kernel maps and convolutions.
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


def _compile() -> Path:
    source = SOURCE.read_bytes()
    tag = hashlib.sha256(source + sys.platform.encode() + _cpu_flags()).hexdigest()[:12]
    target = _cache_dir() / f"insmos_sparse_{tag}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_suffix(f".{os.getpid()}.tmp")
        cmd = ["g++", "-O3", "-march=native", "-std=c++17", "-fopenmp", "-shared", "-fPIC", str(SOURCE), "-o", str(tmp)]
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
    lib.insmos_table_build.restype = ptr
    lib.insmos_table_build.argtypes = [ptr, i64]
    lib.insmos_table_free.argtypes = [ptr]
    lib.insmos_table_pairs.restype = i64
    lib.insmos_table_pairs.argtypes = [ptr, ptr, i64, i64, ptr, ptr]
    lib.insmos_pairs_by_row.argtypes = [ptr, ptr, ptr, i64, i64, ptr, ptr, ptr]
    lib.insmos_conv_rows.argtypes = [ptr, i64, ptr, i64, ptr, ptr, ptr, i64, ptr]
    lib.insmos_conv_weight_grad.argtypes = [ptr, i64, ptr, i64, ptr, ptr, ptr, i64, ptr]
    _lib = lib
    return _lib


def usable(*tensors: torch.Tensor) -> bool:
    return library() is not None and all(t.device.type == "cpu" for t in tensors)


def _p(t: torch.Tensor):
    return ctypes.c_void_p(t.data_ptr()) if t is not None else None


class HashTable:
    """A native hash table of packed keys (row index per key)."""

    def __init__(self, keys: torch.Tensor):
        self.keys = keys.contiguous()
        self._handle = library().insmos_table_build(_p(self.keys), len(self.keys))

    def __del__(self):
        if getattr(self, "_handle", None) and library() is not None:
            library().insmos_table_free(self._handle)
            self._handle = None

    def pairs(self, query_keys: torch.Tensor, delta: int):
        """(rows in this table, rows of the queries) where query + delta is present, in query order."""
        query_keys = query_keys.contiguous()
        n = len(query_keys)
        rows_in = torch.empty(n, dtype=torch.long)
        rows_out = torch.empty(n, dtype=torch.long)
        count = library().insmos_table_pairs(self._handle, _p(query_keys), n, int(delta), _p(rows_in), _p(rows_out))
        return rows_in[:count], rows_out[:count]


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
