// Native kernels that accelerate sparse.py and box_ops.py on the CPU (loaded with ctypes by
// sparse_native.py).
//
// They compute exactly what the plain-PyTorch code there computes (the reference): kernel maps by
// merges of sorted packed keys, the output sites of strided convolutions, the gather -> multiply ->
// scatter-add convolution with its gradients, and the voxel-in-box one-hot of the fusion module.
// tests/test_sparse.py and tests/test_boxes.py check them against the torch path.
//
// Determinism: a convolution sums every output row's taps in tap order in one pass over the pairs
// regrouped by that row (insmos_pairs_by_row; the gradient of the input likewise by input row),
// and every tap's weight gradient in its pair order on one thread: results do not depend on the
// thread count.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include <omp.h>

namespace {

constexpr int64_t kEmpty = -1;  // packed keys are >= 0
// Below this many rows or pairs a loop runs on one thread: waking threads and the barrier of every
// tap cost more than the work (and much more when the cores are shared).
constexpr int64_t kParallelMin = 1 << 16;

// Rows of a fixed width are summed with GCC/Clang vector types: element-wise multiplies and adds,
// the same operations as the scalar loops (compiled with -ffp-contract=off: nothing is fused into
// FMAs), so the sums are bit for bit those of the plain loops. Left to itself the compiler
// vectorised the loops over input channels instead and added the products one scalar at a time
// (~1.3 G multiply-adds a second on an AVX2 core). Unaligned loads and stores: the rows are only
// float-aligned.
typedef float v8 __attribute__((vector_size(32), aligned(4)));
typedef float v4 __attribute__((vector_size(16), aligned(4)));

template <int W>
struct Lanes {  // the vector type and count that cover a row of W floats (0: scalar loops)
  static constexpr int kWidth = W <= 0 ? 0 : W % 8 == 0 ? 8 : W % 4 == 0 ? 4 : 0;
  static constexpr int kCount = kWidth ? W / kWidth : 0;
};
template <int L>
struct VecOf;
template <>
struct VecOf<8> {
  using type = v8;
};
template <>
struct VecOf<4> {
  using type = v4;
};

/// A set of packed keys (open addressing, linear probing).
class KeySet {
 public:
  explicit KeySet(int64_t n) {
    int bits = 4;
    while ((int64_t{1} << bits) < 2 * n) ++bits;
    keys_.assign(size_t{1} << bits, kEmpty);
    mask_ = (uint64_t{1} << bits) - 1;
    shift_ = 64 - bits;
  }

  /// Adds `key`; false when it was there already.
  bool insert(int64_t key) {
    // Fibonacci hashing: the top bits of the product depend on every bit of the key.
    uint64_t s = (static_cast<uint64_t>(key) * 0x9E3779B97F4A7C15ull) >> shift_;
    while (keys_[s] != kEmpty && keys_[s] != key) s = (s + 1) & mask_;
    if (keys_[s] == key) return false;
    keys_[s] = key;
    return true;
  }

 private:
  std::vector<int64_t> keys_;
  uint64_t mask_ = 0;
  int shift_ = 0;
};

}  // namespace

