// Box geometry of the network and the refinement, mirrored line by line from
// training/insmos_train/box_ops.py (rotated BEV IoU by Sutherland–Hodgman clipping, greedy NMS with
// the bounding-circle pre-check, the instance pyramid's voxels in boxes) and
// training/insmos_train/data/boxes.py (points in boxes). Double precision throughout. ROS-free.
#pragma once

#include <array>
#include <cstdint>
#include <vector>

#include "insmos/nn/sparse_tensor.hpp"  // FeatureMatrix
#include "insmos/nn/thread_pool.hpp"
#include "insmos/types.hpp"  // Box, PointsXYZI

namespace insmos {

/// [x, y, z, l, w, h, yaw] (z = centre), as the Python side's box rows.
using BoxParams = std::array<double, 7>;
using BevPoint = std::array<double, 2>;

BoxParams box_params(const Box& box);

/// Decoded detections of one scan, in NMS order (best first).
struct Detections {
  std::vector<BoxParams> boxes;
  std::vector<int> labels;
  std::vector<double> scores;
  size_t size() const { return boxes.size(); }
};

/// Counter-clockwise BEV corners of one box.
std::array<BevPoint, 4> bev_corners(const BoxParams& box);
/// IoU of the BEV rectangles of two boxes (0 when their bounding circles are apart).
double bev_iou(const BoxParams& a, const BoxParams& b);
/// Greedy class-agnostic rotated-BEV NMS: boxes visited by score, descending (ties: lower index
/// first); a kept box suppresses later ones with IoU > iou_threshold; at most max_keep kept.
/// Returns the kept indices in visiting order.
std::vector<int64_t> nms_bev(const std::vector<BoxParams>& boxes, const std::vector<double>& scores,
                             double iou_threshold, int max_keep);

/// Instance pyramid (DESIGN §3.3): one-hot (n × n_classes) where the integer voxel index
/// `cells[i]` (x, y, z in units of the level's stride) lies in a box of that class, the box scaled
/// into the same units: centre (b − origin) / (voxel_size · stride), half sizes b / scale / 2.
FeatureMatrix voxels_in_boxes(const int32_t* cells, int64_t n, const Detections& detections, int n_classes,
                              const std::array<double, 3>& origin, double voxel_size, int stride,
                              ThreadPool* pool = nullptr);

// ---------------------------------------------------------------- points in boxes
// The one point-in-box implementation (the refinement, the Segmenter's instances and the tests use
// it), as inside_box / points_in_boxes of training/insmos_train/data/boxes.py: a point is in a box
// lifted by z_lift when its box-frame coordinates satisfy |local| <= size / 2, in double. A BEV
// grid of the points keeps hundreds of boxes over 1 M points cheap; the answers are those of the
// all-pairs test.

/// Points as rows x, y, z (further columns ignored): a float scan or double coordinates.
using PointsXYZd = Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor>;

/// inside_box of boxes.py: p in the box moved up by z_lift.
bool inside_box(const Eigen::Vector3d& p, const Box& box, double z_lift = 0.0);

/// box_point_sets of refinement.py: the indices (ascending) of the first `n` points inside each
/// lifted box (n < 0: all rows).
std::vector<std::vector<int64_t>> box_point_sets(const PointsXYZI& points, const std::vector<Box>& boxes,
                                                 double z_lift, int64_t n = -1);
std::vector<std::vector<int64_t>> box_point_sets(const PointsXYZd& xyz, const std::vector<Box>& boxes,
                                                 double z_lift);

/// points_in_boxes of boxes.py: per point (the first `n`; n < 0: all rows) the index of the first
/// box that contains it (the box lifted by z_lift), −1 for none. Only points within the box's
/// bounding square (half side 0.5 · hypot(l, w), not lifted) are tested.
std::vector<int32_t> points_in_boxes(const PointsXYZI& points, const std::vector<Box>& boxes, double z_lift = 0.0,
                                     int64_t n = -1);
std::vector<int32_t> points_in_boxes(const PointsXYZd& xyz, const std::vector<Box>& boxes, double z_lift);
std::vector<int32_t> points_in_boxes(const PointsXYZI& points, const std::vector<BoxParams>& boxes, double z_lift = 0.0);

}  // namespace insmos
