// Dense 2D convolutions as a direct blocked GEMM on the shared micro-kernel (docs/KERNELS.md).
//
// conv2d (stride 1): the input is copied once into a zero-padded buffer Xp (c_in planes of padded
// width Wp = W + 2p). Output pixel (y, x) is computed at flat index q = y · Wp + x of an
// H_out × Wp grid, so tap (dy, dx) reads Xp[ci][q + dy · Wp + dx]: every tap is a plain shifted
// view and no im2col matrix is built (the kw − 1 extra columns per row are computed and dropped,
// 1.3 % at 150 columns). A task is a block of TQ flat pixels × all output channels: its
// accumulator (c_out × TQ) stays in cache while the taps are summed in order, then the epilogue
// (bias, ReLU) writes the valid pixels. 1×1 convolutions without padding read x directly.
// Within a task (AVX2 and generic) each column block of the source is copied to a contiguous panel of 64 input
// channels before the output rows read it (dense_tap: read in place, its rows lie a plane
// apart and the TLB, not the FMAs, set the pace); the AVX2 micro-kernel holds 4 output rows ×
// 24 columns (12 accumulators). Neither changes a value: every sum runs over the taps and
// input channels in order, whatever the blocking (test_dense_conv.cpp).
//
// conv_transpose2d (kernel = stride): every output pixel gets exactly one tap, out[co][ky·y + dy]
// [kx·x + dx] = Σ_ci W[ci][co][dy][dx] · x[ci][y][x] + b: per block of input pixels and tap, one
// GEMM W_tapᵀ (c_out × c_in) · x[:, block], scattered to the output with the epilogue.
#include "insmos/nn/dense_conv.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

#include "batch_norm_fold.hpp"
#include "insmos/nn/kernel_isa.hpp"
#include "simd_kernels.hpp"

