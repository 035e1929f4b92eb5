// Private to src/core/nn: folding an eval-mode BatchNorm into the convolution before it, for the
// sparse (ConvWeight) and dense (Conv2dWeight, ConvTranspose2dWeight) weights alike.
#pragma once

#include <cmath>
#include <cstdint>
#include <stdexcept>
#include <vector>

namespace insmos::detail {

/// `weight` laid out [outer][c_out][inner] (every layout of the engine is one: [c_out][rest] is
/// outer = 1, [c_in][c_out][k] is outer = c_in, [taps·c_in][c_out] is inner = 1). Each output
/// channel c is scaled by γ_c / √(σ²_c + ε), and its bias becomes (b_c − μ_c) · scale + β_c.
inline void fold_batch_norm(std::vector<float>& weight, std::vector<float>& bias, int c_out, int64_t outer,
                            int64_t inner, const std::vector<float>& gamma, const std::vector<float>& beta,
                            const std::vector<float>& mean, const std::vector<float>& var, float eps) {
  const size_t C = static_cast<size_t>(c_out);
  if (gamma.size() != C || beta.size() != C || mean.size() != C || var.size() != C)
    throw std::invalid_argument("fold_batch_norm: BatchNorm parameters must have c_out values");
  if (bias.empty()) bias.assign(C, 0.0f);
  for (size_t c = 0; c < C; ++c) {
    const float scale = gamma[c] / std::sqrt(var[c] + eps);
    for (int64_t o = 0; o < outer; ++o)
      for (int64_t i = 0; i < inner; ++i) weight[(o * C + c) * inner + i] *= scale;
    bias[c] = (bias[c] - mean[c]) * scale + beta[c];
  }
}

}  // namespace insmos::detail
