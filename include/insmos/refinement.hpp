// Instance-based refinement (paper Alg. 1, DESIGN §5) with the history of past instances, and the
// point-in-box tests it and the Segmenter use. Mirrors training/insmos_train/refinement.py and
// inside_box / points_in_boxes of training/insmos_train/data/boxes.py. ROS-free.
//
// Rules, in this order, with the Python side's comparisons (all strict):
//   1. a box whose share of moving points is > alpha0 moves;
//   2. cars with a moving share > alpha1 are counted; with more than beta1 of them every car whose
//      points have moving probability > beta0 for more than half of them moves;
//   3. a box matched (centre moved by the relative pose: |dx|, |dy| < match_xy, |dz| < match_z,
//      every size differs by < match_size) to a moving box in more than theta1 of the past theta0
//      scans moves. The history keeps the refined states, rule 3's included, so a matched box
//      stays moving while it keeps matching (a latch; refinement.py's docstring says why);
//   4. every point in a moving box moves; every point of a box that is not moving and whose moving
//      share is < alpha_static is static (0 switches this off, as in the paper; moving wins where
//      boxes overlap); the others keep the network's label.
// Only scans the network saw with a full window join the Refiner's history (Segmenter passes
// remember_scan): on the first N - 1 scans after a start or reset it calls most objects moving,
// and rule 3 would latch them.
// A box's points are those inside it once lifted by z_lift (tested in double); a point may belong
// to several boxes.
#pragma once

#include <cstdint>
#include <deque>
#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "insmos/types.hpp"  // Box, PointsXYZI

namespace insmos {

/// Thresholds of the instance-based refinement (paper Alg. 1, DESIGN §5).
struct RefinementConfig {
  double alpha0 = 0.6;     // share of moving points that makes a box move
  double alpha1 = 0.3;     // share of moving points that counts a car as moving (scene dynamics)
  double beta0 = 1e-5;     // moving probability a car's points need in a highly dynamic scene
  int beta1 = 5;           // more moving cars than this: the scene is highly dynamic
  int theta0 = 5;          // past scans whose boxes are matched
  int theta1 = 3;          // more matches with moving boxes than this: the box moves
  double z_lift = 0.03;    // boxes are lifted this much (m) before taking their points
  double match_xy = 1.0;   // |dx|, |dy| below this (m) for a match
  double match_z = 0.5;    // |dz| below this (m)
  double match_size = 0.3; // every size differs by less than this (m)
  double alpha_static = 0.0;  // a box no rule moves with a smaller moving share is static (0: off, the paper)
};

/// Points as rows x, y, z (further columns ignored): a float scan or double coordinates.
using PointsXYZd = Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor>;

/// inside_box of boxes.py: p in the box moved up by z_lift (box frame, |local| <= size / 2).
bool inside_box(const Eigen::Vector3d& p, const Box& box, double z_lift = 0.0);

/// box_point_sets of refinement.py: the indices (ascending) of the first `n` points inside each
/// lifted box (n < 0: all rows).
std::vector<std::vector<int64_t>> box_point_sets(const PointsXYZI& points, const std::vector<Box>& boxes,
                                                 double z_lift, int64_t n = -1);
std::vector<std::vector<int64_t>> box_point_sets(const PointsXYZd& xyz, const std::vector<Box>& boxes,
                                                 double z_lift);

/// points_in_boxes of boxes.py: per point (the first `n`; n < 0: all rows) the index of the first
/// (lifted) box that contains it, -1 for none. Same answer as points_in_boxes of box_ops.hpp, with
/// a BEV grid instead of the all-pairs scan (hundreds of boxes over 1 M points stay cheap).
std::vector<int32_t> box_owners(const PointsXYZI& points, const std::vector<Box>& boxes, double z_lift,
                                     int64_t n = -1);
std::vector<int32_t> box_owners(const PointsXYZd& xyz, const std::vector<Box>& boxes, double z_lift);

/// What the history keeps of one scan: copies (never views of the caller's data).
struct PastInstances {
  std::vector<Box> boxes;          // in that scan's sensor frame (Box::moving = refined state)
  std::vector<uint8_t> moving;     // refined moving state per box
  Eigen::Matrix4d pose = Eigen::Matrix4d::Identity();  // that scan's sensor pose (odometry frame)
};

struct RefinementOutput {
  std::vector<uint8_t> moving;      // per point, refined label
  std::vector<uint8_t> box_moving;  // per box, refined state
};

/// For each current box, the number of past scans (history newest first, all of it is used) in
/// which it matches a moving box (count_moving_matches of refinement.py).
std::vector<int64_t> count_moving_matches(const std::vector<Box>& boxes, const Eigen::Matrix4d& pose,
                                          const std::vector<const PastInstances*>& history,
                                          const RefinementConfig& cfg);

/// refine() of refinement.py (Alg. 1) on the first n = moving.size() points; `history` newest
/// first (the first theta0 are used). Box::cls is the label (Car = 0). moving and probability
/// have one entry per point.
RefinementOutput refine(const PointsXYZI& points, const std::vector<uint8_t>& moving,
                        const std::vector<float>& probability, const std::vector<Box>& boxes,
                        const Eigen::Matrix4d& pose, const std::vector<const PastInstances*>& history,
                        const RefinementConfig& cfg);
RefinementOutput refine(const PointsXYZd& xyz, const std::vector<uint8_t>& moving,
                        const std::vector<double>& probability, const std::vector<Box>& boxes,
                        const Eigen::Matrix4d& pose, const std::vector<const PastInstances*>& history,
                        const RefinementConfig& cfg);

/// The Refiner of refinement.py: refine() against its history, then, with remember_scan, the scan
/// joins the history (newest first, at most theta0 scans, stored by value).
class Refiner {
 public:
  explicit Refiner(const RefinementConfig& cfg = RefinementConfig{});

  RefinementOutput operator()(const PointsXYZI& points, const std::vector<uint8_t>& moving,
                              const std::vector<float>& probability, const std::vector<Box>& boxes,
                              const Eigen::Matrix4d& pose, bool remember_scan = true);
  RefinementOutput operator()(const PointsXYZd& xyz, const std::vector<uint8_t>& moving,
                              const std::vector<double>& probability, const std::vector<Box>& boxes,
                              const Eigen::Matrix4d& pose, bool remember_scan = true);

  void reset() { history_.clear(); }
  /// New thresholds from the next call on; a smaller theta0 drops the oldest entries now.
  void set_config(const RefinementConfig& cfg);
  const RefinementConfig& config() const { return cfg_; }
  const std::deque<PastInstances>& history() const { return history_; }  // newest first

 private:
  void remember(const std::vector<Box>& boxes, const std::vector<uint8_t>& box_moving,
                const Eigen::Matrix4d& pose);
  std::vector<const PastInstances*> history_view() const;

  RefinementConfig cfg_;
  std::deque<PastInstances> history_;
};

}  // namespace insmos
