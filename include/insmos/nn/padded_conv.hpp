// Sparse layers for any output width on the fast tiled micro-kernel: the kernels' SIMD path
// (ConvAlgorithm::kTiles) needs c_out % 8 == 0, other widths fall back to an Eigen GEMM per
// (tile, tap) that is 3–6× slower (docs/KERNELS.md). A PaddedConv pads the weight (and bias) with
// zero output columns up to the next multiple of 8; the layer runs on the fast path and the extra
// columns are dropped. Each real output column sees exactly the operations it would unpadded
// (the micro-kernel computes columns independently), so results do not change. Layers whose
// c_out is already a multiple of 8 call the kernels directly. ROS-free. docs/NETWORK_CPP.md.
#pragma once

#include "insmos/nn/sparse_conv.hpp"

namespace insmos {

struct PaddedConv {
  ConvWeight w;    // c_out padded up to a multiple of 8 (== c_out when it already is)
  int c_out = 0;   // the real output width
  bool padded() const { return w.c_out != c_out; }
};

/// Pads `w` (BatchNorm already folded) with zero output columns up to a multiple of 8.
PaddedConv pad_conv(const ConvWeight& w);

/// The first `cols` columns of m (a copy).
FeatureMatrix left_columns(const FeatureMatrix& m, int cols);

/// act(Σ_k in · W[k] + bias (+ residual)) over `map`; the residual (n_out × c_out, unpadded) is
/// padded here when needed.
FeatureMatrix apply_padded(const KernelMap& map, const FeatureMatrix& in, const PaddedConv& w, const Epilogue& epi,
                           ThreadPool* pool);

SparseTensor subm_conv(const SparseTensor& x, const Kernel& kernel, const PaddedConv& w, const Epilogue& epi = {});
/// On `out_set` only, a time slice of x's set (sparse_conv.hpp).
SparseTensor subm_conv(const SparseTensor& x, int out_set, const Kernel& kernel, const PaddedConv& w,
                       const Epilogue& epi = {});
SparseTensor strided_conv(const SparseTensor& x, const Kernel& kernel, const Vec4i& factor, const PaddedConv& w,
                          const Epilogue& epi = {});
SparseTensor transposed_conv(const SparseTensor& x, int target_set, const Kernel& kernel, const PaddedConv& w,
                             const Epilogue& epi = {});
SparseTensor linear(const SparseTensor& x, const PaddedConv& w, const Epilogue& epi = {});
/// relu(conv2(relu(conv1(x))) + shortcut(x)), shortcut = identity when null.
SparseTensor basic_block(const SparseTensor& x, const Kernel& kernel, const PaddedConv& conv1, const PaddedConv& conv2,
                         const PaddedConv* shortcut = nullptr);
/// The block computed on `sets` only (sparse_conv.hpp).
SparseTensor basic_block(const SparseTensor& x, const BlockSets& sets, const Kernel& kernel, const PaddedConv& conv1,
                         const PaddedConv& conv2, const PaddedConv* shortcut = nullptr);

}  // namespace insmos
