// MotionNet (include/insmos/motion_net.hpp), as training/insmos_train/motion_net.py.
#include "insmos/motion_net.hpp"

#include "insmos/model.hpp"

#include <stdexcept>
#include <string>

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

Kernel motion_kernel(const Vec4i& size, bool causal) {
  if (!causal && size[3] % 2 == 0) {
    throw std::invalid_argument("motion_net kernel [" + std::to_string(size[0]) + ", " + std::to_string(size[1]) +
                                ", " + std::to_string(size[2]) + ", " + std::to_string(size[3]) +
                                "]: an even temporal size needs motion_net.causal");
  }
  Vec4i pad{0, 0, 0, 0};
  for (int d = 0; d < 4; ++d) pad[d] = (size[d] - 1) / 2;
  if (causal) pad[3] = size[3] - 1;
  return Kernel::make(4, size, pad);
}

int past_reach(const MotionNetConfig& cfg) {
  const PruningPlan plan = plan_depths(0, temporal_reach(motion_kernel(cfg.block_kernel, cfg.causal)));
  return *plan.level[0] + temporal_reach(motion_kernel(cfg.stem_kernel, cfg.causal));
}

void check_window(const MotionNetConfig& cfg, int n_scans) {
  if (!cfg.causal) return;
  const int reach = past_reach(cfg);
  if (n_scans < reach + 1) {
    throw std::invalid_argument("a causal motion_net reaches " + std::to_string(reach) +
                                " scans back: window.n_scans must be >= " + std::to_string(reach + 1) + " (it is " +
                                std::to_string(n_scans) + ")");
  }
}

MotionNet::MotionNet(const Model& model) {
  const MotionNetConfig& cfg = model.config().motion_net;
  const double eps = model.bn_eps().motion_net;
  stem_kernel_ = motion_kernel(cfg.stem_kernel, cfg.causal);
  block_kernel_ = motion_kernel(cfg.block_kernel, cfg.causal);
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

PruningPlan plan_depths(std::optional<int32_t> depth, int block_reach) {
  PruningPlan plan;
  if (!depth) return plan;
  const int32_t grow = 2 * block_reach;  // a BasicBlock: two convs of reach r
  std::array<int32_t, 3> up{0, 0, *depth};
  for (int i = 1; i >= 0; --i) up[i] = up[i + 1] + grow;
  std::array<int32_t, 4> level{0, 0, 0, up[0] + grow};
  for (int i = 2; i >= 0; --i) level[i] = std::max(up[2 - i] + grow, level[i + 1] + grow);
  for (int i = 0; i < 3; ++i) {
    plan.up[i] = up[i];
    plan.up_in[i] = up[i] + grow;
  }
  for (int i = 0; i < 4; ++i) plan.level[i] = level[i];
  return plan;
}

namespace {
std::optional<int32_t> t_min_of(std::optional<int32_t> depth) {
  if (!depth) return std::nullopt;
  return -*depth;
}
std::optional<int32_t> deeper(std::optional<int32_t> depth, int32_t by) {
  if (!depth) return std::nullopt;
  return *depth + by;
}
}  // namespace

SparseTensor MotionNet::forward(const SparseTensor& x_full, std::optional<int32_t> depth, NetworkTrace* trace,
                                StageMarks* marks) const {
  const Epilogue relu{true, nullptr};
  const bool times = marks && marks->active();
  auto mark = [&](const std::string& name) {
    if (times) marks->mark(name);
  };
  CoordinateManager& m = *x_full.manager;
  const int reach = temporal_reach(block_kernel_);
  const PruningPlan plan = plan_depths(depth, reach);
  auto slice = [&](int id, std::optional<int32_t> d) { return m.time_slice(id, t_min_of(d)); };
  auto block_sets = [&](int in_id, std::optional<int32_t> d) {
    return BlockSets{slice(in_id, deeper(d, reach)), slice(in_id, d)};
  };
  // t on the slice covering depth d: t itself when nothing is cut (no copy), else `storage`
  auto sliced = [&](const SparseTensor& t, std::optional<int32_t> d, SparseTensor& storage) -> const SparseTensor& {
    const int id = slice(t.set_id, d);
    if (id == t.set_id) return t;
    storage = restrict_to(t, id);
    return storage;
  };
  SparseTensor x_storage;
  const SparseTensor& x = sliced(x_full, deeper(plan.level[0], temporal_reach(stem_kernel_)), x_storage);
  const int stem_out = slice(x.set_id, plan.level[0]);
  std::array<SparseTensor, 4> levels;
  if (times) {
    m.kernel_map(x.set_id, stem_out, stem_kernel_, x.stride());
    mark("motion_net.stem.maps");
  }
  levels[0] = subm_conv(x, stem_out, stem_kernel_, stem_, relu);
  mark("motion_net.stem");
  if (trace) trace->add_sparse("motion_net.stem", levels[0]);
  for (size_t i = 0; i < 3; ++i) {
    const Block& b = down_[i];
    const std::optional<int32_t> d = plan.level[i + 1];
    // The k_t = 1 strided conv keeps each site's time: it needs its input only where the block does.
    SparseTensor in_storage;
    const SparseTensor& in = sliced(levels[i], deeper(d, 2 * reach), in_storage);
    const int id = m.strided_set(in.set_id, down_kernel_, kDownStride);
    const BlockSets sets = block_sets(id, d);
    if (times) {  // build the sets and maps first, to time them apart from the convolutions
      m.kernel_map(id, sets.mid, block_kernel_, m.set(id).stride);
      m.kernel_map(sets.mid, sets.out, block_kernel_, m.set(id).stride);
      mark("motion_net.down." + std::to_string(i) + ".maps");
    }
    SparseTensor dn = strided_conv(in, down_kernel_, kDownStride, b.conv, relu);
    levels[i + 1] = basic_block(dn, sets, block_kernel_, b.conv1, b.conv2, b.has_shortcut ? &b.shortcut : nullptr);
    mark("motion_net.down." + std::to_string(i));
    if (trace) trace->add_sparse("motion_net.down." + std::to_string(i), levels[i + 1]);
  }
  SparseTensor y = std::move(levels[3]);
  for (size_t i = 0; i < 3; ++i) {
    const Block& b = up_[i];
    SparseTensor skip_storage, y_storage;
    const SparseTensor& skip = sliced(levels[2 - i], plan.up_in[i], skip_storage);
    const SparseTensor& y_in = sliced(y, plan.up_in[i], y_storage);
    const BlockSets sets = block_sets(skip.set_id, plan.up[i]);
    if (times) {
      m.transposed_map(y_in.set_id, skip.set_id, down_kernel_);
      m.kernel_map(skip.set_id, sets.mid, block_kernel_, skip.stride());
      m.kernel_map(sets.mid, sets.out, block_kernel_, skip.stride());
      mark("motion_net.up." + std::to_string(i) + ".maps");
    }
    SparseTensor u = transposed_conv(y_in, skip.set_id, down_kernel_, b.conv, relu);
    SparseTensor c = concat({&u, &skip});
    u = SparseTensor();
    levels[2 - i].feats = FeatureMatrix();  // the skip is no longer needed
    skip_storage.feats = FeatureMatrix();
    y = basic_block(c, sets, block_kernel_, b.conv1, b.conv2, b.has_shortcut ? &b.shortcut : nullptr);
    mark("motion_net.up." + std::to_string(i));
    if (trace) trace->add_sparse("motion_net.up." + std::to_string(i), y);
  }
  SparseTensor out = linear(y, out_);
  mark("motion_net.out");
  if (trace) trace->add_sparse("motion_net.out", out);
  return out;
}

}  // namespace insmos
