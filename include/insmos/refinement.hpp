// Instance-based refinement (paper Alg. 1, DESIGN §5) with the history of past instances, and the
// table of its parameters (refinement_parameters.def). Mirrors training/insmos_train/refinement.py;
// the points in each box come from box_ops.hpp. ROS-free.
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
#include <map>
#include <string>
#include <vector>

#include <Eigen/Core>
#include <Eigen/Geometry>

#include "insmos/box_ops.hpp"  // PointsXYZd, box_point_sets
#include "insmos/types.hpp"    // Box, PointsXYZI

namespace insmos {

/// Thresholds of the instance-based refinement (paper Alg. 1, DESIGN §5): one member per line of
/// refinement_parameters.def, with the default written there (alpha0 = 0.6, alpha1 = 0.3,
/// beta0 = 1e-5, beta1 = 5, theta0 = 5, theta1 = 3, z_lift = 0.03, match_xy = 1, match_z = 0.5,
/// match_size = 0.3, alpha_static = 0).
struct RefinementConfig {
#define INSMOS_REFINEMENT_PARAMETER(name, type, default_value, low, high, optional, doc) type name = default_value;
#include "insmos/refinement_parameters.def"
#undef INSMOS_REFINEMENT_PARAMETER
};

/// One row of refinement_parameters.def: what every front end needs to read, check, show or
/// write a threshold by name (the model loader, ROS parameters, dynamic_reconfigure, diagnostics,
/// insmos_offline --refinement).
struct RefinementParameter {
  const char* name;
  bool integer;          // an int member: values must be whole numbers
  double default_value;  // RefinementConfig's
  double low, high;      // the allowed range, inclusive
  bool optional;         // a model file may lack it (exported before it existed): the default
  const char* doc;       // one line
  double RefinementConfig::*real;  // the member (null for an int one)
  int RefinementConfig::*count;    // the member (null for a double one)

  double get(const RefinementConfig& config) const;
  /// Sets the member; std::invalid_argument "NAME: expected ..." when `value` is out of [low, high]
  /// or, for an int, not a whole number.
  void set(RefinementConfig& config, double value) const;
};

/// Every parameter, in the table's order.
const std::vector<RefinementParameter>& refinement_parameters();
/// The row named `name`; null when there is none.
const RefinementParameter* find_refinement_parameter(const std::string& name);

/// std::invalid_argument "NAME: expected a value in [low, high], got V" for the first threshold out
/// of its range. Every RefinementConfig the core takes in (a model's, SegmenterConfig's
/// overrides applied, set_refinement) is checked with it.
void validate_refinement(const RefinementConfig& config);

/// Thresholds by name: the one way to override a model's (ROS parameters, insmos_offline
/// --refinement NAME=VALUE, SegmenterConfig::refinement).
using RefinementOverrides = std::map<std::string, double>;

/// `base` with every override applied, validated; std::invalid_argument naming the parameter for
/// an unknown name, a fraction given to an int or a value out of range.
RefinementConfig apply_overrides(const RefinementOverrides& overrides, RefinementConfig base);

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
