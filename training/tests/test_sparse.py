"""The sparse convolution semantics (docs/SPARSE_CONV.md): hand cases, dense equivalence, gradients."""
import itertools

import pytest
import torch
import torch.nn.functional as F

from insmos_train import sparse as sp


def tensor(coords, feats=None, stride=1, shape=None, channels=1, dtype=torch.float64):
    coords = torch.as_tensor(coords, dtype=torch.long)
    if feats is None:
        feats = torch.arange(1, len(coords) + 1, dtype=dtype)[:, None].repeat(1, channels)
    return sp.SparseTensor.from_coords(coords, torch.as_tensor(feats, dtype=dtype), stride, shape)


def ones_conv(c_in, c_out, kernel, ndim, **kw):
    conv = sp.SparseConv(c_in, c_out, kernel, ndim, **kw).double()
    with torch.no_grad():
        conv.weight.fill_(1.0)
    return conv


# ---------------------------------------------------------------- taps
def test_taps_run_x_fastest_and_centre_odd_kernels():
    taps = sp.Kernel.make(3, 3).taps()
    assert taps.shape == (27, 3)
    assert taps[0].tolist() == [-1, -1, -1]
    assert taps[1].tolist() == [0, -1, -1]
    assert taps[3].tolist() == [-1, 0, -1]
    assert taps[9].tolist() == [-1, -1, 0]
    assert taps[13].tolist() == [0, 0, 0]


def test_even_kernels_use_offsets_zero_and_one():
    taps = sp.Kernel.make((2, 2, 2, 1), 4).taps()
    assert taps.tolist() == [[x, y, z, 0] for z in (0, 1) for y in (0, 1) for x in (0, 1)]


def test_4d_tap_order_has_time_slowest():
    taps = sp.Kernel.make(3, 4).taps()
    assert taps.shape == (81, 4)
    assert taps[27].tolist() == [-1, -1, -1, 0]
    assert taps[40].tolist() == [0, 0, 0, 0]


# ---------------------------------------------------------------- sites
def test_k2_stride2_sites_are_floor_of_input_sites():
    coords = [[0, 0, 0, 0, 0], [0, 1, 1, 0, 0], [0, -1, 0, 0, -3], [0, 3, 2, 5, -3], [1, 0, 0, 0, 0]]
    x = tensor(coords)
    conv = ones_conv(1, 1, (2, 2, 2, 1), 4, mode="strided", stride=(2, 2, 2, 1))
    y = conv(x)
    assert y.stride == (2, 2, 2, 1)
    # first appearance order: row 0 and 1 share (0,0,0,0)
    assert y.coords.tolist() == [[0, 0, 0, 0, 0], [0, -2, 0, 0, -3], [0, 2, 2, 4, -3], [1, 0, 0, 0, 0]]
    assert y.feats[:, 0].tolist() == [1 + 2, 3, 4, 5]


def test_k3_stride2_pad1_sites_follow_the_spconv_rule():
    # 1-D along x inside a bounded grid of 5 cells: i = 2o - 1 + k, k in {0,1,2}
    x = tensor([[0, 1, 0, 0], [0, 4, 0, 0]], shape=(5, 1, 1))
    conv = ones_conv(1, 1, (3, 1, 1), 3, mode="strided", stride=(2, 1, 1))
    y = conv(x)
    # i = 1 -> o in {0, 1}; i = 4 -> o = 2 (o = 5/2 is not an integer); output shape 3
    # visiting order: row 0 taps -1, 0, +1 give O = 2, (1: odd), 0
    assert y.coords[:, 1].tolist() == [2, 0, 4]
    assert y.cset.shape == (3, 1, 1)
    assert y.feats[:, 0].tolist() == [1.0, 1.0, 2.0]


def test_bounded_grid_drops_sites_past_the_edge():
    # grid of 4 cells: i = 3 would activate o = 2, which is outside the 2-cell output grid
    x = tensor([[0, 3, 0, 0]], shape=(4, 1, 1))
    y = ones_conv(1, 1, (3, 1, 1), 3, mode="strided", stride=(2, 1, 1))(x)
    assert y.cset.shape == (2, 1, 1)
    assert y.coords[:, 1].tolist() == [2]


