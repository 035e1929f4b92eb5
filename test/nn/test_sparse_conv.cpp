// Sparse tensors and convolutions against plain std::map reference implementations
// (docs/SPARSE_CONV.md; the hand cases mirror training/tests/test_sparse.py).
#include <gtest/gtest.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>
#include <map>
#include <memory>
#include <optional>
#include <random>
#include <set>
#include <string>
#include <vector>

#include "insmos/nn/kernel_isa.hpp"
#include "insmos/nn/padded_conv.hpp"
#include "insmos/nn/sparse_conv.hpp"
#include "insmos/nn/sparse_tensor.hpp"
#include "insmos/nn/thread_pool.hpp"

namespace insmos {
namespace {

using Site = std::array<int64_t, 4>;

// ---------------------------------------------------------------- naive references
/// Tap offsets of a kernel, x fastest, written independently of Kernel::tap.
std::vector<Site> naive_taps(int dim, Vec4i size, Vec4i pad) {
  std::vector<Site> taps;
  for (int t = 0; t < (dim > 3 ? size[3] : 1); ++t)
    for (int z = 0; z < (dim > 2 ? size[2] : 1); ++z)
      for (int y = 0; y < (dim > 1 ? size[1] : 1); ++y)
        for (int x = 0; x < size[0]; ++x) {
          Site s{x - pad[0], dim > 1 ? y - pad[1] : 0, dim > 2 ? z - pad[2] : 0, dim > 3 ? t - pad[3] : 0};
          taps.push_back(s);
        }
  return taps;
}

Site site_of(const std::vector<int32_t>& coords, int dim, size_t row) {
  Site s{0, 0, 0, 0};
  for (int d = 0; d < dim; ++d) s[d] = coords[row * dim + d];
  return s;
}

struct NaiveResult {
  std::vector<double> value;    // n_out × co
  std::vector<double> abs_sum;  // Σ |terms| per entry, for the tolerance
};

/// out[o] = Σ_k in[o + sign · off_k · dilation] · W[k] + bias.
NaiveResult naive_conv(const std::vector<int32_t>& in_coords, const FeatureMatrix& in, int dim,
                       const std::vector<Site>& taps, const Vec4i& dilation, const std::vector<int32_t>& out_coords,
                       const ConvWeight& w, int sign) {
  std::map<Site, size_t> lookup;
  for (size_t r = 0; r < in_coords.size() / dim; ++r) lookup[site_of(in_coords, dim, r)] = r;
  const size_t n_out = out_coords.size() / dim;
  NaiveResult res;
  res.value.assign(n_out * w.c_out, 0.0);
  res.abs_sum.assign(n_out * w.c_out, 0.0);
  for (size_t o = 0; o < n_out; ++o) {
    const Site oc = site_of(out_coords, dim, o);
    for (size_t k = 0; k < taps.size(); ++k) {
      Site q = oc;
      for (int d = 0; d < dim; ++d) q[d] += sign * taps[k][d] * dilation[d];
      auto it = lookup.find(q);
      if (it == lookup.end()) continue;
      for (int co = 0; co < w.c_out; ++co)
        for (int ci = 0; ci < w.c_in; ++ci) {
          const double term = double(in(it->second, ci)) * w.weight[(k * w.c_in + ci) * w.c_out + co];
          res.value[o * w.c_out + co] += term;
          res.abs_sum[o * w.c_out + co] += std::abs(term);
        }
    }
    if (w.has_bias())
      for (int co = 0; co < w.c_out; ++co) {
        res.value[o * w.c_out + co] += w.bias[co];
        res.abs_sum[o * w.c_out + co] += std::abs(w.bias[co]);
      }
  }
  return res;
}

/// Output sites of a strided conv: input rows in order, taps in order, candidate I − off_k · s,
/// kept when it is a multiple of the output stride (and inside the output shape), first appearance.
std::vector<int32_t> naive_strided_sites(const std::vector<int32_t>& coords, int dim, const Vec4i& stride,
                                         const std::vector<Site>& taps, const Vec4i& out_stride,
                                         const std::optional<Vec4i>& out_shape) {
  std::set<Site> seen;
  std::vector<int32_t> out;
  for (size_t r = 0; r < coords.size() / dim; ++r) {
    const Site c = site_of(coords, dim, r);
    for (const Site& t : taps) {
      Site o = c;
      bool ok = true;
      for (int d = 0; d < dim; ++d) {
        o[d] -= t[d] * stride[d];
        const int64_t m = ((o[d] % out_stride[d]) + out_stride[d]) % out_stride[d];
        if (m) ok = false;
        if (out_shape) {
          const int64_t cell = (o[d] - m) / out_stride[d];
          if (o[d] < 0 || cell >= (*out_shape)[d]) ok = false;
        }
      }
      if (!ok || !seen.insert(o).second) continue;
      for (int d = 0; d < dim; ++d) out.push_back(static_cast<int32_t>(o[d]));
    }
  }
  return out;
}

// ---------------------------------------------------------------- random data
/// Distinct random sites: spatial cells in [-extent, extent) (or [0, shape) when bounded), time in
/// [-(t_range − 1), 0], times the stride; roughly `fill` of the box is occupied so that
/// neighbourhoods are non-trivial.
std::vector<int32_t> random_sites(int dim, int n, int extent, const Vec4i& stride, const std::optional<Vec4i>& shape,
                                  uint32_t seed, int t_range = 4) {
  std::mt19937 rng(seed);
  std::set<Site> seen;
  std::vector<int32_t> out;
  for (int i = 0; i < n; ++i) {
    Site s{0, 0, 0, 0};
    for (int d = 0; d < dim; ++d) {
      int64_t cell;
      if (shape)
        cell = std::uniform_int_distribution<int>(0, (*shape)[d] - 1)(rng);
      else if (d == 3)
        cell = -std::uniform_int_distribution<int>(0, t_range - 1)(rng);
      else
        cell = std::uniform_int_distribution<int>(-extent, extent - 1)(rng);
      s[d] = cell * stride[d];
    }
    if (!seen.insert(s).second) continue;
    for (int d = 0; d < dim; ++d) out.push_back(static_cast<int32_t>(s[d]));
  }
  return out;
}

FeatureMatrix random_feats(int64_t n, int c, uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  FeatureMatrix f(n, c);
  for (int64_t i = 0; i < n; ++i)
    for (int j = 0; j < c; ++j) f(i, j) = nd(rng);
  return f;
}

ConvWeight random_weight(int volume, int ci, int co, uint32_t seed, bool bias = true) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  std::vector<float> w(static_cast<size_t>(volume) * ci * co), b;
  for (float& x : w) x = u(rng);
  if (bias) {
    b.resize(co);
    for (float& x : b) x = u(rng);
  }
  return ConvWeight(volume, ci, co, std::move(w), std::move(b));
}

ConvWeight ones_weight(int volume, int ci = 1, int co = 1) {
  return ConvWeight(volume, ci, co, std::vector<float>(static_cast<size_t>(volume) * ci * co, 1.0f));
}

void expect_close(const FeatureMatrix& got, const NaiveResult& ref, bool relu = false, const std::string& what = "") {
  ASSERT_EQ(static_cast<size_t>(got.size()), ref.value.size()) << what;
  const int64_t co = got.cols();
  int bad = 0;
  for (int64_t i = 0; i < got.rows(); ++i)
    for (int64_t c = 0; c < co; ++c) {
      double r = ref.value[i * co + c];
      if (relu) r = std::max(r, 0.0);
      const double tol = 3e-6 * ref.abs_sum[i * co + c] + 1e-5;
      if (std::abs(got(i, c) - r) > tol && bad++ < 5)
        ADD_FAILURE() << what << ": row " << i << " channel " << c << ": got " << got(i, c) << ", expected " << r;
    }
  EXPECT_EQ(bad, 0) << what;
}

bool bit_equal(const FeatureMatrix& a, const FeatureMatrix& b) {
  return a.rows() == b.rows() && a.cols() == b.cols() &&
         std::memcmp(a.data(), b.data(), sizeof(float) * static_cast<size_t>(a.size())) == 0;
}

std::vector<KernelIsa> available_isas() {
  std::vector<KernelIsa> isas{KernelIsa::kGeneric};
  if (static_cast<int>(best_kernel_isa()) >= 1) isas.push_back(KernelIsa::kAvx2);
  if (static_cast<int>(best_kernel_isa()) >= 2) isas.push_back(KernelIsa::kAvx512);
  return isas;
}

struct IsaGuard {
  ~IsaGuard() { reset_kernel_isa(); }
};

const std::vector<ConvAlgorithm> kAlgorithms{ConvAlgorithm::kTiles, ConvAlgorithm::kTilesEigen, ConvAlgorithm::kTapGemm};

/// Runs a map with every algorithm (and every ISA for kTiles) and compares with the reference.
void check_all_algorithms(const KernelMap& map, const FeatureMatrix& in, const ConvWeight& w, const NaiveResult& ref,
                          const std::string& what) {
  IsaGuard guard;
  for (ConvAlgorithm algo : kAlgorithms) {
    if (algo == ConvAlgorithm::kTiles && w.c_out % 8) continue;
    const std::vector<KernelIsa> isas = algo == ConvAlgorithm::kTiles ? available_isas() : std::vector<KernelIsa>{best_kernel_isa()};
    for (KernelIsa isa : isas) {
      set_kernel_isa(isa);
      const FeatureMatrix out = apply_kernel_map(map, in, w, Epilogue{}, nullptr, algo);
      expect_close(out, ref, false, what + " algo " + std::to_string(int(algo)) + " isa " + kernel_isa_name(isa));
    }
  }
}

// ---------------------------------------------------------------- packing and the hash
TEST(SparsePacking, RoundTripsAndRejectsTheLimits) {
  const int32_t a[4] = {kCoordLimit, -kCoordLimit, 0, -1};
  int32_t b[4];
  unpack(pack(a, 4), 4, b);
  EXPECT_EQ(std::vector<int32_t>(a, a + 4), std::vector<int32_t>(b, b + 4));
  EXPECT_NE(pack(a, 4), 0u);
  const int32_t over[3] = {0, kCoordLimit + 1, 0};
  const int32_t under[3] = {-kCoordLimit - 1, 0, 0};
  EXPECT_THROW(pack(over, 3), std::out_of_range);
  EXPECT_THROW(pack(under, 3), std::out_of_range);
  EXPECT_FALSE(packable(over, 3));
  EXPECT_TRUE(packable(a, 4));
}

TEST(SparsePacking, HashFindsEveryKeyAndNothingElse) {
  ThreadPool pool(2);
  const auto coords = random_sites(4, 20000, 30, {1, 1, 1, 1}, std::nullopt, 7);
  const int64_t n = coords.size() / 4;
  std::vector<uint64_t> keys(n);
  for (int64_t i = 0; i < n; ++i) keys[i] = pack(&coords[i * 4], 4);
  CoordHash h;
  h.build(keys.data(), n, &pool);
  EXPECT_LE(2 * h.size(), h.capacity());
  for (int64_t i = 0; i < n; ++i) ASSERT_EQ(h.find(keys[i]), i);
  const int32_t absent[4] = {1000, 1000, 1000, 0};
  EXPECT_EQ(h.find(pack(absent, 4)), -1);
  keys.push_back(keys[5]);
  EXPECT_THROW(h.build(keys.data(), n + 1, &pool), std::invalid_argument);
}

TEST(SparsePacking, ManagerRejectsBadSets) {
  CoordinateManager m;
  EXPECT_THROW(m.add(3, {0, 0, 0, 1, 0, 0, 0, 0, 0}, {1, 1, 1, 1}), std::invalid_argument);  // duplicate
  EXPECT_THROW(m.add(3, {1, 0, 0}, {2, 2, 2, 1}), std::invalid_argument);                     // not a multiple
  EXPECT_THROW(m.add(3, {4, 0, 0}, {1, 1, 1, 1}, Vec4i{4, 1, 1, 1}), std::invalid_argument);  // outside shape
  EXPECT_THROW(m.add(3, {kCoordLimit + 1, 0, 0}, {1, 1, 1, 1}), std::out_of_range);
  EXPECT_THROW(m.add(3, {0, 0}, {1, 1, 1, 1}), std::invalid_argument);  // not n × dim
  EXPECT_EQ(m.num_sets(), 0);
}

TEST(SparsePacking, QueriesPastTheLimitsAreAbsentNotUndefined) {
  // Sites at the edge of the packable range: their k3 neighbours beyond it are simply absent.
  CoordinateManager m;
  std::vector<int32_t> coords{kCoordLimit, 0, 0, 0, kCoordLimit - 1, 0, 0, 0, -kCoordLimit, kCoordLimit, 0, -3};
  const int id = m.add(4, coords, {1, 1, 1, 1});
  const Kernel k = Kernel::cube(4, 3);
  const KernelMap& map = m.submanifold_map(id, k);
  const ConvWeight w = random_weight(81, 2, 8, 3);
  const FeatureMatrix x = random_feats(3, 2, 4);
  const NaiveResult ref = naive_conv(coords, x, 4, naive_taps(4, k.size, k.pad), {1, 1, 1, 1}, coords, w, +1);
  check_all_algorithms(map, x, w, ref, "edge of the packable range");
  // a strided conv whose output site would leave the range is an error, not UB
  const int id2 = m.add(3, {-kCoordLimit, 0, 0}, {1, 1, 1, 1});
  EXPECT_THROW(m.strided_set(id2, Kernel::cube(3, 3), {2, 2, 2, 1}), std::out_of_range);
}

// ---------------------------------------------------------------- taps
TEST(SparseKernel, TapsRunXFastestAndCentreOddKernels) {
  const Kernel k = Kernel::cube(3, 3);
  EXPECT_EQ(k.volume(), 27);
  EXPECT_EQ(k.tap(0), (Vec4i{-1, -1, -1, 0}));
  EXPECT_EQ(k.tap(1), (Vec4i{0, -1, -1, 0}));
  EXPECT_EQ(k.tap(3), (Vec4i{-1, 0, -1, 0}));
  EXPECT_EQ(k.tap(9), (Vec4i{-1, -1, 0, 0}));
  EXPECT_EQ(k.tap(13), (Vec4i{0, 0, 0, 0}));
  EXPECT_TRUE(k.symmetric());
}

TEST(SparseKernel, EvenKernelsUseOffsetsZeroAndOneAndTimeIsSlowest) {
  const Kernel k = Kernel::make(4, {2, 2, 2, 1});
  ASSERT_EQ(k.volume(), 8);
  int i = 0;
  for (int z = 0; z < 2; ++z)
    for (int y = 0; y < 2; ++y)
      for (int x = 0; x < 2; ++x) EXPECT_EQ(k.tap(i++), (Vec4i{x, y, z, 0}));
  EXPECT_FALSE(k.symmetric());
  const Kernel k4 = Kernel::cube(4, 3);
  EXPECT_EQ(k4.volume(), 81);
  EXPECT_EQ(k4.tap(27), (Vec4i{-1, -1, -1, 0}));
  EXPECT_EQ(k4.tap(40), (Vec4i{0, 0, 0, 0}));
  const Kernel kz = Kernel::make(3, {1, 1, 3}, {0, 0, 0});
  EXPECT_EQ(kz.tap(0), (Vec4i{0, 0, 0, 0}));
  EXPECT_EQ(kz.tap(2), (Vec4i{0, 0, 2, 0}));
  // every kernel's taps agree with the independent enumeration
  for (const Kernel& kk : {k, k4, kz, Kernel::make(4, {5, 5, 5, 1})}) {
    const auto taps = naive_taps(kk.dim, kk.size, kk.pad);
    ASSERT_EQ(static_cast<int>(taps.size()), kk.volume());
    for (int t = 0; t < kk.volume(); ++t)
      for (int d = 0; d < kk.dim; ++d) EXPECT_EQ(kk.tap(t)[d], taps[t][d]);
  }
}

// ---------------------------------------------------------------- hand cases (test_sparse.py)
TEST(SparseHand, K2Stride2SitesAreFloorOfInputSites) {
  CoordinateManager m;
  // test_k2_stride2_sites_are_floor_of_input_sites without the second batch
  std::vector<int32_t> coords{0, 0, 0, 0, 1, 1, 0, 0, -1, 0, 0, -3, 3, 2, 5, -3};
  FeatureMatrix f(4, 1);
  f << 1, 2, 3, 4;
  const SparseTensor x = SparseTensor::from_coords(m, 4, coords, f, {1, 1, 1, 1});
  const SparseTensor y = strided_conv(x, Kernel::make(4, {2, 2, 2, 1}), {2, 2, 2, 1}, ones_weight(8));
  EXPECT_EQ(y.stride(), (Vec4i{2, 2, 2, 1}));
  EXPECT_EQ(y.cset().coords, (std::vector<int32_t>{0, 0, 0, 0, -2, 0, 0, -3, 2, 2, 4, -3}));
  ASSERT_EQ(y.size(), 3);
  EXPECT_EQ(y.feats(0, 0), 1 + 2);
  EXPECT_EQ(y.feats(1, 0), 3);
  EXPECT_EQ(y.feats(2, 0), 4);
}

TEST(SparseHand, K3Stride2Pad1SitesFollowTheSpconvRule) {
  CoordinateManager m;
  FeatureMatrix f(2, 1);
  f << 1, 2;
  const SparseTensor x = SparseTensor::from_coords(m, 3, {1, 0, 0, 4, 0, 0}, f, {1, 1, 1, 1}, Vec4i{5, 1, 1, 1});
  const SparseTensor y = strided_conv(x, Kernel::make(3, {3, 1, 1}), {2, 1, 1, 1}, ones_weight(3));
  EXPECT_EQ(y.cset().coords, (std::vector<int32_t>{2, 0, 0, 0, 0, 0, 4, 0, 0}));
  ASSERT_TRUE(y.cset().shape.has_value());
  EXPECT_EQ((*y.cset().shape)[0], 3);
  EXPECT_EQ((*y.cset().shape)[1], 1);
  EXPECT_EQ(y.feats(0, 0), 1.0f);
  EXPECT_EQ(y.feats(1, 0), 1.0f);
  EXPECT_EQ(y.feats(2, 0), 2.0f);
}

TEST(SparseHand, BoundedGridDropsSitesPastTheEdge) {
  CoordinateManager m;
  FeatureMatrix f(1, 1);
  f << 1;
  const SparseTensor x = SparseTensor::from_coords(m, 3, {3, 0, 0}, f, {1, 1, 1, 1}, Vec4i{4, 1, 1, 1});
  const SparseTensor y = strided_conv(x, Kernel::make(3, {3, 1, 1}), {2, 1, 1, 1}, ones_weight(3));
  EXPECT_EQ((*y.cset().shape)[0], 2);
  EXPECT_EQ(y.cset().coords, (std::vector<int32_t>{2, 0, 0}));
}

TEST(SparseHand, Pad0OddKernelOnZLikeConvOut) {
  CoordinateManager m;
  FeatureMatrix f(3, 1);
  f << 1, 2, 3;
  const SparseTensor x = SparseTensor::from_coords(m, 3, {0, 0, 0, 0, 0, 2, 0, 0, 4}, f, {1, 1, 1, 1}, Vec4i{1, 1, 5, 1});
  const SparseTensor y = strided_conv(x, Kernel::make(3, {1, 1, 3}, {0, 0, 0}), {1, 1, 2, 1}, ones_weight(3));
  EXPECT_EQ(y.cset().coords, (std::vector<int32_t>{0, 0, 0, 0, 0, 2}));
  EXPECT_EQ((*y.cset().shape)[2], 2);
  EXPECT_EQ(y.feats(0, 0), 1 + 2);
  EXPECT_EQ(y.feats(1, 0), 2 + 3);
}

TEST(SparseHand, SubmanifoldKeepsSitesAndUsesDilationOfTheStride) {
  CoordinateManager m;
  FeatureMatrix f(4, 1);
  f << 1, 2, 3, 4;
  const SparseTensor x = SparseTensor::from_coords(m, 3, {0, 0, 0, 2, 0, 0, 4, 0, 0, 1, 0, 0}, f, {1, 1, 1, 1});
  const SparseTensor y = subm_conv(x, Kernel::cube(3, 3), ones_weight(27));
  EXPECT_EQ(y.set_id, x.set_id);
  EXPECT_EQ(std::vector<float>(y.feats.data(), y.feats.data() + 4), (std::vector<float>{1 + 4, 2 + 4, 3, 4 + 1 + 2}));
  FeatureMatrix f2(3, 1);
  f2 << 1, 2, 3;
  const SparseTensor x2 = SparseTensor::from_coords(m, 3, {0, 0, 0, 2, 0, 0, 4, 0, 0}, f2, {2, 2, 2, 1});
  const SparseTensor y2 = subm_conv(x2, Kernel::cube(3, 3), ones_weight(27));
  EXPECT_EQ(std::vector<float>(y2.feats.data(), y2.feats.data() + 3), (std::vector<float>{1 + 2, 1 + 2 + 3, 2 + 3}));
}

TEST(SparseHand, TransposedConvWritesOnlyOntoExistingFineSites) {
  CoordinateManager m;
  FeatureMatrix f(3, 1);
  f << 1, 2, 3;
  const SparseTensor fine = SparseTensor::from_coords(m, 3, {0, 0, 0, 1, 0, 0, 3, 0, 0}, f, {1, 1, 1, 1});
  const Kernel k = Kernel::make(3, {2, 1, 1});
  const SparseTensor coarse = strided_conv(fine, k, {2, 1, 1, 1}, ones_weight(2));
  EXPECT_EQ(coarse.cset().coords, (std::vector<int32_t>{0, 0, 0, 2, 0, 0}));
  FeatureMatrix c(2, 1);
  c << 1, 2;
  const SparseTensor y = transposed_conv(coarse.replace(c), fine.set_id, k, ConvWeight(2, 1, 1, {10.0f, 100.0f}));
  EXPECT_EQ(y.set_id, fine.set_id);
  EXPECT_EQ(std::vector<float>(y.feats.data(), y.feats.data() + 3), (std::vector<float>{10, 100, 200}));
}

// ---------------------------------------------------------------- random cases vs the naive loops
struct SubmCase {
  int dim;
  Vec4i size;
  Vec4i stride;
  bool bounded;
  int ci, co;
};

TEST(SparseRandom, SubmanifoldMatchesNaiveLoop) {
  const std::vector<SubmCase> cases{
      {4, {5, 5, 5, 1}, {1, 1, 1, 1}, false, 1, 8},  {4, {3, 3, 3, 3}, {1, 1, 1, 1}, false, 8, 8},
      {4, {3, 3, 3, 3}, {2, 2, 2, 1}, false, 8, 16}, {4, {3, 3, 3, 3}, {4, 4, 4, 1}, false, 16, 32},
      {4, {3, 3, 3, 3}, {8, 8, 8, 1}, false, 32, 24}, {3, {3, 3, 3, 1}, {1, 1, 1, 1}, true, 7, 16},
      {3, {3, 3, 3, 1}, {2, 2, 2, 1}, true, 16, 64}, {3, {3, 3, 3, 1}, {4, 4, 4, 1}, true, 19, 40},
      {3, {3, 3, 3, 1}, {8, 8, 8, 1}, true, 35, 3},
  };
  uint32_t seed = 100;
  for (const SubmCase& c : cases) {
    CoordinateManager m;
    const std::optional<Vec4i> shape = c.bounded ? std::optional<Vec4i>(Vec4i{14, 12, 10, 1}) : std::nullopt;
    const auto coords = random_sites(c.dim, 700, 6, c.stride, shape, ++seed);
    const Kernel k = Kernel::make(c.dim, c.size);
    const int id = m.add(c.dim, coords, c.stride, shape);
    const FeatureMatrix x = random_feats(coords.size() / c.dim, c.ci, ++seed);
    const ConvWeight w = random_weight(k.volume(), c.ci, c.co, ++seed);
    const KernelMap& map = m.submanifold_map(id, k);
    const NaiveResult ref = naive_conv(coords, x, c.dim, naive_taps(c.dim, k.size, k.pad), c.stride, coords, w, +1);
    const std::string what = "subm dim " + std::to_string(c.dim) + " K " + std::to_string(k.volume()) + " stride " +
                             std::to_string(c.stride[0]) + " " + std::to_string(c.ci) + "->" + std::to_string(c.co);
    check_all_algorithms(map, x, w, ref, what);
    // every build method gives the same map (merge / hash, with or without the symmetry)
    for (auto method : {MapBuildOptions::Method::kMerge, MapBuildOptions::Method::kHash})
      for (bool sym : {true, false}) {
        CoordinateManager m2;
        MapBuildOptions o;
        o.method = method;
        o.use_symmetry = sym;
        o.prefetch = sym;
        o.chunk_rows = 100;
        m2.set_options(o);
        const int id2 = m2.add(c.dim, coords, c.stride, shape);
        const KernelMap& map2 = m2.submanifold_map(id2, k);
        ASSERT_EQ(map.tap_begin, map2.tap_begin) << what;
        ASSERT_EQ(map.pairs.size(), map2.pairs.size());
        EXPECT_EQ(0, std::memcmp(map.pairs.data(), map2.pairs.data(), map.pairs.size() * sizeof(KernelPair))) << what;
        EXPECT_EQ(map.tile_begin, map2.tile_begin) << what;
      }
  }
}

struct StridedCase {
  int dim;
  Vec4i size, pad, factor, stride;
  std::optional<Vec4i> shape;
  int ci, co;
};

TEST(SparseRandom, StridedAndTransposedMatchNaiveLoop) {
  const std::vector<StridedCase> cases{
      // MotionNet: k(2,2,2,1) s(2,2,2,1) from strides 1, 2, 4
      {4, {2, 2, 2, 1}, {0, 0, 0, 0}, {2, 2, 2, 1}, {1, 1, 1, 1}, std::nullopt, 8, 8},
      {4, {2, 2, 2, 1}, {0, 0, 0, 0}, {2, 2, 2, 1}, {2, 2, 2, 1}, std::nullopt, 8, 16},
      {4, {2, 2, 2, 1}, {0, 0, 0, 0}, {2, 2, 2, 1}, {4, 4, 4, 1}, std::nullopt, 16, 32},
      // detector: k3 s2 p1 bounded, odd and even grid sizes (the even one drops the last cell)
      {3, {3, 3, 3, 1}, {1, 1, 1, 0}, {2, 2, 2, 1}, {1, 1, 1, 1}, Vec4i{13, 11, 9, 1}, 7, 16},
      {3, {3, 3, 3, 1}, {1, 1, 1, 0}, {2, 2, 2, 1}, {2, 2, 2, 1}, Vec4i{12, 10, 8, 1}, 16, 32},
      {3, {3, 3, 3, 1}, {1, 1, 1, 0}, {2, 2, 2, 1}, {4, 4, 4, 1}, Vec4i{6, 6, 4, 1}, 32, 64},
      // conv_out: k(1,1,3) s(1,1,2) pad 0 bounded at stride 8
      {3, {1, 1, 3, 1}, {0, 0, 0, 0}, {1, 1, 2, 1}, {8, 8, 8, 1}, Vec4i{9, 7, 6, 1}, 128, 128},
      {3, {1, 1, 3, 1}, {0, 0, 0, 0}, {1, 1, 2, 1}, {8, 8, 8, 1}, Vec4i{9, 7, 5, 1}, 16, 5},
  };
  uint32_t seed = 500;
  for (const StridedCase& c : cases) {
    CoordinateManager m;
    const auto coords = random_sites(c.dim, 500, 5, c.stride, c.shape, ++seed);
    const Kernel k = Kernel::make(c.dim, c.size, c.pad);
    const int64_t n = coords.size() / c.dim;
    const SparseTensor x = SparseTensor::from_coords(m, c.dim, coords, random_feats(n, c.ci, ++seed), c.stride, c.shape);
    const ConvWeight w = random_weight(k.volume(), c.ci, c.co, ++seed);
    const std::string what = "strided dim " + std::to_string(c.dim) + " K " + std::to_string(k.volume()) +
                             " stride " + std::to_string(c.stride[0]) + " " + std::to_string(c.ci) + "->" +
                             std::to_string(c.co);
    const SparseTensor y = strided_conv(x, k, c.factor, w);
    // the sites, in order
    Vec4i out_stride{1, 1, 1, 1};
    std::optional<Vec4i> out_shape;
    for (int d = 0; d < c.dim; ++d) out_stride[d] = c.stride[d] * c.factor[d];
    if (c.shape) {
      Vec4i sh{1, 1, 1, 1};
      for (int d = 0; d < c.dim; ++d)
        sh[d] = static_cast<int32_t>(std::floor(double((*c.shape)[d] + 2 * c.pad[d] - c.size[d]) / c.factor[d])) + 1;
      out_shape = sh;
      EXPECT_EQ(*y.cset().shape, sh) << what;
    }
    const auto taps = naive_taps(c.dim, k.size, k.pad);
    const auto sites = naive_strided_sites(coords, c.dim, c.stride, taps, out_stride, out_shape);
    ASSERT_EQ(y.cset().coords, sites) << what;
    EXPECT_EQ(y.stride(), out_stride);
    const NaiveResult ref = naive_conv(coords, x.feats, c.dim, taps, c.stride, sites, w, +1);
    expect_close(y.feats, ref, false, what);
    check_all_algorithms(m.kernel_map(x.set_id, y.set_id, k, c.stride), x.feats, w, ref, what);
    // the same map built by merging and by hash queries (not through the site generation)
    for (auto method : {MapBuildOptions::Method::kMerge, MapBuildOptions::Method::kHash}) {
      CoordinateManager m2;
      MapBuildOptions o;
      o.method = method;
      m2.set_options(o);
      const int in2 = m2.add(c.dim, coords, c.stride, c.shape);
      const int out2 = m2.add(c.dim, sites, out_stride, out_shape);
      const KernelMap& q = m2.kernel_map(in2, out2, k, c.stride);
      const KernelMap& s = m.kernel_map(x.set_id, y.set_id, k, c.stride);
      EXPECT_EQ(q.tap_begin, s.tap_begin) << what;
      EXPECT_EQ(0, std::memcmp(q.pairs.data(), s.pairs.data(), q.pairs.size() * sizeof(KernelPair))) << what;
      EXPECT_EQ(q.tile_begin, s.tile_begin) << what;
    }

    // transposed back onto the input sites
    const ConvWeight wt = random_weight(k.volume(), c.co, c.ci, ++seed);
    const SparseTensor yc = y.replace(random_feats(y.size(), c.co, ++seed));
    const SparseTensor z = transposed_conv(yc, x.set_id, k, wt, Epilogue{true, nullptr});
    EXPECT_EQ(z.set_id, x.set_id);
    const NaiveResult ref_t = naive_conv(sites, yc.feats, c.dim, taps, c.stride, coords, wt, -1);
    expect_close(z.feats, ref_t, true, "transposed " + what);
    check_all_algorithms(m.transposed_map(y.set_id, x.set_id, k), yc.feats, wt, ref_t, "transposed " + what);
  }
}

TEST(SparseRandom, LinearMatchesNaiveAndFusesResidualAndRelu) {
  CoordinateManager m;
  const auto coords = random_sites(4, 1000, 8, {1, 1, 1, 1}, std::nullopt, 9);
  const int64_t n = coords.size() / 4;
  for (const auto& [ci, co] : std::vector<std::pair<int, int>>{{8, 3}, {8, 16}, {48, 32}, {7, 24}}) {
    const SparseTensor x = SparseTensor::from_coords(m, 4, coords, random_feats(n, ci, ci), {1, 1, 1, 1});
    const ConvWeight w = random_weight(1, ci, co, co);
    const FeatureMatrix res = random_feats(n, co, 77);
    const SparseTensor y = linear(x, w, Epilogue{true, &res});
    NaiveResult ref = naive_conv(coords, x.feats, 4, {Site{0, 0, 0, 0}}, {1, 1, 1, 1}, coords, w, +1);
    for (size_t i = 0; i < ref.value.size(); ++i) ref.value[i] += res.data()[i];
    expect_close(y.feats, ref, true, "linear " + std::to_string(ci) + "->" + std::to_string(co));
  }
}

TEST(SparseRandom, ResidualAfterReluIsTheUrBlockSum) {
  // fusion: y = relu(subm(X)) + R
  CoordinateManager m;
  const auto coords = random_sites(3, 600, 6, {2, 2, 2, 1}, std::nullopt, 71);
  const int64_t n = coords.size() / 3;
  const SparseTensor x = SparseTensor::from_coords(m, 3, coords, random_feats(n, 12, 72), {2, 2, 2, 1});
  const Kernel k = Kernel::cube(3, 3);
  for (int co : {8, 5}) {  // tiles and the Eigen path
    const ConvWeight w = random_weight(27, 12, co, 73);
    const FeatureMatrix r = random_feats(n, co, 74);
    Epilogue e{true, &r};
    e.residual_after_relu = true;
    const SparseTensor y = subm_conv(x, k, w, e);
    NaiveResult ref = naive_conv(coords, x.feats, 3, naive_taps(3, k.size, k.pad), {2, 2, 2, 1}, coords, w, +1);
    for (size_t i = 0; i < ref.value.size(); ++i) {
      ref.value[i] = std::max(ref.value[i], 0.0) + r.data()[i];
      ref.abs_sum[i] += std::abs(r.data()[i]);
    }
    expect_close(y.feats, ref, false, "relu(conv) + residual, c_out " + std::to_string(co));
    const SparseTensor z = linear(x, random_weight(1, 12, co, 75), e);
    EXPECT_EQ(z.size(), n);
  }
}

TEST(SparseRandom, BasicBlockIsReluOfConv2PlusShortcut) {
  ThreadPool pool(2);
  CoordinateManager m(&pool);
  const auto coords = random_sites(4, 900, 5, {2, 2, 2, 1}, std::nullopt, 21);
  const int64_t n = coords.size() / 4;
  const Kernel k = Kernel::cube(4, 3);
  const SparseTensor x = SparseTensor::from_coords(m, 4, coords, random_feats(n, 8, 1), {2, 2, 2, 1});
  const ConvWeight c1 = random_weight(81, 8, 16, 2), c2 = random_weight(81, 16, 16, 3), sc = random_weight(1, 8, 16, 4);
  const SparseTensor y = basic_block(x, k, c1, c2, &sc);
  EXPECT_EQ(m.num_maps(), 1u);  // both convs share one map
  // reference: the same three steps with the naive loop (on the float intermediate)
  const auto taps = naive_taps(4, k.size, k.pad);
  const FeatureMatrix h = subm_conv(x, k, c1, Epilogue{true, nullptr}).feats;
  const NaiveResult h_ref = naive_conv(coords, x.feats, 4, taps, {2, 2, 2, 1}, coords, c1, +1);
  expect_close(h, h_ref, true, "block conv1");
  NaiveResult ref = naive_conv(coords, h, 4, taps, {2, 2, 2, 1}, coords, c2, +1);
  const NaiveResult s_ref = naive_conv(coords, x.feats, 4, {Site{0, 0, 0, 0}}, {1, 1, 1, 1}, coords, sc, +1);
  for (size_t i = 0; i < ref.value.size(); ++i) {
    ref.value[i] += s_ref.value[i];
    ref.abs_sum[i] += s_ref.abs_sum[i];
  }
  expect_close(y.feats, ref, true, "basic block");
  // identity shortcut
  const ConvWeight c3 = random_weight(81, 8, 8, 5), c4 = random_weight(81, 8, 8, 6);
  const SparseTensor y2 = basic_block(x, k, c3, c4);
  const FeatureMatrix h2 = subm_conv(x, k, c3, Epilogue{true, nullptr}).feats;
  NaiveResult ref2 = naive_conv(coords, h2, 4, taps, {2, 2, 2, 1}, coords, c4, +1);
  for (int64_t i = 0; i < n * 8; ++i) ref2.value[i] += x.feats.data()[i];
  expect_close(y2.feats, ref2, true, "basic block, identity shortcut");
}

// ---------------------------------------------------------------- determinism, caching, edge cases
TEST(SparseDeterminism, BitIdenticalForAnyThreadCount) {
  const auto coords = random_sites(4, 6000, 10, {1, 1, 1, 1}, std::nullopt, 31);
  const int64_t n = coords.size() / 4;
  const FeatureMatrix x = random_feats(n, 16, 32);
  const ConvWeight w = random_weight(81, 16, 16, 33), w5 = random_weight(81, 16, 5, 34);
  const ConvWeight wd = random_weight(8, 16, 32, 35);
  const Kernel k3 = Kernel::cube(4, 3), k2 = Kernel::make(4, {2, 2, 2, 1});
  std::vector<FeatureMatrix> results;
  std::vector<std::vector<int32_t>> coarse_sites;
  std::vector<std::vector<KernelPair>> maps;
  for (int threads : {1, 2, 3}) {
    ThreadPool pool(threads);
    CoordinateManager m(&pool);
    const SparseTensor t = SparseTensor::from_coords(m, 4, coords, x, {1, 1, 1, 1});
    const KernelMap& map = m.submanifold_map(t.set_id, k3);
    maps.push_back(map.pairs);
    for (ConvAlgorithm algo : kAlgorithms) {
      results.push_back(apply_kernel_map(map, x, w, Epilogue{true, nullptr}, &pool, algo));
      results.push_back(apply_kernel_map(map, x, w5, Epilogue{}, &pool,
                                         algo == ConvAlgorithm::kTiles ? ConvAlgorithm::kTilesEigen : algo));
    }
    const SparseTensor d = strided_conv(t, k2, {2, 2, 2, 1}, wd);
    coarse_sites.push_back(d.cset().coords);
    results.push_back(d.feats);
    results.push_back(transposed_conv(d, t.set_id, k2, random_weight(8, 32, 8, 36)).feats);
  }
  const size_t per = results.size() / 3;
  for (size_t run = 1; run < 3; ++run) {
    EXPECT_EQ(maps[run].size(), maps[0].size());
    EXPECT_EQ(0, std::memcmp(maps[run].data(), maps[0].data(), maps[0].size() * sizeof(KernelPair)));
    EXPECT_EQ(coarse_sites[run], coarse_sites[0]);
    for (size_t i = 0; i < per; ++i) EXPECT_TRUE(bit_equal(results[run * per + i], results[i])) << "result " << i;
  }
}

TEST(SparseDeterminism, BitIdenticalForAnyTileSizeAndFmaIsa) {
  // each output element sees the same operations whatever the tiling and register blocking;
  // AVX2 and AVX-512 both use one FMA chain (the generic path uses mul + add and may differ)
  IsaGuard guard;
  const auto coords = random_sites(4, 4000, 9, {1, 1, 1, 1}, std::nullopt, 61);
  const int64_t n = coords.size() / 4;
  const FeatureMatrix x = random_feats(n, 16, 62);
  const ConvWeight w32 = random_weight(81, 16, 32, 63), w8 = random_weight(81, 16, 8, 64);
  std::vector<KernelIsa> fma;
  for (KernelIsa isa : available_isas())
    if (isa != KernelIsa::kGeneric) fma.push_back(isa);
  if (fma.empty()) fma.push_back(KernelIsa::kGeneric);
  FeatureMatrix ref32, ref8;
  for (int tile : {16, 256, 2048})
    for (KernelIsa isa : fma) {
      CoordinateManager m;
      MapBuildOptions o;
      o.tile_rows = tile;
      m.set_options(o);
      const int id = m.add(4, coords, {1, 1, 1, 1});
      const KernelMap& map = m.submanifold_map(id, Kernel::cube(4, 3));
      set_kernel_isa(isa);
      const FeatureMatrix y32 = apply_kernel_map(map, x, w32), y8 = apply_kernel_map(map, x, w8);
      if (ref32.size() == 0) {
        ref32 = y32;
        ref8 = y8;
      }
      EXPECT_TRUE(bit_equal(y32, ref32)) << "tile " << tile << " isa " << kernel_isa_name(isa);
      EXPECT_TRUE(bit_equal(y8, ref8)) << "tile " << tile << " isa " << kernel_isa_name(isa);
    }
}

TEST(SparseDeterminism, FmaTilesAreTheScalarFmaChainForEveryColumnBlock) {
  // The register blocking (rows × column vectors, chosen from c_out) changes nothing of an output
  // element's arithmetic: taps in order, within a tap the input channels in order, one FMA each,
  // then the bias. So every FMA ISA equals this scalar std::fma chain bit for bit, for widths that
  // take each column block (1, 2, 3, 4 vectors) and several blocks a row.
  IsaGuard guard;
  const auto coords = random_sites(3, 3000, 14, {1, 1, 1, 1}, std::nullopt, 71);
  const int64_t n = coords.size() / 3;
  const int ci = 13;
  const FeatureMatrix x = random_feats(n, ci, 72);
  CoordinateManager m;
  const int id = m.add(3, coords, {1, 1, 1, 1});
  const KernelMap& map = m.submanifold_map(id, Kernel::cube(3, 3));
  bool tested = false;
  for (KernelIsa isa : available_isas()) {
    if (isa == KernelIsa::kGeneric) continue;  // mul + add, not one FMA
    set_kernel_isa(isa);
    for (int co : {8, 16, 24, 32, 48, 64, 96, 128}) {
      const ConvWeight w = random_weight(map.volume, ci, co, 73 + co);
      std::vector<float> acc(static_cast<size_t>(map.n_out * co), 0.0f);
      for (int k = 0; k < map.volume; ++k)
        for (int64_t h = 0; h < map.tap_pairs(k); ++h) {
          const KernelPair pr = map.tap(k)[h];
          const float* in = x.data() + static_cast<int64_t>((*map.in_order)[pr.in]) * ci;
          float* a = acc.data() + static_cast<int64_t>(pr.out) * co;
          for (int c = 0; c < co; ++c)
            for (int j = 0; j < ci; ++j)
              a[c] = std::fma(in[j], w.weight[(static_cast<int64_t>(k) * ci + j) * co + c], a[c]);
        }
      FeatureMatrix ref(map.n_out, co);
      for (int64_t p = 0; p < map.n_out; ++p)
        for (int c = 0; c < co; ++c)
          ref.data()[static_cast<int64_t>((*map.out_order)[p]) * co + c] = acc[p * co + c] + w.bias[c];
      EXPECT_TRUE(bit_equal(apply_kernel_map(map, x, w), ref)) << "c_out " << co << " isa " << kernel_isa_name(isa);
      tested = true;
    }
  }
  if (!tested) GTEST_SKIP() << "no FMA kernel ISA on this CPU";
}

TEST(SparseCache, KernelMapsAreCachedPerSetAndKernel) {
  CoordinateManager m;
  const auto coords = random_sites(4, 300, 3, {1, 1, 1, 1}, std::nullopt, 41);
  const SparseTensor x = SparseTensor::from_coords(m, 4, coords, random_feats(coords.size() / 4, 1, 1), {1, 1, 1, 1});
  const Kernel k3 = Kernel::cube(4, 3), k2 = Kernel::make(4, {2, 2, 2, 1});
  subm_conv(x, k3, ones_weight(81));
  subm_conv(x, k3, ones_weight(81));
  EXPECT_EQ(m.num_maps(), 1u);
  const SparseTensor a = strided_conv(x, k2, {2, 2, 2, 1}, ones_weight(8));
  const SparseTensor b = strided_conv(x, k2, {2, 2, 2, 1}, ones_weight(8));
  EXPECT_EQ(a.set_id, b.set_id);
  EXPECT_EQ(m.num_maps(), 2u);
  transposed_conv(a, x.set_id, k2, ones_weight(8));
  transposed_conv(a, x.set_id, k2, ones_weight(8));
  EXPECT_EQ(m.num_maps(), 3u);
  m.clear();
  EXPECT_EQ(m.num_maps(), 0u);
  EXPECT_EQ(m.num_sets(), 0);
}

TEST(SparseEdge, EmptyAndSingleSite) {
  ThreadPool pool(2);
  for (int n : {0, 1}) {
    CoordinateManager m(&pool);
    std::vector<int32_t> coords;
    if (n) coords = {3, -2, 5, -1};
    const SparseTensor x = SparseTensor::from_coords(m, 4, coords, random_feats(n, 8, 1), {1, 1, 1, 1});
    const ConvWeight w = random_weight(81, 8, 8, 2);
    const SparseTensor y = subm_conv(x, Kernel::cube(4, 3), w, Epilogue{true, nullptr});
    ASSERT_EQ(y.size(), n);
    if (n) {
      // only the centre tap: relu(x · W[40] + b)
      for (int c = 0; c < 8; ++c) {
        double v = w.bias[c];
        for (int i = 0; i < 8; ++i) v += double(x.feats(0, i)) * w.weight[(40 * 8 + i) * 8 + c];
        EXPECT_NEAR(y.feats(0, c), std::max(v, 0.0), 1e-5);
      }
    }
    const SparseTensor d = strided_conv(x, Kernel::make(4, {2, 2, 2, 1}), {2, 2, 2, 1}, random_weight(8, 8, 16, 3));
    EXPECT_EQ(d.size(), n);
    if (n) {
      EXPECT_EQ(d.cset().coords, (std::vector<int32_t>{2, -2, 4, -1}));
    }
    const SparseTensor u = transposed_conv(d, x.set_id, Kernel::make(4, {2, 2, 2, 1}), random_weight(8, 16, 8, 4));
    EXPECT_EQ(u.size(), n);
    EXPECT_EQ(linear(x, random_weight(1, 8, 3, 5)).size(), n);
    EXPECT_EQ(concat({&x, &y}).channels(), 16);
  }
}

TEST(SparseEdge, RejectsMismatchedShapes) {
  CoordinateManager m;
  const auto coords = random_sites(3, 50, 4, {1, 1, 1, 1}, std::nullopt, 51);
  const SparseTensor x = SparseTensor::from_coords(m, 3, coords, random_feats(coords.size() / 3, 4, 1), {1, 1, 1, 1});
  EXPECT_THROW(subm_conv(x, Kernel::cube(3, 3), random_weight(27, 5, 8, 1)), std::invalid_argument);
  EXPECT_THROW(subm_conv(x, Kernel::cube(3, 3), random_weight(8, 4, 8, 1)), std::invalid_argument);
  EXPECT_THROW(ConvWeight(27, 4, 8, std::vector<float>(10)), std::invalid_argument);
  const FeatureMatrix bad(3, 8);
  EXPECT_THROW(subm_conv(x, Kernel::cube(3, 3), random_weight(27, 4, 8, 1), Epilogue{false, &bad}), std::invalid_argument);
  CoordinateManager other;
  const SparseTensor z = SparseTensor::from_coords(other, 3, coords, random_feats(coords.size() / 3, 4, 1), {1, 1, 1, 1});
  EXPECT_THROW(concat({&x, &z}), std::invalid_argument);
}

TEST(SparseWeights, FoldBatchNorm) {
  ConvWeight w(2, 1, 2, {1.0f, 2.0f, 3.0f, 4.0f});
  w.fold_batch_norm({2.0f, 1.0f}, {0.5f, -1.0f}, {1.0f, 0.0f}, {3.0f, 0.0f}, 1.0f);
  // scale = γ / √(σ² + ε) = {1, 1}
  EXPECT_FLOAT_EQ(w.weight[0], 1.0f);
  EXPECT_FLOAT_EQ(w.weight[1], 2.0f);
  EXPECT_FLOAT_EQ(w.bias[0], -1.0f + 0.5f);
  EXPECT_FLOAT_EQ(w.bias[1], -1.0f);
}

// ---------------------------------------------------------------- points <-> voxels
TEST(SparseVoxels, VoxelizeOrdersSitesByFirstAppearance) {
  const std::vector<int32_t> pts{5, 0, 0, 1, 0, 0, 5, 0, 0, 2, 0, 0, 1, 0, 0};
  const Voxelization v = voxelize(pts, 3);
  EXPECT_EQ(v.sites, (std::vector<int32_t>{5, 0, 0, 1, 0, 0, 2, 0, 0}));
  EXPECT_EQ(v.point_to_site, (std::vector<int32_t>{0, 1, 0, 2, 1}));
  EXPECT_EQ(voxelize(std::vector<int32_t>{}, 4).num_sites(), 0);
  EXPECT_THROW(voxelize(std::vector<int32_t>{0, 0, 40000}, 3), std::out_of_range);
  // many points: against a std::map
  std::mt19937 rng(3);
  std::vector<int32_t> many;
  for (int i = 0; i < 30000; ++i)
    for (int d = 0; d < 4; ++d) many.push_back(std::uniform_int_distribution<int>(-20, 20)(rng));
  const Voxelization vm = voxelize(many, 4);
  std::map<Site, int32_t> first;
  std::vector<int32_t> sites;
  for (size_t p = 0; p < many.size() / 4; ++p) {
    const Site s = site_of(many, 4, p);
    auto [it, fresh] = first.emplace(s, static_cast<int32_t>(first.size()));
    if (fresh) sites.insert(sites.end(), &many[p * 4], &many[p * 4] + 4);
    ASSERT_EQ(vm.point_to_site[p], it->second);
  }
  EXPECT_EQ(vm.sites, sites);
}

TEST(SparseVoxels, MeanOfFirstPointsCapsEachVoxel) {
  FeatureMatrix f(8, 1);
  f << 1, 2, 7, 3, 4, 5, 100, 100;
  const FeatureMatrix mean = mean_of_first(f, {0, 0, 1, 0, 0, 0, 0, 0}, 2, 5);
  EXPECT_EQ(mean(0, 0), 3.0f);
  EXPECT_EQ(mean(1, 0), 7.0f);
  // negative sites are skipped, sites without points are 0
  const FeatureMatrix m2 = mean_of_first(f, {-1, 0, 2, 0, -1, -1, -1, -1}, 3, 5);
  EXPECT_EQ(m2(0, 0), 2.5f);
  EXPECT_EQ(m2(1, 0), 0.0f);
  EXPECT_EQ(m2(2, 0), 7.0f);
}


// ---------------------------------------------------------------- time slices (exact pruning)
namespace slices {

std::vector<int32_t> rows_of_slice(const CoordinateSet& s, int32_t t_min) {
  std::vector<int32_t> rows;
  for (int64_t r = 0; r < s.size(); ++r)
    if (s.site(r)[3] >= t_min) rows.push_back(static_cast<int32_t>(r));
  return rows;
}

FeatureMatrix rows(const FeatureMatrix& f, const std::vector<int32_t>& r) {
  FeatureMatrix out(static_cast<int64_t>(r.size()), f.cols());
  for (size_t i = 0; i < r.size(); ++i) out.row(static_cast<int64_t>(i)) = f.row(r[i]);
  return out;
}

}  // namespace slices

TEST(SparseSlice, SlicesAreCanonicalAndKeepTheRowOrder) {
  CoordinateManager m;
  const auto coords = random_sites(4, 3000, 12, {1, 1, 1, 1}, std::nullopt, 41, 6);
  const int root = m.add(4, coords, {1, 1, 1, 1});
  EXPECT_EQ(m.time_slice(root, std::nullopt), root);
  EXPECT_EQ(m.time_slice(root, -5), root);  // keeps every site (t in -5..0)
  const int s2 = m.time_slice(root, -2), s1 = m.time_slice(root, -1);
  EXPECT_NE(s2, root);
  EXPECT_EQ(m.time_slice(s2, -1), s1);  // a slice of a slice is the root's slice
  EXPECT_EQ(m.time_slice(s1, -2), s1);  // asking for more than a slice holds keeps it
  EXPECT_EQ(m.time_slice(root, -2), s2);
  const std::vector<int32_t> want = slices::rows_of_slice(m.set(root), -2);
  EXPECT_EQ(m.rows_within(s2, root), want);
  ASSERT_EQ(m.set(s2).size(), static_cast<int64_t>(want.size()));
  for (size_t i = 0; i < want.size(); ++i)
    EXPECT_EQ(0, std::memcmp(m.set(s2).site(static_cast<int64_t>(i)), m.set(root).site(want[i]), 4 * sizeof(int32_t)));
  // positions: the slice's sorted keys are the last ones of its root's
  const auto& rk = m.set(root).sorted_keys;
  const auto& sk = m.set(s2).sorted_keys;
  EXPECT_TRUE(std::equal(sk.begin(), sk.end(), rk.end() - static_cast<int64_t>(sk.size())));
  EXPECT_THROW(m.rows_within(root, s2), std::invalid_argument);
  const int other = m.add(4, coords, {1, 1, 1, 1});
  EXPECT_THROW(m.rows_within(m.time_slice(other, -1), s2), std::invalid_argument);
}

TEST(SparseSlice, CutMapsEqualBuiltMaps) {
  const auto coords = random_sites(4, 4000, 10, {1, 1, 1, 1}, std::nullopt, 43, 6);
  const Kernel k = Kernel::cube(4, 3);
  CoordinateManager cut, built;
  const int a = cut.add(4, coords, {1, 1, 1, 1}), b = built.add(4, coords, {1, 1, 1, 1});
  cut.submanifold_map(a, k);  // the parent the slices' maps are cut from
  const KernelMap& from_parent = cut.kernel_map(cut.time_slice(a, -3), cut.time_slice(a, -2), k, {1, 1, 1, 1});
  const KernelMap& direct = built.kernel_map(built.time_slice(b, -3), built.time_slice(b, -2), k, {1, 1, 1, 1});
  EXPECT_EQ(built.num_maps(), 1u);
  EXPECT_EQ(cut.num_maps(), 2u);
  ASSERT_EQ(from_parent.tap_begin, direct.tap_begin);
  for (int64_t p = 0; p < direct.num_pairs(); ++p) {
    ASSERT_EQ(from_parent.pairs[p].in, direct.pairs[p].in) << p;
    ASSERT_EQ(from_parent.pairs[p].out, direct.pairs[p].out) << p;
  }
  EXPECT_EQ(from_parent.tile_begin, direct.tile_begin);
}

TEST(SparseSlice, PrunedLayersEqualTheFullOnesOnTheirSlice) {
  ThreadPool pool(2);
  CoordinateManager m(&pool);
  const auto coords = random_sites(4, 5000, 9, {2, 2, 2, 1}, std::nullopt, 45, 6);
  const int64_t n = static_cast<int64_t>(coords.size()) / 4;
  const Kernel k = Kernel::cube(4, 3);
  const SparseTensor x = SparseTensor::from_coords(m, 4, coords, random_feats(n, 8, 46), {2, 2, 2, 1});
  const int mid = m.time_slice(x.set_id, -2), out = m.time_slice(x.set_id, -1);
  const std::vector<int32_t> mid_rows = m.rows_within(mid, x.set_id), out_rows = m.rows_within(out, x.set_id);
  ASSERT_LT(out_rows.size(), mid_rows.size());
  // a submanifold conv onto a slice: bit-identical to the full conv's rows (same pairs, same order)
  const ConvWeight w = random_weight(81, 8, 16, 47);
  EXPECT_EQ(subm_conv(x, out, k, w).feats, slices::rows(subm_conv(x, k, w).feats, out_rows));
  // BasicBlocks: the SIMD tile path (c_out 16) and the padded Eigen path (c_out 4)
  for (int co : {16, 4}) {
    const ConvWeight c1 = random_weight(81, 8, co, 48), c2 = random_weight(81, co, co, 49), sc = random_weight(1, 8, co, 50);
    const SparseTensor full = basic_block(x, k, c1, c2, &sc);
    const SparseTensor pruned = basic_block(x, BlockSets{mid, out}, k, c1, c2, &sc);
    EXPECT_EQ(pruned.set_id, out);
    const FeatureMatrix want = slices::rows(full.feats, out_rows);
    if (co % 8 == 0) {
      EXPECT_EQ(pruned.feats, want) << "c_out " << co;
    } else {  // the Eigen path's GEMMs round by tile shape, and a slice has other tiles
      ASSERT_EQ(pruned.feats.rows(), want.rows());
      EXPECT_LE((pruned.feats - want).cwiseAbs().maxCoeff(), 1e-5f * std::max(1.0f, want.cwiseAbs().maxCoeff()));
    }
    const PaddedConv p1 = pad_conv(c1), p2 = pad_conv(c2), ps = pad_conv(sc);
    EXPECT_EQ(basic_block(x, BlockSets{mid, out}, k, p1, p2, &ps).feats,
              slices::rows(basic_block(x, k, p1, p2, &ps).feats, out_rows)) << "padded, c_out " << co;
  }
  EXPECT_THROW(basic_block(x, BlockSets{out, mid}, k, random_weight(81, 8, 16, 51), random_weight(81, 16, 16, 52),
                           nullptr), std::invalid_argument);
}

}  // namespace
}  // namespace insmos
