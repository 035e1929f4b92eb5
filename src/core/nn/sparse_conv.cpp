// Sparse convolution kernels (docs/KERNELS.md).
//
// Default algorithm (kTiles): the input is permuted once into the map's position order (sites
// sorted by (t, z, y, x)), so that the rows a tile gathers are close in memory. Output
// positions are cut into fixed tiles (KernelMap::tile_rows); a task is one tile: an accumulator
// of tile_rows × c_out floats stays in cache, and for every tap k = 0 … K−1 in order the tile's
// pairs of that tap (one contiguous range of the CSR list) go through a register-blocked
// micro-kernel: R gathered input rows at a time, a column block of L·NV outputs,
// acc[o] += Σ_c in[i][c] · W[k][c][:] as one FMA chain over c. Then the epilogue (bias,
// residual, ReLU) writes each output row once, to its row in the original order. The tile, not
// the thread, is the unit of work, so the result does not depend on the thread count (nor on
// the tile size or the register blocking: each output element sees the same operations).
//
// The micro-kernel (simd_kernels.hpp) is compiled three times (generic, AVX2+FMA, AVX-512VL) and
// picked at run time, so a build without -march=native still runs AVX2/AVX-512 code on CPUs
// that have it. It uses GCC/Clang vector extensions and no Eigen, so no Eigen symbol is ever
// compiled for a foreign target. The Eigen-based alternatives (kTilesEigen, kTapGemm) are kept
// for comparison and for c_out that is not a multiple of 8.
#include "insmos/nn/sparse_conv.hpp"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstring>
#include <stdexcept>
#include <string>

#include "batch_norm_fold.hpp"
#include "insmos/nn/kernel_isa.hpp"
#include "simd_kernels.hpp"