def test_pad0_odd_kernel_on_z_like_conv_out():
    # kernel 3 on z with pad 0, stride 2, grid of 5 -> 2 cells; i in {2o, 2o+1, 2o+2}
    x = tensor([[0, 0, 0, 0], [0, 0, 0, 2], [0, 0, 0, 4]], shape=(1, 1, 5))
    y = ones_conv(1, 1, (1, 1, 3), 3, mode="strided", stride=(1, 1, 2), pad=(0, 0, 0))(x)
    assert y.coords[:, 3].tolist() == [0, 2]
    assert y.feats[:, 0].tolist() == [1 + 2, 2 + 3]


def test_submanifold_keeps_sites_and_uses_dilation_of_the_stride():
    x = tensor([[0, 0, 0, 0], [0, 2, 0, 0], [0, 4, 0, 0], [0, 1, 0, 0]], stride=(1, 1, 1))
    y = ones_conv(1, 1, 3, 3)(x)
    assert torch.equal(y.coords, x.coords)
    assert y.feats[:, 0].tolist() == [1 + 4, 2 + 4, 3, 4 + 1 + 2]
    x2 = tensor([[0, 0, 0, 0], [0, 2, 0, 0], [0, 4, 0, 0]], stride=(2, 2, 2))
    y2 = ones_conv(1, 1, 3, 3)(x2)
    assert y2.feats[:, 0].tolist() == [1 + 2, 1 + 2 + 3, 2 + 3]


def test_transposed_conv_writes_only_onto_existing_fine_sites():
    fine = tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 3, 0, 0]])
    down = ones_conv(1, 1, (2, 1, 1), 3, mode="strided", stride=(2, 1, 1))
    coarse = down(fine)
    assert coarse.coords[:, 1].tolist() == [0, 2]
    up = sp.SparseConv(1, 1, (2, 1, 1), 3, mode="transposed").double()
    with torch.no_grad():
        up.weight[:, 0, 0] = torch.tensor([10.0, 100.0])
    y = up(coarse.replace(torch.tensor([[1.0], [2.0]], dtype=torch.float64)), target=fine)
    assert y.set_id == fine.set_id
    # fine x = 0 <- coarse 0 with tap 0; x = 1 <- coarse 0 with tap 1; x = 3 <- coarse 2 with tap 1
    assert y.feats[:, 0].tolist() == [10.0, 100.0, 200.0]


# ---------------------------------------------------------------- dense equivalence
def dense_grid(n, channels, generator):
    coords = torch.tensor(list(itertools.product(range(n), repeat=3)), dtype=torch.long)[:, [2, 1, 0]]
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], dim=1)
    feats = torch.randn(len(coords), channels, generator=generator, dtype=torch.float64)
    return coords, feats


def to_dense(coords, feats, shape, stride=1):
    """(C, Z, Y, X) dense grid of a sparse tensor whose coords are multiples of stride."""
    out = torch.zeros(feats.shape[1], *reversed(shape), dtype=feats.dtype)
    c = coords[:, 1:] // stride
    out[:, c[:, 2], c[:, 1], c[:, 0]] = feats.t()
    return out


def torch_weight(weight, kernel):
    """[K, Cin, Cout] with x fastest -> conv3d's [Cout, Cin, kz, ky, kx]."""
    kx, ky, kz = kernel
    return weight.reshape(kz, ky, kx, weight.shape[1], weight.shape[2]).permute(4, 3, 0, 1, 2)


