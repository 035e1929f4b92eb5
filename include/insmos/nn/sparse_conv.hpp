// Sparse convolutions on SparseTensor (docs/SPARSE_CONV.md; reference: training/insmos_train/sparse.py).
//
// Every convolution is out[o] = act(Σ_k Σ_(i,o) in tap k  in[i] · W[k]  + bias (+ residual)):
// the sum over taps runs k = 0, 1, … for every output row, then the bias, then the residual,
// then the ReLU. The work is cut into fixed tiles of output positions (each tile sums all its
// taps in order, so every tap's pairs are split between threads by output rows, never the taps
// themselves); which thread runs a tile does not change its arithmetic, so results are
// bit-identical for any thread count. See docs/KERNELS.md.
#pragma once

#include <initializer_list>
#include <vector>

#include "insmos/nn/sparse_tensor.hpp"

namespace insmos {

/// Weights of a sparse convolution, [volume, c_in, c_out] row-major (a tap's matrix maps a row
/// of c_in features to c_out), and an optional bias (BatchNorm folded in at export).
struct ConvWeight {
  int volume = 0, c_in = 0, c_out = 0;
  std::vector<float> weight;  // volume × c_in × c_out
  std::vector<float> bias;    // c_out, or empty for none

  ConvWeight() = default;
  /// Throws std::invalid_argument when the sizes do not match.
  ConvWeight(int volume, int c_in, int c_out, std::vector<float> weight, std::vector<float> bias = {});

  const float* tap(int k) const { return weight.data() + static_cast<size_t>(k) * c_in * c_out; }
  bool has_bias() const { return !bias.empty(); }
  /// Folds an eval-mode BatchNorm that follows the convolution into it:
  /// W' = W · γ/√(σ² + ε) per output channel, b' = (b − μ) · γ/√(σ² + ε) + β.
  void fold_batch_norm(const std::vector<float>& gamma, const std::vector<float>& beta,
                       const std::vector<float>& mean, const std::vector<float>& var, float eps);
};

/// What happens after the sum over taps and the bias.
struct Epilogue {
  bool relu = false;
  /// Added after the bias and before the ReLU (a BasicBlock's shortcut), or after the ReLU when
  /// residual_after_relu (the fusion UR block's M + R); n_out × c_out, in row order.
  const FeatureMatrix* residual = nullptr;
  bool residual_after_relu = false;
};

/// Implementations of apply_kernel_map (docs/KERNELS.md compares them).
enum class ConvAlgorithm {
  kAuto,        // kTiles when c_out is a multiple of 8, else kTilesEigen
  kTiles,       // output tiles, register-blocked SIMD micro-kernel on gathered rows (c_out % 8 == 0)
  kTilesEigen,  // output tiles, per (tile, tap): gather -> Eigen GEMM -> add
  kTapGemm,     // per tap: gather all its pairs -> Eigen GEMM -> scatter-add (a barrier per tap)
};

/// out = act(Σ_k in[pairs of k] · W[k] + bias (+ residual)); `out` is resized to n_out × c_out.
/// in, out and residual are in row order; the input is first permuted into the map's position
/// order (one pass) in a per-thread buffer that is kept for the next call (see
/// release_kernel_scratch).
void apply_kernel_map(const KernelMap& map, const FeatureMatrix& in, const ConvWeight& w, const Epilogue& epi,
                      FeatureMatrix& out, ThreadPool* pool, ConvAlgorithm algo = ConvAlgorithm::kAuto);
FeatureMatrix apply_kernel_map(const KernelMap& map, const FeatureMatrix& in, const ConvWeight& w,
                               const Epilogue& epi = {}, ThreadPool* pool = nullptr,
                               ConvAlgorithm algo = ConvAlgorithm::kAuto);

/// Frees the calling thread's buffer of permuted inputs (it grows to the largest input seen).
void release_kernel_scratch();

/// Per-row linear map (1×1 convolution, volume 1) with bias: act(in · W + b (+ residual)).
FeatureMatrix linear(const FeatureMatrix& in, const ConvWeight& w, const Epilogue& epi = {},
                     ThreadPool* pool = nullptr);

// ---------------------------------------------------------------- layers (the manager's pool)
/// Submanifold convolution: output sites = input sites (dilation = the tensor stride).
SparseTensor subm_conv(const SparseTensor& x, const Kernel& kernel, const ConvWeight& w, const Epilogue& epi = {});
/// The same convolution computed on `out_set` only, a time slice of x's set: exactly the rows
/// of the full output that the slice holds (CoordinateManager::time_slice).
SparseTensor subm_conv(const SparseTensor& x, int out_set, const Kernel& kernel, const ConvWeight& w,
                       const Epilogue& epi = {});
/// Strided convolution by `factor`: new coarser sites (CoordinateManager::strided_set).
SparseTensor strided_conv(const SparseTensor& x, const Kernel& kernel, const Vec4i& factor, const ConvWeight& w,
                          const Epilogue& epi = {});
/// Transposed convolution onto the existing finer set `target_set` (its sites, its order).
SparseTensor transposed_conv(const SparseTensor& x, int target_set, const Kernel& kernel, const ConvWeight& w,
                             const Epilogue& epi = {});
/// 1×1 convolution with bias, same sites.
SparseTensor linear(const SparseTensor& x, const ConvWeight& w, const Epilogue& epi = {});
/// BasicBlock: relu(conv2(relu(conv1(x))) + shortcut(x)); shortcut = identity when null (then
/// c_in must equal c_out), else a 1×1 convolution (no ReLU). Both convs share one kernel map.
SparseTensor basic_block(const SparseTensor& x, const Kernel& kernel, const ConvWeight& conv1,
                         const ConvWeight& conv2, const ConvWeight* shortcut = nullptr);

/// Where a pruned BasicBlock computes: conv1 on `mid`, conv2 and the shortcut on `out`, time
/// slices of the input's set with out ⊆ mid (−1: the input's set).
struct BlockSets {
  int mid = -1, out = -1;
};
/// The resolved sets of a block on x (−1 replaced, checked to be nested slices) and its two maps:
/// conv1 from x's set onto mid, conv2 from mid onto out. Throws std::invalid_argument otherwise.
struct BlockMaps {
  int mid = -1, out = -1;
  const KernelMap* conv1 = nullptr;
  const KernelMap* conv2 = nullptr;
};
BlockMaps block_maps(const SparseTensor& x, const BlockSets& sets, const Kernel& kernel);
/// The BasicBlock computed on `sets` only: exactly the rows of the full block's output on sets.out.
SparseTensor basic_block(const SparseTensor& x, const BlockSets& sets, const Kernel& kernel, const ConvWeight& conv1,
                         const ConvWeight& conv2, const ConvWeight* shortcut = nullptr);

/// Column-wise concatenation of feature matrices with the same number of rows.
FeatureMatrix concat_features(std::initializer_list<const FeatureMatrix*> parts);
FeatureMatrix concat_features(const std::vector<const FeatureMatrix*>& parts);
/// Concatenation of tensors on the same sites (same manager and set), in order.
SparseTensor concat(std::initializer_list<const SparseTensor*> parts);

}  // namespace insmos
