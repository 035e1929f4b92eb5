// Upsample fusion module with the instance pyramid (DESIGN §3.3): UR blocks climb from the
// encoder's stride-8 level back to stride 1; at the strides in fusion.instance_levels every voxel
// gets the one-hot class of the predicted box containing it. Mirrors
// training/insmos_train/fusion.py. ROS-free.
#pragma once

#include <array>
#include <vector>

#include "insmos/box_ops.hpp"
#include "insmos/model.hpp"
#include "insmos/nn/padded_conv.hpp"
#include "insmos/nn/sparse_conv.hpp"
#include "insmos/trace.hpp"  // NetworkTrace, StageMarks

namespace insmos {

/// (rows × n_classes) one-hot of the class of the box containing each voxel of the 3D tensor x
/// (cells = coords / stride, box scaled to that stride), as Fusion.instance_onehot.
FeatureMatrix instance_onehot(const SparseTensor& x, const Detections& detections, const DetectorConfig& det);

/// X[:, 2c] + X[:, 2c + 1] for c < cols / 2 (the UR block's channel reduction R).
FeatureMatrix pair_sum(const FeatureMatrix& x);

class Fusion {
 public:
  /// Reads fusion.* from the model, BatchNorm folded (eps bn_eps.fusion).
  explicit Fusion(const Model& model);

  /// levels: the detector encoder's x1, x2, x4, x8, conv_out. Returns the 3 logits per site of
  /// x1 (stride 1). Records fusion.inv_out, fuse8, fuse4, fuse2, fuse1, up1, refine, final and
  /// classifier in `trace`.
  SparseTensor forward(const std::vector<SparseTensor>& levels, const Detections& detections,
                       NetworkTrace* trace = nullptr, StageMarks* marks = nullptr) const;

 private:
  struct UR {
    PaddedConv conv1, conv2, merge, inverse;
    bool has_inverse = false;
  };
  SparseTensor ur_block(const UR& ur, const SparseTensor& lateral, const SparseTensor& bottom, int target_set) const;
  SparseTensor with_instances(const SparseTensor& x, int stride, const Detections& det, const FeatureMatrix* onehot) const;

  DetectorConfig det_;
  FusionConfig cfg_;
  Kernel k3_, conv_out_kernel_;
  PaddedConv inv_out_, fuse8_, fuse4_, fuse2_, fuse1_, refine_, final_, classifier_;
  UR up8_, up4_, up2_, up1_;
};

}  // namespace insmos