extern "C" {

// One tap of a kernel map by a merge of sorted keys: the pairs (source row of dst key j + delta,
// j) in order of the destination row j. src_sorted / src_order:
// the source's keys ascending and their rows; dst_sorted / dst_order the same for the
// destination (adding delta keeps them ascending). Both are read front to back: no random probe
// (a hash probe missed the cache, ~13 ns a query). found: scratch of n_dst. Returns the number of
// pairs written to in_rows / out_rows (each of capacity n_dst).
int64_t insmos_merge_pairs(const int64_t* src_sorted, const int64_t* src_order, int64_t n_src,
                           const int64_t* dst_sorted, const int64_t* dst_order, int64_t n_dst, int64_t delta,
                           int64_t* found, int64_t* in_rows, int64_t* out_rows) {
  std::fill(found, found + n_dst, int64_t{-1});
  int64_t i = 0;
  for (int64_t q = 0; q < n_dst && i < n_src; ++q) {
    const int64_t key = dst_sorted[q] + delta;
    while (i < n_src && src_sorted[i] < key) ++i;
    if (i < n_src && src_sorted[i] == key) found[dst_order[q]] = src_order[i];
  }
  int64_t count = 0;
  for (int64_t j = 0; j < n_dst; ++j)
    if (found[j] >= 0) {
      in_rows[count] = found[j];
      out_rows[count] = j;
      ++count;
    }
  return count;
}

// The output sites of a strided convolution (sparse.py, _strided_sites): for every input row in
// order and every tap in order, the candidate O = I - offset[tap] (batch kept) when each O_d is a
// multiple of step_d and, with a bounded grid (shape not null), 0 <= O_d / step_d < shape_d; the
// distinct candidates in order of first appearance are written to out (capacity n * taps rows of
// 1 + dim). Candidates are told apart by the key sparse.pack gives them (bits per dimension,
// the batch above): returns the number of sites, or -1 when a candidate lies outside the range
// pack accepts (|O_d| beyond limit[d]), which the caller's torch path then reports.
int64_t insmos_strided_sites(const int64_t* coords, int64_t n, int64_t dim, const int64_t* offsets, int64_t taps,
                             const int64_t* step, const int64_t* shape, const int64_t* bits, const int64_t* limit,
                             int64_t* out) {
  const int64_t row = 1 + dim;
  int64_t count = 0;
  auto floor_mod = [](int64_t a, int64_t b) { return ((a % b) + b) % b; };
  auto floor_div = [](int64_t a, int64_t b) { return (a - (((a % b) + b) % b)) / b; };
  // candidates first (at most a few per row): the hash below is sized by their number
  std::vector<int64_t> cand;
  for (int64_t r = 0; r < n; ++r) {
    const int64_t* c = coords + r * row;
    for (int64_t k = 0; k < taps; ++k) {
      bool ok = true;
      for (int64_t d = 0; d < dim && ok; ++d) {
        const int64_t o = c[1 + d] - offsets[k * dim + d];
        if (floor_mod(o, step[d]) != 0) ok = false;
        else if (shape) {
          const int64_t cell = floor_div(o, step[d]);
          ok = cell >= 0 && cell < shape[d];
        }
      }
      if (!ok) continue;
      cand.push_back(c[0]);
      for (int64_t d = 0; d < dim; ++d) {
        const int64_t o = c[1 + d] - offsets[k * dim + d];
        if (o < -limit[d] || o >= limit[d]) return -1;
        cand.push_back(o);
      }
    }
  }
  const int64_t m = static_cast<int64_t>(cand.size()) / row;
  KeySet seen(m);
  for (int64_t i = 0; i < m; ++i) {
    const int64_t* o = cand.data() + i * row;
    int64_t key = o[0];
    for (int64_t d = 0; d < dim; ++d) key = (key << bits[d]) | (o[1 + d] + (int64_t{1} << (bits[d] - 1)));
    if (!seen.insert(key)) continue;
    std::memcpy(out + count * row, o, sizeof(int64_t) * static_cast<size_t>(row));
    ++count;
  }
  return count;
}

// box_ops.voxels_in_boxes's test on its candidates: for every box j and every voxel r =
// x_order[x_lo[j] .. x_hi[j]) whose |y - centre_y| <= reach + 1, with d = v - centre,
// u = c d_x + s d_y and w = (-s) d_x + c d_y (every product and sum rounded, as torch computes
// them), onehot[r][label] = 1 when |u| <= half_x, |w| <= half_y and |d_z| <= half_z.
void insmos_voxels_in_boxes(const double* v, const int64_t* x_order, const int64_t* x_lo, const int64_t* x_hi,
                            const double* centre, const double* half, const double* c, const double* s,
                            const double* reach, const int64_t* labels, int64_t n_boxes, int64_t n_classes,
                            float* onehot) {
  for (int64_t j = 0; j < n_boxes; ++j) {
    const double* m = centre + 3 * j;
    const double* h = half + 3 * j;
    for (int64_t i = x_lo[j]; i < x_hi[j]; ++i) {
      const int64_t r = x_order[i];
      const double* p = v + 3 * r;
      if (!(std::abs(p[1] - m[1]) <= reach[j] + 1)) continue;
      const double dx = p[0] - m[0], dy = p[1] - m[1], dz = p[2] - m[2];
      const double u = c[j] * dx + s[j] * dy;
      const double w = -s[j] * dx + c[j] * dy;
      if (std::abs(u) <= h[0] && std::abs(w) <= h[1] && std::abs(dz) <= h[2]) onehot[r * n_classes + labels[j]] = 1.0f;
    }
  }
}

}  // extern "C"

