// The window of the last N scans aligned into the current sensor frame (DESIGN §2, mirrors
// ScanWindow in training/insmos_train/scan_window.py). ROS-free.
//
// Past scans are chosen by timestamp: for j = 1 .. N-1 the stored scan whose stamp is closest to
// stamp - j * delta_t, if closer than delta_t / 2 (so 10 Hz and 20 Hz sensors both work); a stored
// scan serves at most one j, and on equal gaps the older scan wins (the Python loop's strict `<`).
// A stamp that does not increase clears the history. Points that are not finite (any of x, y, z,
// intensity) or lie beyond max_range of their own sensor never enter the window.
#pragma once

#include <array>
#include <cstdint>
#include <deque>
#include <memory>
#include <optional>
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

/// A scan's points as odometry-frame cells (motion_net.frame = "odometry"): n × 3 int64, row-major.
using OdometryCells = std::vector<int64_t>;

/// scan_window.odometry_cells: per point and axis d, x_o = R[d,0]·x + R[d,1]·y + R[d,2]·z + T[d]
/// summed left to right in double from the float point, then floor(x_o / voxel_size) in double
/// (pose = the scan's own sensor pose). A past scan's cells are then the same in every window.
/// std::out_of_range for a cell beyond int64 (absurd poses).
OdometryCells odometry_cells(const PointsXYZI& points, const Eigen::Isometry3d& pose, double voxel_size,
                             ThreadPool* pool = nullptr);

/// MotionNet's coarsest stride (three stride-2 levels): anchors are multiples of it, so that
/// moving the anchor shifts every level's sites by whole cells and changes no feature.
constexpr int64_t kOdometryAnchorStep = 8;

/// scan_window.odometry_anchor: the multiple of kOdometryAnchorStep cells at or below the cell of
/// the sensor's position, floor(T / voxel_size) in double.
std::array<int64_t, 3> odometry_anchor(const Eigen::Isometry3d& pose, double voxel_size);

/// The network's input for the newest scan: window points (current scan first, then j = 1, 2, ...)
/// aligned into the current sensor frame, with their time coordinate -j.
struct Window {
  PointsXYZI points;            // x, y, z, intensity
  std::vector<int32_t> t;       // 0 for the current scan, -j for the scan j steps back
  int64_t n_current = 0;        // the first n_current rows are the current scan's valid points
  int scans = 0;                // scans in the window (<= N)
  std::vector<int> offsets;     // j of each scan in the window, in order (offsets[0] == 0)
  std::vector<uint64_t> ids;    // each window scan's push number (ScanWindow::push), in order
  std::vector<double> stamps;   // each window scan's stamp, in order
  Eigen::Isometry3d pose = Eigen::Isometry3d::Identity();  // the current scan's sensor pose
  /// Odometry windows (a ScanWindow with an odometry voxel size): every window scan's cells,
  /// computed once when it was pushed, in order. The past scans are then not aligned: points
  /// and t hold the current scan only (MotionNet reads the cells; the detector, fusion and
  /// refinement read the current scan alone).
  std::vector<std::shared_ptr<const OdometryCells>> cells;
  bool odometry() const { return !cells.empty(); }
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
  /// n_scans >= 1, delta_t > 0, max_range > 0 (std::invalid_argument otherwise). With an
  /// odometry voxel size (motion_net.voxel_size of an odometry-frame model), each pushed scan's
  /// odometry cells are computed once, when it is pushed, and its windows are odometry windows.
  explicit ScanWindow(const WindowConfig& config, std::optional<double> odometry_voxel = std::nullopt);

  /// Adds the newest scan; returns its per-point validity (1 = finite and within max_range).
  /// Resets the history first when stamp <= the previous stamp (then reset_count() grows).
  /// Stored scans older than (N-1)·delta_t + delta_t/2 before `stamp` are dropped.
  /// A non-finite stamp or pose is a std::invalid_argument (nothing is changed).
  std::vector<uint8_t> push(const PointsXYZI& points, const Eigen::Isometry3d& pose, double stamp,
                            ThreadPool* pool = nullptr);

  /// The window of the newest scan. Alignment: T = inv(pose_now) * pose_j in double precision,
  /// applied in double to each float point, the result rounded to float (like the Python side);
  /// odometry windows align nothing (Window::cells). Empty (scans == 0) before the first push.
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
    uint64_t id;
    std::shared_ptr<const OdometryCells> cells;  // odometry windows only
  };
  int n_scans_;
  double delta_t_, max_range_;
  std::optional<double> odometry_voxel_;
  uint64_t pushed_ = 0;  // ids are never reused, not even across resets (MotionStream keys by them)
  std::deque<Frame> history_;  // oldest first
  long resets_ = 0;
};

}  // namespace insmos