namespace insmos {

// ---------------------------------------------------------------- ISA selection
namespace {
std::atomic<int> g_isa_override{-1};  // -1: auto

KernelIsa detect_isa() {
#if INSMOS_X86_DISPATCH
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512vl") && __builtin_cpu_supports("fma"))
    return KernelIsa::kAvx512;
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma")) return KernelIsa::kAvx2;
#endif
  return KernelIsa::kGeneric;
}
}  // namespace

KernelIsa best_kernel_isa() {
  static const KernelIsa best = detect_isa();
  return best;
}

KernelIsa kernel_isa() {
  const int o = g_isa_override.load(std::memory_order_relaxed);
  return o < 0 ? best_kernel_isa() : static_cast<KernelIsa>(o);
}

bool set_kernel_isa(KernelIsa isa) {
  if (static_cast<int>(isa) > static_cast<int>(best_kernel_isa())) return false;
  g_isa_override.store(static_cast<int>(isa), std::memory_order_relaxed);
  return true;
}

void reset_kernel_isa() { g_isa_override.store(-1, std::memory_order_relaxed); }

const char* kernel_isa_name(KernelIsa isa) {
  switch (isa) {
    case KernelIsa::kGeneric: return "generic";
    case KernelIsa::kAvx2: return "avx2";
    case KernelIsa::kAvx512: return "avx512";
  }
  return "?";
}

// ---------------------------------------------------------------- weights
ConvWeight::ConvWeight(int volume_, int c_in_, int c_out_, std::vector<float> weight_, std::vector<float> bias_)
    : volume(volume_), c_in(c_in_), c_out(c_out_), weight(std::move(weight_)), bias(std::move(bias_)) {
  if (volume < 1 || c_in < 1 || c_out < 1) throw std::invalid_argument("ConvWeight: sizes must be >= 1");
  if (weight.size() != static_cast<size_t>(volume) * c_in * c_out)
    throw std::invalid_argument("ConvWeight: weight has " + std::to_string(weight.size()) + " values, expected " +
                                std::to_string(static_cast<size_t>(volume) * c_in * c_out) + " [" +
                                std::to_string(volume) + ", " + std::to_string(c_in) + ", " + std::to_string(c_out) +
                                "]");
  if (!bias.empty() && bias.size() != static_cast<size_t>(c_out))
    throw std::invalid_argument("ConvWeight: bias has " + std::to_string(bias.size()) + " values, expected " +
                                std::to_string(c_out));
}

void ConvWeight::fold_batch_norm(const std::vector<float>& gamma, const std::vector<float>& beta,
                                 const std::vector<float>& mean, const std::vector<float>& var, float eps) {
  detail::fold_batch_norm(weight, bias, c_out, static_cast<int64_t>(volume) * c_in, 1, gamma, beta, mean, var, eps);
}

// ---------------------------------------------------------------- the tile kernels
namespace {

struct TileJob {
  const float* in = nullptr;
  int ci = 0;
  const float* w = nullptr;  // [K][ci][co]
  int co = 0;
  const float* bias = nullptr;
  const float* residual = nullptr;  // n_out × co
  bool relu = false;
  bool residual_after_relu = false;
  float* out = nullptr;  // n_out × co
  const KernelPair* pairs = nullptr;
  const int64_t* tile_begin = nullptr;  // null: identity pairs (linear)
  int K = 1;
  int tile_rows = 64;
  int64_t n_out = 0;
  const int32_t* out_rows = nullptr;  // output position -> row of `out` (null: the same)
  const int32_t* res_rows = nullptr;  // output position -> row of `residual` (null: the same)
};

/// Epilogue of rows [r0, r0 + nr): out = act(acc + bias + residual); co is a multiple of 8.
template <typename V>
INSMOS_INLINE void epilogue(const TileJob& j, int64_t r0, int64_t nr, const float* acc) {
  constexpr int L = simd::Lanes<V>::value;
  const int co = j.co;
  const V zero = V{} * 0.0f;
  for (int64_t r = 0; r < nr; ++r) {
    const float* a = acc + r * co;
    const int64_t pos = r0 + r;
    float* o = j.out + (j.out_rows ? j.out_rows[pos] : pos) * co;
    const float* res = j.residual ? j.residual + (j.res_rows ? j.res_rows[pos] : pos) * co : nullptr;
    const bool res_first = res && !j.residual_after_relu;
    for (int c = 0; c < co; c += L) {
      V v = simd::vload<V>(a + c);
      if (j.bias) v += simd::vload<V>(j.bias + c);
      if (res_first) v += simd::vload<V>(res + c);
      if (j.relu) v = v > zero ? v : zero;
      if (res && !res_first) v += simd::vload<V>(res + c);
      simd::vstore<V>(o + c, v);
    }
  }
}

/// One output tile: zero the accumulator, every tap in order, the epilogue.
template <typename V, int NV, int R>
INSMOS_INLINE void tile_body(const TileJob& j, int64_t t, float* acc, KernelPair* ident) {
  constexpr int CB = simd::Lanes<V>::value * NV;
  const int64_t r0 = t * j.tile_rows;
  const int64_t nr = std::min<int64_t>(j.tile_rows, j.n_out - r0);
  const int co = j.co;
  std::memset(acc, 0, sizeof(float) * nr * co);
  const int64_t wstride = static_cast<int64_t>(j.ci) * co;
  for (int k = 0; k < j.K; ++k) {
    const KernelPair* pr;
    int64_t np;
    if (j.tile_begin) {
      const int64_t p0 = j.tile_begin[t * j.K + k], p1 = j.tile_begin[(t + 1) * j.K + k];
      pr = j.pairs + p0;
      np = p1 - p0;
    } else {
      for (int64_t r = 0; r < nr; ++r) ident[r] = KernelPair{static_cast<int32_t>(r0 + r), static_cast<int32_t>(r0 + r)};
      pr = ident;
      np = nr;
    }
    if (np == 0) continue;
    const float* wk = j.w + k * wstride;
    for (int cb = 0; cb < co; cb += CB)
      simd::rows<V, NV, R>(j.in, j.ci, j.ci, wk + cb, co, pr, np, acc + cb, co, r0);
  }
  epilogue<V>(j, r0, nr, acc);
}

template <typename V, int R1, int R2, int R3, int R4>
INSMOS_INLINE void tile_dispatch(const TileJob& j, int64_t t, float* acc, KernelPair* ident) {
  switch (simd::column_vectors(j.co, simd::Lanes<V>::value)) {
    case 1: tile_body<V, 1, R1>(j, t, acc, ident); break;
    case 2: tile_body<V, 2, R2>(j, t, acc, ident); break;
    case 3: tile_body<V, 3, R3>(j, t, acc, ident); break;
    default: tile_body<V, 4, R4>(j, t, acc, ident); break;
  }
}

using TileFn = void (*)(const TileJob&, int64_t, float*, KernelPair*);

// Rows per register block (R for NV = 1, 2, 3, 4): generic (SSE2 on x86-64: 16 registers of 4
// lanes), AVX2 (16 × 8 lanes), AVX-512 (32 registers; 16 lanes when c_out allows).
void tile_generic(const TileJob& j, int64_t t, float* acc, KernelPair* ident) {
  tile_dispatch<simd::v4, 8, 4, 3, 2>(j, t, acc, ident);
}
#if INSMOS_X86_DISPATCH
INSMOS_TARGET_AVX2 void tile_avx2(const TileJob& j, int64_t t, float* acc, KernelPair* ident) {
  tile_dispatch<simd::v8, 8, 4, 4, 3>(j, t, acc, ident);
}
INSMOS_TARGET_AVX512 void tile_avx512(const TileJob& j, int64_t t, float* acc, KernelPair* ident) {
  if (j.co % 16 == 0)
    tile_dispatch<simd::v16, 8, 8, 6, 4>(j, t, acc, ident);
  else
    tile_dispatch<simd::v8, 8, 8, 6, 4>(j, t, acc, ident);
}
#endif

TileFn tile_fn() {
#if INSMOS_X86_DISPATCH
  switch (kernel_isa()) {
    case KernelIsa::kAvx512: return tile_avx512;
    case KernelIsa::kAvx2: return tile_avx2;
    default: break;
  }
#endif
  return tile_generic;
}

void run_tiles(const TileJob& job, int64_t n_tiles, ThreadPool* pool) {
  const TileFn fn = tile_fn();
  const int nw = pool_size(pool);
  std::vector<std::vector<float>> acc(nw);
  std::vector<std::vector<KernelPair>> ident(nw);
  auto body = [&](int64_t t, int worker) {
    auto& a = acc[worker];
    if (a.empty()) a.resize(static_cast<size_t>(job.tile_rows) * job.co);
    auto& id = ident[worker];
    if (!job.tile_begin && id.empty()) id.resize(static_cast<size_t>(job.tile_rows));
    fn(job, t, a.data(), id.data());
  };
  if (pool)
    pool->parallel_for(n_tiles, body);
  else
    for (int64_t t = 0; t < n_tiles; ++t) body(t, 0);
}

// ---------------------------------------------------------------- Eigen-based alternatives
using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstMapRM = Eigen::Map<const RowMat>;

void epilogue_rows(const float* acc, int64_t r0, int64_t nr, const TileJob& j) {
  const int co = j.co;
  for (int64_t r = 0; r < nr; ++r) {
    const float* a = acc + r * co;
    const int64_t pos = r0 + r;
    float* o = j.out + (j.out_rows ? j.out_rows[pos] : pos) * co;
    const float* res = j.residual ? j.residual + (j.res_rows ? j.res_rows[pos] : pos) * co : nullptr;
    const bool res_first = res && !j.residual_after_relu;
    for (int c = 0; c < co; ++c) {
      float v = a[c];
      if (j.bias) v += j.bias[c];
      if (res_first) v += res[c];
      if (j.relu) v = v > 0.0f ? v : 0.0f;
      if (res && !res_first) v += res[c];
      o[c] = v;
    }
  }
}

void run_tiles_eigen(const TileJob& j, int64_t n_tiles, ThreadPool* pool) {
  const int nw = pool_size(pool);
  struct Scratch {
    RowMat acc, g, y;
  };
  std::vector<Scratch> scratch(nw);
  const int ci = j.ci, co = j.co;
  auto body = [&](int64_t t, int worker) {
    Scratch& s = scratch[worker];
    const int64_t r0 = t * j.tile_rows;
    const int64_t nr = std::min<int64_t>(j.tile_rows, j.n_out - r0);
    s.acc.setZero(nr, co);
    for (int k = 0; k < j.K; ++k) {
      int64_t p0 = 0, np = nr;
      if (j.tile_begin) {
        p0 = j.tile_begin[t * j.K + k];
        np = j.tile_begin[(t + 1) * j.K + k] - p0;
      }
      if (np == 0) continue;
      s.g.resize(np, ci);
      for (int64_t p = 0; p < np; ++p) {
        const int64_t row = j.tile_begin ? j.pairs[p0 + p].in : r0 + p;
        std::memcpy(s.g.row(p).data(), j.in + row * ci, sizeof(float) * ci);
      }
      s.y.noalias() = s.g * ConstMapRM(j.w + static_cast<int64_t>(k) * ci * co, ci, co);
      for (int64_t p = 0; p < np; ++p) {
        const int64_t o = (j.tile_begin ? j.pairs[p0 + p].out : r0 + p) - r0;
        s.acc.row(o) += s.y.row(p);
      }
    }
    epilogue_rows(s.acc.data(), r0, nr, j);
  };
  if (pool)
    pool->parallel_for(n_tiles, body);
  else
    for (int64_t t = 0; t < n_tiles; ++t) body(t, 0);
}

void run_tap_gemm(const KernelMap& map, const TileJob& j, ThreadPool* pool) {
  const int ci = j.ci, co = j.co;
  RowMat full = RowMat::Zero(map.n_out, co);
  const int nw = pool_size(pool);
  std::vector<RowMat> g(nw), y(nw);
  constexpr int64_t kChunk = 1024;  // fixed: the result does not depend on the thread count
  for (int k = 0; k < map.volume; ++k) {
    const KernelPair* pr = map.tap(k);
    const ConstMapRM wk(j.w + static_cast<int64_t>(k) * ci * co, ci, co);
    parallel_ranges(pool, map.tap_pairs(k), kChunk, [&](int64_t b, int64_t e, int worker) {
      RowMat& G = g[worker];
      RowMat& Y = y[worker];
      G.resize(e - b, ci);
      for (int64_t p = b; p < e; ++p) std::memcpy(G.row(p - b).data(), j.in + int64_t(pr[p].in) * ci, sizeof(float) * ci);
      Y.noalias() = G * wk;
      for (int64_t p = b; p < e; ++p) full.row(pr[p].out) += Y.row(p - b);
    });
  }
  parallel_ranges(pool, map.n_out, 4096, [&](int64_t b, int64_t e, int) {
    epilogue_rows(full.data() + b * co, b, e - b, j);
  });
}

void check_epilogue(const Epilogue& epi, int64_t n_out, int co) {
  if (epi.residual && (epi.residual->rows() != n_out || epi.residual->cols() != co))
    throw std::invalid_argument("residual is " + std::to_string(epi.residual->rows()) + " x " +
                                std::to_string(epi.residual->cols()) + ", expected " + std::to_string(n_out) + " x " +
                                std::to_string(co));
}

}  // namespace

// ---------------------------------------------------------------- public entry points
namespace {

void check_map_inputs(const KernelMap& map, int64_t in_rows, int64_t in_cols, const ConvWeight& w) {
  if (w.volume != map.volume)
    throw std::invalid_argument("weight has " + std::to_string(w.volume) + " taps, the kernel map " +
                                std::to_string(map.volume));
  if (in_rows != map.n_in)
    throw std::invalid_argument("input has " + std::to_string(in_rows) + " rows, the kernel map expects " +
                                std::to_string(map.n_in));
  if (in_cols != w.c_in)
    throw std::invalid_argument("input has " + std::to_string(in_cols) + " channels, the weight expects " +
                                std::to_string(w.c_in));
}

/// rows of `in` in position order: dst[p] = in[order[p]].
void permute_rows(const float* in, int cols, const std::vector<int32_t>& order, float* dst, ThreadPool* pool) {
  const int64_t n = static_cast<int64_t>(order.size());
  parallel_ranges(pool, n, 8192, [&](int64_t b, int64_t e, int) {
    for (int64_t p = b; p < e; ++p)
      std::memcpy(dst + p * cols, in + static_cast<int64_t>(order[p]) * cols, sizeof(float) * cols);
  });
}

/// The convolution of a map with its input already in position order (in_pos, n_in × c_in).
/// out_rows / res_rows: null when the output / residual are in position order too, else
/// map.out_order.
void run_map(const KernelMap& map, const float* in_pos, const ConvWeight& w, const float* residual,
             const int32_t* res_rows, bool relu, float* out, const int32_t* out_rows, ThreadPool* pool,
             ConvAlgorithm algo, bool residual_after_relu = false) {
  if (map.n_out == 0) return;
  TileJob job;
  job.in = in_pos;
  job.ci = w.c_in;
  job.w = w.weight.data();
  job.co = w.c_out;
  job.bias = w.has_bias() ? w.bias.data() : nullptr;
  job.residual = residual;
  job.res_rows = res_rows;
  job.relu = relu;
  job.residual_after_relu = residual_after_relu;
  job.out = out;
  job.out_rows = out_rows;
  job.pairs = map.pairs.data();
  job.tile_begin = map.tile_begin.data();
  job.K = map.volume;
  job.tile_rows = map.tile_rows;
  job.n_out = map.n_out;
  if (algo == ConvAlgorithm::kAuto) algo = w.c_out % 8 == 0 ? ConvAlgorithm::kTiles : ConvAlgorithm::kTilesEigen;
  switch (algo) {
    case ConvAlgorithm::kTiles:
      if (w.c_out % 8) throw std::invalid_argument("ConvAlgorithm::kTiles needs c_out % 8 == 0");
      run_tiles(job, map.num_tiles(), pool);
      break;
    case ConvAlgorithm::kTilesEigen: run_tiles_eigen(job, map.num_tiles(), pool); break;
    case ConvAlgorithm::kTapGemm: run_tap_gemm(map, job, pool); break;
    default: throw std::invalid_argument("unknown ConvAlgorithm");
  }
}

/// Per-thread buffer for the permuted input (kept between calls: no page faults per layer).
std::vector<float>& input_scratch() {
  static thread_local std::vector<float> buffer;
  return buffer;
}

}  // namespace

void release_kernel_scratch() { std::vector<float>().swap(input_scratch()); }

void apply_kernel_map(const KernelMap& map, const FeatureMatrix& in, const ConvWeight& w, const Epilogue& epi,
                      FeatureMatrix& out, ThreadPool* pool, ConvAlgorithm algo) {
  check_map_inputs(map, in.rows(), in.cols(), w);
  check_epilogue(epi, map.n_out, w.c_out);
  if (epi.residual == &out) throw std::invalid_argument("the residual must not be the output matrix");
  if (&in == &out) throw std::invalid_argument("apply_kernel_map cannot run in place");
  if (!map.in_order || !map.out_order) throw std::invalid_argument("kernel map without set orders");
  out.resize(map.n_out, w.c_out);
  if (map.n_out == 0) return;
  std::vector<float>& scratch = input_scratch();
  if (scratch.size() < static_cast<size_t>(in.size())) scratch.resize(static_cast<size_t>(in.size()));
  permute_rows(in.data(), w.c_in, *map.in_order, scratch.data(), pool);
  run_map(map, scratch.data(), w, epi.residual ? epi.residual->data() : nullptr, map.out_order->data(), epi.relu,
          out.data(), map.out_order->data(), pool, algo, epi.residual_after_relu);
}

FeatureMatrix apply_kernel_map(const KernelMap& map, const FeatureMatrix& in, const ConvWeight& w, const Epilogue& epi,
                               ThreadPool* pool, ConvAlgorithm algo) {
  FeatureMatrix out;
  apply_kernel_map(map, in, w, epi, out, pool, algo);
  return out;
}

FeatureMatrix linear(const FeatureMatrix& in, const ConvWeight& w, const Epilogue& epi, ThreadPool* pool) {
  if (w.volume != 1) throw std::invalid_argument("linear needs a 1-tap weight, got " + std::to_string(w.volume));
  if (in.cols() != w.c_in)
    throw std::invalid_argument("input has " + std::to_string(in.cols()) + " channels, the weight expects " +
                                std::to_string(w.c_in));
  const int64_t n = in.rows();
  check_epilogue(epi, n, w.c_out);
  FeatureMatrix out(n, w.c_out);
  if (n == 0) return out;
  TileJob job;
  job.in = in.data();
  job.ci = w.c_in;
  job.w = w.weight.data();
  job.co = w.c_out;
  job.bias = w.has_bias() ? w.bias.data() : nullptr;
  job.residual = epi.residual ? epi.residual->data() : nullptr;
  job.relu = epi.relu;
  job.residual_after_relu = epi.residual_after_relu;
  job.out = out.data();
  job.tile_begin = nullptr;  // identity pairs
  job.K = 1;
  job.tile_rows = 256;
  job.n_out = n;
  const int64_t n_tiles = (n + job.tile_rows - 1) / job.tile_rows;
  if (w.c_out % 8 == 0)
    run_tiles(job, n_tiles, pool);
  else
    run_tiles_eigen(job, n_tiles, pool);
  return out;
}

// ---------------------------------------------------------------- layers
namespace {
CoordinateManager& manager_of(const SparseTensor& x) {
  if (!x.manager) throw std::invalid_argument("sparse tensor without a coordinate manager");
  if (x.feats.rows() != x.manager->set(x.set_id).size())
    throw std::invalid_argument("sparse tensor: feature rows differ from its sites");
  return *x.manager;
}
}  // namespace

SparseTensor subm_conv(const SparseTensor& x, const Kernel& kernel, const ConvWeight& w, const Epilogue& epi) {
  CoordinateManager& m = manager_of(x);
  const KernelMap& map = m.submanifold_map(x.set_id, kernel);
  SparseTensor y(&m, x.set_id, FeatureMatrix());
  apply_kernel_map(map, x.feats, w, epi, y.feats, m.pool());
  return y;
}

SparseTensor subm_conv(const SparseTensor& x, int out_set, const Kernel& kernel, const ConvWeight& w,
                       const Epilogue& epi) {
  CoordinateManager& m = manager_of(x);
  const KernelMap& map = m.kernel_map(x.set_id, out_set, kernel, m.set(x.set_id).stride);
  SparseTensor y(&m, out_set, FeatureMatrix());
  apply_kernel_map(map, x.feats, w, epi, y.feats, m.pool());
  return y;
}

SparseTensor strided_conv(const SparseTensor& x, const Kernel& kernel, const Vec4i& factor, const ConvWeight& w,
                          const Epilogue& epi) {
  CoordinateManager& m = manager_of(x);
  const int out_id = m.strided_set(x.set_id, kernel, factor);
  const KernelMap& map = m.kernel_map(x.set_id, out_id, kernel, m.set(x.set_id).stride);
  SparseTensor y(&m, out_id, FeatureMatrix());
  apply_kernel_map(map, x.feats, w, epi, y.feats, m.pool());
  return y;
}

SparseTensor transposed_conv(const SparseTensor& x, int target_set, const Kernel& kernel, const ConvWeight& w,
                             const Epilogue& epi) {
  CoordinateManager& m = manager_of(x);
  const KernelMap& map = m.transposed_map(x.set_id, target_set, kernel);
  SparseTensor y(&m, target_set, FeatureMatrix());
  apply_kernel_map(map, x.feats, w, epi, y.feats, m.pool());
  return y;
}

SparseTensor linear(const SparseTensor& x, const ConvWeight& w, const Epilogue& epi) {
  CoordinateManager& m = manager_of(x);
  return x.replace(linear(x.feats, w, epi, m.pool()));
}

BlockMaps block_maps(const SparseTensor& x, const BlockSets& sets, const Kernel& kernel) {
  CoordinateManager& m = manager_of(x);
  BlockMaps b;
  b.mid = sets.mid < 0 ? x.set_id : sets.mid;
  b.out = sets.out < 0 ? b.mid : sets.out;
  if (!m.slice_of(b.mid, x.set_id) || !m.slice_of(b.out, b.mid))
    throw std::invalid_argument("basic_block: its sets must be time slices, out of mid of the input's");
  const Vec4i& stride = m.set(x.set_id).stride;
  b.conv1 = &m.kernel_map(x.set_id, b.mid, kernel, stride);
  b.conv2 = &m.kernel_map(b.mid, b.out, kernel, stride);
  return b;
}

SparseTensor basic_block(const SparseTensor& x, const Kernel& kernel, const ConvWeight& conv1, const ConvWeight& conv2,
                         const ConvWeight* shortcut) {
  return basic_block(x, BlockSets{}, kernel, conv1, conv2, shortcut);
}

SparseTensor basic_block(const SparseTensor& x, const BlockSets& sets, const Kernel& kernel, const ConvWeight& conv1,
                         const ConvWeight& conv2, const ConvWeight* shortcut) {
  CoordinateManager& m = manager_of(x);
  if (!shortcut && conv2.c_out != x.channels())
    throw std::invalid_argument("basic_block without a shortcut conv needs c_in == c_out");
  const BlockMaps maps = block_maps(x, sets, kernel);
  const KernelMap &map1 = *maps.conv1, &map2 = *maps.conv2;
  const int out_id = maps.out;
  check_map_inputs(map1, x.feats.rows(), x.feats.cols(), conv1);
  if (conv2.c_in != conv1.c_out || conv2.volume != map1.volume)
    throw std::invalid_argument("basic_block: conv2 does not follow conv1");
  if (shortcut && (shortcut->c_in != conv1.c_in || shortcut->c_out != conv2.c_out))
    throw std::invalid_argument("basic_block: the shortcut does not map c_in to c_out");
  // The intermediate tensors stay in position order: one permutation in, one scatter out. The
  // output set is a time slice of the input's, so its positions are the input's last ones
  // (sparse_tensor.hpp): the shortcut reads the tail of the permuted input.
  const int64_t n = x.size(), n_mid = map1.n_out, n_out = map2.n_out;
  FeatureMatrix xs(n, x.channels()), h(n_mid, conv1.c_out), out(n_out, conv2.c_out);
  if (n == 0 || n_out == 0) return SparseTensor(&m, out_id, std::move(out));
  ThreadPool* pool = m.pool();
  permute_rows(x.feats.data(), x.channels(), *map1.in_order, xs.data(), pool);
  run_map(map1, xs.data(), conv1, nullptr, nullptr, true, h.data(), nullptr, pool, ConvAlgorithm::kAuto);
  const float* x_out = xs.data() + (n - n_out) * x.channels();
  const FeatureMatrix s = shortcut ? linear(FeatureMatrix(xs.bottomRows(n_out)), *shortcut, Epilogue{}, pool)
                                   : FeatureMatrix();
  run_map(map2, h.data(), conv2, shortcut ? s.data() : x_out, nullptr, true, out.data(), map2.out_order->data(), pool,
          ConvAlgorithm::kAuto);
  return SparseTensor(&m, out_id, std::move(out));
}

FeatureMatrix concat_features(const std::vector<const FeatureMatrix*>& parts) {
  if (parts.empty()) return FeatureMatrix();
  const int64_t n = parts.front()->rows();
  int64_t cols = 0;
  for (const FeatureMatrix* p : parts) {
    if (p->rows() != n) throw std::invalid_argument("concat_features: row counts differ");
    cols += p->cols();
  }
  FeatureMatrix out(n, cols);
  int64_t c0 = 0;
  for (const FeatureMatrix* p : parts) {
    out.middleCols(c0, p->cols()) = *p;
    c0 += p->cols();
  }
  return out;
}

FeatureMatrix concat_features(std::initializer_list<const FeatureMatrix*> parts) {
  return concat_features(std::vector<const FeatureMatrix*>(parts));
}

SparseTensor concat(std::initializer_list<const SparseTensor*> parts) {
  if (parts.size() == 0) throw std::invalid_argument("concat of no tensors");
  const SparseTensor* first = *parts.begin();
  std::vector<const FeatureMatrix*> f;
  for (const SparseTensor* p : parts) {
    if (p->manager != first->manager || p->set_id != first->set_id)
      throw std::invalid_argument("concatenated sparse tensors must share their sites");
    f.push_back(&p->feats);
  }
  return first->replace(concat_features(f));
}

}  // namespace insmos
