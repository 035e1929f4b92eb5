// The one entry point of the core: scan + pose + stamp in, per-point moving labels and boxes out.
// Mirrors training/insmos_train/segmenter.py (window -> network -> refinement). ROS-free.
#pragma once

#include <cstddef>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include <Eigen/Geometry>

#include "insmos/box_filter.hpp"  // MinBoxScore
#include "insmos/intensity.hpp"
#include "insmos/model.hpp"       // ModelInfo
#include "insmos/refinement.hpp"  // RefinementConfig
#include "insmos/types.hpp"       // PointsXYZI, Box

namespace insmos {

struct SegmenterConfig {
  std::string model_path;                 // NAME.json; NAME.safetensors beside it
  int num_threads = 2;                    // results do not depend on it; < 1: all cores
  bool refine = true;                     // run the instance-based refinement
  bool prune = true;                      // MotionNet computes only what the current scan's labels
                                          // need (exact: the same labels; false: the whole window)
  bool stream = true;                     // a streamable model (causal, odometry frame) computes
                                          // MotionNet once per scan (motion_stream.hpp); false:
                                          // the windowed pass (same labels on regular timing)
  std::optional<int> n_scans;             // override the model's window length
  RefinementOverrides refinement;         // thresholds by name over the model's (refinement.hpp)
  IntensityConfig intensity;              // input intensities into [0, 1] (intensity.hpp)
  MinBoxScoreOverrides min_box_score;     // per class over the model's (box_filter.hpp)
};

/// Milliseconds spent per stage of one scan (train.py predict's "window", "network", "refinement"
/// and "total" are window, motion_net + detector + fusion, refinement and total).
struct StageTimings {
  double window = 0;      // validity filter, alignment, 4D voxels
  double motion_net = 0;
  double detector = 0;    // voxelisation, encoder, BEV backbone, head, decoding + NMS
  double fusion = 0;
  double refinement = 0;  // refinement (when on) and the per-point instance ids
  double total = 0;
  double network_input = 0;  // the 4D quantisation + voxelisation part of `window`
  double network() const { return motion_net + detector + fusion; }
};

struct SegmentationResult {
  std::vector<std::uint8_t> moving;       // per input point, final label (1 = moving)
  std::vector<float> probability;         // per input point, network moving probability (0 if unused)
  std::vector<std::int32_t> instance;     // per input point, 1 + index into boxes, 0 = none
  std::vector<std::uint8_t> valid;        // per input point, 1 if it entered the network
  std::vector<Box> boxes;                 // detected boxes at or above their class's min_box_score
                                          // (sensor frame), with their moving state
  std::size_t boxes_below_min_score = 0;  // detected boxes not answered (box_filter.hpp)
  std::size_t invalid_points = 0;         // NaN/Inf or beyond max_range: answered static
  bool history_reset = false;             // the stamp went backwards: the window restarted
  int window_scans = 0;                   // scans in this window (N, fewer after a start/reset)
  /// Set on the one scan that decided the intensity range: the divisor chosen (1, 255 or 65535).
  /// A front end says so once (a divisor other than 1 means the sensor's values were rescaled).
  std::optional<float> intensity_divisor_decided;
  StageTimings timings;
  std::vector<std::uint8_t> network_moving;  // per input point, the network's label before refinement
  /// The network's finer stages in run order (NetworkOutput::stage_ms), milliseconds.
  std::vector<std::pair<std::string, double>> network_stages;
};

/// What Segmenter::remember did with a scan.
struct RememberedScan {
  std::size_t invalid_points = 0;  // NaN/Inf or beyond max_range: not in the window
  bool history_reset = false;      // the stamp went backwards: the window restarted
  std::optional<float> intensity_divisor_decided;  // as SegmentationResult's
  double ms = 0;                   // time spent
};

class Segmenter {
 public:
  /// Loads the model; throws std::runtime_error (a ModelError) naming the file/tensor/field, or
  /// std::invalid_argument for a bad n_scans or refinement override.
  explicit Segmenter(const SegmenterConfig& config);
  ~Segmenter();
  Segmenter(const Segmenter&) = delete;
  Segmenter& operator=(const Segmenter&) = delete;

  /// One scan in the sensor frame, the sensor pose in a fixed odometry frame, its stamp (s).
  /// Every point is answered. A stamp that does not increase resets the window and the history.
  /// A non-finite stamp or pose is a std::invalid_argument (the state is then unchanged).
  SegmentationResult process(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp);

  /// A scan that is not answered but joins the window, as process() would put it there: a front
  /// end that cannot keep up with its sensor (the node's `overloaded` scans) remembers the scans
  /// it skips, so that the scans it answers see the full window the model was trained on, not a
  /// window with holes. It costs the window's bookkeeping, and for a streaming model the scan's
  /// MotionNet slice; the detector, the fusion and the refinement do not run, and the
  /// refinement's history does not see the scan. Same errors and reset rule as process().
  RememberedScan remember(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp);

  /// Forget the window and the refinement history.
  void reset();

  /// New refinement thresholds from the next scan on (e.g. from dynamic_reconfigure);
  /// std::invalid_argument naming the first one out of its range (nothing changes then).
  void set_refinement(const RefinementConfig& refinement);
  const RefinementConfig& refinement() const;
  /// Scans in the refinement's history (only full windows join it; at most theta0).
  std::size_t refinement_history_size() const;

  /// Per class the score a box needs to be answered, from the next scan on; std::invalid_argument
  /// naming the class's parameter when one is out of [0, 1] (nothing changes then).
  void set_min_box_score(const MinBoxScore& min_score);
  const MinBoxScore& min_box_score() const;

  const ModelInfo& model_info() const;
  /// The window length in use (SegmenterConfig::n_scans, else the model's) and the thread count.
  int n_scans() const;
  int num_threads() const;
  /// True when MotionNet streams (a causal odometry-frame model and SegmenterConfig::stream).
  bool streams() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace insmos
