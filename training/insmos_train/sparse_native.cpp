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
#pragma omp parallel for schedule(static)
  for (int64_t j = 0; j < n; ++j) rows[j] = t->find(queries[j] + delta);
}

// One tap of a kernel map: the pairs (row of dst_keys[j] + delta in the table, j), in order of j.
// Returns the number of pairs written to in_rows / out_rows (each of capacity n).
int64_t insmos_table_pairs(const void* table, const int64_t* dst_keys, int64_t n, int64_t delta,
                           int64_t* in_rows, int64_t* out_rows) {
  const auto* t = static_cast<const Table*>(table);
  std::vector<int64_t> found(static_cast<size_t>(n));
#pragma omp parallel for schedule(static)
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

// out[out_rows[p]] += feats[in_rows[p]] @ W[k] for the pairs p of every tap k (CSR offsets).
void insmos_conv_forward(const float* feats, int64_t cin, const float* weight, int64_t cout,
                         const int64_t* in_rows, const int64_t* out_rows, const int64_t* offsets,
                         int64_t taps, float* out) {
#pragma omp parallel
  for (int64_t k = 0; k < taps; ++k) {
    const float* w = weight + k * cin * cout;
#pragma omp for schedule(static)
    for (int64_t p = offsets[k]; p < offsets[k + 1]; ++p) {
      const float* x = feats + in_rows[p] * cin;
      float* y = out + out_rows[p] * cout;
      for (int64_t ci = 0; ci < cin; ++ci) {
        const float xv = x[ci];
        const float* wr = w + ci * cout;
        for (int64_t co = 0; co < cout; ++co) y[co] += xv * wr[co];
      }
    }
  }
}

// grad_in[in_rows[p]] += grad_out[out_rows[p]] @ W[k]^T; grad_w[k] = sum_p feats[in]^T grad_out[out].
// Either output may be null.
void insmos_conv_backward(const float* feats, int64_t cin, const float* weight, int64_t cout,
                          const int64_t* in_rows, const int64_t* out_rows, const int64_t* offsets,
                          int64_t taps, const float* grad_out, float* grad_in, float* grad_w) {
  if (grad_in != nullptr) {
#pragma omp parallel
    for (int64_t k = 0; k < taps; ++k) {
      const float* w = weight + k * cin * cout;
#pragma omp for schedule(static)
      for (int64_t p = offsets[k]; p < offsets[k + 1]; ++p) {
        const float* g = grad_out + out_rows[p] * cout;
        float* gx = grad_in + in_rows[p] * cin;
        for (int64_t ci = 0; ci < cin; ++ci) {
          const float* wr = w + ci * cout;
          float acc = 0.f;
          for (int64_t co = 0; co < cout; ++co) acc += g[co] * wr[co];
          gx[ci] += acc;
        }
      }
    }
  }
  if (grad_w != nullptr) {
    const int threads = omp_get_max_threads();
    std::vector<float> partial(static_cast<size_t>(threads) * cin * cout);
    for (int64_t k = 0; k < taps; ++k) {
      std::fill(partial.begin(), partial.end(), 0.f);
#pragma omp parallel num_threads(threads)
      {
        float* acc = partial.data() + static_cast<size_t>(omp_get_thread_num()) * cin * cout;
#pragma omp for schedule(static)
        for (int64_t p = offsets[k]; p < offsets[k + 1]; ++p) {
          const float* x = feats + in_rows[p] * cin;
          const float* g = grad_out + out_rows[p] * cout;
          for (int64_t ci = 0; ci < cin; ++ci) {
            const float xv = x[ci];
            float* a = acc + ci * cout;
            for (int64_t co = 0; co < cout; ++co) a[co] += xv * g[co];
          }
        }
      }
      float* gw = grad_w + k * cin * cout;
      for (int t = 0; t < threads; ++t) {
        const float* a = partial.data() + static_cast<size_t>(t) * cin * cout;
        for (int64_t i = 0; i < cin * cout; ++i) gw[i] += a[i];
      }
    }
  }
}

}  // extern "C"
