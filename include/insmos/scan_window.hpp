// The window of the last N scans aligned into the current sensor frame (DESIGN §2, mirrors
// ScanWindow in training/insmos_train/scan_window.py). ROS-free.
//
// Past scans are chosen by timestamp: for j = 1 .. N-1 the stored scan whose stamp is closest to
// stamp - j * delta_t, if closer than delta_t / 2 (so 10 Hz and 20 Hz sensors both work); a stored
// scan serves at most one j, and on equal gaps the older scan wins (the Python loop's strict `<`).
// A stamp that does not increase clears the history. Points that are not finite (any of x, y, z,
// intensity) or lie beyond max_range of their own sensor never enter the window.
#pragma once

#include <cstdint>
#include <deque>
#include <vector>

#include <Eigen/Geometry>

#include "insmos/types.hpp"  // PointsXYZI

namespace insmos {

class ThreadPool;  // thread_pool.hpp

/// The window's parameters: the `window` section of an exported model (ModelInfo::window).
struct WindowConfig {
  int n_scans = 10;          // window length N (>= 1)
  double delta_t = 0.1;      // seconds between window scans (> 0)
  double max_range = 150.0;  // points farther from their own sensor are not used (m, > 0)
};

/// The network's input for the newest scan: window points (current scan first, then j = 1, 2, ...)
/// aligned into the current sensor frame, with their time coordinate -j.
struct Window {
  PointsXYZI points;            // x, y, z, intensity
  std::vector<int32_t> t;       // 0 for the current scan, -j for the scan j steps back
  int64_t n_current = 0;        // the first n_current rows are the current scan's valid points
  int scans = 0;                // scans in the window (<= N)
  std::vector<int> offsets;     // j of each scan in the window, in order (offsets[0] == 0)
};

/// valid_mask of scan_window.py: every column finite and x² + y² + z² <= max_range², all in float32
/// (the squares rounded, then summed x, y, z in that order, against float(max_range)²).
std::vector<uint8_t> valid_points(const PointsXYZI& points, double max_range);

/// align() of scan_window.py: T = inv(pose_to) * pose_from (general 4x4 inverse, double), applied
/// in double to each point, rounded to float; the intensity is copied.
PointsXYZI align_points(const PointsXYZI& points, const Eigen::Isometry3d& pose_from,
                        const Eigen::Isometry3d& pose_to, ThreadPool* pool = nullptr);

class ScanWindow {
 public:
  /// n_scans >= 1, delta_t > 0, max_range > 0 (std::invalid_argument otherwise).
  explicit ScanWindow(const WindowConfig& config);

  /// Adds the newest scan; returns its per-point validity (1 = finite and within max_range).
  /// Resets the history first when stamp <= the previous stamp (then reset_count() grows).
  /// Stored scans older than (N-1)·delta_t + delta_t/2 before `stamp` are dropped.
  /// A non-finite stamp or pose is a std::invalid_argument (nothing is changed).
  std::vector<uint8_t> push(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp);

  /// The window of the newest scan. Alignment: T = inv(pose_now) * pose_j in double precision,
  /// applied in double to each float point, the result rounded to float (like the Python side).
  /// Empty (scans == 0) before the first push.
  Window window(ThreadPool* pool = nullptr) const;

  void clear();
  int n_scans() const { return n_scans_; }
  double delta_t() const { return delta_t_; }
  double max_range() const { return max_range_; }
  long reset_count() const { return resets_; }
  std::size_t stored_scans() const { return history_.size(); }

 private:
  struct Frame {
    PointsXYZI points;  // valid points only
    Eigen::Isometry3d pose;
    double stamp;
  };
  int n_scans_;
  double delta_t_, max_range_;
  std::deque<Frame> history_;  // oldest first
  long resets_ = 0;
};

}  // namespace insmos