namespace insmos {

namespace {

void check_bias(const std::vector<float>& bias, int c_out) {
  if (!bias.empty() && bias.size() != static_cast<size_t>(c_out))
    throw std::invalid_argument("bias has " + std::to_string(bias.size()) + " values, expected " + std::to_string(c_out));
}

}  // namespace

// ---------------------------------------------------------------- weights
Conv2dWeight::Conv2dWeight(int c_out_, int c_in_, int kh_, int kw_, std::vector<float> weight_, std::vector<float> bias_)
    : c_out(c_out_), c_in(c_in_), kh(kh_), kw(kw_), weight(std::move(weight_)), bias(std::move(bias_)) {
  if (c_out < 1 || c_in < 1 || kh < 1 || kw < 1) throw std::invalid_argument("Conv2dWeight: sizes must be >= 1");
  if (weight.size() != static_cast<size_t>(c_out) * c_in * kh * kw)
    throw std::invalid_argument("Conv2dWeight: weight has " + std::to_string(weight.size()) + " values, expected [" +
                                std::to_string(c_out) + ", " + std::to_string(c_in) + ", " + std::to_string(kh) +
                                ", " + std::to_string(kw) + "]");
  check_bias(bias, c_out);
  repack();
}

void Conv2dWeight::repack() {
  const int T = kh * kw;
  packed.resize(weight.size());
  for (int co = 0; co < c_out; ++co)
    for (int ci = 0; ci < c_in; ++ci)
      for (int t = 0; t < T; ++t)
        packed[(static_cast<size_t>(t) * c_out + co) * c_in + ci] = weight[(static_cast<size_t>(co) * c_in + ci) * T + t];
}

void Conv2dWeight::fold_batch_norm(const std::vector<float>& gamma, const std::vector<float>& beta,
                                   const std::vector<float>& mean, const std::vector<float>& var, float eps) {
  detail::fold_batch_norm(weight, bias, c_out, 1, static_cast<int64_t>(c_in) * kh * kw, gamma, beta, mean, var, eps);
  repack();
}

ConvTranspose2dWeight::ConvTranspose2dWeight(int c_in_, int c_out_, int kh_, int kw_, std::vector<float> weight_,
                                             std::vector<float> bias_)
    : c_in(c_in_), c_out(c_out_), kh(kh_), kw(kw_), weight(std::move(weight_)), bias(std::move(bias_)) {
  if (c_out < 1 || c_in < 1 || kh < 1 || kw < 1) throw std::invalid_argument("ConvTranspose2dWeight: sizes must be >= 1");
  if (weight.size() != static_cast<size_t>(c_out) * c_in * kh * kw)
    throw std::invalid_argument("ConvTranspose2dWeight: weight has " + std::to_string(weight.size()) +
                                " values, expected [" + std::to_string(c_in) + ", " + std::to_string(c_out) + ", " +
                                std::to_string(kh) + ", " + std::to_string(kw) + "]");
  check_bias(bias, c_out);
  repack();
}

void ConvTranspose2dWeight::repack() {
  const int T = kh * kw;
  packed.resize(weight.size());
  for (int ci = 0; ci < c_in; ++ci)
    for (int co = 0; co < c_out; ++co)
      for (int t = 0; t < T; ++t)
        packed[(static_cast<size_t>(t) * c_out + co) * c_in + ci] = weight[(static_cast<size_t>(ci) * c_out + co) * T + t];
}

void ConvTranspose2dWeight::fold_batch_norm(const std::vector<float>& gamma, const std::vector<float>& beta,
                                            const std::vector<float>& mean, const std::vector<float>& var, float eps) {
  detail::fold_batch_norm(weight, bias, c_out, c_in, static_cast<int64_t>(kh) * kw, gamma, beta, mean, var, eps);
  repack();
}

// ---------------------------------------------------------------- the kernels
namespace {

/// One GEMM job: for a block of TQ source columns starting at q0 and every tap t,
/// acc_t[co][i] = Σ_ci A_t[co][ci] · src[ci][q0 + shift_t + i]; then the epilogue.
struct DenseJob {
  const float* a = nullptr;  // [taps][c_out][c_in]
  int taps = 1;
  int c_in = 0, c_out = 0;
  const float* src = nullptr;  // c_in planes
  int64_t plane = 0;           // plane stride of src
  const int64_t* shift = nullptr;
  bool accumulate_taps = true;  // conv: one accumulator over all taps; transposed: one per tap
  // epilogue
  const float* bias = nullptr;
  bool relu = false;
  float* out = nullptr;
  int64_t n_q = 0;  // flat source positions that exist
  // conv: q -> (y, x) = (q / grid_w, q % grid_w), valid when x < out_w
  // transposed: q -> input pixel (y, x) = (q / in_w, q % in_w), tap (dy, dx) -> out (ky y + dy, kx x + dx)
  int grid_w = 0, out_w = 0, out_h = 0;
  int kh = 1, kw = 1;
};

/// Input channels per panel: a panel of 64 × 32 floats (8 KiB, AVX2) stays in L1 beside the
/// accumulators. The accumulator rows are stored after each panel and loaded for the next, so
/// every sum still runs over ci = 0, 1, … in order.
constexpr int kPanelDepth = 64;
/// A panel is copied once and read by every output row, so it pays from a few dozen rows on:
/// below this (the 1×1 heads: 3 and 8 rows) `select` picks a kernel that reads the source in
/// place (bench_kernels).
constexpr int kPanelMinRows = 24;

/// acc[co][0 : tq] += Σ_ci A_t[co][ci] · src[ci][src_q0 + shift_t + (0 : tq)].
///
/// Each column block of the source is first copied into a contiguous panel (c_in × CB floats):
/// read in place, the c_in rows of a block lie a plane apart, one page each, and every group of
/// output rows walks all of those pages again (TLB misses that capped the kernel at a third of
/// the FMA rate). The copy changes no value and no order of the sums.
template <typename V, int NV, int R, bool kPack>
INSMOS_INLINE void dense_tap(const DenseJob& j, int t, int tq, float* acc, const float* src, int64_t plane,
                             int64_t src_q0, const KernelPair* ident, float* panel) {
  constexpr int CB = simd::Lanes<V>::value * NV;
  const float* a = j.a + static_cast<int64_t>(t) * j.c_out * j.c_in;
  const float* s = src + (src_q0 + j.shift[t]);
  if constexpr (!kPack) {
    for (int cb = 0; cb < tq; cb += CB) simd::rows<V, NV, R>(a, j.c_in, j.c_in, s + cb, plane, ident, j.c_out, acc + cb, tq, 0);
    return;
  }
  for (int cb = 0; cb < tq; cb += CB)
    for (int k0 = 0; k0 < j.c_in; k0 += kPanelDepth) {
      const int depth = std::min(kPanelDepth, j.c_in - k0);
      for (int ci = 0; ci < depth; ++ci)
        std::memcpy(panel + static_cast<int64_t>(ci) * CB, s + (k0 + ci) * plane + cb, sizeof(float) * CB);
      simd::rows<V, NV, R>(a + k0, j.c_in, depth, panel, CB, ident, j.c_out, acc + cb, tq, 0);
    }
}

/// The epilogue of a block (tap t for transposed convolutions): act(acc + bias) to the output.
INSMOS_INLINE void dense_store(const DenseJob& j, int64_t q0, int tq, const float* acc, int t, int64_t* dst) {
  if (j.accumulate_taps) {
    // conv: the valid pixels of a block are runs of one output row, contiguous in the output
    // too, so each (run, channel) is a plain loop the compiler vectorises (the per-element,
    // indexed store below was ~15 % of a 3×3 conv); the same bias add and ReLU per element.
    const int64_t out_plane = static_cast<int64_t>(j.out_h) * j.out_w;
    const int64_t q_end = std::min<int64_t>(q0 + tq, j.n_q);
    for (int64_t q = q0; q < q_end;) {
      const int64_t y = q / j.grid_w, x = q % j.grid_w;
      if (x >= j.out_w) {  // the kw − 1 columns computed past the row's end
        q += j.grid_w - x;
        continue;
      }
      const int64_t len = std::min<int64_t>(j.out_w - x, q_end - q);
      const int64_t a0 = q - q0, o0 = y * j.out_w + x;
      for (int co = 0; co < j.c_out; ++co) {
        const float b = j.bias ? j.bias[co] : 0.0f;
        const float* ar = acc + static_cast<int64_t>(co) * tq + a0;
        float* o = j.out + co * out_plane + o0;
        if (j.relu) {
          for (int64_t i = 0; i < len; ++i) {
            const float v = ar[i] + b;
            o[i] = v > 0.0f ? v : 0.0f;
          }
        } else {
          for (int64_t i = 0; i < len; ++i) o[i] = ar[i] + b;
        }
      }
      q += len;
    }
    return;
  }
  int n = 0;
  const int64_t out_plane = static_cast<int64_t>(j.out_h) * j.out_w;
  for (int i = 0; i < tq; ++i) {
    const int64_t q = q0 + i;
    if (q >= j.n_q) break;
    const int64_t y = q / j.grid_w, x = q % j.grid_w;
    dst[i] = (y * j.kh + t / j.kw) * j.out_w + x * j.kw + t % j.kw;
    n = i + 1;
  }
  for (int co = 0; co < j.c_out; ++co) {
    const float b = j.bias ? j.bias[co] : 0.0f;
    const float* ar = acc + static_cast<int64_t>(co) * tq;
    float* o = j.out + co * out_plane;
    for (int i = 0; i < n; ++i) {
      float v = ar[i] + b;
      if (j.relu) v = v > 0.0f ? v : 0.0f;
      o[dst[i]] = v;
    }
  }
}

template <typename V, int NV, int R, bool kPack>
INSMOS_INLINE void dense_task(const DenseJob& j, int64_t q0, int tq, float* acc, const float* src, int64_t plane,
                              int64_t src_q0, const KernelPair* ident, float* panel) {
  const size_t n_acc = static_cast<size_t>(j.c_out) * tq;
  int64_t dst[512];  // tq <= 512
  if (j.accumulate_taps) {
    std::memset(acc, 0, sizeof(float) * n_acc);
    for (int t = 0; t < j.taps; ++t) dense_tap<V, NV, R, kPack>(j, t, tq, acc, src, plane, src_q0, ident, panel);
    dense_store(j, q0, tq, acc, 0, dst);
  } else {
    for (int t = 0; t < j.taps; ++t) {
      std::memset(acc, 0, sizeof(float) * n_acc);
      dense_tap<V, NV, R, kPack>(j, t, tq, acc, src, plane, src_q0, ident, panel);
      dense_store(j, q0, tq, acc, t, dst);
    }
  }
}

/// Block width (pixels per task) of each ISA: 2 column blocks of its micro-kernel (generic 4 × 4
/// lanes, AVX2 3 × 8 (4 × 8 for the narrow heads), AVX-512 4 × 16).
constexpr int kTqGeneric = 64, kTqAvx2 = 48, kTqAvx2Narrow = 64, kTqAvx512 = 128;

/// Columns of a panel: the widest column block of any ISA (AVX-512: 4 × 16).
constexpr int kPanelColumns = 64;

using DenseFn = void (*)(const DenseJob&, int64_t, float*, const float*, int64_t, int64_t, const KernelPair*, float*);

void dense_generic(const DenseJob& j, int64_t q0, float* acc, const float* src, int64_t plane, int64_t src_q0,
                   const KernelPair* id, float* panel) {
  dense_task<simd::v4, 4, 2, false>(j, q0, kTqGeneric, acc, src, plane, src_q0, id, panel);
}
void dense_generic_packed(const DenseJob& j, int64_t q0, float* acc, const float* src, int64_t plane, int64_t src_q0,
                          const KernelPair* id, float* panel) {
  dense_task<simd::v4, 4, 2, true>(j, q0, kTqGeneric, acc, src, plane, src_q0, id, panel);
}
#if INSMOS_X86_DISPATCH
INSMOS_TARGET_AVX2 void dense_avx2(const DenseJob& j, int64_t q0, float* acc, const float* src, int64_t plane,
                                   int64_t src_q0, const KernelPair* id, float* panel) {
  dense_task<simd::v8, 3, 4, true>(j, q0, kTqAvx2, acc, src, plane, src_q0, id, panel);
}
/// The 1×1 heads (fewer than kPanelMinRows outputs): in place, 2 rows × 32 columns, as before the
/// panels (the 4 × 24 block measured slower there, bench_kernels "conv1x1 256->8").
INSMOS_TARGET_AVX2 void dense_avx2_narrow(const DenseJob& j, int64_t q0, float* acc, const float* src, int64_t plane,
                                          int64_t src_q0, const KernelPair* id, float* panel) {
  dense_task<simd::v8, 4, 2, false>(j, q0, kTqAvx2Narrow, acc, src, plane, src_q0, id, panel);
}
INSMOS_TARGET_AVX512 void dense_avx512(const DenseJob& j, int64_t q0, float* acc, const float* src, int64_t plane,
                                       int64_t src_q0, const KernelPair* id, float* panel) {
  // in place: this path ran at ~95 GFLOP/s a core without panels (docs/KERNELS.md), and the
  // panels were measured on AVX2 and generic machines only
  dense_task<simd::v16, 4, 6, false>(j, q0, kTqAvx512, acc, src, plane, src_q0, id, panel);
}
#endif

/// The kernel, its block width, and whether it reads the source through panels (which it does
/// from kPanelMinRows output channels on, except on AVX-512).
void select(int c_out, DenseFn& fn, int& tq, bool& packs) {
  packs = c_out >= kPanelMinRows;
  fn = packs ? dense_generic_packed : dense_generic;
  tq = kTqGeneric;
#if INSMOS_X86_DISPATCH
  switch (kernel_isa()) {
    case KernelIsa::kAvx512:
      fn = dense_avx512;
      tq = kTqAvx512;
      packs = false;
      break;
    case KernelIsa::kAvx2:
      fn = packs ? dense_avx2 : dense_avx2_narrow;
      tq = packs ? kTqAvx2 : kTqAvx2Narrow;
      break;
    default: break;
  }
#endif
}

/// Runs the job over all blocks of n_q positions. `src` (plane stride `plane`) must be readable
/// up to q + max shift for every q < n_blocks · tq; when `src_len` (readable length of each
/// plane) is shorter, the last blocks read from a zero-padded copy.
void run_dense(DenseJob& j, const float* src, int64_t plane, int64_t src_len, ThreadPool* pool) {
  DenseFn fn;
  int tq;
  bool packs;
  select(j.c_out, fn, tq, packs);
  const int64_t n_blocks = (j.n_q + tq - 1) / tq;
  int64_t max_shift = 0;
  for (int t = 0; t < j.taps; ++t) max_shift = std::max(max_shift, j.shift[t]);
  const int nw = pool_size(pool);
  std::vector<std::vector<float>> acc(nw), stage(nw), panel(nw);
  std::vector<KernelPair> ident(static_cast<size_t>(j.c_out));
  for (int co = 0; co < j.c_out; ++co) ident[co] = KernelPair{co, co};
  parallel_ranges(pool, n_blocks, 1, [&](int64_t b0, int64_t b1, int worker) {
    auto& a = acc[worker];
    if (a.empty()) a.resize(static_cast<size_t>(j.c_out) * tq);
    auto& pn = panel[worker];
    if (packs && pn.empty()) pn.resize(static_cast<size_t>(kPanelDepth) * kPanelColumns);
    for (int64_t b = b0; b < b1; ++b) {
      const int64_t q0 = b * tq;
      if (q0 + tq + max_shift <= src_len) {
        fn(j, q0, a.data(), src, plane, q0, ident.data(), pn.data());
      } else {
        // the block would read past the planes: stage its columns in a zero-padded copy
        auto& s = stage[worker];
        const int64_t w = tq + max_shift;
        s.assign(static_cast<size_t>(j.c_in) * w, 0.0f);
        const int64_t n = std::max<int64_t>(0, std::min<int64_t>(w, src_len - q0));
        for (int ci = 0; ci < j.c_in; ++ci) std::memcpy(s.data() + ci * w, src + ci * plane + q0, sizeof(float) * n);
        fn(j, q0, a.data(), s.data(), w, 0, ident.data(), pn.data());
      }
    }
  });
}

}  // namespace

void conv2d(const DenseTensor& x, const Conv2dWeight& w, int pad, bool relu, DenseTensor& y, ThreadPool* pool) {
  if (x.channels != w.c_in)
    throw std::invalid_argument("conv2d: input has " + std::to_string(x.channels) + " channels, the weight expects " +
                                std::to_string(w.c_in));
  if (pad < 0) throw std::invalid_argument("conv2d: negative padding");
  if (&x == &y) throw std::invalid_argument("conv2d cannot run in place");
  const int H = x.height, W = x.width;
  const int Hp = H + 2 * pad, Wp = W + 2 * pad;
  const int Ho = Hp - w.kh + 1, Wo = Wp - w.kw + 1;
  if (Ho < 1 || Wo < 1) throw std::invalid_argument("conv2d: kernel larger than the padded input");
  if (y.channels != w.c_out || y.height != Ho || y.width != Wo) y = DenseTensor(w.c_out, Ho, Wo);
  if (w.packed.size() != w.weight.size()) throw std::invalid_argument("conv2d: weight not packed (repack())");

  std::vector<int64_t> shift(static_cast<size_t>(w.kh) * w.kw);
  for (int dy = 0; dy < w.kh; ++dy)
    for (int dx = 0; dx < w.kw; ++dx) shift[dy * w.kw + dx] = static_cast<int64_t>(dy) * Wp + dx;
  DenseJob j;
  j.a = w.packed.data();
  j.taps = w.kh * w.kw;
  j.c_in = w.c_in;
  j.c_out = w.c_out;
  j.shift = shift.data();
  j.accumulate_taps = true;
  j.bias = w.bias.empty() ? nullptr : w.bias.data();
  j.relu = relu;
  j.out = y.data.data();
  j.n_q = static_cast<int64_t>(Ho) * Wp;
  j.grid_w = Wp;
  j.out_w = Wo;
  j.out_h = Ho;

  if (pad == 0) {
    // read x directly (the last blocks are staged)
    run_dense(j, x.data.data(), x.plane(), x.plane(), pool);
    return;
  }
  // zero-padded copy, with a zero tail so that every block reads inside it
  const int64_t plane = static_cast<int64_t>(Hp) * Wp + 256 + w.kw + 2 * static_cast<int64_t>(Wp);
  std::vector<float> xp(static_cast<size_t>(w.c_in) * plane);
  parallel_ranges(pool, w.c_in, 4, [&](int64_t c0, int64_t c1, int) {
    for (int64_t c = c0; c < c1; ++c) {
      float* d = xp.data() + c * plane;
      std::fill(d, d + plane, 0.0f);
      const float* s = x.channel(static_cast<int>(c));
      for (int yy = 0; yy < H; ++yy) std::memcpy(d + static_cast<int64_t>(yy + pad) * Wp + pad, s + static_cast<int64_t>(yy) * W, sizeof(float) * W);
    }
  });
  run_dense(j, xp.data(), plane, plane, pool);
}

DenseTensor conv2d(const DenseTensor& x, const Conv2dWeight& w, int pad, bool relu, ThreadPool* pool) {
  DenseTensor y;
  conv2d(x, w, pad, relu, y, pool);
  return y;
}

void conv_transpose2d(const DenseTensor& x, const ConvTranspose2dWeight& w, bool relu, DenseTensor& y, ThreadPool* pool) {
  if (x.channels != w.c_in)
    throw std::invalid_argument("conv_transpose2d: input has " + std::to_string(x.channels) +
                                " channels, the weight expects " + std::to_string(w.c_in));
  if (&x == &y) throw std::invalid_argument("conv_transpose2d cannot run in place");
  if (w.packed.size() != w.weight.size()) throw std::invalid_argument("conv_transpose2d: weight not packed (repack())");
  const int Ho = x.height * w.kh, Wo = x.width * w.kw;
  if (y.channels != w.c_out || y.height != Ho || y.width != Wo) y = DenseTensor(w.c_out, Ho, Wo);
  std::vector<int64_t> shift(static_cast<size_t>(w.kh) * w.kw, 0);
  DenseJob j;
  j.a = w.packed.data();
  j.taps = w.kh * w.kw;
  j.c_in = w.c_in;
  j.c_out = w.c_out;
  j.shift = shift.data();
  j.accumulate_taps = false;
  j.bias = w.bias.empty() ? nullptr : w.bias.data();
  j.relu = relu;
  j.out = y.data.data();
  j.n_q = x.plane();
  j.grid_w = x.width;
  j.out_w = Wo;
  j.out_h = Ho;
  j.kh = w.kh;
  j.kw = w.kw;
  run_dense(j, x.data.data(), x.plane(), x.plane(), pool);
}

DenseTensor conv_transpose2d(const DenseTensor& x, const ConvTranspose2dWeight& w, bool relu, ThreadPool* pool) {
  DenseTensor y;
  conv_transpose2d(x, w, relu, y, pool);
  return y;
}

}  // namespace insmos
