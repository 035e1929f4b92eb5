// Native kernels that accelerate sparse.py on the CPU (loaded with ctypes by sparse_native.py).
//
// They compute exactly what the plain-PyTorch code in sparse.py computes (the reference): kernel
// maps by hash lookups of packed keys, and the gather -> multiply -> scatter-add convolution with
// its gradients. tests/test_sparse.py checks them against the torch path.
//
// Determinism: a convolution sums every output row's taps in tap order in one pass over the pairs
// regrouped by that row (insmos_pairs_by_row; the gradient of the input likewise by input row),
// and every tap's weight gradient in its pair order on one thread: results do not depend on the
// thread count.
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include <omp.h>

namespace {

constexpr int64_t kEmpty = -1;  // packed keys are >= 0
// Below this many rows or pairs a loop runs on one thread: waking threads and the barrier of every
// tap cost more than the work (and much more when the cores are shared).
constexpr int64_t kParallelMin = 1 << 16;

struct Table {
  std::vector<int64_t> keys;
  std::vector<int64_t> rows;
  uint64_t mask = 0;
  int shift = 0;

  uint64_t slot(int64_t key) const {
    // Fibonacci hashing: the top bits of the product depend on every bit of the key.
    return (static_cast<uint64_t>(key) * 0x9E3779B97F4A7C15ull) >> shift;
  }

  int64_t find(int64_t key) const {
    for (uint64_t s = slot(key);; s = (s + 1) & mask) {
      const int64_t stored = keys[s];
      if (stored == key) return rows[s];
      if (stored == kEmpty) return -1;
    }
  }
};

}  // namespace

extern "C" {

void* insmos_table_build(const int64_t* keys, int64_t n) {
  auto* t = new Table;
  int bits = 4;
  while ((int64_t{1} << bits) < 2 * n) ++bits;
  t->keys.assign(size_t{1} << bits, kEmpty);
  t->rows.assign(size_t{1} << bits, -1);
  t->mask = (uint64_t{1} << bits) - 1;
  t->shift = 64 - bits;
  for (int64_t i = 0; i < n; ++i) {
    uint64_t s = t->slot(keys[i]);
    while (t->keys[s] != kEmpty && t->keys[s] != keys[i]) s = (s + 1) & t->mask;
    t->keys[s] = keys[i];
    t->rows[s] = i;
  }
  return t;
}

void insmos_table_free(void* table) { delete static_cast<Table*>(table); }

// rows[j] = row of (queries[j] + delta) in the table, or -1.
void insmos_table_find(const void* table, const int64_t* queries, int64_t n, int64_t delta, int64_t* rows) {
  const auto* t = static_cast<const Table*>(table);
#pragma omp parallel for schedule(static) if (n >= kParallelMin)
  for (int64_t j = 0; j < n; ++j) rows[j] = t->find(queries[j] + delta);
}

// One tap of a kernel map: the pairs (row of dst_keys[j] + delta in the table, j), in order of j.
// Returns the number of pairs written to in_rows / out_rows (each of capacity n).
int64_t insmos_table_pairs(const void* table, const int64_t* dst_keys, int64_t n, int64_t delta,
                           int64_t* in_rows, int64_t* out_rows) {
  const auto* t = static_cast<const Table*>(table);
  std::vector<int64_t> found(static_cast<size_t>(n));
#pragma omp parallel for schedule(static) if (n >= kParallelMin)
  for (int64_t j = 0; j < n; ++j) found[j] = t->find(dst_keys[j] + delta);
  int64_t count = 0;
  for (int64_t j = 0; j < n; ++j) {
    if (found[j] >= 0) {
      in_rows[count] = found[j];
      out_rows[count] = j;
      ++count;
    }
  }
  return count;
}

}  // extern "C"

namespace {

// acc += x[in]^T g[out] over the pairs [begin, end) (acc is cin x cout).
template <int COUT>
void outer_pairs(const float* x_all, int64_t cin, const float* g_all, int64_t cout_rt, const int64_t* in_rows,
                 const int64_t* out_rows, int64_t begin, int64_t end, float* acc) {
  const int64_t cout = COUT > 0 ? COUT : cout_rt;
  for (int64_t p = begin; p < end; ++p) {
    const float* x = x_all + in_rows[p] * cin;
    const float* g = g_all + out_rows[p] * cout;
    for (int64_t ci = 0; ci < cin; ++ci) {
      const float xv = x[ci];
      float* a = acc + ci * cout;
      if constexpr (COUT > 0) {
        for (int co = 0; co < COUT; ++co) a[co] += xv * g[co];
      } else {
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
void rows_product(const float* x_all, int64_t cin, const float* w_all, int64_t cout_rt, const int64_t* begin,
                  const int32_t* other, const int32_t* tap, int64_t n_rows, float* y_all) {
  const int64_t cout = COUT > 0 ? COUT : cout_rt;
#pragma omp parallel for schedule(static, 256) if (n_rows >= kParallelMin)
  for (int64_t r = 0; r < n_rows; ++r) {
    // a fixed width sums in registers, any other straight into the output row
    float local[COUT > 0 ? COUT : 1];
    float* acc = COUT > 0 ? local : y_all + r * cout;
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
    if constexpr (COUT > 0) std::memcpy(y_all + r * cout, local, sizeof(local));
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
