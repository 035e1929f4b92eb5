// Upsample fusion module (include/insmos/fusion.hpp), as training/insmos_train/fusion.py.
#include "insmos/fusion.hpp"

namespace insmos {

FeatureMatrix instance_onehot(const SparseTensor& x, const Detections& detections, const DetectorConfig& det) {
  const CoordinateSet& s = x.cset();
  const int64_t n = s.size();
  std::vector<int32_t> cells(static_cast<size_t>(3 * n));
  for (int64_t r = 0; r < n; ++r)
    for (int d = 0; d < 3; ++d) cells[static_cast<size_t>(3 * r + d)] = s.site(r)[d] / s.stride[d];  // coords >= 0
  const std::array<double, 3> origin{det.point_range[0], det.point_range[1], det.point_range[2]};
  return voxels_in_boxes(cells.data(), n, detections, det.n_classes(), origin, det.voxel_size, s.stride[0],
                         x.manager->pool());
}

FeatureMatrix pair_sum(const FeatureMatrix& x) {
  const int64_t n = x.rows();
  const int c = static_cast<int>(x.cols() / 2);
  FeatureMatrix r(n, c);
  for (int64_t i = 0; i < n; ++i) {
    const float* in = x.data() + i * x.cols();
    float* out = r.data() + i * c;
    for (int k = 0; k < c; ++k) out[k] = in[2 * k] + in[2 * k + 1];
  }
  return r;
}

Fusion::Fusion(const Model& model) : det_(model.config().detector), cfg_(model.config().fusion) {
  if (!cfg_.enabled) throw ModelError("model " + model.path() + ": the fusion module is disabled in its config");
  const double eps = model.bn_eps().fusion;
  k3_ = Kernel::cube(3, 3);
  conv_out_kernel_ = Kernel::make(3, Vec4i{1, 1, 3, 1}, Vec4i{0, 0, 0, 0});
  auto conv = [&](const std::string& p) { return pad_conv(model.sparse_conv_bn("fusion." + p, eps)); };
  auto ur = [&](const std::string& p, bool inverse) {
    UR u;
    u.conv1 = conv(p + ".transform.conv1");
    u.conv2 = conv(p + ".transform.conv2");
    u.merge = conv(p + ".merge");
    u.has_inverse = inverse;
    if (inverse) u.inverse = conv(p + ".inverse");
    return u;
  };
  inv_out_ = conv("inv_out");
  fuse8_ = conv("fuse8");
  up8_ = ur("up8", true);
  fuse4_ = conv("fuse4");
  up4_ = ur("up4", true);
  fuse2_ = conv("fuse2");
  up2_ = ur("up2", true);
  fuse1_ = conv("fuse1");
  up1_ = ur("up1", false);
  refine_ = conv("refine");
  final_ = conv("final");
  classifier_ = pad_conv(model.sparse_linear("fusion.classifier"));
}

SparseTensor Fusion::ur_block(const UR& ur, const SparseTensor& lateral, const SparseTensor& bottom,
                              int target_set) const {
  // T = SparseBasicBlock(lateral); X = [bottom, T]; out = relu(BN(subm(X))) + R, R[c] = X[2c] + X[2c+1]
  const SparseTensor t = basic_block(lateral, k3_, ur.conv1, ur.conv2, nullptr);
  const SparseTensor x = concat({&bottom, &t});
  const FeatureMatrix reduced = pair_sum(x.feats);
  Epilogue epi;
  epi.relu = true;
  epi.residual = &reduced;
  epi.residual_after_relu = true;
  SparseTensor y = subm_conv(x, k3_, ur.merge, epi);
  if (!ur.has_inverse) return y;
  return transposed_conv(y, target_set, k3_, ur.inverse, Epilogue{true, nullptr});
}

SparseTensor Fusion::with_instances(const SparseTensor& x, int stride, const Detections& det,
                                    const FeatureMatrix* onehot) const {
  if (!cfg_.has_level(stride)) return x;
  if (onehot) return x.replace(concat_features({&x.feats, onehot}));
  const FeatureMatrix oh = instance_onehot(x, det, det_);
  return x.replace(concat_features({&x.feats, &oh}));
}

SparseTensor Fusion::forward(const std::vector<SparseTensor>& levels, const Detections& det, NetworkTrace* trace,
                             StageMarks* marks) const {
  if (levels.size() != 5) throw std::invalid_argument("Fusion::forward needs the 5 encoder levels");
  const SparseTensor &x1 = levels[0], &x2 = levels[1], &x4 = levels[2], &x8 = levels[3], &x_out = levels[4];
  const Epilogue relu{true, nullptr};
  auto mark = [&](const std::string& name) {
    if (marks) marks->mark(name);
  };
  SparseTensor y8 = transposed_conv(x_out, x8.set_id, conv_out_kernel_, inv_out_, relu);
  if (trace) trace->add_sparse("fusion.inv_out", y8);
  y8 = subm_conv(with_instances(y8, 8, det, nullptr), k3_, fuse8_, relu);
  if (trace) trace->add_sparse("fusion.fuse8", y8);
  mark("fusion.level8");
  SparseTensor y4 = subm_conv(with_instances(ur_block(up8_, y8, y8, x4.set_id), 4, det, nullptr), k3_, fuse4_, relu);
  if (trace) trace->add_sparse("fusion.fuse4", y4);
  mark("fusion.up8+fuse4");
  SparseTensor y2 = subm_conv(with_instances(ur_block(up4_, x4, y4, x2.set_id), 2, det, nullptr), k3_, fuse2_, relu);
  if (trace) trace->add_sparse("fusion.fuse2", y2);
  mark("fusion.up4+fuse2");
  // the stride-1 one-hot is used twice (fuse1, final) on the same sites: computed once
  FeatureMatrix onehot1;
  if (cfg_.has_level(1)) onehot1 = instance_onehot(x1, det, det_);
  SparseTensor y1 = subm_conv(with_instances(ur_block(up2_, x2, y2, x1.set_id), 1, det, &onehot1), k3_, fuse1_, relu);
  if (trace) trace->add_sparse("fusion.fuse1", y1);
  mark("fusion.up2+fuse1");
  SparseTensor z = ur_block(up1_, x1, y1, -1);
  if (trace) trace->add_sparse("fusion.up1", z);
  z = subm_conv(z, k3_, refine_, relu);
  if (trace) trace->add_sparse("fusion.refine", z);
  z = subm_conv(with_instances(z, 1, det, &onehot1), k3_, final_, relu);
  if (trace) trace->add_sparse("fusion.final", z);
  SparseTensor logits = linear(z, classifier_);
  if (trace) trace->add_sparse("fusion.classifier", logits);
  mark("fusion.up1+final");
  return logits;
}

}  // namespace insmos
