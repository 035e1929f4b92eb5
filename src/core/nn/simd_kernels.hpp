// Private to src/core: the register-blocked gather-FMA micro-kernel shared by sparse_conv.cpp and
// dense_conv.cpp. Everything here is always inlined into ISA-specific wrapper functions
// (__attribute__((target(...)))) of the including file, so it is compiled once per ISA; it uses
// GCC/Clang vector extensions only (no Eigen, no intrinsics headers).
#pragma once

#include <cstdint>

#include "insmos/nn/sparse_tensor.hpp"  // KernelPair

#define INSMOS_INLINE inline __attribute__((always_inline))

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define INSMOS_X86_DISPATCH 1
#define INSMOS_TARGET_AVX2 __attribute__((target("avx2,fma")))
#define INSMOS_TARGET_AVX512 __attribute__((target("avx512f,avx512vl,avx2,fma")))
#else
#define INSMOS_X86_DISPATCH 0
#endif

// The vector helpers are always inlined: no vector crosses a call boundary, so the note "AVX
// vector return without AVX enabled changes the ABI" does not apply.
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"
#endif

namespace insmos {
namespace simd {
namespace {

typedef float v4 __attribute__((vector_size(16)));
typedef float v4u __attribute__((vector_size(16), aligned(4)));
typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));
typedef float v16 __attribute__((vector_size(64)));
typedef float v16u __attribute__((vector_size(64), aligned(4)));

template <typename V>
struct Lanes;
template <>
struct Lanes<v4> {
  static constexpr int value = 4;
  using unaligned = v4u;
};
template <>
struct Lanes<v8> {
  static constexpr int value = 8;
  using unaligned = v8u;
};
template <>
struct Lanes<v16> {
  static constexpr int value = 16;
  using unaligned = v16u;
};

template <typename V>
INSMOS_INLINE V vload(const float* p) {
  return *reinterpret_cast<const typename Lanes<V>::unaligned*>(p);
}
template <typename V>
INSMOS_INLINE void vstore(float* p, const V& v) {
  *reinterpret_cast<typename Lanes<V>::unaligned*>(p) = v;
}

/// R rows at once: acc_r[0 : L·NV] += Σ_j a_r[j] · w[j][0 : L·NV], with
///   a_r = a + pr[r].in · lda  (a gathered row, contiguous over j, length depth)
///   acc_r = acc + (pr[r].out − r0) · ldacc
///   w[j] = w + j · ldw.
/// For every output element the sum runs j = 0 … depth−1 as one FMA chain (or mul+add where the
/// ISA has no FMA), whatever R and NV are.
template <typename V, int NV, int R>
INSMOS_INLINE void micro(const float* __restrict a, int64_t lda, int depth, const float* __restrict w, int64_t ldw,
                         const KernelPair* pr, float* acc, int64_t ldacc, int64_t r0) {
  constexpr int L = Lanes<V>::value;
  const float* ar[R];
  float* o[R];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r) {
    ar[r] = a + static_cast<int64_t>(pr[r].in) * lda;
    o[r] = acc + (pr[r].out - r0) * ldacc;
  }
  V c[R][NV];
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) c[r][v] = vload<V>(o[r] + L * v);
  for (int j = 0; j < depth; ++j) {
    const float* wr = w + j * ldw;
    V wv[NV];
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) wv[v] = vload<V>(wr + L * v);
#pragma GCC unroll 16
    for (int r = 0; r < R; ++r) {
      const float s = ar[r][j];
#pragma GCC unroll 4
      for (int v = 0; v < NV; ++v) c[r][v] += s * wv[v];
    }
  }
#pragma GCC unroll 16
  for (int r = 0; r < R; ++r)
#pragma GCC unroll 4
    for (int v = 0; v < NV; ++v) vstore<V>(o[r] + L * v, c[r][v]);
}

/// All np rows of pr: groups of R, the rest with R/2, R/4, …, 1.
template <typename V, int NV, int R>
INSMOS_INLINE void rows(const float* a, int64_t lda, int depth, const float* w, int64_t ldw, const KernelPair* pr,
                        int64_t np, float* acc, int64_t ldacc, int64_t r0) {
  int64_t p = 0;
  for (; p + R <= np; p += R) micro<V, NV, R>(a, lda, depth, w, ldw, pr + p, acc, ldacc, r0);
  if constexpr (R > 1) {
    if (p < np) rows<V, NV, R / 2>(a, lda, depth, w, ldw, pr + p, np - p, acc, ldacc, r0);
  }
}

/// Vectors per column block for `cols` columns (a multiple of `lanes`): the widest of 4, 3, 2, 1
/// that divides cols / lanes.
inline int column_vectors(int cols, int lanes) {
  const int n = cols / lanes;
  for (int nv : {4, 3, 2})
    if (n % nv == 0) return nv;
  return 1;
}

}  // namespace
}  // namespace simd
}  // namespace insmos