@pytest.mark.parametrize("kernel,stride,pad", [(3, 1, 1), ((3, 3, 3), 2, 1), ((2, 2, 2), 2, 0), ((1, 1, 3), (1, 1, 2), 0)])
def test_matches_dense_conv3d_on_a_full_grid(kernel, stride, pad):
    g = torch.Generator().manual_seed(0)
    n, c_in, c_out = 6, 3, 4
    coords, feats = dense_grid(n, c_in, g)
    mode = "subm" if stride == 1 else "strided"
    conv = sp.SparseConv(c_in, c_out, kernel, 3, mode=mode, stride=stride, pad=pad).double()
    x = sp.SparseTensor.from_coords(coords, feats, shape=(n, n, n))
    y = conv(x)
    k = sp._per_dim(kernel, 3)
    s = sp._per_dim(stride, 3)
    p = sp._per_dim(pad, 3)
    ref = F.conv3d(to_dense(coords, feats, (n, n, n))[None], torch_weight(conv.weight, k),
                   stride=tuple(reversed(s)), padding=tuple(reversed(p)))[0]
    out_shape = y.cset.shape
    assert tuple(reversed(out_shape)) == tuple(ref.shape[1:])
    got = to_dense(y.coords // torch.tensor([1, *s]), y.feats, out_shape)
    assert torch.allclose(got, ref, atol=1e-10)
    assert len(y) == ref[0].numel()  # a full grid activates every output cell


def test_transposed_matches_dense_conv_transpose3d():
    g = torch.Generator().manual_seed(1)
    n, c_in, c_out = 4, 2, 3
    coords, feats = dense_grid(n, c_in, g)
    fine = sp.SparseTensor.from_coords(coords, feats)
    coarse = sp.SparseConv(c_in, c_in, 2, 3, mode="strided", stride=2).double()(fine)
    coarse = coarse.replace(torch.randn(len(coarse), c_in, generator=g, dtype=torch.float64))
    up = sp.SparseConv(c_in, c_out, 2, 3, mode="transposed").double()
    y = up(coarse, target=fine)
    dense_coarse = to_dense(coarse.coords, coarse.feats, (n // 2,) * 3, stride=2)
    w = up.weight.reshape(2, 2, 2, c_in, c_out).permute(3, 4, 0, 1, 2)  # [Cin, Cout, kz, ky, kx]
    ref = F.conv_transpose3d(dense_coarse[None], w, stride=2)[0]
    assert torch.allclose(to_dense(y.coords, y.feats, (n,) * 3), ref, atol=1e-10)


# ---------------------------------------------------------------- 4D against a naive loop
def naive_conv(coords, feats, weight, kernel: sp.Kernel, dilation, out_coords, sign=+1):
    lookup = {tuple(c.tolist()): i for i, c in enumerate(coords)}
    taps = kernel.taps()
    out = torch.zeros(len(out_coords), weight.shape[2], dtype=feats.dtype)
    for o, oc in enumerate(out_coords.tolist()):
        for k, tap in enumerate(taps.tolist()):
            q = (oc[0],) + tuple(c + sign * t * d for c, t, d in zip(oc[1:], tap, dilation))
            if q in lookup:
                out[o] += feats[lookup[q]] @ weight[k]
    return out


def random_4d(n_points, extent, channels, seed, stride=(1, 1, 1, 1)):
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randint(-extent, extent, (n_points, 3), generator=g)
    t = -torch.randint(0, 4, (n_points, 1), generator=g)
    b = torch.randint(0, 2, (n_points, 1), generator=g)
    coords = torch.cat([b, xyz, t], dim=1) * torch.tensor([1, *stride])
    coords = torch.unique(coords, dim=0)
    return coords, torch.randn(len(coords), channels, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("kernel,stride", [(3, 1), ((5, 5, 5, 1), 1), ((2, 2, 2, 1), (2, 2, 2, 1))])
def test_4d_conv_matches_naive_loop(kernel, stride):
    coords, feats = random_4d(300, 4, 3, seed=2)
    mode = "subm" if stride == 1 else "strided"
    conv = sp.SparseConv(3, 2, kernel, 4, mode=mode, stride=stride).double()
    x = sp.SparseTensor.from_coords(coords, feats)
    y = conv(x)
    ref = naive_conv(coords, feats, conv.weight.detach(), conv.kernel, (1, 1, 1, 1), y.coords)
    assert torch.allclose(y.feats, ref, atol=1e-10)


def test_4d_subm_at_a_coarse_stride_and_transposed_match_naive_loop():
    coords, feats = random_4d(300, 6, 2, seed=3)
    x = sp.SparseTensor.from_coords(coords, feats)
    down = sp.SparseConv(2, 2, (2, 2, 2, 1), 4, mode="strided", stride=(2, 2, 2, 1)).double()
    coarse = down(x)
    block = sp.SparseConv(2, 3, 3, 4).double()
    y = block(coarse)
    ref = naive_conv(coarse.coords, coarse.feats.detach(), block.weight.detach(), block.kernel, (2, 2, 2, 1), y.coords)
    assert torch.allclose(y.feats, ref, atol=1e-10)
    up = sp.SparseConv(3, 2, (2, 2, 2, 1), 4, mode="transposed").double()
    z = up(y, target=x)
    ref_up = naive_conv(y.coords, y.feats.detach(), up.weight.detach(), up.kernel, (1, 1, 1, 1), x.coords, sign=-1)
    assert torch.allclose(z.feats, ref_up, atol=1e-10)


def test_kernel_maps_are_cached_per_set_and_kernel():
    coords, feats = random_4d(100, 3, 1, seed=4)
    x = sp.SparseTensor.from_coords(coords, feats)
    a, b = sp.SparseConv(1, 1, 3, 4).double(), sp.SparseConv(1, 1, 3, 4).double()
    a(x), b(x)
    assert len(x.manager._maps) == 1
    s1 = sp.SparseConv(1, 1, (2, 2, 2, 1), 4, mode="strided", stride=(2, 2, 2, 1)).double()(x)
    s2 = sp.SparseConv(1, 1, (2, 2, 2, 1), 4, mode="strided", stride=(2, 2, 2, 1)).double()(x)
    assert s1.set_id == s2.set_id


# ---------------------------------------------------------------- gradients
@pytest.mark.parametrize("mode", ["subm", "strided", "transposed"])
def test_gradcheck(mode):
    coords, feats = random_4d(40, 2, 2, seed=5)
    x = sp.SparseTensor.from_coords(coords, feats.requires_grad_())
    if mode == "transposed":
        coarse = sp.SparseConv(2, 2, (2, 2, 2, 1), 4, mode="strided", stride=(2, 2, 2, 1)).double()(x)
        conv = sp.SparseConv(2, 3, (2, 2, 2, 1), 4, mode="transposed").double()
        src = coarse.replace(torch.randn(len(coarse), 2, dtype=torch.float64, requires_grad=True))

        def f(inp, w):
            return sp.apply_kernel_map(inp, w, x.manager.transposed_map(coarse.set_id, x.set_id, conv.kernel), len(x))

        assert torch.autograd.gradcheck(f, (src.feats, conv.weight))
        return
    conv = sp.SparseConv(2, 3, 3 if mode == "subm" else (2, 2, 2, 1), 4, mode=mode,
                         stride=1 if mode == "subm" else (2, 2, 2, 1)).double()
    y = conv(x)
    kmap = x.manager.kernel_map(x.set_id, y.set_id, conv.kernel, x.stride)
    assert torch.autograd.gradcheck(lambda inp, w: sp.apply_kernel_map(inp, w, kmap, len(y)), (x.feats, conv.weight))


# ---------------------------------------------------------------- points <-> voxels
def test_voxelize_orders_sites_by_first_appearance():
    pts = torch.tensor([[0, 5, 0, 0], [0, 1, 0, 0], [0, 5, 0, 0], [0, 2, 0, 0], [0, 1, 0, 0]])
    sites, p2s = sp.voxelize(pts)
    assert sites[:, 1].tolist() == [5, 1, 2]
    assert p2s.tolist() == [0, 1, 0, 2, 1]


def test_mean_of_first_points_caps_each_voxel():
    p2s = torch.tensor([0, 0, 1, 0, 0, 0, 0, 0])
    feats = torch.tensor([[1.0], [2.0], [7.0], [3.0], [4.0], [5.0], [100.0], [100.0]])
    mean = sp.mean_of_first(feats, p2s, 2, max_points=5)
    assert mean[:, 0].tolist() == [3.0, 7.0]


def test_pack_rejects_coordinates_it_cannot_hold():
    with pytest.raises(ValueError, match="cannot pack"):
        sp.pack(torch.tensor([[0, 1 << 20, 0, 0]]))


# ---------------------------------------------------------------- native kernels == torch reference
@pytest.mark.skipif(sp.sparse_native.library() is None, reason="no C++ compiler for the native kernels")
@pytest.mark.parametrize("kernel,mode,stride", [(3, "subm", 1), ((2, 2, 2, 1), "strided", (2, 2, 2, 1)),
                                                ((2, 2, 2, 1), "transposed", 1)])
def test_native_kernels_match_the_torch_reference(monkeypatch, kernel, mode, stride):
    coords, feats64 = random_4d(2000, 10, 5, seed=7)
    feats = feats64.float()

    def run(native: bool):
        monkeypatch.setattr(sp.sparse_native, "usable", lambda *t: native and sp.sparse_native.library() is not None)
        x = sp.SparseTensor.from_coords(coords, feats.clone().requires_grad_())
        torch.manual_seed(0)
        conv = sp.SparseConv(5, 6, kernel, 4, mode=mode if mode != "transposed" else "transposed", stride=stride)
        if mode == "transposed":
            coarse = sp.SparseConv(5, 5, (2, 2, 2, 1), 4, mode="strided", stride=(2, 2, 2, 1))(x)
            y = conv(coarse, target=x)
            kmap = x.manager.transposed_map(coarse.set_id, x.set_id, conv.kernel)
        else:
            y = conv(x)
            kmap = x.manager.kernel_map(x.set_id, y.set_id, conv.kernel, x.stride)
        y.feats.square().sum().backward()
        return kmap, y.feats.detach(), x.feats.grad, conv.weight.grad

    ref, nat = run(False), run(True)
    assert torch.equal(ref[0].in_rows, nat[0].in_rows) and torch.equal(ref[0].out_rows, nat[0].out_rows)
    assert torch.equal(ref[0].offsets, nat[0].offsets)
    for a, b in zip(ref[1:], nat[1:]):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("native", [False, True])
@pytest.mark.parametrize("kernel,stride,pad", [((2, 2, 2, 1), (2, 2, 2, 1), None), (3, 2, 1), ((1, 1, 3), (1, 1, 2), 0)])
def test_strided_sites_equal_floor_mod_and_division(monkeypatch, native, kernel, stride, pad):
    # the torch path's masks and shifts for power-of-two strides and the native candidates + hash,
    # against floor mod / division and voxelize, on negative and positive sites, bounded and
    # unbounded, at an input stride above 1
    from insmos_train import sparse_native
    if native and sparse_native.library() is None:
        pytest.skip("no native kernels")
    if not native:
        monkeypatch.setattr(sparse_native, "usable", lambda *t: False)
    ndim = 4 if isinstance(kernel, tuple) and len(kernel) == 4 else 3
    k = sp.Kernel.make(kernel, ndim, pad)
    in_stride = (2,) * ndim if ndim == 3 else (2, 2, 2, 1)
    factor = sp._per_dim(stride, ndim)
    out_stride = tuple(a * b for a, b in zip(in_stride, factor))
    g = torch.Generator().manual_seed(3)
    coords = torch.randint(-40, 40, (500, 1 + ndim), generator=g) * torch.tensor((0,) + in_stride)
    coords[:, 0] = torch.randint(0, 2, (500,), generator=g)
    coords = torch.unique(coords, dim=0)
    taps = k.taps() * torch.tensor(in_stride)
    cand = coords[:, None, 1:] - taps[None]
    step = torch.tensor(out_stride)
    for shape in (None, (30,) * ndim):
        ok = (torch.remainder(cand, step) == 0).all(dim=2)
        if shape is not None:
            cell = torch.div(cand, step, rounding_mode="floor")
            ok &= ((cell >= 0) & (cell < torch.tensor(shape))).all(dim=2)
        rows, tap_ids = torch.nonzero(ok, as_tuple=True)
        want = sp.voxelize(torch.cat([coords[rows, :1], cand[rows, tap_ids]], dim=1))[0]
        got = sp._strided_sites(coords, in_stride, k, out_stride, shape)
        assert len(want) > 10 and torch.equal(got, want)


def test_strided_sites_outside_the_packable_range_raise_packs_error():
    # a site the output key cannot hold (an input site at the edge of the range, a 5-wide kernel
    # reaching 2 cells past it): the native path hands it to the torch path, which names it
    limit = (1 << 15) - sp.MARGIN
    x = tensor([[0, -limit, 0, 0]], stride=1)
    conv = ones_conv(1, 1, 5, 3, mode="strided", stride=2)
    with pytest.raises(ValueError, match="cannot pack it"):
        conv(x)
