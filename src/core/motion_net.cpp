// MotionNet (include/insmos/motion_net.hpp), as training/insmos_train/motion_net.py.
#include "insmos/motion_net.hpp"

#include "insmos/model.hpp"

namespace insmos {

namespace {
constexpr Vec4i kDownKernel{2, 2, 2, 1};
constexpr Vec4i kDownStride{2, 2, 2, 1};
}  // namespace

SparseTensor window_tensor(CoordinateManager& manager, std::vector<int32_t> coords4d) {
  const int64_t n = static_cast<int64_t>(coords4d.size()) / 4;
  FeatureMatrix feats = FeatureMatrix::Constant(n, 1, kMotionInputFeature);
  return SparseTensor::from_coords(manager, 4, std::move(coords4d), std::move(feats), Vec4i{1, 1, 1, 1});
}

MotionNet::MotionNet(const Model& model) {
  const MotionNetConfig& cfg = model.config().motion_net;
  const double eps = model.bn_eps().motion_net;
  stem_kernel_ = Kernel::make(4, cfg.stem_kernel);
  block_kernel_ = Kernel::make(4, cfg.block_kernel);
  down_kernel_ = Kernel::make(4, kDownKernel);
  stem_ = pad_conv(model.sparse_conv_bn("motion_net.stem", eps));
  for (int i = 0; i < 3; ++i) {
    for (int up = 0; up < 2; ++up) {
      const std::string p = std::string(up ? "motion_net.up." : "motion_net.down.") + std::to_string(i);
      Block& b = up ? up_[static_cast<size_t>(i)] : down_[static_cast<size_t>(i)];
      b.conv = pad_conv(model.sparse_conv_bn(p + ".conv", eps));
      b.conv1 = pad_conv(model.sparse_conv_bn(p + ".block.conv1", eps));
      b.conv2 = pad_conv(model.sparse_conv_bn(p + ".block.conv2", eps));
      b.has_shortcut = model.has_tensor(p + ".block.shortcut.conv.weight");
      if (b.has_shortcut) b.shortcut = pad_conv(model.sparse_conv_bn(p + ".block.shortcut", eps));
    }
  }
  out_ = pad_conv(model.sparse_linear("motion_net.out"));
}

SparseTensor MotionNet::forward(const SparseTensor& x, NetworkTrace* trace, StageMarks* marks) const {
  const Epilogue relu{true, nullptr};
  const bool times = marks && marks->active();
  auto mark = [&](const std::string& name) {
    if (times) marks->mark(name);
  };
  std::array<SparseTensor, 4> levels;
  if (times) {
    x.manager->submanifold_map(x.set_id, stem_kernel_);
    mark("motion_net.stem.maps");
  }
  levels[0] = subm_conv(x, stem_kernel_, stem_, relu);
  mark("motion_net.stem");
  if (trace) trace->add_sparse("motion_net.stem", levels[0]);
  for (size_t i = 0; i < 3; ++i) {
    const Block& b = down_[i];
    if (times) {  // build the sets and maps first, to time them apart from the convolutions
      CoordinateManager& m = *x.manager;
      const int id = m.strided_set(levels[i].set_id, down_kernel_, kDownStride);
      m.submanifold_map(id, block_kernel_);
      mark("motion_net.down." + std::to_string(i) + ".maps");
    }
    SparseTensor d = strided_conv(levels[i], down_kernel_, kDownStride, b.conv, relu);
    levels[i + 1] = basic_block(d, block_kernel_, b.conv1, b.conv2, b.has_shortcut ? &b.shortcut : nullptr);
    mark("motion_net.down." + std::to_string(i));
    if (trace) trace->add_sparse("motion_net.down." + std::to_string(i), levels[i + 1]);
  }
  SparseTensor y = std::move(levels[3]);
  for (size_t i = 0; i < 3; ++i) {
    const Block& b = up_[i];
    const SparseTensor& skip = levels[2 - i];
    if (times) {
      x.manager->transposed_map(y.set_id, skip.set_id, down_kernel_);
      x.manager->submanifold_map(skip.set_id, block_kernel_);
      mark("motion_net.up." + std::to_string(i) + ".maps");
    }
    SparseTensor u = transposed_conv(y, skip.set_id, down_kernel_, b.conv, relu);
    SparseTensor c = concat({&u, &skip});
    u = SparseTensor();
    y = basic_block(c, block_kernel_, b.conv1, b.conv2, b.has_shortcut ? &b.shortcut : nullptr);
    levels[2 - i].feats = FeatureMatrix();  // the skip is no longer needed
    mark("motion_net.up." + std::to_string(i));
    if (trace) trace->add_sparse("motion_net.up." + std::to_string(i), y);
  }
  SparseTensor out = linear(y, out_);
  mark("motion_net.out");
  if (trace) trace->add_sparse("motion_net.out", out);
  return out;
}

}  // namespace insmos
