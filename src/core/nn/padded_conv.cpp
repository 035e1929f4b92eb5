// Sparse layers on the fast micro-kernel for any output width (include/insmos/padded_conv.hpp).
#include "insmos/nn/padded_conv.hpp"

#include <stdexcept>

namespace insmos {

PaddedConv pad_conv(const ConvWeight& w) {
  PaddedConv p;
  p.c_out = w.c_out;
  const int cp = (w.c_out + 7) / 8 * 8;
  if (cp == w.c_out) {
    p.w = w;
    return p;
  }
  std::vector<float> weight(static_cast<size_t>(w.volume) * w.c_in * cp, 0.0f);
  for (int64_t r = 0; r < int64_t{w.volume} * w.c_in; ++r)
    for (int c = 0; c < w.c_out; ++c) weight[static_cast<size_t>(r * cp + c)] = w.weight[static_cast<size_t>(r * w.c_out + c)];
  std::vector<float> bias;
  if (w.has_bias()) {
    bias.assign(static_cast<size_t>(cp), 0.0f);
    std::copy(w.bias.begin(), w.bias.end(), bias.begin());
  }
  p.w = ConvWeight(w.volume, w.c_in, cp, std::move(weight), std::move(bias));
  return p;
}

FeatureMatrix left_columns(const FeatureMatrix& m, int cols) {
  FeatureMatrix out(m.rows(), cols);
  const int64_t n = m.rows(), c = m.cols();
  for (int64_t r = 0; r < n; ++r)
    for (int k = 0; k < cols; ++k) out.data()[r * cols + k] = m.data()[r * c + k];
  return out;
}

namespace {

FeatureMatrix padded_residual(const FeatureMatrix& r, int cols) {
  FeatureMatrix out = FeatureMatrix::Zero(r.rows(), cols);
  out.leftCols(r.cols()) = r;
  return out;
}

CoordinateManager& manager_of(const SparseTensor& x) {
  if (!x.manager) throw std::invalid_argument("sparse tensor without a coordinate manager");
  return *x.manager;
}

}  // namespace

FeatureMatrix apply_padded(const KernelMap& map, const FeatureMatrix& in, const PaddedConv& w, const Epilogue& epi,
                           ThreadPool* pool) {
  if (!w.padded()) return apply_kernel_map(map, in, w.w, epi, pool);
  Epilogue e = epi;
  FeatureMatrix res;
  if (epi.residual) {
    res = padded_residual(*epi.residual, w.w.c_out);
    e.residual = &res;
  }
  return left_columns(apply_kernel_map(map, in, w.w, e, pool), w.c_out);
}

SparseTensor subm_conv(const SparseTensor& x, const Kernel& kernel, const PaddedConv& w, const Epilogue& epi) {
  if (!w.padded()) return subm_conv(x, kernel, w.w, epi);
  CoordinateManager& m = manager_of(x);
  return x.replace(apply_padded(m.submanifold_map(x.set_id, kernel), x.feats, w, epi, m.pool()));
}

SparseTensor subm_conv(const SparseTensor& x, int out_set, const Kernel& kernel, const PaddedConv& w,
                       const Epilogue& epi) {
  if (!w.padded()) return subm_conv(x, out_set, kernel, w.w, epi);
  CoordinateManager& m = manager_of(x);
  const KernelMap& map = m.kernel_map(x.set_id, out_set, kernel, m.set(x.set_id).stride);
  return SparseTensor(&m, out_set, apply_padded(map, x.feats, w, epi, m.pool()));
}

SparseTensor strided_conv(const SparseTensor& x, const Kernel& kernel, const Vec4i& factor, const PaddedConv& w,
                          const Epilogue& epi) {
  if (!w.padded()) return strided_conv(x, kernel, factor, w.w, epi);
  CoordinateManager& m = manager_of(x);
  const int out_id = m.strided_set(x.set_id, kernel, factor);
  const KernelMap& map = m.kernel_map(x.set_id, out_id, kernel, m.set(x.set_id).stride);
  return SparseTensor(&m, out_id, apply_padded(map, x.feats, w, epi, m.pool()));
}

SparseTensor transposed_conv(const SparseTensor& x, int target_set, const Kernel& kernel, const PaddedConv& w,
                             const Epilogue& epi) {
  if (!w.padded()) return transposed_conv(x, target_set, kernel, w.w, epi);
  CoordinateManager& m = manager_of(x);
  const KernelMap& map = m.transposed_map(x.set_id, target_set, kernel);
  return SparseTensor(&m, target_set, apply_padded(map, x.feats, w, epi, m.pool()));
}

SparseTensor linear(const SparseTensor& x, const PaddedConv& w, const Epilogue& epi) {
  if (!w.padded()) return linear(x, w.w, epi);
  CoordinateManager& m = manager_of(x);
  Epilogue e = epi;
  FeatureMatrix res;
  if (epi.residual) {
    res = padded_residual(*epi.residual, w.w.c_out);
    e.residual = &res;
  }
  return x.replace(left_columns(linear(x.feats, w.w, e, m.pool()), w.c_out));
}

SparseTensor basic_block(const SparseTensor& x, const Kernel& kernel, const PaddedConv& conv1, const PaddedConv& conv2,
                         const PaddedConv* shortcut) {
  return basic_block(x, BlockSets{}, kernel, conv1, conv2, shortcut);
}

SparseTensor basic_block(const SparseTensor& x, const BlockSets& sets, const Kernel& kernel, const PaddedConv& conv1,
                         const PaddedConv& conv2, const PaddedConv* shortcut) {
  if (!conv1.padded() && !conv2.padded() && (!shortcut || !shortcut->padded()))
    return basic_block(x, sets, kernel, conv1.w, conv2.w, shortcut ? &shortcut->w : nullptr);
  CoordinateManager& m = manager_of(x);
  if (!shortcut && conv2.c_out != x.channels())
    throw std::invalid_argument("basic_block without a shortcut conv needs c_in == c_out");
  const BlockMaps maps = block_maps(x, sets, kernel);
  const KernelMap &map1 = *maps.conv1, &map2 = *maps.conv2;
  const int out_id = maps.out;
  ThreadPool* pool = m.pool();
  const FeatureMatrix h = apply_padded(map1, x.feats, conv1, Epilogue{true, nullptr}, pool);
  SparseTensor sliced;
  const SparseTensor& x_out = out_id == x.set_id ? x : (sliced = restrict_to(x, out_id));
  // the residual goes in padded to conv2's width: the shortcut's padded output is that already
  FeatureMatrix skip;
  if (shortcut) {
    if (shortcut->w.c_out == conv2.w.c_out) {
      skip = linear(x_out.feats, shortcut->w, Epilogue{}, pool);
    } else {
      skip = padded_residual(left_columns(linear(x_out.feats, shortcut->w, Epilogue{}, pool), shortcut->c_out),
                             conv2.w.c_out);
    }
  } else {
    skip = conv2.padded() ? padded_residual(x_out.feats, conv2.w.c_out) : x_out.feats;
  }
  Epilogue e{true, &skip};
  FeatureMatrix out = apply_kernel_map(map2, h, conv2.w, e, pool);
  return SparseTensor(&m, out_id, conv2.padded() ? left_columns(out, conv2.c_out) : std::move(out));
}

}  // namespace insmos
