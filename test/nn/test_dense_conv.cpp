// Dense 2D convolutions (BEV backbone, CenterHead) against plain loops in PyTorch's conventions.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <random>
#include <vector>

#include "insmos/nn/dense_conv.hpp"
#include "insmos/nn/kernel_isa.hpp"
#include "insmos/nn/thread_pool.hpp"

namespace insmos {
namespace {

DenseTensor random_tensor(int c, int h, int w, uint32_t seed) {
  std::mt19937 rng(seed);
  std::normal_distribution<float> nd(0.0f, 1.0f);
  DenseTensor t(c, h, w);
  for (float& x : t.data) x = nd(rng);
  return t;
}

std::vector<float> random_values(size_t n, uint32_t seed) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(-1.0f, 1.0f);
  std::vector<float> v(n);
  for (float& x : v) x = u(rng);
  return v;
}

/// torch.nn.functional.conv2d(x, w, b, stride=1, padding=pad), then ReLU, in double.
std::vector<double> naive_conv2d(const DenseTensor& x, const Conv2dWeight& w, int pad, bool relu, int& ho, int& wo,
                                 std::vector<double>* abs_sum) {
  ho = x.height + 2 * pad - w.kh + 1;
  wo = x.width + 2 * pad - w.kw + 1;
  std::vector<double> out(static_cast<size_t>(w.c_out) * ho * wo, 0.0);
  abs_sum->assign(out.size(), 0.0);
  for (int co = 0; co < w.c_out; ++co)
    for (int y = 0; y < ho; ++y)
      for (int xx = 0; xx < wo; ++xx) {
        double s = w.bias.empty() ? 0.0 : w.bias[co], a = std::abs(s);
        for (int ci = 0; ci < w.c_in; ++ci)
          for (int dy = 0; dy < w.kh; ++dy)
            for (int dx = 0; dx < w.kw; ++dx) {
              const int iy = y + dy - pad, ix = xx + dx - pad;
              if (iy < 0 || iy >= x.height || ix < 0 || ix >= x.width) continue;
              const double t = double(x.at(ci, iy, ix)) * w.weight[((co * w.c_in + ci) * w.kh + dy) * w.kw + dx];
              s += t;
              a += std::abs(t);
            }
        const size_t i = (static_cast<size_t>(co) * ho + y) * wo + xx;
        out[i] = relu ? std::max(s, 0.0) : s;
        (*abs_sum)[i] = a;
      }
  return out;
}

/// torch.nn.functional.conv_transpose2d(x, w, b, stride=(kh, kw)), then ReLU, in double.
std::vector<double> naive_deconv(const DenseTensor& x, const ConvTranspose2dWeight& w, bool relu,
                                 std::vector<double>* abs_sum) {
  const int ho = x.height * w.kh, wo = x.width * w.kw;
  std::vector<double> out(static_cast<size_t>(w.c_out) * ho * wo, 0.0);
  abs_sum->assign(out.size(), 0.0);
  for (int co = 0; co < w.c_out; ++co)
    for (int oy = 0; oy < ho; ++oy)
      for (int ox = 0; ox < wo; ++ox) {
        double s = w.bias.empty() ? 0.0 : w.bias[co], a = std::abs(s);
        // the general transposed-conv sum: out[oy] = Σ_{iy, ky: iy·stride + ky = oy} x[iy] w[ky]
        for (int ci = 0; ci < w.c_in; ++ci)
          for (int iy = 0; iy < x.height; ++iy)
            for (int ix = 0; ix < x.width; ++ix) {
              const int ky = oy - iy * w.kh, kx = ox - ix * w.kw;
              if (ky < 0 || ky >= w.kh || kx < 0 || kx >= w.kw) continue;
              const double t = double(x.at(ci, iy, ix)) * w.weight[((ci * w.c_out + co) * w.kh + ky) * w.kw + kx];
              s += t;
              a += std::abs(t);
            }
        const size_t i = (static_cast<size_t>(co) * ho + oy) * wo + ox;
        out[i] = relu ? std::max(s, 0.0) : s;
        (*abs_sum)[i] = a;
      }
  return out;
}

void expect_close(const DenseTensor& got, const std::vector<double>& ref, const std::vector<double>& abs_sum,
                  const std::string& what) {
  ASSERT_EQ(static_cast<size_t>(got.size()), ref.size()) << what;
  int bad = 0;
  for (size_t i = 0; i < ref.size(); ++i)
    if (std::abs(got.data[i] - ref[i]) > 3e-6 * abs_sum[i] + 1e-5 && bad++ < 5)
      ADD_FAILURE() << what << ": element " << i << " got " << got.data[i] << " expected " << ref[i];
  EXPECT_EQ(bad, 0) << what;
}

std::vector<KernelIsa> isas() {
  std::vector<KernelIsa> v{KernelIsa::kGeneric};
  if (static_cast<int>(best_kernel_isa()) >= 1) v.push_back(KernelIsa::kAvx2);
  if (static_cast<int>(best_kernel_isa()) >= 2) v.push_back(KernelIsa::kAvx512);
  return v;
}

struct IsaGuard {
  ~IsaGuard() { reset_kernel_isa(); }
};

TEST(DenseConv, Conv2dMatchesNaiveLoops) {
  IsaGuard guard;
  ThreadPool pool(2);
  struct Case {
    int ci, co, h, w, k, pad;
    bool relu, bias;
  };
  // 3×3 pad 1 (the backbone, "zero-pad 1 + conv pad 0" included), 3×3 pad 0, 1×1 (the head),
  // odd sizes and channel counts that are not multiples of the vector width
  const std::vector<Case> cases{{16, 8, 9, 13, 3, 1, true, true},  {5, 3, 7, 6, 3, 1, false, true},
                                {8, 16, 6, 5, 3, 0, true, false},  {32, 8, 11, 21, 1, 0, false, true},
                                {3, 10, 4, 37, 1, 0, true, true},  {7, 12, 12, 10, 3, 1, true, true},
                                // enough output rows for the packed panels, more inputs than one panel holds
                                {80, 32, 9, 13, 3, 1, true, true},  {130, 25, 5, 19, 1, 0, false, true}};
  uint32_t seed = 1;
  for (const Case& c : cases) {
    const DenseTensor x = random_tensor(c.ci, c.h, c.w, seed += 3);
    const Conv2dWeight w(c.co, c.ci, c.k, c.k, random_values(size_t(c.co) * c.ci * c.k * c.k, seed + 1),
                         c.bias ? random_values(c.co, seed + 2) : std::vector<float>{});
    int ho, wo;
    std::vector<double> abs_sum;
    const auto ref = naive_conv2d(x, w, c.pad, c.relu, ho, wo, &abs_sum);
    for (KernelIsa isa : isas()) {
      set_kernel_isa(isa);
      for (ThreadPool* p : {static_cast<ThreadPool*>(nullptr), &pool}) {
        const DenseTensor y = conv2d(x, w, c.pad, c.relu, p);
        ASSERT_EQ(y.channels, c.co);
        ASSERT_EQ(y.height, ho);
        ASSERT_EQ(y.width, wo);
        expect_close(y, ref, abs_sum,
                     "conv " + std::to_string(c.k) + "x" + std::to_string(c.k) + " " + std::to_string(c.ci) + "->" +
                         std::to_string(c.co) + " isa " + kernel_isa_name(isa));
      }
    }
  }
}

TEST(DenseConv, TransposedConv2x2Stride2MatchesNaiveLoops) {
  IsaGuard guard;
  ThreadPool pool(2);
  struct Case {
    int ci, co, h, w, k;
  };
  const std::vector<Case> cases{{16, 32, 5, 7, 2}, {6, 5, 3, 9, 2}, {8, 8, 4, 4, 3}, {72, 24, 5, 7, 2}};
  uint32_t seed = 50;
  for (const Case& c : cases) {
    const DenseTensor x = random_tensor(c.ci, c.h, c.w, seed += 3);
    const ConvTranspose2dWeight w(c.ci, c.co, c.k, c.k, random_values(size_t(c.co) * c.ci * c.k * c.k, seed + 1),
                                  random_values(c.co, seed + 2));
    std::vector<double> abs_sum;
    const auto ref = naive_deconv(x, w, true, &abs_sum);
    for (KernelIsa isa : isas()) {
      set_kernel_isa(isa);
      const DenseTensor y = conv_transpose2d(x, w, true, &pool);
      ASSERT_EQ(y.height, c.h * c.k);
      ASSERT_EQ(y.width, c.w * c.k);
      expect_close(y, ref, abs_sum, "deconv " + std::to_string(c.ci) + "->" + std::to_string(c.co) + " isa " +
                                        kernel_isa_name(isa));
    }
  }
}

TEST(DenseConv, BitIdenticalForAnyThreadCount) {
  const DenseTensor x = random_tensor(24, 17, 31, 7);
  const Conv2dWeight w(16, 24, 3, 3, random_values(16 * 24 * 9, 8), random_values(16, 9));
  const ConvTranspose2dWeight wt(24, 8, 2, 2, random_values(24 * 8 * 4, 10));
  const DenseTensor y1 = conv2d(x, w, 1, true, nullptr), t1 = conv_transpose2d(x, wt, false, nullptr);
  for (int threads : {2, 3}) {
    ThreadPool pool(threads);
    const DenseTensor y = conv2d(x, w, 1, true, &pool), t = conv_transpose2d(x, wt, false, &pool);
    EXPECT_EQ(0, std::memcmp(y.data.data(), y1.data.data(), sizeof(float) * y1.data.size()));
    EXPECT_EQ(0, std::memcmp(t.data.data(), t1.data.data(), sizeof(float) * t1.data.size()));
  }
}

TEST(DenseConv, PackedPanelsGiveTheBitsOfTheSourceReadInPlace) {
  // 24 output rows take the packed path (a copy of each source block, 64 input channels a
  // panel), 23 read the source in place: the first 23 channels must agree bit for bit, since
  // the copy changes no value and no order of the sums. 150 inputs: three panels.
  IsaGuard guard;
  const DenseTensor x = random_tensor(150, 9, 37, 21);
  const std::vector<float> weight = random_values(24 * 150 * 9, 22), bias = random_values(24, 23);
  const Conv2dWeight packed(24, 150, 3, 3, weight, bias);
  const Conv2dWeight in_place(23, 150, 3, 3, std::vector<float>(weight.begin(), weight.begin() + 23 * 150 * 9),
                              std::vector<float>(bias.begin(), bias.begin() + 23));
  for (KernelIsa isa : isas()) {
    set_kernel_isa(isa);
    const DenseTensor a = conv2d(x, packed, 1, false), b = conv2d(x, in_place, 1, false);
    EXPECT_EQ(0, std::memcmp(a.data.data(), b.data.data(), sizeof(float) * b.data.size())) << kernel_isa_name(isa);
  }
}

TEST(DenseConv, FoldBatchNormAndShapeErrors) {
  const DenseTensor x = random_tensor(4, 5, 6, 11);
  Conv2dWeight w(3, 4, 3, 3, random_values(3 * 4 * 9, 12));
  const DenseTensor before = conv2d(x, w, 1, false);
  const std::vector<float> gamma{2.0f, 0.5f, 1.0f}, beta{0.1f, -0.2f, 0.3f}, mean{0.5f, 0.0f, -1.0f},
      var{3.0f, 1.0f, 0.25f};
  w.fold_batch_norm(gamma, beta, mean, var, 1e-3f);
  const DenseTensor after = conv2d(x, w, 1, false);
  for (int c = 0; c < 3; ++c) {
    const float scale = gamma[c] / std::sqrt(var[c] + 1e-3f);
    for (int i = 0; i < 30; ++i)
      EXPECT_NEAR(after.data[c * 30 + i], (before.data[c * 30 + i] - mean[c]) * scale + beta[c], 1e-4);
  }
  ConvTranspose2dWeight wt(4, 2, 2, 2, random_values(4 * 2 * 4, 13));
  const DenseTensor tb = conv_transpose2d(x, wt, false);
  wt.fold_batch_norm({2.0f, 1.0f}, {0.0f, 1.0f}, {0.0f, 0.0f}, {1.0f, 1.0f}, 0.0f);
  const DenseTensor ta = conv_transpose2d(x, wt, false);
  for (int i = 0; i < 120; ++i) {
    EXPECT_NEAR(ta.data[i], 2.0f * tb.data[i], 1e-4);
    EXPECT_NEAR(ta.data[120 + i], tb.data[120 + i] + 1.0f, 1e-4);
  }
  EXPECT_THROW(conv2d(random_tensor(5, 4, 4, 1), w, 1, false), std::invalid_argument);
  EXPECT_THROW(Conv2dWeight(3, 4, 3, 3, std::vector<float>(10)), std::invalid_argument);
  EXPECT_THROW(conv2d(random_tensor(4, 1, 1, 1), w, 0, false), std::invalid_argument);  // kernel larger than input
}

}  // namespace
}  // namespace insmos
