// Native kernels that accelerate sparse.py on the CPU (loaded with ctypes by sparse_native.py).
//
// They compute exactly what the plain-PyTorch code in sparse.py computes (the reference): kernel
// maps by hash lookups of packed keys, and the gather -> multiply -> scatter-add convolution with
// its gradients. tests/test_sparse.py checks them against the torch path.
//
// Determinism: inside one tap every output row (and every input row) appears at most once, so the
// pairs of one tap are split among threads without races, and taps run one after the other.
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

// y[out] += x[in] @ w for the pairs [begin, end) of one tap; COUT > 0 fixes the output width at
// compile time so that the inner loops vectorise (0 = any width).
template <int COUT>
void gemm_pairs(const float* x_all, int64_t cin, const float* w, int64_t cout_rt, const int64_t* in_rows,
                const int64_t* out_rows, int64_t begin, int64_t end, float* y_all) {
  const int64_t cout = COUT > 0 ? COUT : cout_rt;
  for (int64_t p = begin; p < end; ++p) {
    const float* x = x_all + in_rows[p] * cin;
    float* y = y_all + out_rows[p] * cout;
    if constexpr (COUT > 0) {
      float acc[COUT];
      for (int co = 0; co < COUT; ++co) acc[co] = y[co];
      for (int64_t ci = 0; ci < cin; ++ci) {
        const float xv = x[ci];
        const float* wr = w + ci * COUT;
        for (int co = 0; co < COUT; ++co) acc[co] += xv * wr[co];
      }
      for (int co = 0; co < COUT; ++co) y[co] = acc[co];
    } else {
      for (int64_t ci = 0; ci < cin; ++ci) {
        const float xv = x[ci];
        const float* wr = w + ci * cout;
        for (int64_t co = 0; co < cout; ++co) y[co] += xv * wr[co];
      }
    }
  }
}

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

PairKernel gemm_kernel(int64_t width) {
  switch (width) {
#define INSMOS_CASE(N) \
  case N:              \
    return gemm_pairs<N>;
    INSMOS_WIDTHS(INSMOS_CASE)
#undef INSMOS_CASE
    default:
      return gemm_pairs<0>;
  }
}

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

// Runs fn(k, begin, end) over the pairs of every tap: taps one after the other, the pairs of a tap
// split statically among the threads (each row appears once per tap, so there are no races).
template <class Fn>
void for_each_tap(const int64_t* offsets, int64_t taps, bool parallel, Fn fn) {
#pragma omp parallel if (parallel)
  {
    const int64_t threads = omp_get_num_threads(), me = omp_get_thread_num();
    for (int64_t k = 0; k < taps; ++k) {
      const int64_t n = offsets[k + 1] - offsets[k];
      const int64_t begin = offsets[k] + n * me / threads, end = offsets[k] + n * (me + 1) / threads;
      if (begin < end) fn(k, begin, end);
#pragma omp barrier
    }
  }
}

}  // namespace

extern "C" {

// out[out_rows[p]] += feats[in_rows[p]] @ W[k] for the pairs p of every tap k (CSR offsets).
void insmos_conv_forward(const float* feats, int64_t cin, const float* weight, int64_t cout,
                         const int64_t* in_rows, const int64_t* out_rows, const int64_t* offsets,
                         int64_t taps, float* out) {
  const PairKernel kernel = gemm_kernel(cout);
  for_each_tap(offsets, taps, offsets[taps] >= kParallelMin, [&](int64_t k, int64_t begin, int64_t end) {
    kernel(feats, cin, weight + k * cin * cout, cout, in_rows, out_rows, begin, end, out);
  });
}

// grad_in[in_rows[p]] += grad_out[out_rows[p]] @ W[k]^T; grad_w[k] = sum_p feats[in]^T grad_out[out].
// Either output may be null.
void insmos_conv_backward(const float* feats, int64_t cin, const float* weight, int64_t cout,
                          const int64_t* in_rows, const int64_t* out_rows, const int64_t* offsets,
                          int64_t taps, const float* grad_out, float* grad_in, float* grad_w) {
  const bool parallel = offsets[taps] >= kParallelMin;
  if (grad_in != nullptr) {
    // The transposed product is the forward product with W^T and the pairs' roles swapped.
    std::vector<float> wt(static_cast<size_t>(taps * cin * cout));
    for (int64_t k = 0; k < taps; ++k)
      for (int64_t ci = 0; ci < cin; ++ci)
        for (int64_t co = 0; co < cout; ++co) wt[(k * cout + co) * cin + ci] = weight[(k * cin + ci) * cout + co];
    const PairKernel kernel = gemm_kernel(cin);
    for_each_tap(offsets, taps, parallel, [&](int64_t k, int64_t begin, int64_t end) {
      kernel(grad_out, cout, wt.data() + k * cout * cin, cin, out_rows, in_rows, begin, end, grad_in);
    });
  }
  if (grad_w != nullptr) {
    // Every thread sums into its own copy of all taps (no barrier between taps), then the copies
    // are added in thread order: deterministic for a given thread count.
    const int threads = parallel ? omp_get_max_threads() : 1;
    const int64_t per_thread = taps * cin * cout;
    std::vector<float> partial(static_cast<size_t>(threads) * per_thread, 0.f);
    const PairKernel kernel = outer_kernel(cout);
#pragma omp parallel num_threads(threads)
    {
      const int64_t me = omp_get_thread_num();
      float* mine = partial.data() + static_cast<size_t>(me) * per_thread;
      for (int64_t k = 0; k < taps; ++k) {
        const int64_t n = offsets[k + 1] - offsets[k];
        const int64_t begin = offsets[k] + n * me / threads, end = offsets[k] + n * (me + 1) / threads;
        if (begin < end) kernel(feats, cin, grad_out, cout, in_rows, out_rows, begin, end, mine + k * cin * cout);
      }
    }
    for (int t = 0; t < threads; ++t) {
      const float* a = partial.data() + static_cast<size_t>(t) * per_thread;
      for (int64_t i = 0; i < per_thread; ++i) grad_w[i] += a[i];
    }
  }
}

}  // extern "C"
