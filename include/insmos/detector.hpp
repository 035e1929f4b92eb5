// Instance detection module (DESIGN §3.2): voxelisation of the current scan (7 features: x, y,
// z, intensity, 3 MotionNet logits), bounded 3D sparse encoder, BEV folding, 2D backbone,
// CenterHead, decoding (peak extraction, stable score sort, rotated NMS). Mirrors
// training/insmos_train/detector.py and box_ops.decode_heads. ROS-free.
#pragma once

#include <array>
#include <vector>

#include "insmos/box_ops.hpp"
#include "insmos/decision.hpp"  // Logits
#include "insmos/nn/dense_conv.hpp"
#include "insmos/model.hpp"
#include "insmos/nn/padded_conv.hpp"
#include "insmos/nn/sparse_conv.hpp"
#include "insmos/trace.hpp"  // NetworkTrace, StageMarks

namespace insmos {

constexpr int kDetectorPointFeatures = 7;

/// The bounded 3D input of the current scan and each point's voxel row (−1 outside the range).
struct DetectorInput {
  SparseTensor x;
  std::vector<int32_t> point_voxel;
};

struct DetectorOutput {
  std::vector<SparseTensor> levels;  // encoder x1, x2, x4, x8 (strides 1, 2, 4, 8) and conv_out
  DenseTensor bev;                   // (C · Z, Y, X), channel = c · Z + z
  DenseTensor head;                  // (n_classes + 8, 2Y, 2X): heatmap logits, then the box code
  Detections detections;
};

/// Integer cells floor((p − min) / voxel) in float32 and whether they lie in the grid.
void voxel_cell(const float* xyz, const std::array<float, 3>& lo, float voxel, const Vec4i& grid, int32_t* cell,
                bool* inside);

/// Dense (C · Z, Y, X) map of a bounded 3D tensor (its shape in units of its stride): channel c · Z + z.
DenseTensor to_bev(const SparseTensor& x);

/// One scan's head output (n_classes heatmap channels, then 8 code channels [dx, dy, z, log l,
/// log w, log h, sin, cos]) -> NMS'd boxes, as box_ops.decode_heads.
Detections decode_heads(const DenseTensor& head, int n_classes, const DetectorConfig& cfg);

class Detector {
 public:
  /// Reads detector.* from the model, BatchNorm folded (eps bn_eps.detector).
  explicit Detector(const Model& model);
  const DetectorConfig& config() const { return cfg_; }

  /// The bounded 3D input: points inside the range, mean of the first max_points_per_voxel
  /// points' [x, y, z, intensity, motion logits] per voxel (voxels in order of their first point).
  DetectorInput voxelize(CoordinateManager& manager, const PointsXYZI& points, const Logits& motion_logits,
                         ThreadPool* pool = nullptr) const;

  /// Encoder, BEV, backbone, head, decoding. Records detector.encoder.*, detector.bev,
  /// detector.backbone, detector.head.{0,1} in `trace`, the stage times in `marks`.
  DetectorOutput forward(const SparseTensor& x, NetworkTrace* trace = nullptr, StageMarks* marks = nullptr) const;

 private:
  DetectorConfig cfg_;
  Kernel k3_, conv_out_kernel_;
  PaddedConv conv_input_, conv1_, conv_out_;
  std::array<std::array<PaddedConv, 3>, 3> stages_;  // conv2..conv4: down, subm1, subm2
  std::vector<Conv2dWeight> bev_convs_;
  ConvTranspose2dWeight bev_up_;
  Conv2dWeight head_;  // heatmap and box 1×1 convs stacked: n_classes + 8 outputs
};

}  // namespace insmos
