// Dense 2D convolutions for the BEV backbone and the CenterHead (DESIGN §3.2), on CHW float
// tensors, with the weight layouts of PyTorch (they come from an exported model). ROS-free.
//
// All ops are stride-1 convolutions (any kh × kw, zero pad p: "zero-pad 1 + conv 3×3 pad 0" is
// conv pad 1) or non-overlapping transposed convolutions (kernel = stride, e.g. 2×2 stride 2),
// each with bias and optional ReLU. The implementation is a direct blocked GEMM: for a block of
// output pixels, out[co][q] = Σ_taps Σ_ci W_tap[co][ci] · X_pad[ci][q + shift_tap], taps in
// order, ci in order, so results do not depend on the thread count (docs/KERNELS.md).
#pragma once

#include <cstdint>
#include <vector>

#include "insmos/nn/thread_pool.hpp"

namespace insmos {

/// channels × height × width, row-major (PyTorch's CHW for one image).
struct DenseTensor {
  int channels = 0, height = 0, width = 0;
  std::vector<float> data;

  DenseTensor() = default;
  DenseTensor(int c, int h, int w) : channels(c), height(h), width(w), data(static_cast<size_t>(c) * h * w, 0.0f) {}
  int64_t plane() const { return static_cast<int64_t>(height) * width; }
  int64_t size() const { return static_cast<int64_t>(data.size()); }
  float* channel(int c) { return data.data() + c * plane(); }
  const float* channel(int c) const { return data.data() + c * plane(); }
  float& at(int c, int y, int x) { return data[c * plane() + static_cast<int64_t>(y) * width + x]; }
  float at(int c, int y, int x) const { return data[c * plane() + static_cast<int64_t>(y) * width + x]; }
};

/// nn.Conv2d weight [c_out, c_in, kh, kw] and bias [c_out] (optional).
struct Conv2dWeight {
  int c_out = 0, c_in = 0, kh = 0, kw = 0;
  std::vector<float> weight;
  std::vector<float> bias;

  Conv2dWeight() = default;
  /// Throws std::invalid_argument when the sizes do not match.
  Conv2dWeight(int c_out, int c_in, int kh, int kw, std::vector<float> weight, std::vector<float> bias = {});
  /// Folds a following eval-mode BatchNorm2d (W' = W · γ/√(σ² + ε), b' = (b − μ) · γ/√(σ² + ε) + β).
  void fold_batch_norm(const std::vector<float>& gamma, const std::vector<float>& beta,
                       const std::vector<float>& mean, const std::vector<float>& var, float eps);
  /// Re-derives the kernels' layout [kh·kw][c_out][c_in]; call it after changing `weight` by hand.
  void repack();
  std::vector<float> packed;
};

/// nn.ConvTranspose2d weight [c_in, c_out, kh, kw] and bias [c_out] (optional).
struct ConvTranspose2dWeight {
  int c_in = 0, c_out = 0, kh = 0, kw = 0;
  std::vector<float> weight;
  std::vector<float> bias;

  ConvTranspose2dWeight() = default;
  ConvTranspose2dWeight(int c_in, int c_out, int kh, int kw, std::vector<float> weight, std::vector<float> bias = {});
  void fold_batch_norm(const std::vector<float>& gamma, const std::vector<float>& beta,
                       const std::vector<float>& mean, const std::vector<float>& var, float eps);
  void repack();
  std::vector<float> packed;  // [kh·kw][c_out][c_in]
};

/// y = act(conv2d(x, w, stride 1, zero padding `pad`) + bias): y is c_out × (H + 2 pad − kh + 1) ×
/// (W + 2 pad − kw + 1). `y` must not be `x`.
void conv2d(const DenseTensor& x, const Conv2dWeight& w, int pad, bool relu, DenseTensor& y,
            ThreadPool* pool = nullptr);
DenseTensor conv2d(const DenseTensor& x, const Conv2dWeight& w, int pad, bool relu, ThreadPool* pool = nullptr);

/// y = act(conv_transpose2d(x, w, stride = kernel size, no padding) + bias): c_out × H·kh × W·kw
/// (the BEV upsampling: 2×2 stride 2).
void conv_transpose2d(const DenseTensor& x, const ConvTranspose2dWeight& w, bool relu, DenseTensor& y,
                      ThreadPool* pool = nullptr);
DenseTensor conv_transpose2d(const DenseTensor& x, const ConvTranspose2dWeight& w, bool relu,
                             ThreadPool* pool = nullptr);

}  // namespace insmos