namespace {

// acc += x[in]^T g[out] over the pairs [begin, end) (acc is cin x cout).
template <int COUT>
void outer_pairs(const float* __restrict x_all, int64_t cin, const float* __restrict g_all, int64_t cout_rt,
                 const int64_t* __restrict in_rows, const int64_t* __restrict out_rows, int64_t begin, int64_t end,
                 float* __restrict acc) {
  constexpr int kW = Lanes<COUT>::kWidth, kN = Lanes<COUT>::kCount;
  if constexpr (kW > 0) {
    using V = typename VecOf<kW>::type;
    for (int64_t p = begin; p < end; ++p) {
      const float* x = x_all + in_rows[p] * cin;
      const V* g = reinterpret_cast<const V*>(g_all + out_rows[p] * COUT);
      V gv[kN];
      for (int v = 0; v < kN; ++v) gv[v] = g[v];
      for (int64_t ci = 0; ci < cin; ++ci) {
        const float xv = x[ci];
        V* a = reinterpret_cast<V*>(acc + ci * COUT);
        for (int v = 0; v < kN; ++v) a[v] += xv * gv[v];
      }
    }
  } else {
    const int64_t cout = COUT > 0 ? COUT : cout_rt;
    for (int64_t p = begin; p < end; ++p) {
      const float* x = x_all + in_rows[p] * cin;
      const float* g = g_all + out_rows[p] * cout;
      for (int64_t ci = 0; ci < cin; ++ci) {
        const float xv = x[ci];
        float* a = acc + ci * cout;
        for (int64_t co = 0; co < cout; ++co) a[co] += xv * g[co];
      }
    }
  }
}

using PairKernel = void (*)(const float*, int64_t, const float*, int64_t, const int64_t*, const int64_t*, int64_t,
                            int64_t, float*);

#define INSMOS_WIDTHS(X) X(1) X(2) X(3) X(4) X(6) X(8) X(12) X(16) X(24) X(32) X(48) X(64) X(128)

PairKernel outer_kernel(int64_t width) {
  switch (width) {
#define INSMOS_CASE(N) \
  case N:              \
    return outer_pairs<N>;
    INSMOS_WIDTHS(INSMOS_CASE)
#undef INSMOS_CASE
    default:
      return outer_pairs<0>;
  }
}

// Pair lists reordered by one side's row (row-major CSR), built once per kernel map and side.
// For every row r the pairs with that row, in tap order: a convolution can then sum each output
// row's taps in one pass (the row stays in registers and is written once, no barrier per tap),
// adding them in the same order as a tap-by-tap loop, so the sums are the same.
template <int COUT>
void rows_product(const float* __restrict x_all, int64_t cin, const float* __restrict w_all, int64_t cout_rt,
                  const int64_t* __restrict begin, const int32_t* __restrict other, const int32_t* __restrict tap,
                  int64_t n_rows, float* __restrict y_all) {
  constexpr int kW = Lanes<COUT>::kWidth, kN = Lanes<COUT>::kCount;
  if constexpr (kW > 0) {
    using V = typename VecOf<kW>::type;
#pragma omp parallel for schedule(static, 256) if (n_rows >= kParallelMin)
    for (int64_t r = 0; r < n_rows; ++r) {
      V acc[kN];  // the row's sums stay in registers
      for (int v = 0; v < kN; ++v) acc[v] = V{} ;
      for (int64_t p = begin[r]; p < begin[r + 1]; ++p) {
        const float* x = x_all + static_cast<int64_t>(other[p]) * cin;
        const V* w = reinterpret_cast<const V*>(w_all + static_cast<int64_t>(tap[p]) * cin * COUT);
        for (int64_t ci = 0; ci < cin; ++ci) {
          const float xv = x[ci];
          for (int v = 0; v < kN; ++v) acc[v] += xv * w[ci * kN + v];
        }
      }
      V* y = reinterpret_cast<V*>(y_all + r * COUT);
      for (int v = 0; v < kN; ++v) y[v] = acc[v];
    }
  } else {
    const int64_t cout = COUT > 0 ? COUT : cout_rt;
#pragma omp parallel for schedule(static, 256) if (n_rows >= kParallelMin)
    for (int64_t r = 0; r < n_rows; ++r) {
      float* acc = y_all + r * cout;
      for (int64_t co = 0; co < cout; ++co) acc[co] = 0.f;
      for (int64_t p = begin[r]; p < begin[r + 1]; ++p) {
        const float* x = x_all + static_cast<int64_t>(other[p]) * cin;
        const float* w = w_all + static_cast<int64_t>(tap[p]) * cin * cout;
        for (int64_t ci = 0; ci < cin; ++ci) {
          const float xv = x[ci];
          const float* wr = w + ci * cout;
          for (int64_t co = 0; co < cout; ++co) acc[co] += xv * wr[co];
        }
      }
    }
  }
}

using RowsKernel = void (*)(const float*, int64_t, const float*, int64_t, const int64_t*, const int32_t*,
                            const int32_t*, int64_t, float*);

RowsKernel rows_kernel(int64_t width) {
  switch (width) {
#define INSMOS_CASE(N) \
  case N:              \
    return rows_product<N>;
    INSMOS_WIDTHS(INSMOS_CASE)
#undef INSMOS_CASE
    default:
      return rows_product<0>;
  }
}

}  // namespace

extern "C" {

// The pairs of a tap-major list (key[p], other[p], taps by CSR offsets) grouped by key row:
// begin (n_rows + 1), and per pair its other row and tap, key rows ascending, taps in order.
void insmos_pairs_by_row(const int64_t* key, const int64_t* other, const int64_t* offsets, int64_t taps,
                         int64_t n_rows, int64_t* begin, int32_t* other_out, int32_t* tap_out) {
  std::fill(begin, begin + n_rows + 1, 0);
  const int64_t n = offsets[taps];
  for (int64_t p = 0; p < n; ++p) ++begin[key[p] + 1];
  for (int64_t r = 0; r < n_rows; ++r) begin[r + 1] += begin[r];
  std::vector<int64_t> next(begin, begin + n_rows);
  for (int64_t k = 0; k < taps; ++k)
    for (int64_t p = offsets[k]; p < offsets[k + 1]; ++p) {
      const int64_t q = next[key[p]]++;
      other_out[q] = static_cast<int32_t>(other[p]);
      tap_out[q] = static_cast<int32_t>(k);
    }
}

// out[r] = sum over the pairs of row r (in tap order) of feats[other] @ W[tap]; every row written.
void insmos_conv_rows(const float* feats, int64_t cin, const float* weight, int64_t cout, const int64_t* begin,
                      const int32_t* other, const int32_t* tap, int64_t n_rows, float* out) {
  rows_kernel(cout)(feats, cin, weight, cout, begin, other, tap, n_rows, out);
}

// grad_w[k] = sum over tap k's pairs (in order) of feats[in]^T grad_out[out]: the taps are split
// among the threads, each tap summed by one thread in pair order, so the result does not depend on
// the thread count.
void insmos_conv_weight_grad(const float* feats, int64_t cin, const float* grad_out, int64_t cout,
                             const int64_t* in_rows, const int64_t* out_rows, const int64_t* offsets, int64_t taps,
                             float* grad_w) {
  const PairKernel kernel = outer_kernel(cout);
#pragma omp parallel for schedule(dynamic, 1) if (offsets[taps] >= kParallelMin)
  for (int64_t k = 0; k < taps; ++k)
    kernel(feats, cin, grad_out, cout, in_rows, out_rows, offsets[k], offsets[k + 1], grad_w + k * cin * cout);
}

}  // extern "C"
